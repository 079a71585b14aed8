"""Helpers for tests that share what is slow to make (a helper, not a test).

* :func:`small_catalog`: the project's catalog with small evaluation and animation counts, for a
  test that runs an evaluation or a generation without measuring those counts;
* :func:`copy_data_root`: a writable copy of a data root that a session fixture built (and
  trained) once, with the MLflow store's absolute paths moved to the copy, so a test that
  deletes or adds to it never touches the shared original.
"""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path
from typing import Any

import yaml

from trajectory_lib.core.catalog import default_catalog_path

SMALL_EVALUATION = {"commands_per_task": 3, "pose_samples": 6, "path_samples": 4, "refine_steps": 5,
                    "interpolation_steps": 3, "noise_sweep": [0.001]}
SMALL_ANIMATION = {"per_task": 1, "frames": 6, "width": 96, "height": 72}


def small_catalog(path: Path, **sections: dict[str, Any]) -> Path:
    """Write the project's catalog with SMALL_EVALUATION, SMALL_ANIMATION and ``sections``
    (``train={"loop": {...}}``: merged one level deep) to ``path``; returns it."""
    raw = yaml.safe_load(default_catalog_path().read_text())
    raw["evaluate"].update(SMALL_EVALUATION)
    raw["generate"]["animation"] = {**raw["generate"].get("animation", {}), **SMALL_ANIMATION}
    for name, values in sections.items():
        for key, value in values.items():
            if isinstance(value, dict) and isinstance(raw[name].get(key), dict):
                raw[name][key] = {**raw[name][key], **value}
            else:
                raw[name][key] = value
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def copy_data_root(src: Path, dst: Path) -> Path:
    """Copy the folder ``src`` (a data root and whatever lies beside it in the same parent
    layout) to ``dst``; every text value in the MLflow SQLite stores under it that names ``src``
    (artifact locations, model version sources) is made to name ``dst``."""
    shutil.copytree(src, dst, symlinks=True)
    for db in dst.rglob("mlflow.db"):
        with sqlite3.connect(db) as con:
            tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
            for table in tables:
                columns = [r[1] for r in con.execute(f'PRAGMA table_info("{table}")')
                           if any(t in (r[2] or "").upper() for t in ("CHAR", "TEXT", "CLOB"))]
                for c in columns:
                    con.execute(f'UPDATE "{table}" SET "{c}" = replace("{c}", ?, ?) WHERE instr("{c}", ?) > 0',
                                (str(src), str(dst), str(src)))
        con.close()
    return dst


def prefect_console_to_current_stderr() -> None:
    """Point Prefect's console log handlers at the current ``sys.stderr``. They keep the stream
    that was current when Prefect set up logging: in a test session, the first test's captured
    stream, closed by the time a later test runs a flow (pytest's capsys swaps it per test)."""
    import logging
    import sys

    from prefect.logging.handlers import PrefectConsoleHandler

    # every handler alive (logging's own weak list): also those no logger lists any more
    for ref in list(logging._handlerList):  # noqa: SLF001
        handler = ref()
        if isinstance(handler, PrefectConsoleHandler):
            handler.stream = sys.stderr  # not setStream: it flushes the old, closed stream
            handler.console.file = sys.stderr
