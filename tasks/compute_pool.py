"""The local process pool the batch tasks hand their computation to.

Why not Prefect's ProcessPoolTaskRunner: it spawns each worker afresh (~3 s of imports) and runs
every task's orchestration (cache key, result persistence, API calls) in the 2 busy cores'
processes. Here the tasks run in threads of the flow process and only the computation crosses
to these processes, which live as long as the flow process. They come from a forkserver that has
already imported the library, and the initializer builds the robot, planner and pybullet client
while the first categories are still being downloaded and parsed.
On a Dask cluster (run.execution.dask_address) the tasks compute inline in the Dask workers.
"""

from __future__ import annotations

import atexit
import multiprocessing
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable

_PRELOAD = ["trajectory_lib.pipeline", "trajectory_lib.compiled"]  # the library, its kernels ready
_lock = threading.Lock()
_pool: ProcessPoolExecutor | None = None
_pool_workers = 0


def _warm(cfg_json: str) -> None:
    import json

    from trajectory_lib.core.config import RunConfig
    from trajectory_lib.pipeline import worker_for

    worker_for(RunConfig.from_dict(json.loads(cfg_json)))


def compute_pool(workers: int, warm_config_json: str = "{}") -> ProcessPoolExecutor:
    """The shared pool of `workers` processes (made on first use, remade when the size changes)."""
    global _pool, _pool_workers
    with _lock:
        if _pool is None or _pool_workers != workers:
            _discard(wait=False)
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(_PRELOAD)
            _pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_warm,
                                        initargs=(warm_config_json,))
            _pool_workers = workers
            # start every worker now: the executor would otherwise start them one by one on demand
            for _ in range(workers):
                _pool.submit(_noop)
        return _pool


def _noop() -> None:
    return None


def map_in_pool(workers: int, fn: Callable[..., Any], calls: list[tuple[Any, ...]],
                warm_config_json: str = "{}") -> list[Any]:
    """[fn(*args) for args in calls], the calls spread over the pool's processes. A crashed worker
    process raises BrokenProcessPool and the pool is remade for the next call (the task's retry
    then runs on fresh processes)."""
    pool = compute_pool(workers, warm_config_json)
    futures: list[Future] = [pool.submit(fn, *args) for args in calls]
    try:
        return [f.result() for f in futures]
    except BrokenProcessPool:
        with _lock:
            _discard(wait=False)
        raise
    finally:
        for f in futures:
            f.cancel()  # an error in one call: the others of this task do not run for nothing


@atexit.register
def shutdown() -> None:
    """Stop the pool's processes (the next call makes a new pool)."""
    with _lock:
        _discard(wait=True)


def _discard(wait: bool) -> None:
    """Drop the pool (the caller holds _lock)."""
    global _pool, _pool_workers
    if _pool is not None:
        _pool.shutdown(wait=wait, cancel_futures=True)
    _pool, _pool_workers = None, 0
