"""CLI overhead benchmark: the fixed cost of a `flow run` on the temporary Prefect API, part by part.

    python benchmarks/cli_overhead_benchmark.py [--repeats 3] [--category apple] [--per-class 1] [--skip-new]
                                                [--baseline DIR]

    # before/after: the committed code beside the working tree, in the same rounds
    mkdir /tmp/base && git archive HEAD | tar -x -C /tmp/base
    python benchmarks/cli_overhead_benchmark.py --baseline /tmp/base

Everything runs in fresh subprocesses of this tree's code (`python -m flows.cli`, cwd = the repo
root; with --baseline also of that tree, part after part, alternating which goes first, so a busy
spell of the shared machine hits both) without PREFECT_API_URL, and with PREFECT_HOME and
TRAJECTORY_CACHE_DIR in a folder of the benchmark, so no database of the user is read or
written: "reused database" is a folder the benchmark warmed with one server start first, "new
database" an empty one each time (the schema migration runs). Input: the embedded sample (the
default source), one category, a new data root per run. Parts (medians over --repeats, min-max
beside):

* python start (`python -c pass`); `import flows.cli`; `flow --help`; an argument error
  (`--per-class 0`, exit 2); the imports of a build run (flows.cli, flows.local_api,
  flows.build_dataset and Prefect's settings), and `prefect.server.api.server` alone;
* the server alone, nothing overlapping: `prefect_api()` entered until its block runs (the
  server healthy), a trivial flow run on it (`@flow` returning 1), leaving `prefect_api()`
  (queues drained, server stopped);
* `flow run build-dataset --per-class 1 --categories <one>` under a tracer (the same `main`,
  with `prefect_api` and the flow function wrapped to note the time): process start, checks and
  imports until the API is asked for; the wait for the server; the flow engine before the flow
  function; the flow function; the engine after it; leaving the API; printing the report; the
  process exit. "fixed cost" = the whole run minus the flow function;
* the same command untraced: wall time, on a reused and on a new database.

The one-drawing run exits 1 (one drawing cannot fill the train/val/test splits, so the dataset
is not published); the exit codes are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable

# run with `python -c`: no __main__ file for the process pool's forkserver to re-import
TRACER = r"""
import atexit, json, os, sys, time
marks = {}
def mark(k):
    marks.setdefault(k, time.time())
atexit.register(lambda: open(os.environ["BENCH_MARKS"], "w").write(json.dumps(marks)))  # runs last
from contextlib import contextmanager
import flows.local_api as la
_api = la.prefect_api
@contextmanager
def traced():
    mark("api_asked")
    try:
        with _api() as url:
            mark("api_ready")
            bd = sys.modules.get("flows.build_dataset")
            if bd is not None and not hasattr(bd.build_dataset, "_bench"):
                fn = bd.build_dataset.fn
                def wrapped(*a, **k):
                    mark("fn_start")
                    try:
                        return fn(*a, **k)
                    finally:
                        mark("fn_end")
                bd.build_dataset.fn, bd.build_dataset._bench = wrapped, True
            try:
                yield url
            finally:
                mark("api_leave")
    finally:
        mark("api_left")
la.prefect_api = traced
from flows.cli import main
rc = main(sys.argv[1:])
mark("main_returned")
sys.exit(rc)
"""

SERVER_ALONE = r"""
import json, sys, time
import prefect.settings
from prefect import flow
@flow(name="bench-noop")
def noop():
    return 1
from flows.local_api import prefect_api
t = [time.perf_counter()]
with prefect_api():
    t.append(time.perf_counter())
    assert noop() == 1
    t.append(time.perf_counter())
t.append(time.perf_counter())
print(json.dumps({"start": t[1] - t[0], "noop flow": t[2] - t[1], "leave": t[3] - t[2]}))
"""

IMPORTS = r"""
import json, time
t0 = time.perf_counter()
import flows.cli, flows.local_api, flows.build_dataset, prefect.settings
t1 = time.perf_counter()
print(json.dumps({"imports": t1 - t0}))
"""

IMPORT_SERVER = r"""
import json, time
t0 = time.perf_counter()
import prefect.server.api.server
print(json.dumps({"import prefect.server": time.perf_counter() - t0}))
"""


def env_for(home: Path, root: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PREFECT_HOME=str(home / "prefect_home"), TRAJECTORY_CACHE_DIR=str(home / "cache"),
               PYTHONPATH=str(root) + os.pathsep + env.get("PYTHONPATH", ""), BENCH_ROOT=str(root))
    return env


def run(cmd: list[str], env: dict[str, str], ok: tuple[int, ...] = (0,)) -> tuple[float, int, str]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=env["BENCH_ROOT"], env=env, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    if p.returncode not in ok:
        raise RuntimeError(f"{cmd[:4]}... exited {p.returncode}:\n{p.stderr[-3000:]}")
    return wall, p.returncode, p.stdout


def child_json(code: str, env: dict[str, str]) -> dict[str, float]:
    _, _, out = run([PY, "-c", code], env)
    return json.loads(out.strip().splitlines()[-1])


def new_home(base: Path, warmed: Path) -> Path:
    """An empty Prefect home and cache, with the warmed cache's generated URDFs (only the
    database is new)."""
    home = Path(tempfile.mkdtemp(dir=base))
    (home / "cache").mkdir()
    for f in (warmed / "cache").glob("*.urdf"):
        shutil.copy(f, home / "cache" / f.name)
    return home


def traced_cli(build_args: list[str], env: dict[str, str], data_root: Path, marks_file: Path) -> dict[str, float]:
    env = {**env, "BENCH_MARKS": str(marks_file)}
    t0 = time.time()
    wall, rc, _ = run([PY, "-c", TRACER, *build_args, "--data-root", str(data_root)], env, ok=(0, 1))
    t_end = time.time()
    m = json.loads(marks_file.read_text())
    out = {"rc": rc,
           "start, checks, imports until the API is asked": m["api_asked"] - t0,
           "wait for the server": m["api_ready"] - m["api_asked"],
           "flow engine before the flow function": m["fn_start"] - m["api_ready"],
           "flow function": m["fn_end"] - m["fn_start"],
           "flow engine after the flow function": m["api_leave"] - m["fn_end"],
           "leaving the API (drain queues, stop server)": m["api_left"] - m["api_leave"],
           "printing the report": m["main_returned"] - m["api_left"],
           "process exit (atexit, interpreter teardown)": t_end - m["main_returned"]}
    out["fixed cost (whole run - flow function)"] = (t_end - t0) - out["flow function"]
    return out


def one_round(r: int, tree: str, root: Path, base: Path, build: list[str], skip_new: bool,
              add: Any, codes: dict[str, set[int]]) -> None:
    warmed = base / tree / "warmed"
    env = env_for(warmed, root)
    flow_cli = [PY, "-m", "flows.cli"]
    add(tree, "python start (python -c pass)", run([PY, "-c", "pass"], env)[0])
    add(tree, "python + import flows.cli", run([PY, "-c", "import flows.cli"], env)[0])
    add(tree, "flow --help", run([*flow_cli, "--help"], env)[0])
    add(tree, "argument error (--per-class 0, exit 2)",
        run([*flow_cli, *build[:2], "--per-class", "0", "--data-root", str(base / "x")], env, ok=(2,))[0])
    add(tree, "imports of a build run (in-process)", child_json(IMPORTS, env)["imports"])
    add(tree, "import prefect.server.api.server (in-process)", child_json(IMPORT_SERVER, env)["import prefect.server"])
    for k, v in child_json(SERVER_ALONE, env).items():
        add(tree, f"server alone, reused db: {k}", v)
    if not skip_new:
        for k, v in child_json(SERVER_ALONE, env_for(new_home(base, warmed), root)).items():
            add(tree, f"server alone, new db: {k}", v)
    t = traced_cli(build, env, base / tree / f"traced{r}", base / tree / f"marks{r}.json")
    codes.setdefault(f"{tree}: traced run", set()).add(int(t.pop("rc")))
    for k, v in t.items():
        add(tree, f"CLI run, reused db: {k}", v)
    wall, rc, _ = run([*flow_cli, *build, "--data-root", str(base / tree / f"plain{r}")], env, ok=(0, 1))
    codes.setdefault(f"{tree}: run", set()).add(rc)
    add(tree, "CLI run, reused db: WHOLE (untraced)", wall)
    if not skip_new:
        wall, rc, _ = run([*flow_cli, *build, "--data-root", str(base / tree / f"new{r}")],
                          env_for(new_home(base, warmed), root), ok=(0, 1))
        add(tree, "CLI run, new db: WHOLE (untraced)", wall)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--category", default="apple")
    ap.add_argument("--per-class", type=int, default=1)
    ap.add_argument("--skip-new", action="store_true", help="skip the parts on a new (unmigrated) database")
    ap.add_argument("--baseline", type=Path, help="another checkout (e.g. `git archive <rev> | tar -x -C DIR`), "
                                                  "measured in the same rounds, part after part")
    args = ap.parse_args()
    build = ["run", "build-dataset", "--per-class", str(args.per_class), "--categories", args.category]
    trees = {"this": ROOT, **({"baseline": args.baseline.resolve()} if args.baseline else {})}
    rows: dict[str, dict[str, list[float]]] = {}
    codes: dict[str, set[int]] = {}

    def add(tree: str, name: str, value: float) -> None:
        rows.setdefault(name, {}).setdefault(tree, []).append(value)

    with tempfile.TemporaryDirectory(prefix="cli_overhead_") as tmp:
        base = Path(tmp)
        for tree, root in trees.items():
            (base / tree / "warmed").mkdir(parents=True)
            child_json(SERVER_ALONE, env_for(base / tree / "warmed", root))  # migrates the reused database once
        for r in range(args.repeats):
            for tree, root in (trees.items() if r % 2 == 0 else reversed(trees.items())):
                one_round(r, tree, root, base, build, args.skip_new, add, codes)
            print(f"round {r + 1}/{args.repeats} done", file=sys.stderr)

    print(f"\nCLI overhead: `flow {' '.join(build)}` on the embedded sample, {args.repeats} round(s), "
          f"{os.cpu_count()} CPUs; trees: {', '.join(f'{k} = {v}' for k, v in trees.items())}; "
          f"exit codes: {', '.join(f'{k} {sorted(v)}' for k, v in codes.items())}")
    width = max(len(k) for k in rows) + 2
    head = f"{'part':{width}}" + "".join(f" {t + ' median s':>20} {'min-max':>11}" for t in trees)
    print(head)
    print("-" * len(head))
    for k, per_tree in rows.items():
        cells = "".join(f" {statistics.median(v):20.2f} {min(v):5.2f}-{max(v):<5.2f}" if (v := per_tree.get(t))
                        else f" {'':20} {'':11}" for t in trees)
        print(f"{k:{width}}{cells}")
    print(json.dumps({t: {k: statistics.median(v[t]) for k, v in rows.items() if t in v} for t in trees}))


if __name__ == "__main__":
    main()
