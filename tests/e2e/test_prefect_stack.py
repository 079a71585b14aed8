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
    """`flow stack up`, the build deployment as a user runs it, the scheduled retraining (one
    training) and the evaluation deployment through the worker, `flow stack down`. The catalog
    has small evaluation counts (tests/shared_roots.py) and 60/20/20 splits, so that 20 drawings a
    task fill every split: the server path is under test here, the numbers elsewhere."""
    from tests.shared_roots import small_catalog

    prefect = str(Path(sys.executable).parent / "prefect")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    env.update(PREFECT_HOME=str(tmp_path / "home"), TRAJECTORY_DATA_ROOT=str(tmp_path / "data"),
               PREFECT_SERVER_ANALYTICS_ENABLED="false",
               TRAJECTORY_CATALOG=str(small_catalog(tmp_path / "catalog.yaml",
                                                            run={"split": {"train": 0.6, "val": 0.2, "test": 0.2}})))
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
        # 20 drawings per task (the deployment's default takes all 320: the same code, 16x the planning)
        run = subprocess.run([prefect, "deployment", "run", "build-dataset/default", "--watch",
                              "--params", json.dumps({"per_class": 20})], env=env,
                             capture_output=True, text=True, timeout=400)
        assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-4000:]
        assert "Completed" in run.stdout
        report = json.loads((tmp_path / "data" / "08_reporting" / "build_report_simplified.json").read_text())
        assert report["reconciles"] and len(report["categories"]) == 8
        assert all(c["status"] == "ok" and c["accepted"] == 20 for c in report["categories"].values())
        _retraining_on_the_server(prefect, env, tmp_path / "data", state["api_url"])
    finally:
        down = subprocess.run([*flow, "stack", "down"], env=env, capture_output=True, text=True, timeout=120)
    assert down.returncode == 0, down.stderr
    assert not state_file.exists()
    assert not any(_alive(state[k]) for k in ("server_pid", "worker_pid", "mlflow_pid"))


def _deployment_run(prefect: str, env: dict[str, str], name: str, params: dict | None = None) -> str:
    """Run a deployment to completion (as a user does, `--watch`); returns its flow run id."""
    cmd = [prefect, "deployment", "run", name, "--watch"] + (["--params", json.dumps(params)] if params else [])
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    assert run.returncode == 0 and "Completed" in run.stdout, run.stdout[-4000:] + run.stderr[-4000:]
    return re.search(r"UUID: ([0-9a-f-]{36})", run.stdout).group(1)


def _logs(api: str, flow_run_id: str) -> str:
    """The flow run's log messages, from the server's API."""
    import httpx

    body = {"logs": {"flow_run_id": {"any_": [flow_run_id]}}, "sort": "TIMESTAMP_ASC", "limit": 200}
    return "\n".join(r["message"] for r in httpx.post(f"{api}/logs/filter", json=body, timeout=30).json())


def _two_triggers_run_one_after_the_other(prefect: str, env: dict[str, str], api: str, name: str,
                                          params: dict) -> list[dict]:
    """Two triggers of a deployment with a concurrency limit of 1 (ENQUEUE), made together: one
    waits in AwaitingConcurrencySlot, then runs; the two runs never overlap. Returns both flow
    runs, first started first."""
    import time

    import httpx

    triggers = [subprocess.Popen([prefect, "deployment", "run", name, "--params", json.dumps(params)], env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    ids = []
    for t in triggers:
        out, err = t.communicate(timeout=120)
        assert t.returncode == 0, out[-2000:] + err[-2000:]
        ids.append(re.search(r"UUID: ([0-9a-f-]{36})", out).group(1))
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
    return [first, second]


def _retraining_on_the_server(prefect: str, env: dict[str, str], data_root: Path, api: str) -> None:
    """Every deployment is there, retrain/scheduled with its nightly schedule and one run at a
    time; two retrain triggers at once train one challenger (the second finds the dataset
    unchanged) and record the promotion decision in MLflow; the evaluation deployment scores the
    champion into the Parquet tables."""
    import httpx
    from mlflow import MlflowClient

    deployments = {f"{d['flow_name']}/{d['name']}": d for d in _deployments(api)}
    for name in ("train/default", "retrain/scheduled", "pipeline/default", "build-dataset/default", "evaluate/default",
                 "generate/default", "feasibility/default"):
        assert name in deployments, sorted(deployments)
    scheduled = deployments["retrain/scheduled"]
    assert [s["schedule"].get("cron") for s in scheduled["schedules"] if s["active"]] == ["0 3 * * *"], scheduled
    limit = httpx.get(f"{api}/deployments/{scheduled['id']}", timeout=30).json()
    assert limit["concurrency_limit"] == 1 or limit.get("global_concurrency_limit", {}).get("limit") == 1, limit
    assert (limit.get("concurrency_options") or {}).get("collision_strategy") == "ENQUEUE", limit
    small = {"latents": [16], "recipes": ["paper"], "epochs": 1}
    first, second = _two_triggers_run_one_after_the_other(prefect, env, api, "retrain/scheduled", small)
    client = MlflowClient(f"sqlite:///{data_root / '06_models' / 'mlflow.db'}")
    versions = client.search_model_versions("name='cvae-latent16'")
    assert [int(v.version) for v in versions] == [1]  # one training: the second run found nothing to do
    assert "unchanged for every model family; nothing trained" in _logs(api, second["id"])
    tags = client.get_run(versions[0].run_id).data.tags
    assert tags["promotion.promote"] == "True" and "path accuracy" in tags["promotion.rule"], tags
    champion = client.get_model_version_by_alias("cvae-latent16", "champion")
    assert int(champion.version) == 1
    # the evaluation deployment scores the champion into the Parquet tables
    _deployment_run(prefect, env, "evaluate/default", {"latents": [16], "recipes": ["paper"]})
    import pyarrow.parquet as pq

    table2 = pq.read_table(data_root / "07_model_output" / "metrics" / "table2.parquet").to_pydict()
    # the champion, and the same model with refined codes (evaluate.refine_steps, docs/evaluation.md)
    assert set(table2["model"]) == {"cvae-latent16", "cvae-latent16+refined"}
    assert set(table2["model_version"]) == {int(champion.version)} and set(table2["run_id"]) == {champion.run_id}


def _deployments(api: str) -> list[dict]:
    import httpx

    deployments = httpx.post(f"{api}/deployments/filter", json={"limit": 200}, timeout=30).json()
    flows = {f["id"]: f["name"] for f in httpx.post(f"{api}/flows/filter", json={"limit": 200}, timeout=30).json()}
    return [{**d, "flow_name": flows[d["flow_id"]]} for d in deployments]
