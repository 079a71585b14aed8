"""Build benchmark: ndjson in -> validated 512-step trajectory out, on 1 and 2 processes.

    python benchmarks/build_benchmark.py [--format simplified|raw] [--source DIR] [--categories 8]
                                         [--per-category 64] [--batch-size 128] [--piece-size N] [--repeats 3] [--skip-flow]
                                         [--overhead-only] [--skip-ompl] [--collision-check exhaustive|certified]

Prints a table: drawings/s (total and per core), the time split per stage, peak RSS per
worker process, the share of the pool's process-seconds not spent computing (start, tail and
hand-over), the same with OMPL forced on every transit, the scaling ceiling (two independent
1-process runs started together), and the Prefect flow's wall time
on the same input (orchestration overhead = 1 - library wall / flow wall). --repeats rounds,
each running every mode once (so a slow spell of the shared machine hits all modes alike);
walls are medians over rounds, ratios are taken within a round and their median is printed.
Default input: ../shared/data/quickdraw-large (simplified, 800 per category) for --format
simplified, ../shared/data/quickdraw (about 28 per category) for --format raw; else the
embedded sample. Every stage runs from the ndjson file: parse + validate (+ raw normalisation),
waypoints, IK + planning + resampling, pybullet validation of all 512 states, FK + write.
The library modes run the batches as the flow's local pool does: each batch's parse + waypoints
in a pool process, then the batch planned in a pool process (the last batches cut into pieces of
run.execution.piece_size drawings spread over the pool), then its artifact written by the main
process.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import resource
import shutil
import statistics
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.sketches.canvas import build_waypoint_set, save_waypoint_set  # noqa: E402
from trajectory_lib.core.config import RunConfig  # noqa: E402
from trajectory_lib.sketches.quickdraw import ingest_file, quickdraw_categories, read_drawings, sample_source  # noqa: E402

STAGES = ("parse", "waypoints", "ik_plan_resample", "validate", "fk_write")


def prepare_chunk(raw_file: str, category: str, fmt: str, cfg_dict: dict, workdir: str, label: int = 0) -> dict:
    """Parse + validate one batch file and make its waypoints, in this process (the ingest task's
    work); returns the waypoint file, per-stage seconds and peak RSS."""
    cfg = RunConfig.from_dict(cfg_dict)
    work = Path(workdir)
    t0 = time.perf_counter()
    stem = Path(raw_file).stem
    ingest_file(raw_file, fmt, category, drawings_out=work / f"{stem}.d", quarantine_out=work / f"{stem}.q",
                per_class=None, rdp_epsilon=cfg.ingest.rdp_epsilon)
    t1 = time.perf_counter()
    ws = build_waypoint_set(read_drawings(work / f"{stem}.d"), label, cfg.canvas, cfg.pen)
    wp = save_waypoint_set(ws, work / f"{stem}.npz")
    return {"waypoints": str(wp), "drawings": len(ws), "timing": {"parse": t1 - t0, "waypoints": time.perf_counter() - t1},
            "rss_mb": _rss_mb(), "pid": os.getpid()}


def plan_piece_job(waypoints: str, start: int, stop: int, cfg_dict: dict):
    """One piece of a batch in this process, as the flow's pool runs it."""
    from trajectory_lib.pipeline import plan_piece

    return plan_piece(waypoints, start, stop, RunConfig.from_dict(cfg_dict)), _rss_mb()


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_chunks(pool, processes: int, chunks, fmt: str, cfg: RunConfig, work: Path, labels: list[str]) -> list[dict]:
    """Every batch as the flow runs it: its parse + waypoints in a pool process, then the batch
    planned in a pool process (the last ``processes`` batches cut into pieces of
    ``run.execution.piece_size`` spread over the pool), then its artifact written here."""
    from trajectory_lib.pipeline import piece_bounds, save_pieces

    cfg_dict = cfg.to_dict()
    preps = [pool.submit(prepare_chunk, f, c, fmt, cfg_dict, str(work), labels.index(c)) for f, c in chunks]
    planned = []
    for k, prep in enumerate(as_completed(preps)):
        r = prep.result()
        size = cfg.execution.piece_size if k >= len(chunks) - processes else r["drawings"]
        planned.append((r, [pool.submit(plan_piece_job, r["waypoints"], a, b, cfg_dict)
                            for a, b in piece_bounds(0, r["drawings"], max(1, size))]))
    results = []
    for r, futures in planned:
        pieces = [f.result() for f in futures]
        stats = save_pieces([p for p, _ in pieces], r["waypoints"], cfg, r["waypoints"].replace(".npz", ".traj.npz"))
        timing = {**r["timing"], **stats["timing"]}
        timing["ik_plan_resample"] += timing.pop("setup_load")
        busy = {r["pid"]: sum(r["timing"].values())}  # seconds each pool process computed
        for p, _ in pieces:
            busy[p.worker_pid] = busy.get(p.worker_pid, 0.0) + sum(p.timing.values())
        results.append({"drawings": stats["drawings"], "valid": stats["valid"], "rejected": stats["rejection_reasons"],
                        "ompl": stats["transits_ompl"], "transits": stats["transits"], "timing": timing,
                        "rss": {r["pid"]: r["rss_mb"], **{p.worker_pid: rss for p, rss in pieces}}, "busy": busy})
    return results


def make_input(source: Path, fmt: str, n_categories: int, per_category: int, batch_size: int,
               out: Path) -> list[tuple[str, str]]:
    """Split real files into batch files of <= batch_size drawings: [(path, category)]."""
    raw = source / fmt if (source / fmt).is_dir() else source
    cats = sorted(p.stem for p in raw.glob("*.ndjson") if p.stem in quickdraw_categories())[:n_categories]
    chunks, folder = [], out / "chunks"
    folder.mkdir(parents=True)
    flow_src = out / "flow_source" / fmt
    flow_src.mkdir(parents=True)
    for c in cats:
        lines = (raw / f"{c}.ndjson").read_bytes().splitlines(keepends=True)[:per_category]
        (flow_src / f"{c}.ndjson").write_bytes(b"".join(lines))
        for b in range(0, len(lines), batch_size):
            p = folder / f"{c}-{b // batch_size}.ndjson"
            p.write_bytes(b"".join(lines[b:b + batch_size]))
            chunks.append((str(p), c))
    return chunks


def bench_library(chunks, fmt: str, cfg: RunConfig, processes: int, workdir: Path, finish: bool = False) -> dict:
    """The pipeline without an orchestrator; with ``finish`` also the shards and the figure
    (as the flow does), so the flow's wall time can be compared with it."""
    work = workdir / f"lib-{processes}-{time.monotonic_ns()}-{os.getpid()}-{threading.get_ident()}"
    work.mkdir()
    t0 = time.perf_counter()
    # the same kind of pool as the flow's (tasks/compute_pool.py): forkserver, library preloaded
    with ProcessPoolExecutor(max_workers=processes, mp_context=multiprocessing.get_context("forkserver")) as pool:
        tasks = sorted({c for _, c in chunks})  # label = index in the task list, as the shards expect
        results = run_chunks(pool, processes, chunks, fmt, cfg, work, tasks)
    wall = time.perf_counter() - t0
    finish_s = 0.0
    if finish:
        from trajectory_lib.reporting.plots import plot_trajectory_examples
        from trajectory_lib.dataset.shards import write_shards

        t1 = time.perf_counter()
        batches = sorted(str(p) for p in work.glob("*.traj.npz"))
        write_shards(batches, work / "shards", work / "manifest.json", tasks=tasks,
                     config={}, split_fractions={"train": 0.8, "val": 0.1, "test": 0.1})
        plot_trajectory_examples({Path(b).stem: b for b in batches[:8]}, work / "fig.png")
        finish_s = time.perf_counter() - t1
    shutil.rmtree(work)
    n = sum(r["drawings"] for r in results)
    stage = {s: sum(r["timing"][s] for r in results) for s in STAGES}
    peak: dict[int, float] = {}
    for r in results:
        for pid, rss in r["rss"].items():
            peak[pid] = max(peak.get(pid, 0), rss)
    busy: dict[int, float] = {}
    for r in results:
        for pid, sec in r["busy"].items():
            busy[pid] = busy.get(pid, 0.0) + sec
    # the share of the pool's process-seconds not spent computing: waiting at the start and the
    # end (the tail), and handing work and results across processes
    idle = 1 - sum(busy.values()) / (processes * wall)
    return {"wall": wall, "finish": finish_s, "idle": idle, "drawings": n, "valid": sum(r["valid"] for r in results),
            "ompl": sum(r["ompl"] for r in results), "transits": sum(r["transits"] for r in results),
            "stage": stage, "rss_mb": max(peak.values())}


def two_copies(chunks, fmt: str, cfg: RunConfig, workdir: Path, single_wall: float) -> float:
    """Throughput of two independent 1-process runs of all ``chunks`` started together, as a
    speed-up over one run alone (``single_wall``): what two processes could at best give on
    this machine, interference between them included."""
    from concurrent.futures import ThreadPoolExecutor

    t0 = time.perf_counter()
    with ThreadPoolExecutor(2) as both:
        list(both.map(lambda _: bench_library(chunks, fmt, cfg, 1, workdir), range(2)))
    return 2 * single_wall / (time.perf_counter() - t0)


def _own_cpu() -> float:
    """CPU seconds of this process so far, all threads (user + system)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _server_cpu() -> float:
    """CPU seconds so far of the temporary Prefect API server (a child process of this one)."""
    import psutil

    for child in psutil.Process().children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if any("api_server" in part for part in child.cmdline()):
                t = child.cpu_times()
                return t.user + t.system
    return 0.0


def bench_flow(flow_source: Path, fmt: str, categories: list[str], cfg_overrides: dict, workdir: Path) -> dict:
    """The flow's wall time, and the CPU seconds it cost this process (the flow process: the
    task threads, Prefect's client, ingest, shards, figure) and the API server."""
    from flows.build_dataset import build_dataset
    from tasks.compute_pool import shutdown

    root = workdir / f"flow-{time.monotonic_ns()}"
    cpu0, server0 = _own_cpu(), _server_cpu()
    t0 = time.perf_counter()
    build_dataset(source=str(flow_source), format=fmt, categories=categories, per_class=None,
                  data_root=str(root), overrides=cfg_overrides)
    wall = time.perf_counter() - t0
    out = {"wall": wall, "cpu": _own_cpu() - cpu0, "server_cpu": _server_cpu() - server0}
    shutdown()  # the next round starts its pool afresh, as every new flow-run process does
    shutil.rmtree(root)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--format", choices=("simplified", "raw"), default="simplified")
    ap.add_argument("--source", type=Path)
    ap.add_argument("--categories", type=int, default=8)
    ap.add_argument("--per-category", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--piece-size", type=int, help="run.execution.piece_size (default: the run config's)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-flow", action="store_true")
    ap.add_argument("--skip-ompl", action="store_true", help="leave out the OMPL-forced modes")
    ap.add_argument("--overhead-only", action="store_true", help="only the flow vs the same work without Prefect")
    ap.add_argument("--collision-check", choices=("exhaustive", "certified"),
                    help="run.validation.collision_check of every mode (default: the run config's)")
    args = ap.parse_args()
    shared = ROOT.parent / "shared" / "data" / ("quickdraw-large" if args.format == "simplified" else "quickdraw")
    source = args.source or (shared if shared.is_dir() else sample_source())

    cfg = RunConfig()
    cfg = replace(cfg, validation=replace(cfg.validation, collision_check=args.collision_check or
                                          cfg.validation.collision_check))
    cfg = replace(cfg, execution=replace(cfg.execution, piece_size=args.piece_size or cfg.execution.piece_size))
    overrides = {"validation": {"collision_check": cfg.validation.collision_check}}
    tmp = Path(tempfile.mkdtemp(prefix="trajbench-"))
    try:
        chunks = make_input(source, args.format, args.categories, args.per_category, args.batch_size, tmp)
        cats = sorted({c for _, c in chunks})
        rows = {}
        forced = replace(cfg, planning=replace(cfg.planning, force_ompl=True))
        quarter = chunks[: max(2, len(chunks) // 4)]
        modes = [] if args.overhead_only else [
            ("1 process", 1, cfg, chunks), ("2 processes", 2, cfg, chunks),
            ("1 process, OMPL forced", 1, forced, quarter), ("2 processes, OMPL forced", 2, forced, quarter)]
        if args.skip_ompl:
            modes = modes[:2]
        runs: dict[str, list[dict]] = {label: [] for label, *_ in modes}
        baselines, flows, ceilings, base_cpus, flow_cpus = [], [], [], [], []
        if args.skip_flow:
            api = contextlib.nullcontext()
        else:
            from flows.local_api import prefect_api

            api = prefect_api()
        multiprocessing.set_forkserver_preload(["trajectory_lib.pipeline", "trajectory_lib.compiled"])
        with api:
            # Warm-up, untimed: one-off imports and Prefect's first-flow-run costs are not the work.
            bench_library(chunks[:1], args.format, cfg, 1, tmp)
            if not args.skip_flow:
                bench_flow(tmp / "flow_source", args.format, cats[:1],
                           {**overrides, "execution": {"workers": 1, "batch_size": args.batch_size,
                                                       "piece_size": cfg.execution.piece_size}}, tmp)
            # Rounds: every mode once per round, so a slow spell of the shared machine hits all
            # modes alike; ratios (speed-up, overhead) are taken within a round.
            for _ in range(args.repeats):
                for label, procs, c, sub in modes:
                    runs[label].append(bench_library(sub, args.format, c, procs, tmp))
                    if label == "1 process":  # the ceiling: two independent 1-process runs started together
                        ceilings.append(two_copies(chunks, args.format, c, tmp, runs[label][-1]["wall"]))
                cpu0 = _own_cpu()
                base = bench_library(chunks, args.format, cfg, 2, tmp, finish=True)
                baselines.append(base["wall"] + base["finish"])
                # + the parse and waypoints, which the library computes in its pool and the flow in
                # its own process (the ingest task)
                base_cpus.append(_own_cpu() - cpu0 + base["stage"]["parse"] + base["stage"]["waypoints"])
                if not args.skip_flow:
                    f = bench_flow(tmp / "flow_source", args.format, cats,
                                   {**overrides, "execution": {"workers": 2, "batch_size": args.batch_size,
                                                               "piece_size": cfg.execution.piece_size}}, tmp)
                    flows.append(f["wall"])
                    flow_cpus.append(f)
        for label, procs, _, _ in modes:
            rs = runs[label]
            wall = statistics.median(r["wall"] for r in rs)
            r0 = rs[0]
            rows[label] = {"procs": procs, "wall": wall, "drawings": r0["drawings"], "valid": r0["valid"],
                           "per_s": r0["drawings"] / wall, "per_core": r0["drawings"] / wall / procs,
                           "stage": {s: statistics.median(r["stage"][s] for r in rs) for s in STAGES},
                           "rss_mb": max(r["rss_mb"] for r in rs), "ompl": f"{r0['ompl']}/{r0['transits']}"}
        # memory: a run with half the drawings; peak RSS should not grow with the count
        half = None if args.overhead_only else bench_library(chunks[: max(1, len(chunks) // 2)], args.format, cfg, 1, tmp)
        baseline = statistics.median(baselines)
        flow_wall = statistics.median(flows) if flows else None
        overheads = [1 - b / f for b, f in zip(baselines, flows)]
        speedups = [] if args.overhead_only else [
            a["wall"] / b["wall"] for a, b in zip(runs["1 process"], runs["2 processes"])]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"\nbuild benchmark: {args.per_category} real {args.format} drawings x {len(cats)} categories, "
          f"batches of {args.batch_size} (the last ones in pieces of {cfg.execution.piece_size}), "
          f"{cfg.validation.collision_check} collision check, "
          f"median of {args.repeats}\n")
    def spread(xs: list[float], fmt: str) -> str:
        return f"median {fmt.format(statistics.median(xs))} (per round: {', '.join(fmt.format(x) for x in xs)})"

    if args.overhead_only:
        print(f"Prefect flow build-dataset: {flow_wall:.2f} s; the same work without Prefect {baseline:.2f} s "
              f"(medians); orchestration overhead {spread([100 * o for o in overheads], '{:.1f}%')} of the flow's "
              f"wall time")
        _print_cpu(base_cpus, flow_cpus, baselines, spread)
        return
    head = f"{'mode':26} {'drawings':>8} {'valid':>6} {'wall s':>7} {'dr/s':>7} {'dr/s/core':>9} " + \
           " ".join(f"{s[:10]:>10}" for s in STAGES) + f" {'peak RSS MB':>11} {'OMPL transits':>14}"
    print(head)
    print("-" * len(head))
    for label, r in rows.items():
        total = sum(r["stage"].values())
        split = " ".join(f"{100 * r['stage'][s] / total:9.1f}%" for s in STAGES)
        print(f"{label:26} {r['drawings']:8d} {r['valid']:6d} {r['wall']:7.2f} {r['per_s']:7.1f} {r['per_core']:9.1f} "
              f"{split} {r['rss_mb']:11.0f} {r['ompl']:>14}")
    one = rows["1 process"]
    print(f"\nspeed-up 1 -> 2 processes: {spread(speedups, '{:.2f}x')}")
    print("pool processes idle (not computing) over the wall: " + "; ".join(
        f"{label} {spread([100 * r['idle'] for r in runs[label]], '{:.1f}%')}" for label, *_ in modes[:2]))
    print(f"ceiling, two independent 1-process copies started together: {spread(ceilings, '{:.2f}x')}; "
          f"2 processes / ceiling {spread([a / b for a, b in zip(speedups, ceilings)], '{:.3f}')}")
    print(f"peak RSS, 1 process: {half['drawings']} drawings {half['rss_mb']:.0f} MB, "
          f"{one['drawings']} drawings {one['rss_mb']:.0f} MB")
    if flow_wall is not None:
        print(f"Prefect flow build-dataset (all stages, planning on 2 processes, shards, figure): {flow_wall:.2f} s; "
              f"the same work without Prefect {baseline:.2f} s (medians); "
              f"orchestration overhead {spread([100 * o for o in overheads], '{:.1f}%')} of the flow's wall time")
        _print_cpu(base_cpus, flow_cpus, baselines, spread)
    print(json.dumps({k: {kk: vv for kk, vv in v.items()} for k, v in rows.items()}, default=float))


def _print_cpu(base_cpus: list[float], flow_cpus: list[dict], baselines: list[float], spread) -> None:
    """Prefect's CPU: the flow process's CPU beyond the library's main process (which does the
    same reading, writing, shards and figure) and its parse + waypoints (in its pool; the flow's
    ingest task does them in the flow process), plus the API server's. Less at the mercy of a
    busy shared machine than wall-time ratios."""
    extra = [f["cpu"] - b + f["server_cpu"] for f, b in zip(flow_cpus, base_cpus)]
    share = [100 * e / (2 * w) for e, w in zip(extra, baselines)]
    print(f"Prefect's CPU per build: flow process {statistics.median(f['cpu'] for f in flow_cpus):.2f} s against "
          f"the library's main process + parse + waypoints {statistics.median(base_cpus):.2f} s, API server "
          f"{statistics.median(f['server_cpu'] for f in flow_cpus):.2f} s: {spread(extra, '{:.2f} core-s')}, "
          f"{spread(share, '{:.1f}%')} of the 2 cores over the library's wall time")


if __name__ == "__main__":
    main()
