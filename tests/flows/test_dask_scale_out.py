"""The planning batches of build-dataset on an existing Dask cluster (prefect-dask)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from distributed import LocalCluster

from flows.build_dataset import build_dataset


def test_build_dataset_runs_its_batch_tasks_on_a_local_dask_cluster(prefect_api, fixtures_dir, tmp_path):
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = build_dataset(source=str(fixtures_dir), categories=["The Eiffel Tower", "teddy-bear"],
                               data_root=str(tmp_path / "data"),
                               overrides={"execution": {"dask_address": cluster.scheduler_address, "batch_size": 10}})
        with cluster.get_client() as client:
            dask_pids = set(client.run(os.getpid).values())
    assert len(dask_pids) == 2 and os.getpid() not in dask_pids
    plans = {k: v for k, v in result["task_states"].items() if k.startswith("plan[")}
    assert len(plans) >= 5 and set(plans.values()) == {"Completed"}
    report = json.loads(Path(result["report"]).read_text())
    for cat in ("The Eiffel Tower", "teddy-bear"):
        row = report["categories"][cat]
        assert row["valid"] + row["rejected"] == row["accepted"] and row["valid"] > 0
        assert all(Path(p).exists() for p in row["trajectory_batches"])
    ran_in = {pid for b in result["batches"] for pid in b["worker_pids"]}
    assert ran_in <= dask_pids  # the batch tasks ran in the Dask workers' processes
