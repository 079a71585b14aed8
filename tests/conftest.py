from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_LOGGING_LEVEL", "CRITICAL")
# The CLI's temporary Prefect server keeps its database in the cache folder (flows/local_api.py):
# a test session gets its own, so tests never write into the user's, and its CLI runs share it.
if "TRAJECTORY_CACHE_DIR" not in os.environ:
    import tempfile

    os.environ["TRAJECTORY_CACHE_DIR"] = tempfile.mkdtemp(prefix="trajectory-lib-tests-")

# Two xdist workers on two cores: each process (and every CLI run it starts) computes on one
# thread. Two trainings of two OpenMP threads each on two cores ran 3-7x slower than alone
# (oversubscribed pools spin); loop.threads yields to TRAJECTORY_TORCH_THREADS (model/training.py).
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT") or 1) > 1:
    os.environ.setdefault("TRAJECTORY_TORCH_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)

TESTS = Path(__file__).parent
FIXTURES = TESTS / "data" / "quickdraw"


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES


@pytest.fixture(scope="session")
def sample_dir() -> Path:
    from trajectory_lib.sketches.quickdraw import sample_source

    return sample_source()


@pytest.fixture(scope="session")
def prefect_api():
    """One real Prefect API server (subprocess) for the flow tests of this session, tuned as
    every server the project starts is (flows/local_api.py SERVER_TUNING: task-run events
    recorded 100 at a time)."""
    from prefect.testing.utilities import prefect_test_harness

    from flows.local_api import SERVER_TUNING

    for key, value in SERVER_TUNING.items():
        os.environ.setdefault(key, value)

    from prefect.settings import get_current_settings

    with prefect_test_harness(server_startup_timeout=90):
        # worker processes of a process pool read the API URL from the environment
        os.environ["PREFECT_API_URL"] = get_current_settings().api.url
        try:
            yield
        finally:
            os.environ.pop("PREFECT_API_URL", None)


def pytest_collection_modifyitems(config, items):
    """The quick tier (`-m "not slow and not e2e"`, README) leaves out every flow test: each runs
    flows on a real Prefect server, builds or trains (seconds to minutes).

    Then the longest first (e2e, then slow, each module's tests kept together): xdist hands
    tests out in this order, so the two workers end together instead of one waiting on a long
    test started last (longest-processing-time-first scheduling)."""
    flows = TESTS / "flows"
    for item in items:
        if flows in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.slow)
    items.sort(key=lambda it: (it.get_closest_marker("e2e") is None, it.get_closest_marker("slow") is None))
