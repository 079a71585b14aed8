"""A Prefect API for a command-line run, shared with the run's worker processes.

Prefect's ephemeral mode gives every process its own temporary server, so tasks run in other
processes (a Dask cluster, a process pool) would report elsewhere, and each would pay a server
start. When no API is configured (``PREFECT_API_URL`` in the environment or the Prefect
profile), one temporary local server serves the run (flows/api_server.py: Prefect's own server
app under uvicorn, ephemeral services, no UI, as Prefect's ``SubprocessASGIServer`` runs it) and
its URL is exported to the environment while the run lasts.

What the fixed cost of a CLI run is made of, and what is done about it:

* The server's start is Python importing ``prefect.server`` in the server process (~2.5 s),
  the app and its start-up (~0.7 s), and on a new SQLite database the schema migration (~9 s
  more). The server keeps one database for every CLI run, ``<cache>/prefect/server-<prefect
  version>.db`` (``<cache>``: ``$TRAJECTORY_CACHE_DIR`` or ``~/.cache/trajectory-lib``, as for the
  generated URDF), whatever ``PREFECT_HOME`` is: the first run migrates it, later runs reuse it,
  and after a start that succeeded they skip the migration check and, while nothing was
  installed since, the block registration check (flows/api_server.py; ~0.4 s). The Prefect
  version in the name keeps another install of Prefect away from a schema it does not know. A
  database named in the Prefect settings (``PREFECT_API_DATABASE_CONNECTION_URL``, ...) is used
  instead. Runs at the same time share the file (SQLite, WAL journal; Prefect's own default
  database is shared the same way); the servers' start-ups, migration included, take turns on
  ``<cache>/prefect/server.lock``, so two first runs do not race on one new schema.
* ``start_local_api()`` launches the server as soon as the command line is parsed, without
  importing Prefect here (flows/cli.py ``main``), so it starts while the arguments and inputs are
  checked and the flow's modules are imported (~1.2 s); ``prefect_api()`` then waits only for the
  rest. An argument error stops it unused (SIGTERM while it still imports: it ends at once). An
  API or a database configured in the Prefect profile is seen by ``prefect_api()``, which then
  stops that server and uses the API, or starts again on the database. Before, this process
  imported ``prefect.server`` itself (~2.5 s) and only then started the server.
* On the way out, what the Prefect client still queues (logs, events) is sent while the server
  listens (``QueueService.drain_all``: ~0.03 s, it returns as soon as the queues are empty), then
  the server gets SIGTERM and is waited for (~0.2 s): uvicorn shuts the app down gracefully and
  its services write what they hold (task-run states arrive as events) before it exits. The
  flow run's final state was set through the API before.
* flows/cli.py freezes the garbage collector at exit: the interpreter's last collections then
  skip the objects of Prefect's ~1,400 modules (0.3 s of teardown).

Measured with ``python benchmarks/cli_overhead_benchmark.py --repeats 3 --skip-new --baseline
/tmp/base`` (``/tmp/base``: ``git archive`` of the code before; both in the same rounds, on the
2-core VM while it was otherwise quiet; medians of 3, seconds), a one-drawing
``flow run build-dataset --per-class 1 --categories apple`` on the embedded sample, its Prefect
database already migrated (before: in ``PREFECT_HOME``; after: in the cache folder):

==========================================================  ======  =====
part                                                        before  after
==========================================================  ======  =====
start, checks and imports until the API is asked              1.16   1.29
wait for the server (healthy)                                 5.29   2.30
flow engine before the flow function (first API calls)        0.59   0.83
the flow function (the work, one drawing)                     1.62   1.65
flow engine after it                                          0.04   0.04
leaving the API (drain the queues, stop the server)           0.24   0.23
process exit (exit handlers, interpreter teardown)            1.02   0.09
fixed cost: the whole run minus the flow function             8.45   4.78
the whole command, untraced                                  10.14   6.42
the server alone, start until healthy (nothing overlapping)   5.49   3.47
==========================================================  ======  =====

(The server alone, before: with this process importing ``prefect.server`` first.)

A second full run of the benchmark (``--repeats 3 --baseline /tmp/base``, the machine busier):
fixed cost 4.91 s (4.40-5.37) against 8.74 s, the whole command 6.95 s against 10.88 s. On a new
database (the first run per cache folder and Prefect version now; before, every run with a new
``PREFECT_HOME``, as the tests have) the migration adds ~9 s: the whole command 14.9 s against
20.8 s. The rest of the fixed cost is the server's own start (Python importing ``prefect.server``,
~2.5 s, then the app, ~0.7 s, and its first requests, ~0.4 s), which only a server that outlives
the command could take off; disabling more server services did not shorten the start.
"""

from __future__ import annotations

import atexit
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

# what Prefect's SubprocessASGIServer gives its server process
SERVER_ENV = {"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"}
# Task runs reach the server as events, and its task-run recorder writes them by default one
# event per read and per transaction: ~56 ms of server CPU per task run on a 2-core worker, on
# the cores that plan. Read and written 100 at a time (or every second), ~22 ms
# (benchmarks/prefect_task_cost.py). Given to every server this project starts (the temporary
# one here and `flow stack up`'s); a value in the environment wins.
SERVER_TUNING = {"PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_READ_BATCH_SIZE": "100",
                 "PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_BATCH_SIZE": "100",
                 "PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_FLUSH_INTERVAL": "1"}


def server_environment(env: dict[str, str]) -> dict[str, str]:
    """``env`` with :data:`SERVER_TUNING` where it sets nothing of its own."""
    return {**SERVER_TUNING, **env}
# settings that name a database: when one is set, the temporary server uses the user's database
_DB_FIELDS = ("connection_url", "driver", "host", "port", "user", "name", "password")
_DB_ENV_PREFIXES = ("PREFECT_API_DATABASE_", "PREFECT_SERVER_DATABASE_")


def server_home() -> Path:
    """The folder of the temporary server's database, lock and memo store."""
    from trajectory_lib.robot.panda import cache_dir

    return cache_dir() / "prefect"


def server_database() -> Path:
    from importlib.metadata import version

    return server_home() / f"server-{version('prefect')}.db"


class LocalServer:
    """One temporary server process. Launched at construction (nothing waits, nothing imports
    Prefect); ``wait()`` polls its health; ``stop()`` ends it gracefully."""

    def __init__(self, own_database: bool = True) -> None:
        home = server_home()
        home.mkdir(parents=True, exist_ok=True)
        env = server_environment({**os.environ, **SERVER_ENV})
        env.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")  # offline: no telemetry errors
        self.own_database = own_database
        if own_database:
            env["PREFECT_API_DATABASE_CONNECTION_URL"] = f"sqlite+aiosqlite:///{server_database()}"
            env.setdefault("PREFECT_MEMO_STORE_PATH", str(home / "memo_store.toml"))
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.bind(("127.0.0.1", 0))  # held from here on: the port cannot be taken in between
            self.port = sock.getsockname()[1]
            # the script by its path, and -P: a `flows` or `prefect` folder in the current
            # directory cannot shadow what the server imports
            cmd = [sys.executable, "-P", str(Path(__file__).with_name("api_server.py")), "--fd", str(sock.fileno()),
                   "--lock", str(home / "server.lock")]
            self.process: subprocess.Popen[bytes] | None = subprocess.Popen(
                cmd + (["--db", str(server_database())] if own_database else []), env=env, pass_fds=(sock.fileno(),))
        finally:
            sock.close()
        atexit.register(self.stop)

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/api"

    def wait(self, timeout: float = 120.0) -> str:
        """The API URL, once the server answers its health check."""
        deadline = time.monotonic() + timeout
        while True:
            if self.process is None or self.process.poll() is not None:
                code = None if self.process is None else self.process.returncode
                raise RuntimeError(f"the temporary Prefect server exited with status {code} before it was ready "
                                   "(its messages are above)")
            try:
                with urllib.request.urlopen(f"{self.api_url}/health", timeout=5) as r:
                    if r.status == 200:
                        return self.api_url
            except (urllib.error.URLError, OSError):
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the temporary Prefect server did not answer within {timeout:.0f} s")
            time.sleep(0.05)

    def stop(self, wait: bool = True) -> None:
        """SIGTERM: uvicorn shuts the app down gracefully (the services write what they hold),
        and (``wait``) the process is waited for; else it is reaped at exit."""
        proc = self.process
        if proc is None:
            return
        if proc.poll() is None:
            proc.terminate()
        if not wait:
            return
        self.process = None
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


_early: LocalServer | None = None


def start_local_api() -> None:
    """Launch the temporary server now, so that it starts while this process checks and imports
    what it needs; ``prefect_api()`` then takes it. Nothing is started when ``PREFECT_API_URL``
    is in the environment; an API or a database configured elsewhere (the Prefect profile, a
    prefect.toml) is seen by ``prefect_api()``, which then stops this server unused."""
    global _early
    if _early is None and not os.environ.get("PREFECT_API_URL"):
        _early = LocalServer(own_database=not _environment_names_database())


def _environment_names_database() -> bool:
    return any(k.startswith(_DB_ENV_PREFIXES) and k.split("DATABASE_", 1)[1].lower() in _DB_FIELDS
               for k in os.environ)


def discard_local_api() -> None:
    """Stop the server ``start_local_api()`` launched if ``prefect_api()`` did not take it (an
    argument error): SIGTERM while it still imports ends it at once, later it shuts down
    gracefully."""
    global _early
    server, _early = _early, None
    if server is not None:
        server.stop()


def _user_database(settings: Any) -> bool:
    return bool(set(_DB_FIELDS) & set(settings.server.database.model_fields_set))


@contextmanager
def prefect_api() -> Iterator[str]:
    """The API URL for the run: the configured one, else a temporary local server's (the one
    ``start_local_api()`` launched, or a new one), exported as ``PREFECT_API_URL`` while the
    block runs."""
    global _early
    from prefect.settings import PREFECT_API_URL, get_current_settings, temporary_settings

    settings = get_current_settings()
    server, _early = _early, None
    configured = os.environ.get("PREFECT_API_URL") or settings.api.url
    if configured:
        if server is not None:
            server.stop(wait=False)
        os.environ["PREFECT_API_URL"] = configured
        yield configured
        return
    own_database = not _user_database(settings)
    if server is not None and server.own_database != own_database:
        server.stop(wait=False)  # the profile names a database: start again on that one
        server = None
    server = server or LocalServer(own_database=own_database)
    try:
        api_url = server.wait()
        os.environ["PREFECT_API_URL"] = api_url
        with temporary_settings({PREFECT_API_URL: api_url}):
            yield api_url
    finally:
        # send what is queued (logs, events) while the server still listens
        from prefect._internal.concurrency.services import QueueService

        QueueService.drain_all(timeout=10)
        os.environ.pop("PREFECT_API_URL", None)
        server.stop()


@contextmanager
def no_console_traceback(expected: tuple[type[BaseException], ...] | Callable[[BaseException], bool]
                         ) -> Iterator[None]:
    """While inside: Prefect's console log of a failed task or flow run keeps its one-line
    message but drops the traceback when the exception is ``expected`` (a tuple of types or a
    predicate; the CLI then says what happened in one line). Unexpected errors keep theirs. The
    run still ends Failed."""
    import logging

    from prefect.logging.handlers import PrefectConsoleHandler

    is_expected = expected if callable(expected) and not isinstance(expected, tuple) else (
        lambda exc: isinstance(exc, expected))

    class _Drop(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            if record.exc_info and record.exc_info[1] is not None and is_expected(record.exc_info[1]):
                record.exc_info, record.exc_text = None, None
            return True

    drop = _Drop()
    handlers = {h for lg in [logging.getLogger(), *(logging.getLogger(n) for n in logging.root.manager.loggerDict
                                                    if n.startswith("prefect"))]
                for h in getattr(lg, "handlers", []) if isinstance(h, PrefectConsoleHandler)}
    for h in handlers:
        h.addFilter(drop)
    try:
        yield
    finally:
        for h in handlers:
            h.removeFilter(drop)


def run_cli_flow(call: Callable[[], Any], expected: tuple[type[BaseException], ...],
                 missing_hint: str | None = None) -> tuple[Any, int]:
    """(result, 0) of ``call()`` on the local API; an ``expected`` error, or (with
    ``missing_hint``) a registry error meaning "no such model", is one line on stderr and exit 1
    (Prefect's console log of the failed run keeps its message line, without the traceback)."""
    from trajectory_lib.model.registry import is_missing

    def quiet(exc: BaseException) -> bool:  # an error the CLI explains in one line
        return isinstance(exc, expected) or (missing_hint is not None and isinstance(exc, Exception)
                                             and is_missing(exc))

    try:
        with prefect_api(), no_console_traceback(quiet):
            return call(), 0
    except expected as exc:
        print(f"flow: {exc}", file=sys.stderr)
    except Exception as exc:
        if missing_hint is None or not is_missing(exc):
            raise
        print(f"flow: {exc}{missing_hint}", file=sys.stderr)
    return None, 1
