"""The package as users get it: importable from any folder, without Prefect, and installable
as a wheel (not only editable) with its catalog and sample data."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _py(code: str, cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_importing_the_library_never_imports_prefect(tmp_path):
    code = ("import importlib, pkgutil, sys, trajectory_lib\n"
            "names = [m.name for m in pkgutil.walk_packages(trajectory_lib.__path__, 'trajectory_lib.')]\n"
            "for n in names: importlib.import_module(n)\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('prefect', 'prefect_dask', 'flows', 'tasks'))\n"
            "print(len(names), bad)\nassert not bad, bad\n")
    proc = _py(code, ROOT, dict(os.environ))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert int(proc.stdout.split()[0]) >= 20  # the walk saw the subpackages


def test_the_library_imports_from_the_temp_folder_after_making_its_urdf(tmp_path):
    """The URDF cache once lived in <tmp>/trajectory_lib/, which a script run from <tmp> then
    imported as a namespace package instead of the real one."""
    env = {**os.environ, "TMPDIR": str(tmp_path), "HOME": str(tmp_path / "home")}
    env.pop("TRAJECTORY_CACHE_DIR", None)
    env.pop("XDG_CACHE_HOME", None)
    made = _py("from trajectory_lib.robot.panda import pen_urdf; print(pen_urdf())", tmp_path, env)
    assert made.returncode == 0, made.stderr
    assert not (tmp_path / "trajectory_lib").exists()
    again = _py("from trajectory_lib import __version__; from trajectory_lib.robot.panda import PandaModel; "
                "print(__version__, PandaModel().urdf_path)", tmp_path, env)
    assert again.returncode == 0, again.stderr
    assert "trajectory-lib" in again.stdout


@pytest.mark.slow
def test_a_non_editable_install_finds_its_catalog_and_sample(tmp_path):
    wheels = tmp_path / "wheels"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation",
                            "-w", str(wheels), str(ROOT)], capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stderr[-2000:]
    # the metadata is current: an SPDX license expression and license-files (PEP 639); the
    # `license = {text = ...}` table it replaced made setuptools warn on every install
    assert "Deprecat" not in built.stdout + built.stderr, [line for line in (built.stdout + built.stderr).splitlines()
                                                           if "Deprecat" in line]
    import zipfile

    with zipfile.ZipFile(next(wheels.glob("trajectory_lib-*.whl"))) as whl:
        meta = whl.read(next(n for n in whl.namelist() if n.endswith(".dist-info/METADATA"))).decode()
        assert "License-Expression: Apache-2.0 AND CC-BY-4.0" in meta
        assert any(n.endswith("licenses/LICENSE") for n in whl.namelist())
    target = tmp_path / "site"
    wheel = next(wheels.glob("trajectory_lib-*.whl"))
    inst = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
                           str(wheel)], capture_output=True, text=True, timeout=600)
    assert inst.returncode == 0, inst.stderr[-2000:]
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(target)}
    env.pop("TRAJECTORY_DATA_ROOT", None)
    env.pop("TRAJECTORY_CATALOG", None)
    code = ("import trajectory_lib\n"
            "from trajectory_lib.core.catalog import Catalog\n"
            "from trajectory_lib.sketches.quickdraw import sample_source\n"
            "c = Catalog.load()\n"
            "print(trajectory_lib.__file__); print(c.source_file); print(c.data_root)\n"
            "print(len(list((sample_source() / 'simplified').glob('*.ndjson'))), c.run_defaults['ingest']['categories'])\n")
    proc = _py(code, work, env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    package, catalog, data_root, sample = proc.stdout.splitlines()
    assert package.startswith(str(target)) and catalog.startswith(str(target))
    assert Path(data_root) == work / "data"  # never inside site-packages
    assert sample.startswith("8 ")
