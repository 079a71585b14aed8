"""`flow stack`'s record of its processes: a PID never started is not alive, and `down` of a record
whose processes are gone removes it."""

from __future__ import annotations

import json
import subprocess
import sys

from flows import stack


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


def test_down_of_a_record_whose_processes_are_gone_removes_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    (tmp_path / "trajectory_stack.json").write_text(json.dumps(
        {"server_pid": gone.pid, "worker_pid": -1, "mlflow_pid": -1, "api_url": "http://127.0.0.1:1/api"}))
    assert stack.down() == 0
    assert "stack down" in capsys.readouterr().out
    assert not (tmp_path / "trajectory_stack.json").exists()
