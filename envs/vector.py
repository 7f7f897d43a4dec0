"""The vectorized environment contract shared by every game in `envs`.

A `VecEnv` steps `num_envs` independent copies of a two-player game in one numpy call. Every
dict it returns is keyed by agent name and every array in it has a leading `(num_envs,)` axis:

    obs, infos = env.reset(seed=0)
    obs, rewards, terminations, truncations, infos = env.step({"adversary_0": a0, "agent_0": a1})

Copies that finish are reset automatically inside `step`: the observation returned for such a copy
is the first one of its next episode, and `infos` carries what a learner needs about the episode
that just ended:

    infos["done"]               bool (num_envs,)      the copy's episode ended on this step
    infos["final_observation"]  {agent: (num_envs, obs_dim)}  last observation (rows where done)
    infos["episode_return"]     {agent: float64 (num_envs,)}  undiscounted return (rows where done)
    infos["episode_length"]     int64 (num_envs,)     steps in the episode (rows where done)

Both games end only at a time limit, reported as `truncations` (so a learner bootstraps there);
`terminations` is always False for them but is part of the contract for games that do end.
Games add their own keys to `infos` (Laser Tag reports its chance outcomes there).

This module must not import torch, sockets or databases.
"""

from __future__ import annotations

import abc
from typing import Any, Mapping

import numpy as np
from gymnasium import spaces

Obs = dict[str, np.ndarray]


class VecEnv(abc.ABC):
    """Base class: argument checking, episode statistics and auto-reset; games fill in the rest.

    Subclasses set `name` and `possible_agents`, build `_observation_spaces` and
    `_action_spaces` in `__init__`, and implement `_reset_copies`, `_step_copies` and `_observe`.
    """

    name: str
    possible_agents: tuple[str, ...]
    reset_options: frozenset[str] = frozenset()
    """the keys `reset(options=...)` takes; a game raises ValueError for any other"""
    _observation_spaces: dict[str, spaces.Box]
    _action_spaces: dict[str, spaces.Space]

    def __init__(self, num_envs: int, seed: int | None = None):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.np_random = np.random.default_rng(seed)
        self._episode_return = {a: np.zeros(self.num_envs) for a in self.possible_agents}
        self._episode_length = np.zeros(self.num_envs, dtype=np.int64)

    # --- the public API -------------------------------------------------------------------------

    def observation_space(self, agent: str) -> spaces.Box:
        """The observation space of one copy, for `agent`."""
        return self._observation_spaces[self._check_agent(agent)]

    def action_space(self, agent: str) -> spaces.Space:
        """The action space of one copy, for `agent` (`Discrete` or `MultiDiscrete`)."""
        return self._action_spaces[self._check_agent(agent)]

    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None) -> tuple[Obs, dict]:
        """Reset every copy. `seed` reseeds the env's generator; `options` are game-specific."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        options = dict(options or {})
        infos = self._reset_copies(np.arange(self.num_envs), options)
        for returns in self._episode_return.values():
            returns[:] = 0.0
        self._episode_length[:] = 0
        return self._observe(), infos

    def step(self, actions: Mapping[str, Any], **step_options: Any) -> tuple[Obs, dict, dict, dict, dict]:
        """Advance every copy by one joint step, then reset the copies whose episode ended."""
        actions = self._check_actions(actions)
        rewards, terminated, truncated, infos = self._step_copies(actions, **step_options)
        for agent in self.possible_agents:
            self._episode_return[agent] += rewards[agent]
        self._episode_length += 1

        obs = self._observe()
        done = terminated | truncated
        infos["done"] = done
        infos["episode_return"] = {a: r.copy() for a, r in self._episode_return.items()}
        infos["episode_length"] = self._episode_length.copy()
        finished = np.flatnonzero(done)
        # Copy only when some copy is reset: the final rows are then overwritten in `obs`.
        infos["final_observation"] = {a: o.copy() for a, o in obs.items()} if finished.size else dict(obs)
        if finished.size:
            infos["reset"] = self._reset_copies(finished, {})
            for returns in self._episode_return.values():
                returns[finished] = 0.0
            self._episode_length[finished] = 0
            fresh = self._observe()
            for agent in self.possible_agents:
                obs[agent][finished] = fresh[agent][finished]
        terminations = {a: terminated.copy() for a in self.possible_agents}
        truncations = {a: truncated.copy() for a in self.possible_agents}
        return obs, rewards, terminations, truncations, infos

    # --- what each game implements --------------------------------------------------------------

    @abc.abstractmethod
    def _reset_copies(self, idx: np.ndarray, options: dict[str, Any]) -> dict:
        """Start a new episode in copies `idx`; return the infos of the reset (e.g. chance outcomes).

        `options` is what the user passed to `reset` (empty for auto-resets); a game raises
        `ValueError` for keys it does not know.
        """

    @abc.abstractmethod
    def _step_copies(
        self, actions: dict[str, np.ndarray], **step_options: Any
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, dict]:
        """Apply validated actions to every copy; return (rewards, terminated, truncated, infos)."""

    @abc.abstractmethod
    def _observe(self) -> Obs:
        """Fresh float32 observation arrays `(num_envs, obs_dim)` for every agent."""

    # --- argument checking ----------------------------------------------------------------------

    def _check_agent(self, agent: str) -> str:
        if agent not in self.possible_agents:
            raise KeyError(f"{self.name} has no agent {agent!r}; its agents are {list(self.possible_agents)}")
        return agent

    def _check_actions(self, actions: Mapping[str, Any]) -> dict[str, np.ndarray]:
        if not isinstance(actions, Mapping):
            raise TypeError(f"actions must be a dict keyed by agent name, got {type(actions).__name__}")
        missing = [a for a in self.possible_agents if a not in actions]
        unknown = [a for a in actions if a not in self.possible_agents]
        if missing or unknown:
            raise KeyError(
                f"{self.name} needs one action array per agent {list(self.possible_agents)}; "
                f"missing {missing}, unknown {unknown}"
            )
        return {agent: self._check_agent_actions(agent, actions[agent]) for agent in self.possible_agents}

    def _check_agent_actions(self, agent: str, action: Any) -> np.ndarray:
        space = self._action_spaces[agent]
        array = np.asarray(action)
        if array.dtype.kind not in "iu":
            if array.dtype.kind == "f" and np.all(np.mod(array, 1) == 0):
                array = array.astype(np.int64)
            else:
                raise TypeError(f"actions for {agent!r} must be integers, got dtype {array.dtype}")
        discrete = isinstance(space, spaces.Discrete)
        expected = (self.num_envs,) if discrete else (self.num_envs, len(space.nvec))
        if array.shape != expected:
            raise ValueError(f"actions for {agent!r} must have shape {expected}, got {array.shape}")
        if discrete:
            # One reduction, no temporaries: seen as unsigned, a negative action is huge, so `max >= n`
            # catches both ends (four passes and two bool arrays were a tenth of a Laser Tag step).
            out_of_range = array.view(array.dtype.str.replace("i", "u")).max() >= int(space.n)
        else:
            out_of_range = np.any(array < 0) or np.any(array >= space.nvec.astype(np.int64))
        if out_of_range:
            raise ValueError(f"actions for {agent!r} out of range for {space}: got values {np.unique(array)[:10]}")
        return array.astype(np.int64, copy=False)
