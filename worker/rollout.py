"""Rollouts: step a vectorized env with batched inference and record what the learners need.

Each seat (agent name) of the game is played by a `SeatPlan`: a list of policies and how the env
copies are shared among them.

- A trained seat gives every policy its own contiguous block of copies, and records a
  `Trajectory` per policy (a policy being trained must see exactly its own batch).
- A frozen seat is played either by fixed blocks as well, or, with `per_episode=True`, by a
  mixture: each copy samples one of the policies at the start of each episode and keeps it for the
  whole episode (PBRL's protagonist against its population).

Inference is batched per policy: one forward pass for all the copies a policy plays; a large
frozen mixture plays in one batched pass for the whole seat (`StackedActors`).

A procedure asks a `Collector` for its rollouts. `InProcessCollector` plays them here (the library
path, `pbrl train`); `worker.rollout_service.RolloutService` has rollout processes play them and
uses `InProcessCollector` inside each, so both paths run the same code from the same seeds.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
import torch

import envs
from envs import VecEnv
from policies import ActorCritic, StackedActors

STACKED_POPULATION_MIN = 5
"""A frozen per-episode mixture of at least this many policies plays through `StackedActors`
(one batched pass for the whole seat); smaller ones play one forward pass per policy, which is
faster when each policy has many rows."""


@dataclasses.dataclass
class SeatPlan:
    """Who plays one seat in a rollout."""

    models: list[ActorCritic]
    trained: bool
    """record trajectories for learning (each model plays a fixed block of copies)"""
    per_episode: bool = False
    """frozen seats only: each copy samples its model at every episode start"""
    versions: list[tuple[str, int]] | None = None
    """(policy_id, policy_version) of each model: how a rollout process, which does not share
    this process's memory, names the weights it fetches and caches. Only a collector in other
    processes needs them; the version must change whenever the model's weights do."""

    def __post_init__(self):
        if not self.models:
            raise ValueError("a seat needs at least one policy")
        if self.trained and self.per_episode:
            raise ValueError("a trained seat plays fixed blocks of copies, not a per-episode mixture")
        if self.versions is not None and len(self.versions) != len(self.models):
            raise ValueError(f"a seat of {len(self.models)} models needs as many versions, got {len(self.versions)}")


@dataclasses.dataclass
class Trajectory:
    """What one trained policy saw and did, `(num_steps, num_copies, ...)`, plus finished episodes."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    values: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    episode_end: torch.Tensor
    next_values: torch.Tensor
    """V(s_{t+1}): the next step's value inside an episode, the final observation's value at a
    truncation, the value after the last step at the rollout's end (see `policies.compute_gae`)"""
    episode_returns: np.ndarray
    episode_lengths: np.ndarray
    opponent_returns: np.ndarray
    """returns of the other seat in the same finished episodes"""

    @property
    def num_samples(self) -> int:
        return self.rewards.numel()


@dataclasses.dataclass(frozen=True)
class RolloutSeeds:
    """Everything random in one rollout, as seeds: the env's reset, the actions, the opponents."""

    env_seed: int
    generator_seed: int
    """the torch generator that samples every action"""
    rng_seed: int
    """the numpy generator that samples the opponent of each copy of a per-episode mixture"""


class Collector(Protocol):
    """Where a procedure's rollouts are played."""

    def collect(self, plans: dict[str, SeatPlan], num_envs: int, num_steps: int,
                seeds: RolloutSeeds) -> dict[tuple[str, int], Trajectory]:
        """`collect`'s result for `num_envs` copies of the game, played from `seeds`."""
        ...


class InProcessCollector:
    """Plays rollouts in this process, on envs of the game built once per copy count."""

    def __init__(self, env_name: str, env_options: dict, device: str | torch.device = "cpu"):
        self.env_name, self.env_options, self.device = env_name, dict(env_options), device
        self._envs: dict[int, VecEnv] = {}

    def env(self, num_envs: int) -> VecEnv:
        if num_envs not in self._envs:
            self._envs[num_envs] = envs.make_vec(self.env_name, num_envs=num_envs, **self.env_options)
        return self._envs[num_envs]

    def collect(self, plans: dict[str, SeatPlan], num_envs: int, num_steps: int,
                seeds: RolloutSeeds) -> dict[tuple[str, int], Trajectory]:
        generator = torch.Generator(device=self.device).manual_seed(seeds.generator_seed)
        rng = np.random.default_rng(seeds.rng_seed)
        with torch.no_grad():
            return collect(self.env(num_envs), plans, num_steps, seeds.env_seed, generator, rng, self.device)


def blocks(num_envs: int, count: int) -> list[slice]:
    """`count` equal contiguous blocks of `num_envs` copies."""
    if num_envs % count:
        raise ValueError(f"{num_envs} env copies cannot be split evenly among {count} policies")
    size = num_envs // count
    return [slice(i * size, (i + 1) * size) for i in range(count)]


def collect(
    env: VecEnv,
    plans: dict[str, SeatPlan],
    num_steps: int,
    env_seed: int,
    generator: torch.Generator,
    rng: np.random.Generator,
    device: str | torch.device = "cpu",
) -> dict[tuple[str, int], Trajectory]:
    """Reset `env` with `env_seed`, play `num_steps` joint steps, return the trajectory of each
    trained policy keyed by (seat, index of the model in its plan)."""
    if set(plans) != set(env.possible_agents):
        raise ValueError(f"plans must cover the seats {env.possible_agents}, got {list(plans)}")
    num_envs = env.num_envs
    agents = env.possible_agents
    other = {agents[0]: agents[1], agents[1]: agents[0]}
    obs, _ = env.reset(seed=env_seed)

    seat_blocks = {a: blocks(num_envs, len(p.models)) for a, p in plans.items() if not p.per_episode}
    mixture = {a: rng.integers(len(p.models), size=num_envs) for a, p in plans.items() if p.per_episode}
    stacks = {a: StackedActors(plans[a].models) for a in mixture if len(plans[a].models) >= STACKED_POPULATION_MIN}
    for agent, stack in stacks.items():
        stack.assign(torch.from_numpy(mixture[agent]).to(device))

    # Buffers span the whole seat; each trained policy's block is sliced out at the end.
    buffers = {}
    for agent, plan in plans.items():
        if not plan.trained:
            continue
        obs_dim = env.observation_space(agent).shape[0]
        action_shape = env.action_space(agent).shape  # () for Discrete, (k,) for MultiDiscrete
        shape = (num_steps, num_envs)
        buffers[agent] = {
            "obs": torch.zeros(shape + (obs_dim,), dtype=torch.float32, device=device),
            "actions": torch.zeros(shape + tuple(action_shape), dtype=torch.int64, device=device),
            "logprobs": torch.zeros(shape, device=device),
            "values": torch.zeros(shape, device=device),
            "rewards": torch.zeros(shape, device=device),
            "terminated": torch.zeros(shape, dtype=torch.bool, device=device),
            "episode_end": torch.zeros(shape, dtype=torch.bool, device=device),
            "next_values": torch.zeros(shape, device=device),
        }
    finished = {agent: [] for agent in buffers}  # (copy index, return, length, opponent return)

    for t in range(num_steps):
        actions = {}
        for agent, plan in plans.items():
            agent_obs = torch.from_numpy(obs[agent]).to(device)
            action_shape = env.action_space(agent).shape
            seat_actions = torch.zeros((num_envs,) + tuple(action_shape), dtype=torch.int64, device=device)
            if plan.trained:
                buf = buffers[agent]
                buf["obs"][t] = agent_obs
                for model, rows in zip(plan.models, seat_blocks[agent]):
                    action, logprob, value = model.act(agent_obs[rows], generator)
                    seat_actions[rows] = action
                    buf["logprobs"][t, rows] = logprob
                    buf["values"][t, rows] = value
                buf["actions"][t] = seat_actions
            elif agent in stacks:
                seat_actions = stacks[agent].sample(agent_obs, generator)
            elif plan.per_episode:
                for index in np.unique(mixture[agent]):
                    rows = torch.from_numpy(np.flatnonzero(mixture[agent] == index)).to(device)
                    seat_actions[rows] = plan.models[index].sample(agent_obs[rows], generator)
            else:
                for model, rows in zip(plan.models, seat_blocks[agent]):
                    seat_actions[rows] = model.sample(agent_obs[rows], generator)
            actions[agent] = seat_actions.cpu().numpy()

        obs, rewards, terminations, truncations, infos = env.step(actions)
        done = infos["done"]
        done_rows = np.flatnonzero(done)
        for agent, buf in buffers.items():
            buf["rewards"][t] = torch.from_numpy(rewards[agent]).to(device)
            buf["terminated"][t] = torch.from_numpy(terminations[agent]).to(device)
            buf["episode_end"][t] = torch.from_numpy(done).to(device)
            if done_rows.size:
                _bootstrap_truncated(plans[agent], seat_blocks[agent], buf, t, infos["final_observation"][agent],
                                     truncations[agent] & ~terminations[agent], device)
                for row in done_rows:
                    finished[agent].append((row, infos["episode_return"][agent][row], infos["episode_length"][row],
                                            infos["episode_return"][other[agent]][row]))
        for agent in mixture:
            if done_rows.size:
                mixture[agent][done_rows] = rng.integers(len(plans[agent].models), size=done_rows.size)
                if agent in stacks:
                    stacks[agent].assign(torch.from_numpy(mixture[agent]).to(device))

    trajectories = {}
    for agent, buf in buffers.items():
        # Inside an episode V(s_{t+1}) is the next step's value; episode ends were filled above.
        ends = buf["episode_end"]
        buf["next_values"][:-1] = torch.where(ends[:-1], buf["next_values"][:-1], buf["values"][1:])
        last_obs = torch.from_numpy(obs[agent]).to(device)
        episodes = np.array(finished[agent], dtype=np.float64).reshape(-1, 4)
        for index, (model, rows) in enumerate(zip(plans[agent].models, seat_blocks[agent])):
            with torch.no_grad():
                last_value = model.get_value(last_obs[rows])
            buf["next_values"][-1, rows] = torch.where(ends[-1, rows], buf["next_values"][-1, rows], last_value)
            mine = (episodes[:, 0] >= rows.start) & (episodes[:, 0] < rows.stop)
            trajectories[(agent, index)] = Trajectory(
                **{key: value[:, rows] for key, value in buf.items()},
                episode_returns=episodes[mine, 1],
                episode_lengths=episodes[mine, 2],
                opponent_returns=episodes[mine, 3],
            )
    return trajectories


def _bootstrap_truncated(plan, seat_blocks, buf, t, final_obs, truncated, device):
    """Value of the final observation of each copy truncated at step t, for the GAE bootstrap."""
    rows = np.flatnonzero(truncated)
    if not rows.size:
        return
    final = torch.from_numpy(final_obs[rows]).to(device)
    values = torch.zeros(rows.size, device=device)
    for model, block in zip(plan.models, seat_blocks):
        mine = (rows >= block.start) & (rows < block.stop)
        if mine.any():
            with torch.no_grad():
                values[torch.from_numpy(mine).to(device)] = model.get_value(final[torch.from_numpy(mine).to(device)])
    buf["next_values"][t, torch.from_numpy(rows).to(device)] = values
