"""A PettingZoo `ParallelEnv` view of one copy of any `VecEnv`.

The games are written once, vectorized; this adapter runs a one-copy `VecEnv` and presents it
with PettingZoo's contract (`agents` empties when the episode ends, observations unbatched).

`render_mode="rgb_array"` makes `render()` return the board as a uint8 `(height, width, 3)`
frame, drawn in numpy by the renderer the game registers (`EnvSpec.renderer`: `envs.laser_tag.render`,
`envs.simple_push.render`). There is no `"human"` mode: pbrl opens no windows (it runs on servers
and needs no display library); write the frames to a video with `pbrl render`, or show them with
any image viewer. The frame after an episode's last step cannot be drawn: the vectorized env
has already started that copy's next episode (its auto-reset), so `render()` then raises and
asks for `reset()`.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

import numpy as np
from pettingzoo import ParallelEnv

from envs.vector import VecEnv


RENDER_MODES = ("rgb_array",)

Renderer = Callable[[VecEnv, int], Any]
"""A game's drawing, called as renderer(vec_env, copy): an object with `reset()`,
`before_step(actions)`, `after_step(rewards, infos)` (so that it can draw what a step did, a Laser
Tag beam say) and `frame()`."""


class VecParallelEnv(ParallelEnv):
    """PettingZoo's `ParallelEnv` over copy 0 of a `VecEnv` built with `num_envs=1`."""

    def __init__(self, vec_env: VecEnv, render_mode: str | None = None, renderer: Renderer | None = None):
        """`renderer` is the game's (`EnvSpec.renderer`), called as renderer(vec_env, copy); None
        for a game that cannot be drawn."""
        if vec_env.num_envs != 1:
            raise ValueError(f"VecParallelEnv needs a VecEnv with num_envs=1, got {vec_env.num_envs}")
        self.vec_env = vec_env
        self._renderer = renderer(vec_env, 0) if renderer is not None else None
        modes = list(RENDER_MODES) if self._renderer is not None else []
        if render_mode is not None and render_mode not in modes:
            why = ("pbrl draws frames as arrays only and opens no window: use render_mode='rgb_array' and show "
                   "or save the frames (pbrl render writes a video)" if modes else f"{vec_env.name} cannot be drawn")
            raise ValueError(f"{vec_env.name} has no render_mode {render_mode!r} ({why}); its render modes: {modes}")
        self.metadata = {"name": vec_env.name, "render_modes": modes}
        self.render_mode = render_mode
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
        if self.render_mode is not None:
            self._renderer.reset()
        return {a: obs[a][0] for a in self.agents}, {a: _first(infos) for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        batched = {a: np.asarray(actions[a])[None] for a in self.possible_agents if a in actions}
        if self.render_mode is not None:
            self._renderer.before_step(batched)
        obs, rewards, terminations, truncations, infos = self.vec_env.step(batched)
        if self.render_mode is not None:
            self._renderer.after_step(rewards, infos)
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

    def render(self) -> np.ndarray | None:
        """The frame of the board now (`render_mode="rgb_array"`), None without a render mode."""
        if self.render_mode is None:
            return None
        if not self.agents:
            raise RuntimeError("render(): the episode is over and the env has already reset its copy (the "
                               "vectorized auto-reset), so its last state cannot be drawn; call reset() first")
        return self._renderer.frame()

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
