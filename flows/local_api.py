"""A Prefect API for a command-line run, shared with the run's worker processes.

Prefect's ephemeral mode gives every process its own temporary server, so tasks run in a
process pool would report elsewhere (and each child would pay a server start). When no API is
configured, start one temporary local server and export its URL to the environment.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any


@contextmanager
def prefect_api() -> Iterator[str]:
    from prefect.settings import PREFECT_API_URL, get_current_settings, temporary_settings

    configured = os.environ.get("PREFECT_API_URL") or get_current_settings().api.url
    if configured:
        os.environ["PREFECT_API_URL"] = configured
        yield configured
        return
    from prefect.server.api.server import SubprocessASGIServer

    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")  # offline: no telemetry errors
    server = SubprocessASGIServer()
    server.start(timeout=120)
    os.environ["PREFECT_API_URL"] = server.api_url
    try:
        with temporary_settings({PREFECT_API_URL: server.api_url}):
            yield server.api_url
    finally:
        # send what is queued (logs, events) while the server still listens
        from prefect._internal.concurrency.services import QueueService

        QueueService.drain_all(timeout=10)
        os.environ.pop("PREFECT_API_URL", None)
        server.stop()


def run_cli_flow(call: Callable[[], Any], expected: tuple[type[BaseException], ...],
                 missing_hint: str | None = None) -> tuple[Any, int]:
    """(result, 0) of ``call()`` on the local API; an ``expected`` error, or (with
    ``missing_hint``) a registry error meaning "no such model", is one line on stderr and exit 1."""
    import sys

    try:
        with prefect_api():
            return call(), 0
    except expected as exc:
        print(f"flow: {exc}", file=sys.stderr)
    except Exception as exc:
        from trajectory_lib.model.registry import is_missing

        if missing_hint is None or not is_missing(exc):
            raise
        print(f"flow: {exc}{missing_hint}", file=sys.stderr)
    return None, 1
