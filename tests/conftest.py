"""Suite-wide settings."""

import torch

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
