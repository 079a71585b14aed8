"""The process of the temporary Prefect server that flows/local_api.py starts for a CLI run.

    python -P flows/api_server.py --fd FD [--lock PATH] [--db PATH]

(run by its path, and -P: it imports nothing of this project, only Prefect and uvicorn, and a
``prefect`` folder in the current directory cannot shadow them).

Prefect's own server app (``prefect.server.api.server:create_app``) under uvicorn, as Prefect's
``SubprocessASGIServer`` runs it (the environment it gets says ephemeral, no UI), with these
differences:

* it serves on the listening socket FD that the parent bound to a free port on 127.0.0.1 and
  passed down, so the port cannot be taken in between and a health check on it can only reach
  this server;
* Prefect is imported before uvicorn starts catching SIGTERM, so a run that ends early (an
  argument error) ends this process at once;
* the app's start-up (schema migration, block registration, services) holds an exclusive lock
  on ``--lock``, so runs started together on one new database migrate it one after the other;
* with ``--db`` (the SQLite database this project keeps for its temporary servers, one per
  Prefect version), a start-up that succeeded leaves ``<db>.ready.json``: the schema revision
  it left and the modification times of site-packages. A later start whose database still has
  that revision skips the migration check (~0.15 s), and, while nothing was installed or removed
  since, the block registration, whose check imports every Prefect collection, prefect-dask
  with dask and distributed (~0.3-0.5 s). A settings value the user gave for either wins.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
from contextlib import AsyncExitStack, asynccontextmanager
from pathlib import Path
from typing import Any, AsyncIterator


def create_app(lock_path: str | None = None, db: Path | None = None) -> Any:
    from prefect.server.api.server import create_app as prefect_app

    app = prefect_app()
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def startup(a: Any) -> AsyncIterator[None]:
        async with AsyncExitStack() as stack:
            with _exclusive(lock_path):  # nothing else runs in the loop yet: a blocking wait is fine
                await stack.enter_async_context(inner(a))
                if db is not None:
                    _write_ready(db)
            yield

    app.router.lifespan_context = startup
    return app


class _exclusive:
    def __init__(self, path: str | None) -> None:
        self.path = path
        self.fd = -1

    def __enter__(self) -> None:
        try:
            import fcntl
        except ImportError:  # no POSIX locks: concurrent first runs rely on SQLite's own locking
            return
        if self.path:
            self.fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o600)
            fcntl.flock(self.fd, fcntl.LOCK_EX)

    def __exit__(self, *exc: object) -> None:
        if self.fd >= 0:
            os.close(self.fd)  # releases the lock


def _ready_file(db: Path) -> Path:
    return db.with_name(db.name + ".ready.json")


def _revision(db: Path) -> str | None:
    """The Alembic revision the database is at (None: no database, or no schema yet)."""
    import sqlite3

    if not db.exists():
        return None
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
        try:
            row = con.execute("SELECT version_num FROM alembic_version").fetchone()
        finally:
            con.close()
    except sqlite3.Error:
        return None
    return row[0] if row else None


def _packages() -> dict[str, int]:
    """site-packages folders and their modification times: an install or removal changes them."""
    import sysconfig

    paths = sysconfig.get_paths()
    out = {}
    for d in sorted({paths["purelib"], paths["platlib"]}):
        try:
            out[d] = os.stat(d).st_mtime_ns
        except OSError:
            pass
    return out


def _write_ready(db: Path) -> None:
    ready = _ready_file(db)
    tmp = ready.with_name(f"{ready.name}.{os.getpid()}")
    tmp.write_text(json.dumps({"revision": _revision(db), "packages": _packages()}))
    os.replace(tmp, ready)


def _skip_checks_done_before(db: Path) -> None:
    try:
        ready = json.loads(_ready_file(db).read_text())
    except (OSError, ValueError):
        return
    revision = ready.get("revision")
    if not revision or _revision(db) != revision:
        return
    os.environ.setdefault("PREFECT_API_DATABASE_MIGRATE_ON_START", "false")
    if ready.get("packages") == _packages():
        os.environ.setdefault("PREFECT_API_BLOCKS_REGISTER_ON_START", "false")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="api_server.py")
    p.add_argument("--fd", type=int, required=True, help="a bound TCP socket inherited from the parent")
    p.add_argument("--lock", help="lock file held while the app starts (migration)")
    p.add_argument("--db", type=Path, help="the project's own SQLite database (the connection URL names it)")
    args = p.parse_args(argv)
    sock = socket.socket(fileno=args.fd)
    if args.db is not None:
        _skip_checks_done_before(args.db)  # before Prefect reads its settings
    # The long import first, before uvicorn catches SIGTERM: a run that ends early (an argument
    # error) ends this process at once instead of waiting for a graceful start and stop.
    import prefect.server.api.server  # noqa: F401
    import uvicorn

    host, port = sock.getsockname()[:2]
    config = uvicorn.Config(lambda: create_app(args.lock, args.db), factory=True, host=host, port=port,
                            log_level="error", lifespan="on")
    uvicorn.Server(config).run(sockets=[sock])


if __name__ == "__main__":
    sys.exit(main())
