"""What the README's Reproducibility section claims, with real `pbrl train` processes: the same run
in two fresh processes under the same conditions (seed, torch build, CPU, vector ISA, thread
count) gives the same metrics and checkpoints bit for bit, while another thread count or another
vector ISA for torch's CPU kernels (`ATEN_CPU_CAPABILITY`, as a CPU of another generation would
pick) changes the bits. If one of the latter starts to agree, the README overstates what a run
depends on and should say less."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from helpers import run_records
from worker_helpers import PBRL, set_flags, without_timing

REPO = Path(__file__).resolve().parents[2]
# Two iterations of a small Simple Push self-play: 8 copies x 25 steps, two epochs of two minibatches.
TINY = {"batch_size": 200, "minibatch_size": 100, "num_envs": 8, "num_epochs": 2, "hidden_sizes": [64, 64]}
NUMERICS = ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def train(out: Path, threads: int = 1, **env: str) -> tuple[list[dict], dict[str, bytes]]:
    """`pbrl train selfplay` in a fresh process; its metrics (timing left out) and checkpoint files."""
    environ = {k: v for k, v in os.environ.items() if k not in NUMERICS}
    environ.update(OMP_NUM_THREADS=str(threads), **env)
    flags = set_flags(TINY)
    done = subprocess.run(PBRL + ["train", "selfplay", "--env", "simple_push_comm50", "--timesteps", "400",
                                  "--seed", "7", "--out", str(out), "--no-progress", *flags],
                          capture_output=True, text=True, cwd=REPO, env=environ, timeout=120)
    assert done.returncode == 0, done.stderr
    metrics = without_timing(run_records(out))
    checkpoints = {p.name: p.read_bytes() for p in sorted((out / "checkpoints").glob("*.safetensors"))}
    assert len(metrics) == 4 and len(checkpoints) == 4
    return metrics, checkpoints


def has_avx2() -> bool:
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        return False
    return {"avx2", "fma"} <= set(flags.split())


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[list[dict], dict[str, bytes]]:
    """The run the others are compared with: one thread, the CPU's own choice of kernels."""
    return train(tmp_path_factory.mktemp("reference"))


def test_the_same_conditions_give_the_same_bits(tmp_path, reference):
    assert train(tmp_path) == reference  # metrics and every checkpoint file, byte for byte


def test_another_thread_count_changes_the_bits(tmp_path, reference):
    metrics, checkpoints = train(tmp_path, threads=2)
    assert metrics[0]["episode_return_mean"] == reference[0][0]["episode_return_mean"]  # the same first rollout
    assert metrics != reference[0] and checkpoints != reference[1]  # but its updates round differently


@pytest.mark.skipif(not has_avx2(), reason="needs a CPU with AVX2, on which torch picks vectorized kernels")
def test_another_vector_isa_for_torch_kernels_changes_the_bits(tmp_path, reference):
    """A CPU of another generation picks other kernels (AVX2 here, AVX-512 on newer CPUs): the
    scalar ones, which `ATEN_CPU_CAPABILITY=default` asks for, stand in for them."""
    metrics, checkpoints = train(tmp_path, ATEN_CPU_CAPABILITY="default")
    assert metrics[0]["episode_return_mean"] == reference[0][0]["episode_return_mean"]
    assert metrics != reference[0] and checkpoints != reference[1]
