"""build-dataset on a real Prefect API: caching across runs, resume after failure, invalidation."""

from __future__ import annotations

import functools
import gzip
import http.server
import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from flows.build_dataset import BuildFailed, build_dataset
from trajectory_lib.core.catalog import Catalog

CATS = ["The Eiffel Tower", "teddy-bear", "alarm clock"]


@pytest.fixture()
def source(fixtures_dir, tmp_path) -> Path:
    dst = tmp_path / "source"
    shutil.copytree(fixtures_dir, dst)
    for p in dst.rglob("*.ndjson"):
        p.chmod(0o644)
    return dst


def _run(source: Path, root: Path, **kw):
    return build_dataset(source=str(source), categories=CATS, data_root=str(root), **kw)


def test_rerun_hits_the_cache_for_every_task(prefect_api, source, tmp_path):
    root = tmp_path / "data"
    first = _run(source, root)
    assert set(first["task_states"].values()) == {"Completed"}
    # a local source: ingest (the copy, the waypoints), 1 plan batch per category; shards; report; figure
    assert len(first["task_states"]) == 2 * len(CATS) + 3
    assert not any(k.startswith("download") for k in first["task_states"])
    for c in CATS:  # the raw copy in the data root is the source file
        raw = Catalog.load(str(root)).path("raw_ndjson", format="simplified", category=c)
        assert raw.read_bytes() == (source / "simplified" / f"{c}.ndjson").read_bytes()
    assert Path(first["figure"]).stat().st_size > 10_000
    report = json.loads(Path(first["report"]).read_text())
    assert report["reconciles"] and all(c["status"] == "ok" for c in report["categories"].values())
    for c in report["categories"].values():
        assert c["valid"] + c["rejected"] == c["accepted"] and c["valid"] >= 0.99 * c["accepted"]
        assert c["max_tip_error_mm"] <= 1.0
    before = {p: Path(p).read_bytes() for p in first["waypoints"].values()}
    # the last step: HDF5 shards of every valid trajectory, verified, with an info table
    assert first["dataset"]["n_trajectories"] == sum(c["valid"] for c in report["categories"].values())
    from flows.cli import main as cli

    assert cli(["dataset", "verify", "--data-root", str(root)]) == 0
    assert cli(["dataset", "info", "--data-root", str(root)]) == 0
    # the progress artifact of the run: every drawing planned, the valid ones counted
    from tests.prefect_artifacts import artifacts_of, latest_artifact

    latest = [a for a, _ in artifacts_of("build-progress", root)]  # this run's, newest first
    accepted = sum(c["accepted"] for c in report["categories"].values())
    valid = sum(c["valid"] for c in report["categories"].values())
    assert latest and max(a.data for a in latest) == 100.0
    assert any(a.description.startswith(f"{accepted}/{accepted} drawings planned, {valid} valid") for a in latest)

    second = _run(source, root)
    assert set(second["task_states"].values()) == {"Cached"}, second["task_states"]
    # the build report as a table artifact of the run, also when every step was cached
    art, flow_name, rows = latest_artifact("build-report-simplified", root)
    assert flow_name == "build-dataset" and art.flow_run_id != latest[0].flow_run_id
    assert {r["category"]: r["valid"] for r in rows} == {c: v["valid"] for c, v in report["categories"].items()}
    assert first["dataset"]["dataset_version"] in art.description
    assert second["waypoints"] == first["waypoints"]
    assert all(Path(p).read_bytes() == b for p, b in before.items())


def test_a_failed_category_fails_alone_and_the_rerun_resumes(prefect_api, source, tmp_path):
    root = tmp_path / "data"
    bad = source / "simplified" / "teddy-bear.ndjson"
    good_bytes = bad.read_bytes()
    bad.write_bytes(gzip.compress(good_bytes))
    with pytest.raises(BuildFailed, match="teddy-bear"):
        _run(source, root)
    report = json.loads((root / "08_reporting" / "build_report_simplified.json").read_text())
    assert report["categories"]["teddy-bear"]["status"] == "failed"
    assert "gzip" in report["categories"]["teddy-bear"]["error"]
    assert "teddy-bear.ndjson" in report["categories"]["teddy-bear"]["error"]
    assert report["categories"]["alarm clock"]["status"] == "ok"

    bad.write_bytes(good_bytes)
    states = _run(source, root)["task_states"]
    for c in ("The Eiffel Tower", "alarm clock"):
        assert states[f"ingest[{c}]"] == "Cached"
    assert states["ingest[teddy-bear]"] == "Completed"


def test_a_changed_input_file_reruns_only_what_depends_on_it(prefect_api, source, tmp_path):
    root = tmp_path / "data"
    _run(source, root)
    f = source / "simplified" / "alarm clock.ndjson"
    lines = f.read_bytes().splitlines(keepends=True)
    f.write_bytes(b"".join(lines[:-3]))
    result = _run(source, root)
    states = result["task_states"]
    assert states["ingest[alarm clock]"] == "Completed"
    assert states["plan[alarm clock#0]"] == "Completed"
    assert states["build-report"] == "Completed"
    others = {v for k, v in states.items() if "alarm clock" not in k and k not in ("build-report", "figure-trajectories", "shards")}
    assert others == {"Cached"}
    report = json.loads(Path(result["report"]).read_text())
    assert report["categories"]["alarm clock"]["lines"] == len(lines) - 3
    with np.load(result["waypoints"]["alarm clock"]) as z:
        assert len(z["offsets"]) - 1 == report["categories"]["alarm clock"]["accepted"]


# 5 or 8 drawings per class cannot fill val and test: these caching tests put all in train
ALL_TRAIN = {"split": {"train": 1.0, "val": 0.0, "test": 0.0}}


def test_a_changed_setting_reruns_the_stages_that_read_it(prefect_api, source, tmp_path):
    root = tmp_path / "data"
    _run(source, root, overrides=ALL_TRAIN)
    states = _run(source, root, per_class=5, overrides=ALL_TRAIN)["task_states"]
    assert {v for k, v in states.items() if k.startswith("ingest")} == {"Completed"}
    assert {v for k, v in states.items() if k.startswith("plan")} == {"Completed"}


def test_going_back_to_earlier_settings_never_returns_files_of_a_later_run(prefect_api, source, tmp_path):
    root = tmp_path / "data"
    _run(source, root, per_class=5, overrides=ALL_TRAIN)
    _run(source, root, per_class=8, overrides=ALL_TRAIN)  # rewrites the same drawings / waypoint / batch files
    third = _run(source, root, per_class=5, overrides=ALL_TRAIN)
    report = json.loads(Path(third["report"]).read_text())
    assert {c["accepted"] for c in report["categories"].values()} == {5}
    assert {c["valid"] + c["rejected"] for c in report["categories"].values()} == {5}
    with np.load(third["waypoints"]["teddy-bear"]) as z:
        assert len(z["offsets"]) - 1 == 5
    assert third["dataset"]["n_trajectories"] == sum(c["valid"] for c in report["categories"].values())
    # the cache hits whose files had changed ran again
    assert third["task_states"]["ingest[teddy-bear]"] == "Completed"


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def test_an_http_source_is_downloaded_by_its_own_task_and_cached(prefect_api, source, tmp_path):
    """A real HTTP server on 127.0.0.1: a download task per category (network retries live
    there), its file what the server serves; a rerun is all cache hits."""
    handler = functools.partial(_QuietHandler, directory=str(source))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{httpd.server_address[1]}"
    root = tmp_path / "data"
    try:
        first = build_dataset(source=url, categories=CATS[:2], data_root=str(root), overrides=ALL_TRAIN)
        second = build_dataset(source=url, categories=CATS[:2], data_root=str(root), overrides=ALL_TRAIN)
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert {first["task_states"][f"{s}[{c}]"] for s in ("download", "ingest") for c in CATS[:2]} == {"Completed"}
    for c in CATS[:2]:
        raw = Catalog.load(str(root)).path("raw_ndjson", format="simplified", category=c)
        assert raw.read_bytes() == (source / "simplified" / f"{c}.ndjson").read_bytes()
    assert set(second["task_states"].values()) == {"Cached"}, second["task_states"]
    assert second["dataset"]["dataset_version"] == first["dataset"]["dataset_version"]
