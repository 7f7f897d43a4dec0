"""Evaluation: checkpoint A plays checkpoint B for a number of episodes; the mean returns of both,
with their spread and 95% confidence intervals.

A plays the seat its checkpoint was trained on (`metadata["agent"]`), B the other seat. In an
asymmetric game B's checkpoint must have been trained on that other seat; in a symmetric game
any checkpoint of the game can take either seat.

Actions are *sampled* from each policy, as in training (the paper's returns and exploitability
are those of the stochastic policies), from one torch generator seeded by `seed`; the env copies
are reset with `seed` too, so an evaluation is reproducible bit for bit. Episodes are played on
up to `MAX_EVAL_ENVS` copies at once, with one batched forward pass per policy and step. Each copy
counts a fixed quota of episodes (the first ones it plays), so that copies whose episodes end
sooner do not weigh more in the means.

The statistics of each side's per-episode returns are computed here, and only here (the
coordinator stores them, `pbrl report` draws them): the mean, the sample standard deviation (ddof
1) and the two-sided 95% Student-t interval of the mean, mean +- t(0.975, n - 1) * s / sqrt(n)
(scipy.stats). The episodes are independent (each from its own reset), so the interval is that of
n independent samples. With one episode there is no spread: standard deviation and interval are None.

`Match` is that seating and sampling, shared with `worker.render` (which plays one copy and draws
it). Library code: no sockets, no files (checkpoints come as bytes). Runs on the CPU, where models of
this size evaluate fastest.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import stats

import envs
from policies import ActorCritic, load_checkpoint
from policies.checkpoint import Checkpoint
from worker.procedures import seed_for

MAX_EVAL_ENVS = 256
"""the most env copies stepped at once; more costs memory and buys little speed on a CPU"""
CONFIDENCE = 0.95
"""the coverage of the intervals of the mean returns"""


class Match:
    """A against B on `num_envs` copies of `env_name`: each checkpoint seated (module docstring), its
    network checked to fit its seat, and the seeded streams of the play.

    Raises ValueError (a `CheckpointError` for an invalid blob) saying what is wrong with the request.
    """

    def __init__(self, env_name: str, a_blob: bytes, b_blob: bytes, num_envs: int, seed: int,
                 env_options: dict | None = None):
        try:
            spec = envs.spec(env_name)
        except KeyError as error:
            raise ValueError(error.args[0]) from None
        a, b = _load("A", a_blob, env_name), _load("B", b_blob, env_name)
        self.a_side = a.metadata["agent"]
        if self.a_side not in spec.agents:
            raise ValueError(f"checkpoint A plays {self.a_side!r}, which is not a seat of {env_name} "
                             f"{list(spec.agents)}")
        self.b_side = spec.other_side(self.a_side)
        if not spec.symmetric and b.metadata["agent"] != self.b_side:
            raise ValueError(f"checkpoint B plays {b.metadata['agent']!r}, but against A on {self.a_side!r} "
                             f"it must play {self.b_side!r}")
        try:
            self.env = envs.make_vec(env_name, num_envs=num_envs, **(env_options or {}))
        except (TypeError, ValueError) as error:
            raise ValueError(f"environment options: {error}") from None
        self.models = {self.a_side: _model("A", a, self.env, self.a_side),
                       self.b_side: _model("B", b, self.env, self.b_side)}
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed_for(seed, 0))

    @property
    def env_seed(self) -> int:
        """the seed the env copies are reset with first"""
        return seed_for(self.seed, 1)

    def actions(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Both seats' actions for `obs`, sampled as in training (call under torch.no_grad())."""
        return {side: model.sample(obs[side], self.generator).numpy() for side, model in self.models.items()}


def evaluate(env_name: str, a_blob: bytes, b_blob: bytes, episodes: int, seed: int,
             env_options: dict | None = None) -> dict:
    """Play A against B for `episodes` episodes of `env_name`.

    Returns {"a_return_mean", "a_return_std", "a_return_ci_low", "a_return_ci_high", the same four
    of B, "episodes", "a_side", "b_side"} (module docstring: the statistics). Raises ValueError
    (a `CheckpointError` for an invalid blob) saying what is wrong with the request.
    """
    check_episodes(episodes)
    num_envs = min(episodes, MAX_EVAL_ENVS)
    match = Match(env_name, a_blob, b_blob, num_envs, seed, env_options)
    a_side, b_side = match.a_side, match.b_side

    quota = np.full(num_envs, episodes // num_envs)
    quota[: episodes % num_envs] += 1
    played = np.zeros(num_envs, dtype=np.int64)
    returns: dict[str, list[np.ndarray]] = {a_side: [], b_side: []}
    obs, _ = match.env.reset(seed=match.env_seed)
    with torch.no_grad():
        while (played < quota).any():
            obs, _, _, _, infos = match.env.step(match.actions(obs))
            done = infos["done"]
            counted = np.flatnonzero(done & (played < quota))
            for side in returns:
                returns[side].append(infos["episode_return"][side][counted])
            played[done] += 1
    return {
        **_statistics("a", np.concatenate(returns[a_side])),
        **_statistics("b", np.concatenate(returns[b_side])),
        "episodes": episodes,
        "a_side": a_side,
        "b_side": b_side,
    }


def _statistics(name: str, returns: np.ndarray) -> dict[str, float | None]:
    """The mean of one side's per-episode returns, their standard deviation and the interval of the
    mean (module docstring), keyed "<name>_return_mean" etc."""
    mean = float(returns.mean())
    std = low = high = None
    if returns.size > 1:
        std = float(returns.std(ddof=1))
        low = high = mean  # every episode alike: the interval is the point (scipy's, of a zero scale, NaN)
        if std > 0:
            low, high = (float(bound) for bound in stats.t.interval(CONFIDENCE, returns.size - 1, loc=mean,
                                                                     scale=std / np.sqrt(returns.size)))
    return {f"{name}_return_mean": mean, f"{name}_return_std": std, f"{name}_return_ci_low": low,
            f"{name}_return_ci_high": high}


def check_episodes(episodes: object) -> int:
    """`episodes` if it is a positive integer, else ValueError saying so."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    return episodes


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
