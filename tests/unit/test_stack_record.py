"""`flow stack`'s record of its processes: a PID never started is not alive; `down` removes the
record once nothing it names runs, and keeps it (exit 1, one line per process) while something
does, unless told to forget it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from flows import stack


@pytest.fixture()
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    # `down` unsets the profile's URL with a `prefect` process (seconds of imports): not under test
    monkeypatch.setattr(stack, "_prefect_cmd", lambda *args: [sys.executable, "-c", "pass"])
    return tmp_path


def _record(home, **pids) -> None:
    (home / "trajectory_stack.json").write_text(json.dumps(
        {"server_pid": -1, "worker_pid": -1, "mlflow_pid": -1, "api_url": "http://127.0.0.1:1/api", **pids}))


def test_a_pid_never_started_is_not_alive_and_a_live_one_is():
    assert not stack._alive(-1)  # os.kill(-1, 0) would have asked about every process
    assert not stack._alive(0)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert stack._alive(child.pid)
    finally:
        child.kill()
        child.wait()
    assert not stack._alive(child.pid)


def test_down_stops_what_the_record_names_and_removes_the_record(home, capsys):
    server = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True)
    _record(home, server_pid=server.pid)
    assert stack.down() == 0
    assert "stack down" in capsys.readouterr().out
    assert server.poll() is not None  # stopped (SIGTERM to its process group)
    assert not (home / "trajectory_stack.json").exists()


def test_down_keeps_the_record_of_a_process_it_could_not_stop_unless_forced(home, capsys, monkeypatch):
    server = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True)
    monkeypatch.setattr(stack, "_stop_group", lambda pid, grace=20.0: None)  # as if the signal were refused
    _record(home, server_pid=server.pid)
    try:
        assert stack.down() == 1
        err = capsys.readouterr().err
        assert f"the server (pid {server.pid}) is still running" in err and "--force" in err
        assert (home / "trajectory_stack.json").exists()  # kept: the PIDs to stop later
        assert stack.down(force=True) == 1
        assert not (home / "trajectory_stack.json").exists()
        assert server.poll() is None  # forgotten, not killed
    finally:
        server.kill()
        server.wait()
