"""Suite-wide settings, and where the tests' helper modules are found."""

import os
import sys
from pathlib import Path

# pytest's importlib mode puts no test directory on sys.path, so the helper modules are found from
# here, for every directory at once: support/ holds `helpers` (what tests of several directories
# share); the others hold the helpers of their own tests (`handling`, `harness`, `netns`,
# `deploy_helpers`, `slurm_cluster`, `worker_helpers`). Not tests/ itself: its coordinator/, worker/,
# envs/ and policies/ would shadow the packages of the same names.
TESTS = Path(__file__).resolve().parent
for folder in ("support", "coordinator", "deploy", "integration", "worker"):
    sys.path.insert(0, str(TESTS / folder))

# Before torch loads its OpenMP runtime, for this process and every one a test starts (they inherit
# the environment): the integration tests run coordinators, workers, task, rollout and helper
# processes, two tests at a time, on a 2-core machine, each task with threads of its own. OpenMP's
# default is to spin while it waits for work, so oversubscribed threads burn the cores that the
# threads they wait for need: three service tests took 203 s side by side, 64 s with PASSIVE (a wait
# policy changes no result, only how idle threads wait).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

# The tests' models are tiny: one intra-op thread is faster than two threads waiting on each
# other, and it makes the seeded, bit-for-bit comparisons independent of the machine's cores.
torch.set_num_threads(1)


def pytest_collection_modifyitems(items):
    """With pytest-xdist (`make test` runs two workers), tests that share something outside their
    tmp_path run one after another on one worker: those on the PostgreSQL server of
    PBRL_TEST_POSTGRES_URL (each empties it first), and the fault and service tests, which build
    network namespaces and time heartbeats in seconds."""
    import pytest

    for item in items:
        callspec = getattr(item, "callspec", None)
        if callspec is not None and any(isinstance(v, str) and v == "postgresql" for v in callspec.params.values()):
            item.add_marker(pytest.mark.xdist_group("postgresql"))
        elif item.path.name in ("test_faults.py", "test_service.py"):
            item.add_marker(pytest.mark.xdist_group("faults"))
