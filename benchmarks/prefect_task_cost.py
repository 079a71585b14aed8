"""What one Prefect task run costs in CPU: the flow's process (client) and the API server.

    python benchmarks/prefect_task_cost.py [--tasks 60] [--repeats 3]

One flow run of ``--tasks`` trivial tasks (the project's kind: a stage cache policy, a persisted
result, one log line each) on a temporary local server (flows/local_api.py), per round and per
server setting: Prefect's defaults for the task-run recorder, and this project's
``SERVER_TUNING``. Each mode runs in its own process with its own server; the server's CPU is
read after its services have written what they hold (their flush interval), less what the idle
server uses in the same time. Prints medians over rounds, in ms of CPU per task run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SETTLE_S = 6.0  # longer than the services' flush intervals (5 s by default)


def _cpu(proc) -> float:
    t = proc.cpu_times()
    return t.user + t.system


def measure(n_tasks: int) -> dict[str, float]:
    """In this process: one warm-up flow run, then one of ``n_tasks`` tasks."""
    import psutil
    from prefect import flow, get_run_logger, task
    from prefect._internal.concurrency.services import QueueService
    from prefect.task_runners import ThreadPoolTaskRunner

    import trajectory_lib.core.config as config_mod
    from flows.local_api import prefect_api
    from tasks.caching import stage_cache_policy

    storage = Path(tempfile.mkdtemp(prefix="task-cost-"))

    @task(task_run_name="t[{i}]", cache_policy=stage_cache_policy([config_mod]), persist_result=True)
    def one(i: int, payload: dict) -> dict:
        get_run_logger().info("task %d done", i)
        return {"i": i, **payload}

    @flow(task_runner=ThreadPoolTaskRunner(max_workers=4))
    def many(n: int, salt: str) -> list[dict]:
        futures = [one.with_options(result_storage=storage).submit(i, {"salt": salt, "x": list(range(20))})
                   for i in range(n)]
        return [f.result() for f in futures]

    with prefect_api():
        me = psutil.Process()
        server = next(p for p in me.children(recursive=True) if "api_server.py" in " ".join(p.cmdline()))
        many(2, "warm-up")
        time.sleep(SETTLE_S)
        s0 = _cpu(server)
        time.sleep(SETTLE_S)
        idle = _cpu(server) - s0
        c0, s0, t0 = _cpu(me), _cpu(server), time.perf_counter()
        many(n_tasks, f"{time.time()}")  # a new salt: no cache hits
        wall = time.perf_counter() - t0
        client = _cpu(me) - c0
        QueueService.drain_all(timeout=10)
        time.sleep(SETTLE_S)
        busy = _cpu(server) - s0
    return {"wall_s": wall, "client_ms": 1000 * client / n_tasks,
            "server_ms": 1000 * max(0.0, busy - idle) / n_tasks}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.tasks)))
        return
    from flows.local_api import SERVER_TUNING

    defaults = {k: v for k, v in zip(SERVER_TUNING, ("1", "1", "5"))}  # Prefect 3.9's recorder defaults
    modes = {"Prefect's defaults": defaults, "project tuning": {}}
    cache = tempfile.mkdtemp(prefix="task-cost-cache-")  # its own server database
    rows: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
    for _ in range(args.repeats):
        for mode, env in modes.items():
            base = {k: v for k, v in os.environ.items() if k not in SERVER_TUNING and k != "PREFECT_API_URL"}
            out = subprocess.run([sys.executable, __file__, "--child", "--tasks", str(args.tasks)], cwd=ROOT,
                                 env={**base, **env, "TRAJECTORY_CACHE_DIR": cache}, capture_output=True,
                                 text=True, check=True)
            rows[mode].append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"\nPrefect CPU per task run, {args.tasks} tasks in one flow run, median of {args.repeats}\n")
    print(f"{'server setting':22} {'client ms':>10} {'server ms':>10} {'total ms':>9} {'flow wall s':>12}")
    for mode, rs in rows.items():
        c = statistics.median(r["client_ms"] for r in rs)
        s = statistics.median(r["server_ms"] for r in rs)
        w = statistics.median(r["wall_s"] for r in rs)
        print(f"{mode:22} {c:10.1f} {s:10.1f} {c + s:9.1f} {w:12.2f}")


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
