"""Finished task futures for the flows: settled cache hits, one-line error messages."""

from __future__ import annotations

from typing import Any

from prefect import get_run_logger
from prefect.futures import wait

from tasks.caching import outputs_changed


def settle(task: Any, kwargs: dict[str, Any], future: Any) -> Any:
    """A finished future, or the re-run of a cache hit whose output files have changed since it
    was made (another run with other settings rewrote them)."""
    if future.state.name == "Cached" and outputs_changed(future.result()):
        get_run_logger().info("re-running a cached task whose outputs changed since: %s", future.task_run_id)
        future = task.with_options(refresh_cache=True).submit(**kwargs)
        future.wait()
    return future


def submit_all(task: Any, calls: dict[Any, dict[str, Any]]) -> dict[Any, Any]:
    """Submit one task per call, wait, and settle each."""
    futures = {k: task.submit(**kw) for k, kw in calls.items()}
    wait(list(futures.values()))
    return {k: settle(task, calls[k], f) for k, f in futures.items()}


def error_message(fut: Any) -> str:
    try:
        fut.result()
    except BaseException as exc:  # noqa: BLE001 - we report every kind of failure
        return f"{type(exc).__name__}: {exc}"
    return f"task ended {fut.state.name}"
