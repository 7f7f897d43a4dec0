"""What the worker tests share: `pbrl` in a fresh process, the tiny Simple Push run they train, its
records without their wall times, and checkpoints of the rock-paper-scissors test game (`test_rps`,
tests/worker/conftest.py)."""

from __future__ import annotations

import json
import sys

import torch

from policies import ActorCritic, PPOConfig, PPOLearner, save_checkpoint

PBRL = [sys.executable, "-c", "from pbrl.cli import pbrl_main; raise SystemExit(pbrl_main())"]
"""`pbrl` in a fresh process of this interpreter, whichever `pbrl` is on PATH"""
# A tiny Simple Push run: 8 copies x 25 steps = one episode per copy per iteration.
TINY_PUSH = {"batch_size": 200, "minibatch_size": 100, "num_envs": 8, "num_epochs": 2, "hidden_sizes": (32, 32)}
TIMING = ("rollout_s", "learn_s", "steps_per_s")
"""wall times: the only fields of a metrics record that differ between runs"""


def without_timing(rows) -> list[dict]:
    """The metrics records `rows` without their TIMING fields, in their order."""
    return [{k: v for k, v in row.items() if k not in TIMING} for row in rows]


def set_flags(overrides: dict) -> list[str]:
    """PPO settings as the `--set FIELD=VALUE` flags of `pbrl train` and `pbrl submit` (values in JSON)."""
    return [f"--set={k}={json.dumps(list(v) if isinstance(v, tuple) else v)}" for k, v in overrides.items()]


def rps_checkpoint(config: PPOConfig, agent: str, logits: list[float], **meta) -> bytes:
    """A test_rps checkpoint for `agent` whose policy draws rock, paper and scissors by these
    logits, whatever it sees: [8, 0, 0] plays rock (almost) always, [0, 0, 0] each a third of the
    time. Its network is `config`'s; `meta` adds to the checkpoint's metadata."""
    model = ActorCritic(obs_dim=1, action_nvec=(3,), hidden_sizes=config.hidden_sizes)
    with torch.no_grad():
        head = model.actor[-1]
        head.weight.zero_()
        head.bias.copy_(torch.tensor(logits))
    return save_checkpoint(PPOLearner(model, config, seed=0), {"env": "test_rps", "agent": agent, "timesteps": 0,
                                                               **meta})
