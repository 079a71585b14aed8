"""End to end on a real Prefect server: `flow stack up`, `prefect deployment run ... --watch`, `flow stack down`."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from trajectory_lib.core.catalog import PROJECT_ROOT

pytestmark = pytest.mark.e2e


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2]


def test_deployment_runs_to_completed_on_a_real_server(tmp_path):
    prefect = str(Path(sys.executable).parent / "prefect")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(tmp_path / "home"), TRAJECTORY_DATA_ROOT=str(tmp_path / "data"),
               PREFECT_SERVER_ANALYTICS_ENABLED="false")
    flow = [sys.executable, "-m", "flows.cli"]
    port = _free_port()
    up = subprocess.run([*flow, "stack", "up", "--port", str(port)], env=env, cwd=PROJECT_ROOT,
                        capture_output=True, text=True, timeout=240)
    state_file = tmp_path / "home" / "trajectory_stack.json"
    try:
        assert up.returncode == 0, up.stdout + up.stderr
        state = json.loads(state_file.read_text())
        assert state["api_url"] == f"http://127.0.0.1:{port}/api"
        # No PREFECT_API_URL in the environment: `stack up` pointed the profile at the server.
        run = subprocess.run([prefect, "deployment", "run", "build-dataset/default", "--watch"], env=env,
                             capture_output=True, text=True, timeout=400)
        assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-4000:]
        assert "Completed" in run.stdout
        report = json.loads((tmp_path / "data" / "08_reporting" / "build_report_simplified.json").read_text())
        assert report["reconciles"] and len(report["categories"]) == 8
        assert all(c["status"] == "ok" and c["accepted"] > 0 for c in report["categories"].values())
    finally:
        down = subprocess.run([*flow, "stack", "down"], env=env, capture_output=True, text=True, timeout=120)
    assert down.returncode == 0, down.stderr
    assert not state_file.exists()
    assert not _alive(state["server_pid"]) and not _alive(state["worker_pid"])
