"""The temporary server's shortcuts: which start-up checks a later start may skip, and when not."""

from __future__ import annotations

import json
import os
import sqlite3
from pathlib import Path

import pytest

from flows import api_server  # run by its path in production; importable all the same

SKIPS = ("PREFECT_API_DATABASE_MIGRATE_ON_START", "PREFECT_API_BLOCKS_REGISTER_ON_START")


def _db(path: Path, revision: str | None) -> Path:
    with sqlite3.connect(path) as con:
        con.execute("CREATE TABLE alembic_version (version_num VARCHAR(32) NOT NULL)")
        if revision:
            con.execute("INSERT INTO alembic_version VALUES (?)", (revision,))
    return path


def _unset(monkeypatch: pytest.MonkeyPatch, *names: str) -> None:
    """Unset now; at teardown each gets back the value it had before the test, whatever the code
    under test set since (a plain delenv of an unset name records nothing to restore, and one of
    a name the code set restores the code's value: a later test's server would then skip its
    migrations)."""
    for k in names:
        monkeypatch.setenv(k, "")
        monkeypatch.delenv(k)


def _skipped(db: Path, monkeypatch: pytest.MonkeyPatch) -> set[str]:
    _unset(monkeypatch, *SKIPS)
    api_server._skip_checks_done_before(db)
    out = {k for k in SKIPS if os.environ.get(k) == "false"}
    for k in SKIPS:
        os.environ.pop(k, None)
    return out


def test_a_start_skips_only_the_checks_a_successful_start_did_on_the_same_schema(tmp_path, monkeypatch):
    db = _db(tmp_path / "server.db", "27d8f4e1a6c9")
    assert _skipped(db, monkeypatch) == set()  # no start succeeded yet
    api_server._write_ready(db)
    assert json.loads(api_server._ready_file(db).read_text())["revision"] == "27d8f4e1a6c9"
    assert _skipped(db, monkeypatch) == set(SKIPS)

    ready = api_server._ready_file(db)
    marker = json.loads(ready.read_text())
    ready.write_text(json.dumps({**marker, "packages": {"/elsewhere": 1}}))  # something was installed since
    assert _skipped(db, monkeypatch) == {"PREFECT_API_DATABASE_MIGRATE_ON_START"}

    ready.write_text(json.dumps(marker))
    with sqlite3.connect(db) as con:  # another schema revision (the file was replaced, or migrated since)
        con.execute("UPDATE alembic_version SET version_num = 'aaaaaaaaaaaa'")
    assert _skipped(db, monkeypatch) == set()

    db.unlink()  # the database is gone, the marker stays: the next start migrates a new one
    assert _skipped(db, monkeypatch) == set()
    assert _skipped(_db(tmp_path / "server.db", None), monkeypatch) == set()


def test_the_users_setting_wins(tmp_path, monkeypatch):
    db = _db(tmp_path / "server.db", "27d8f4e1a6c9")
    api_server._write_ready(db)
    monkeypatch.setenv("PREFECT_API_DATABASE_MIGRATE_ON_START", "true")
    _unset(monkeypatch, "PREFECT_API_BLOCKS_REGISTER_ON_START")
    api_server._skip_checks_done_before(db)
    assert os.environ["PREFECT_API_DATABASE_MIGRATE_ON_START"] == "true"
    assert os.environ["PREFECT_API_BLOCKS_REGISTER_ON_START"] == "false"


def test_no_server_is_started_when_the_environment_names_an_api(monkeypatch):
    import flows.local_api as la

    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:9/api")
    monkeypatch.setattr(la, "_early", None)
    la.start_local_api()
    assert la._early is None
