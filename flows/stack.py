"""The local stack: Prefect server and UI (SQLite, 127.0.0.1), process work pool, deployments,
worker, and the MLflow UI on the data root's registry.

``up`` starts everything in its own process groups, waits for the API, points the Prefect
profile at it (``prefect config set PREFECT_API_URL``) so a later
``prefect deployment run build-dataset/default`` reaches it, records PIDs in
``$PREFECT_HOME/trajectory_stack.json`` and prints both UIs' URLs. ``down`` signals the process
groups and unsets the URL.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from flows.local_api import server_environment
from trajectory_lib.core.catalog import DATA_ROOT_ENV, PROJECT_ROOT, Catalog

POOL_NAME = "trajectory-process"
WORKER_SLOTS = 2  # the workers of this project have 2 cores


def _prefect_home() -> Path:
    return Path(os.environ.get("PREFECT_HOME", Path.home() / ".prefect")).expanduser()


def _state_file() -> Path:
    return _prefect_home() / "trajectory_stack.json"


def _prefect_cmd(*args: str) -> list[str]:
    exe = Path(sys.executable).parent / "prefect"
    return [str(exe) if exe.exists() else "prefect", *args]


def _alive(pid: int) -> bool:
    if pid <= 0:  # not started (-1 in the record); os.kill(-1, 0) would ask about every process
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie child counts as gone
        return os.waitpid(pid, os.WNOHANG) == (0, 0)
    except ChildProcessError:  # not our child: gone if a zombie (a PID 1 that never reaps leaves them)
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except (OSError, IndexError):
            return True


def _wait_healthy(api_url: str, timeout: float, proc: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"prefect server exited with {proc.returncode}; see {log}")
        try:
            with urllib.request.urlopen(f"{api_url}/health", timeout=2) as r:
                if r.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.5)
    raise TimeoutError(f"prefect server not healthy after {timeout:.0f} s; see {log}")


def up(port: int = 4200, data_root: str | None = None, timeout: float = 90.0, mlflow_port: int = 5000) -> int:
    state_file = _state_file()
    if state_file.exists():
        st = json.loads(state_file.read_text())
        if any(_alive(st[k]) for k in ("server_pid", "worker_pid")):
            print(f"stack already running at {st['api_url']} (flow stack down first)")
            return 0
    home = _prefect_home()
    home.mkdir(parents=True, exist_ok=True)
    logs = home / "trajectory_stack_logs"
    logs.mkdir(exist_ok=True)
    api_url = f"http://127.0.0.1:{port}/api"
    root = Catalog.load(data_root).data_root
    env = {**os.environ, "PREFECT_API_URL": api_url, "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "PREFECT_WORKER_QUERY_SECONDS": os.environ.get("PREFECT_WORKER_QUERY_SECONDS", "2"),
           DATA_ROOT_ENV: str(root)}
    server_log = logs / "server.log"
    server = subprocess.Popen(_prefect_cmd("server", "start", "--host", "127.0.0.1", "--port", str(port)),
                              env=server_environment(env), stdout=open(server_log, "wb"), stderr=subprocess.STDOUT,
                              start_new_session=True, cwd=PROJECT_ROOT)
    state: dict[str, Any] = {"api_url": api_url, "port": port, "server_pid": server.pid, "worker_pid": -1,
                             "mlflow_pid": -1, "mlflow_url": f"http://127.0.0.1:{mlflow_port}",
                             "data_root": str(root), "logs": str(logs)}
    state_file.write_text(json.dumps(state))
    try:
        print(f"starting Prefect server on {api_url} ...", flush=True)
        # What needs no server starts beside it (each `prefect` command is a process that imports
        # Prefect, seconds each): the profile's API URL and the MLflow UI.
        config = _spawn(["config", "set", f"PREFECT_API_URL={api_url}"], env)
        mlflow_ui = _spawn_mlflow_ui(Catalog.load(data_root), mlflow_port, logs / "mlflow.log", env)
        state["mlflow_pid"] = mlflow_ui.pid
        state_file.write_text(json.dumps(state))
        _wait_healthy(api_url, timeout, server, server_log)
        _run(["work-pool", "create", POOL_NAME, "--type", "process", "--overwrite"], env)
        deploy = _spawn(["--no-prompt", "deploy", "--all", "--prefect-file", "deploy/prefect.yaml"], env)
        worker_log = logs / "worker.log"
        worker = subprocess.Popen(_prefect_cmd("worker", "start", "--pool", POOL_NAME, "--limit", str(WORKER_SLOTS)),
                                  env=env, stdout=open(worker_log, "wb"), stderr=subprocess.STDOUT,
                                  start_new_session=True, cwd=PROJECT_ROOT)
        state["worker_pid"] = worker.pid
        state_file.write_text(json.dumps(state))
        _finish(deploy)
        _finish(config)
        _wait_mlflow_ui(mlflow_ui, mlflow_port, logs / "mlflow.log")
    except Exception as exc:
        print(f"stack up failed: {exc}", file=sys.stderr)
        down()
        return 1
    print(f"stack up: server {api_url}, pool {POOL_NAME!r}, worker with {WORKER_SLOTS} slots, "
          f"data root {root}\n  Prefect UI: {api_url[:-len('/api')]}  (runs, logs, artifacts: Table 2, build report)\n"
          f"  MLflow UI:  {state['mlflow_url']}  (models, runs, loss curves, evaluation figures)\n"
          f"  now: prefect deployment run pipeline/default --watch\n"
          f"  logs: {logs}\n  stop: flow stack down")
    return 0


def _spawn_mlflow_ui(catalog: Catalog, port: int, log: Path, env: dict[str, str]) -> subprocess.Popen:
    """``mlflow ui`` on the data root's tracking store (or $MLFLOW_TRACKING_URI), started."""
    from trajectory_lib.model.registry import tracking_uri

    uri = tracking_uri(catalog.path("model_registry"))
    mlflow = Path(sys.executable).with_name("mlflow")
    # Without MLflow's job execution (GenAI evaluation jobs, trace roll-ups; nothing this UI shows):
    # it starts a job runner and 4-8 huey consumers, each a process importing MLflow (~35 CPU-s
    # and ~1.5 GB on 2 cores), beside the UI's own.
    env = {**env, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    return subprocess.Popen([str(mlflow), "ui", "--backend-store-uri", uri, "--host", "127.0.0.1", "--port", str(port),
                             "--workers", "1"], env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                            start_new_session=True, cwd=PROJECT_ROOT)


def _wait_mlflow_ui(proc: subprocess.Popen, port: int, log: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                if r.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            if proc.poll() is not None:
                raise RuntimeError(f"the MLflow UI exited ({proc.returncode}); see {log}") from None
        time.sleep(0.5)
    raise RuntimeError(f"the MLflow UI did not answer on port {port} within {timeout:.0f} s; see {log}")


def _spawn(args: list[str], env: dict[str, str]) -> tuple[list[str], subprocess.Popen]:
    """A `prefect` command started; :func:`_finish` waits for it."""
    return args, subprocess.Popen(_prefect_cmd(*args), env=env, cwd=PROJECT_ROOT, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)


def _finish(started: tuple[list[str], subprocess.Popen]) -> None:
    args, proc = started
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"prefect {' '.join(args)} failed ({proc.returncode}):\n{out}\n{err}")


def _run(args: list[str], env: dict[str, str]) -> None:
    _finish(_spawn(args, env))


def _stop_group(pid: int, grace: float = 20.0) -> None:
    if pid <= 0 or not _alive(pid):
        return
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    if not _gone_within(pid, grace):
        try:
            os.killpg(pid, signal.SIGKILL)
        except ProcessLookupError:
            return
        _gone_within(pid, 5.0)  # SIGKILL is not instant: the caller checks what is left


def _gone_within(pid: int, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and _alive(pid):
        time.sleep(0.1)
    return not _alive(pid)


def down(force: bool = False) -> int:
    """Stop what the record names; the record goes when nothing of it runs any more, or with
    ``force`` (a process this user cannot signal, or a PID reused since)."""
    state_file = _state_file()
    if not state_file.exists():
        print("no stack recorded; nothing to stop")
        return 0
    st = json.loads(state_file.read_text())
    # the profile's URL is unset beside the stops (a `prefect` process: seconds of imports)
    unset = subprocess.Popen(_prefect_cmd("config", "unset", "PREFECT_API_URL", "-y"), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, env={k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"})
    # the worker and the MLflow UI together, the server last (the worker reports to it as it stops)
    errors: dict[str, Exception] = {}

    def stop(key: str) -> None:
        try:
            _stop_group(st.get(key, -1))
        except Exception as exc:  # reported below, with what is still running
            errors[key] = exc

    stops = [threading.Thread(target=stop, args=(k,)) for k in ("worker_pid", "mlflow_pid")]
    for t in stops:
        t.start()
    for t in stops:
        t.join()
    stop("server_pid")
    unset.wait()
    running = [k for k in ("worker_pid", "mlflow_pid", "server_pid") if _alive(st.get(k, -1))]
    for k in errors:
        print(f"stack down: stopping the {k.split('_')[0]} (pid {st.get(k)}) failed: {errors[k]}", file=sys.stderr)
    for k in running:
        print(f"stack down: the {k.split('_')[0]} (pid {st.get(k)}) is still running", file=sys.stderr)
    if running and not force:
        print(f"the stack's record stays in {state_file}: `flow stack down` again, or `flow stack down --force` "
              "to forget it", file=sys.stderr)
        return 1
    state_file.unlink()
    print("stack down" if not running else "stack record removed (--force); what still runs was left as it is")
    return 1 if running else 0


def status() -> int:
    state_file = _state_file()
    if not state_file.exists():
        print("stack: not running")
        return 1
    st = json.loads(state_file.read_text())
    for k in ("server_pid", "worker_pid", "mlflow_pid"):
        if k in st:
            print(f"{k.split('_')[0]}: pid {st[k]} {'running' if _alive(st[k]) else 'stopped'}")
    print(f"Prefect API: {st['api_url']}; MLflow UI: {st.get('mlflow_url', '-')}; data root: {st['data_root']}; "
          f"logs: {st['logs']}")
    return 0
