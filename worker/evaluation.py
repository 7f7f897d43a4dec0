"""Evaluation: checkpoint A plays checkpoint B for a number of episodes; the mean returns of both.

A plays the seat its checkpoint was trained on (`metadata["agent"]`), B the other seat. In an
asymmetric game B's checkpoint must have been trained on that other seat; in a symmetric game
any checkpoint of the game can take either seat.

Actions are *sampled* from each policy, as in training (the paper's returns and exploitability
are those of the stochastic policies), from one torch generator seeded by `seed`; the env copies
are reset with `seed` too, so an evaluation is reproducible bit for bit. Episodes are played on
up to `MAX_EVAL_ENVS` copies at once, with one batched forward pass per policy and step. Each copy
counts a fixed quota of episodes (the first ones it plays), so that copies whose episodes end
sooner do not weigh more in the means.

Library code: no sockets, no files (checkpoints come as bytes). Runs on the CPU, where models of
this size evaluate fastest.
"""

from __future__ import annotations

import numpy as np
import torch

import envs
from policies import ActorCritic, load_checkpoint
from policies.checkpoint import Checkpoint
from worker.procedures import seed_for

MAX_EVAL_ENVS = 256
"""the most env copies stepped at once; more costs memory and buys little speed on a CPU"""


def evaluate(env_name: str, a_blob: bytes, b_blob: bytes, episodes: int, seed: int,
             env_options: dict | None = None) -> dict:
    """Play A against B for `episodes` episodes of `env_name`.

    Returns {"a_return_mean", "b_return_mean", "episodes", "a_side", "b_side"}. Raises ValueError
    (a `CheckpointError` for an invalid blob) saying what is wrong with the request.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    try:
        spec = envs.spec(env_name)
    except KeyError as error:
        raise ValueError(error.args[0]) from None
    a, b = _load("A", a_blob, env_name), _load("B", b_blob, env_name)
    a_side = a.metadata["agent"]
    if a_side not in spec.agents:
        raise ValueError(f"checkpoint A plays {a_side!r}, which is not a seat of {env_name} {list(spec.agents)}")
    b_side = spec.other_side(a_side)
    if not spec.symmetric and b.metadata["agent"] != b_side:
        raise ValueError(f"checkpoint B plays {b.metadata['agent']!r}, but against A on {a_side!r} "
                         f"it must play {b_side!r}")

    num_envs = min(episodes, MAX_EVAL_ENVS)
    try:
        env = envs.make_vec(env_name, num_envs=num_envs, **(env_options or {}))
    except (TypeError, ValueError) as error:
        raise ValueError(f"environment options: {error}") from None
    models = {a_side: _model("A", a, env, a_side), b_side: _model("B", b, env, b_side)}

    quota = np.full(num_envs, episodes // num_envs)
    quota[: episodes % num_envs] += 1
    played = np.zeros(num_envs, dtype=np.int64)
    returns: dict[str, list[np.ndarray]] = {a_side: [], b_side: []}
    generator = torch.Generator().manual_seed(seed_for(seed, 0))
    obs, _ = env.reset(seed=seed_for(seed, 1))
    with torch.no_grad():
        while (played < quota).any():
            actions = {side: model.sample(obs[side], generator).numpy() for side, model in models.items()}
            obs, _, _, _, infos = env.step(actions)
            done = infos["done"]
            counted = np.flatnonzero(done & (played < quota))
            for side in returns:
                returns[side].append(infos["episode_return"][side][counted])
            played[done] += 1
    return {
        "a_return_mean": float(np.concatenate(returns[a_side]).mean()),
        "b_return_mean": float(np.concatenate(returns[b_side]).mean()),
        "episodes": episodes,
        "a_side": a_side,
        "b_side": b_side,
    }


def _load(name: str, blob: bytes, env_name: str) -> Checkpoint:
    checkpoint = load_checkpoint(blob)
    trained_on = checkpoint.metadata["env"]
    if trained_on != env_name:
        raise ValueError(f"checkpoint {name} was trained on {trained_on!r}, not {env_name!r}")
    return checkpoint


def _model(name: str, checkpoint: Checkpoint, env: envs.VecEnv, side: str) -> ActorCritic:
    """The checkpoint's network in eval mode, checked to fit the seat it plays."""
    model = checkpoint.build_model()
    # A network built for the seat, of any size, tells what its input and output must be.
    seat = ActorCritic.from_spaces(env.observation_space(side), env.action_space(side), hidden_sizes=(1,))
    if (model.obs_dim, model.action_nvec) != (seat.obs_dim, seat.action_nvec):
        raise ValueError(f"checkpoint {name} maps {model.obs_dim} observations to actions {list(model.action_nvec)}; "
                         f"seat {side!r} of {env.name} has {seat.obs_dim} observations and actions "
                         f"{list(seat.action_nvec)}")
    model.eval()
    return model
