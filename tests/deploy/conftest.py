"""tests/deploy: the real one-node Slurm cluster its Slurm tests share (`slurm`). Its helper modules
(`deploy_helpers`, `slurm_cluster`) are found on the sys.path that tests/conftest.py sets."""

import pytest

from slurm_cluster import SlurmCluster, SlurmUnavailable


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
