"""What the tests of deploy/ share: paths, the tiny job they run, and the environment they run it in
(a free port is `helpers.free_port`)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
BIN = Path(sys.executable).parent

# A tiny Simple Push comm10 run, as in tests/integration: 200 env steps per iteration, 2 iterations.
TINY_SELFPLAY = ["selfplay", "--env", "simple_push_comm10", "--timesteps", "400", "--checkpoint-every", "200",
                 "--set", "batch_size=200", "--set", "minibatch_size=100", "--set", "num_envs=8",
                 "--set", "num_epochs=2", "--set", "hidden_sizes=[32,32]"]
# Bounds for processes that hang, never for speed.
START_S = 120
JOB_S = 240


def clean_env(base: dict[str, str] | None = None, **extra: str) -> dict[str, str]:
    """`base` (this environment) with the virtualenv first on PATH and no PBRL_* settings of the caller's."""
    env = {k: v for k, v in (os.environ if base is None else base).items() if not k.startswith("PBRL_")}
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env.update(extra)
    return env


def pbrl(*args: str, env: dict[str, str], timeout_s: float = JOB_S + 30) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "pbrl"), *args], env=env, capture_output=True, text=True, timeout=timeout_s)


def submit(host: str, env: dict[str, str], *flags: str) -> int:
    """A tiny self-play job (later flags win); returns its id."""
    done = pbrl("submit", *TINY_SELFPLAY, "--host", host, *flags, env=env)
    assert done.returncode == 0, done.stderr
    return int(done.stdout.strip().splitlines()[-1])
