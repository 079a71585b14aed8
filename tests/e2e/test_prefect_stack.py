"""End to end on a real Prefect server: `flow stack up`, `prefect deployment run ... --watch`, `flow stack down`."""

from __future__ import annotations

import json
import os
import re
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
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    env.update(PREFECT_HOME=str(tmp_path / "home"), TRAJECTORY_DATA_ROOT=str(tmp_path / "data"),
               PREFECT_SERVER_ANALYTICS_ENABLED="false")
    flow = [sys.executable, "-m", "flows.cli"]
    port, mlflow_port = _free_port(), _free_port()
    up = subprocess.run([*flow, "stack", "up", "--port", str(port), "--mlflow-port", str(mlflow_port)], env=env,
                        cwd=PROJECT_ROOT,
                        capture_output=True, text=True, timeout=240)
    state_file = tmp_path / "home" / "trajectory_stack.json"
    try:
        assert up.returncode == 0, up.stdout + up.stderr
        state = json.loads(state_file.read_text())
        assert state["api_url"] == f"http://127.0.0.1:{port}/api"
        assert f"MLflow UI:  http://127.0.0.1:{mlflow_port}" in up.stdout and f"Prefect UI: http://127.0.0.1:{port}" in up.stdout
        import httpx

        assert httpx.get(f"http://127.0.0.1:{mlflow_port}/health", timeout=30).status_code == 200
        assert "<html" in httpx.get(f"http://127.0.0.1:{port}/", timeout=30).text.lower()  # the Prefect UI is served
        # No PREFECT_API_URL in the environment: `stack up` pointed the profile at the server.
        run = subprocess.run([prefect, "deployment", "run", "build-dataset/default", "--watch"], env=env,
                             capture_output=True, text=True, timeout=400)
        assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-4000:]
        assert "Completed" in run.stdout
        report = json.loads((tmp_path / "data" / "08_reporting" / "build_report_simplified.json").read_text())
        assert report["reconciles"] and len(report["categories"]) == 8
        assert all(c["status"] == "ok" and c["accepted"] > 0 for c in report["categories"].values())
        _retraining_on_the_server(prefect, env, tmp_path / "data")
    finally:
        down = subprocess.run([*flow, "stack", "down"], env=env, capture_output=True, text=True, timeout=120)
    assert down.returncode == 0, down.stderr
    assert not state_file.exists()
    assert not any(_alive(state[k]) for k in ("server_pid", "worker_pid", "mlflow_pid"))


def _deployment_run(prefect: str, env: dict[str, str], name: str, params: dict | None = None) -> str:
    """Run a deployment to completion; returns its flow run's logs."""
    cmd = [prefect, "deployment", "run", name, "--watch"] + (["--params", json.dumps(params)] if params else [])
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    assert run.returncode == 0 and "Completed" in run.stdout, run.stdout[-4000:] + run.stderr[-4000:]
    flow_run_id = re.search(r"UUID: ([0-9a-f-]{36})", run.stdout).group(1)
    logs = subprocess.run([prefect, "flow-run", "logs", flow_run_id], env=env, capture_output=True, text=True,
                          timeout=60)
    return logs.stdout


def _two_triggers_run_one_after_the_other(prefect: str, env: dict[str, str], name: str, params: dict) -> None:
    """Two triggers of a deployment with a concurrency limit of 1 (ENQUEUE): the second waits
    in AwaitingConcurrencySlot, then runs; the two runs never overlap."""
    import time

    import httpx

    api = json.loads((Path(env["PREFECT_HOME"]) / "trajectory_stack.json").read_text())["api_url"]
    ids = []
    for _ in range(2):
        r = subprocess.run([prefect, "deployment", "run", name, "--params", json.dumps(params)], env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        ids.append(re.search(r"UUID: ([0-9a-f-]{36})", r.stdout).group(1))
    seen: dict[str, set[str]] = {i: set() for i in ids}
    deadline = time.time() + 600
    while time.time() < deadline:
        runs = {i: httpx.get(f"{api}/flow_runs/{i}", timeout=30).json() for i in ids}
        for i, run in runs.items():
            seen[i].add(run["state"]["name"])
        if all(run["state"]["type"] in ("COMPLETED", "FAILED", "CRASHED", "CANCELLED") for run in runs.values()):
            break
        time.sleep(0.5)
    assert all(run["state"]["type"] == "COMPLETED" for run in runs.values()), seen
    first, second = sorted(runs.values(), key=lambda run: run["start_time"])
    assert first["end_time"] <= second["start_time"], (first["end_time"], second["start_time"])  # never at once
    assert any("AwaitingConcurrencySlot" in states for states in seen.values()), seen


def _retraining_on_the_server(prefect: str, env: dict[str, str], data_root: Path) -> None:
    """train/default and retrain/scheduled are deployed with the schedule; a retrain acts only
    when the dataset changed, and records its promotion decision in MLflow."""
    from mlflow import MlflowClient

    listed = subprocess.run([prefect, "deployment", "ls"], env=env, capture_output=True, text=True, timeout=60)
    for name in ("train/default", "retrain/scheduled", "pipeline/default", "build-dataset/default", "evaluate/default",
                 "generate/default", "feasibility/default"):
        assert name in listed.stdout, listed.stdout
    inspect = subprocess.run([prefect, "deployment", "inspect", "retrain/scheduled"], env=env, capture_output=True,
                             text=True, timeout=60)
    assert "0 3 * * *" in inspect.stdout and "'active': True" in inspect.stdout, inspect.stdout[-3000:]
    assert "ENQUEUE" in inspect.stdout, inspect.stdout[-3000:]  # one run at a time: a second trigger waits
    small = {"latents": [16], "recipes": ["paper"], "epochs": 1}
    _deployment_run(prefect, env, "retrain/scheduled", small)  # no champion yet: trains one
    client = MlflowClient(f"sqlite:///{data_root / '06_models' / 'mlflow.db'}")
    assert [int(v.version) for v in client.search_model_versions("name='cvae-latent16'")] == [1]
    logs = _deployment_run(prefect, env, "retrain/scheduled", small)
    assert "unchanged for every model family; nothing trained" in logs, logs[-3000:]
    assert len(client.search_model_versions("name='cvae-latent16'")) == 1
    _deployment_run(prefect, env, "build-dataset/default", {"per_class": 300})  # a new dataset version
    _two_triggers_run_one_after_the_other(prefect, env, "retrain/scheduled", small)
    versions = {int(v.version): v for v in client.search_model_versions("name='cvae-latent16'")}
    assert sorted(versions) == [1, 2]
    tags = client.get_run(versions[2].run_id).data.tags
    assert tags["promotion.promote"] in ("True", "False") and "path accuracy" in tags["promotion.rule"]
    champion = client.get_model_version_by_alias("cvae-latent16", "champion")
    assert int(champion.version) == (2 if tags["promotion.promote"] == "True" else 1)
    # the evaluation deployment scores the champion into the Parquet tables
    _deployment_run(prefect, env, "evaluate/default", {"latents": [16], "recipes": ["paper"]})
    import pyarrow.parquet as pq

    table2 = pq.read_table(data_root / "07_model_output" / "metrics" / "table2.parquet").to_pydict()
    # the champion, and the same model with refined codes (evaluate.refine_steps, docs/evaluation.md)
    assert set(table2["model"]) == {"cvae-latent16", "cvae-latent16+refined"}
    assert set(table2["model_version"]) == {int(champion.version)} and set(table2["run_id"]) == {champion.run_id}
