"""Cache keys that survive across flow runs and notice what Prefect's INPUTS cannot.

Prefect hashes a path by its string and TASK_SOURCE covers only the task's own source
(shared/NOTES.md), so every stage key also holds:
* the sha256 of the *content* of each input file named by the task's path parameters;
* a fingerprint of the library modules the stage calls (their source bytes).
The run configuration arrives as task parameters, so INPUTS covers it.
"""

from __future__ import annotations

import hashlib
import inspect
from collections.abc import Callable, Iterable
from functools import lru_cache
from pathlib import Path
from types import ModuleType
from typing import Any

from prefect.cache_policies import INPUTS, TASK_SOURCE, CacheKeyFnPolicy, CachePolicy

from trajectory_lib.core.fileio import sha256_file


@lru_cache(maxsize=None)
def _module_digest(module_file: str) -> str:
    return hashlib.sha256(Path(module_file).read_bytes()).hexdigest()


def code_fingerprint(modules: Iterable[ModuleType | Path]) -> str:
    """Of modules, or of source files by path (for modules the flow process should not import,
    such as the numba kernels)."""
    return hashlib.sha256("".join(_module_digest(str(m) if isinstance(m, Path) else inspect.getfile(m))
                                  for m in modules).encode()).hexdigest()


def _content_digest(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, dict):
        return _content_digest([f"{k}" for k in sorted(value)] + [value[k] for k in sorted(value)])
    if isinstance(value, (list, tuple)):
        return hashlib.sha256("|".join(_content_digest(v) for v in value).encode()).hexdigest()
    p = Path(value)
    return sha256_file(p) if p.is_file() else f"missing:{p}"


def stage_cache_policy(modules: Iterable[ModuleType | Path], file_params: tuple[str, ...] = (),
                       extra: Callable[[dict[str, Any]], str] | None = None,
                       exclude: tuple[str, ...] = ()) -> CachePolicy:
    """INPUTS (less ``exclude``: parameters that say where to run, not what) + TASK_SOURCE +
    (input-file content, library code, optional extra key)."""
    mods = tuple(modules)

    def key_fn(_ctx: Any, params: dict[str, Any]) -> str:
        parts = [code_fingerprint(mods)]
        parts += [f"{name}={_content_digest(params.get(name))}" for name in file_params]
        if extra is not None:
            parts.append(extra(params))
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()

    inputs = INPUTS
    for name in exclude:
        inputs = inputs - name
    return inputs + TASK_SOURCE + CacheKeyFnPolicy(cache_key_fn=key_fn)


# A cached result is only a pointer to files. A later run with other settings may have rewritten
# those files (paths do not hold every setting), so every task returns the sha256 of what it
# wrote, and the flow re-runs a cache hit whose files changed since (flows/build_dataset.submit_all).
OUTPUTS_KEY = "outputs"


def with_outputs(result: dict[str, Any], *paths: str | Path) -> dict[str, Any]:
    return {**result, OUTPUTS_KEY: {str(p): sha256_file(p) for p in paths}}


def outputs_changed(result: Any) -> bool:
    if not isinstance(result, dict) or OUTPUTS_KEY not in result:
        return False
    return any(not Path(p).is_file() or sha256_file(p) != digest for p, digest in result[OUTPUTS_KEY].items())
