"""Shared real fixtures of the flow tests: one build and one trained model per test session,
read-only; every test gets its own copy (tests/shared_roots.py), so what one test writes or
deletes never reaches another. The flows run with a catalog of small evaluation counts
(``small_catalog``), which no test here measures."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.shared_roots import copy_data_root, small_catalog

CATS = ["The Eiffel Tower", "teddy-bear", "alarm clock"]
SPLIT = {"split": {"train": 0.6, "val": 0.2, "test": 0.2}}


@pytest.fixture(scope="session")
def flow_catalog(tmp_path_factory) -> Path:
    return small_catalog(tmp_path_factory.mktemp("catalog") / "catalog.yaml")


def _made_once(tmp_path_factory, name: str, make) -> Path:
    """``<shared>/<name>``, made by ``make(folder)`` once per test session: under pytest-xdist
    the first worker to ask makes it (a file lock) and the other waits for it, instead of
    making its own (one build and one training fewer on 2 cores)."""
    import os

    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # the workers' common folder
    folder, done = shared / name, shared / f"{name}.done"
    with FileLock(str(shared / f"{name}.lock")):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)  # a worker that failed half-way
            folder.mkdir(parents=True)
            make(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def built_once(prefect_api, fixtures_dir, flow_catalog, tmp_path_factory) -> Path:
    """``<base>/source`` (the fixture drawings) and ``<base>/data``: the three categories built."""
    from flows.build_dataset import build_dataset

    def make(base: Path) -> None:
        shutil.copytree(fixtures_dir, base / "source")
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("TRAJECTORY_CATALOG", str(flow_catalog))
            mp.delenv("MLFLOW_TRACKING_URI", raising=False)
            build_dataset(source=str(base / "source"), categories=CATS, data_root=str(base / "data"), overrides=SPLIT)

    return _made_once(tmp_path_factory, "built-once", make)


@pytest.fixture(scope="session")
def trained_once(built_once, flow_catalog, tmp_path_factory) -> Path:
    """A copy of ``built_once`` with ``cvae-latent16-fit`` v1, the champion (one epoch)."""
    from flows.train import train

    def make(folder: Path) -> None:
        base = copy_data_root(built_once, folder / "base")
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("TRAJECTORY_CATALOG", str(flow_catalog))
            mp.delenv("MLFLOW_TRACKING_URI", raising=False)
            train(latents=[16], recipes=["fit"], epochs=1, data_root=str(base / "data"))

    return _made_once(tmp_path_factory, "trained-once", make) / "base"


def _own_copy(base: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, flow_catalog: Path) -> Path:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setenv("TRAJECTORY_CATALOG", str(flow_catalog))
    copy_data_root(base, tmp_path / "base")
    return tmp_path / "base" / "data"


@pytest.fixture()
def built(built_once, tmp_path, monkeypatch, flow_catalog) -> Path:
    """This test's data root: the three categories built (``root.parent / "source"``: their drawings)."""
    return _own_copy(built_once, tmp_path, monkeypatch, flow_catalog)


@pytest.fixture()
def trained(trained_once, tmp_path, monkeypatch, flow_catalog) -> Path:
    """This test's data root: built, with ``cvae-latent16-fit`` v1 as the champion."""
    return _own_copy(trained_once, tmp_path, monkeypatch, flow_catalog)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_call(item):
    """Prefect's console log writes into this test's captured stderr (tests/shared_roots.py), so
    a test that reads stderr sees what a user would, and no closed stream of an earlier test.
    Here, not in a fixture: capsys swaps sys.stderr in only for the call."""
    from tests.shared_roots import prefect_console_to_current_stderr

    prefect_console_to_current_stderr()
