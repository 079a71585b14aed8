"""Where numba keeps the compiled kernels on disk: a folder named by the digest of every kernel
module's source, under the project's cache folder.

Why: numba re-compiles a cached function only when its own file changes, and the kernels call
each other across files (``fk_kernel.frames_one`` from the IK and from the planner's checks).
With the in-tree cache an edit of one file would leave the others running the old code
(reproduced). A new digest means a new folder, so every kernel compiles afresh (~8 s, once).
A ``NUMBA_CACHE_DIR`` in the environment wins. Each kernel module calls :func:`use` before its
first ``@njit(cache=True)``.
"""

from __future__ import annotations

import hashlib
import os
from functools import lru_cache
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
KERNEL_FILES = ("robot/fk_kernel.py", "robot/ik_kernel.py", "planning/scene_kernel.py", "simulation/kernels.py")


@lru_cache(maxsize=None)
def cache_folder() -> Path:
    """``<cache>/numba/<digest>``; ``<cache>``: ``$TRAJECTORY_CACHE_DIR`` or ``~/.cache/trajectory-lib``
    (the temporary Prefect server's database lives there too)."""
    digest = hashlib.sha256(b"".join((_ROOT / f).read_bytes() for f in KERNEL_FILES)).hexdigest()[:16]
    base = Path(os.environ.get("TRAJECTORY_CACHE_DIR") or Path.home() / ".cache" / "trajectory-lib")
    return base / "numba" / digest


def use() -> None:
    """Point numba's disk cache at :func:`cache_folder` (unless ``NUMBA_CACHE_DIR`` is set). If the
    folder cannot be made, numba falls back to its own in-tree cache."""
    from numba import config

    if not os.environ.get("NUMBA_CACHE_DIR"):
        config.CACHE_DIR = str(cache_folder())
