"""A PettingZoo `ParallelEnv` view of one copy of any `VecEnv`.

The games are written once, vectorized; this adapter runs a one-copy `VecEnv` and presents it
with PettingZoo's contract (`agents` empties when the episode ends, observations unbatched).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

from envs.vector import VecEnv


class VecParallelEnv(ParallelEnv):
    """PettingZoo's `ParallelEnv` over copy 0 of a `VecEnv` built with `num_envs=1`."""

    def __init__(self, vec_env: VecEnv):
        if vec_env.num_envs != 1:
            raise ValueError(f"VecParallelEnv needs a VecEnv with num_envs=1, got {vec_env.num_envs}")
        self.vec_env = vec_env
        self.metadata = {"name": vec_env.name, "render_modes": []}
        self.render_mode = None
        self.possible_agents = list(vec_env.possible_agents)
        self.agents: list[str] = []

    def observation_space(self, agent: str):
        return self.vec_env.observation_space(agent)

    def action_space(self, agent: str):
        return self.vec_env.action_space(agent)

    def reset(self, seed: int | None = None, options: dict | None = None):
        # PettingZoo's convention (and its API test) lets callers pass options an env does not
        # use; the vectorized env is strict, so unknown keys are dropped here with a warning.
        options = dict(options or {})
        ignored = sorted(set(options) - self.vec_env.reset_options)
        if ignored:
            warnings.warn(f"{self.vec_env.name} ignores reset options {ignored}; it takes {sorted(self.vec_env.reset_options)}")
        obs, infos = self.vec_env.reset(seed=seed, options={k: v for k, v in options.items() if k not in ignored})
        self.agents = list(self.possible_agents)
        return {a: obs[a][0] for a in self.agents}, {a: _first(infos) for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        batched = {a: np.asarray(actions[a])[None] for a in self.possible_agents if a in actions}
        obs, rewards, terminations, truncations, infos = self.vec_env.step(batched)
        if infos["done"][0]:
            obs = infos["final_observation"]
        agents = self.agents
        out = (
            {a: obs[a][0] for a in agents},
            {a: float(rewards[a][0]) for a in agents},
            {a: bool(terminations[a][0]) for a in agents},
            {a: bool(truncations[a][0]) for a in agents},
            {a: _first(infos) for a in agents},
        )
        if infos["done"][0]:
            self.agents = []
        return out

    def close(self):
        pass


def _first(infos: dict) -> dict:
    """Copy 0 of each array in a (possibly nested) infos dict; keys with no per-copy arrays are dropped."""
    out = {}
    for key, value in infos.items():
        if key in ("final_observation",):
            continue
        if isinstance(value, dict):
            out[key] = _first(value)
        elif isinstance(value, np.ndarray) and value.ndim >= 1:
            out[key] = value[0].item() if value.ndim == 1 else value[0]
    return out
