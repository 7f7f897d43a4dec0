"""tests/deploy: puts this directory on sys.path (pytest's importlib mode does not) for its helper
modules, and the real one-node Slurm cluster its Slurm tests share (`slurm_cluster`)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from slurm_cluster import SlurmCluster, SlurmUnavailable  # noqa: E402


@pytest.fixture(scope="session")
def slurm():
    """A running one-node Slurm cluster, stopped (every job and daemon) when the tests are done;
    the tests that need it skip, saying why, where it cannot start."""
    try:
        cluster = SlurmCluster()
    except SlurmUnavailable as why:
        pytest.skip(f"no Slurm cluster: {why}")
    try:
        cluster.start()
    except SlurmUnavailable as why:
        cluster.stop()
        pytest.skip(f"no Slurm cluster: {why}")
    yield cluster
    left = cluster.stop()
    assert not left, f"still running after the Slurm cluster stopped: {left}"
