"""Environments by name: `make`, `make_vec`, `names`, and what the trainers need to know of a game.

Each game registers an `EnvSpec` with the factory of its `VecEnv` and the options that its
named variants fix (e.g. `simple_push_comm50` is `simple_push` with `comm_tokens=50`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from envs.parallel import Renderer, VecParallelEnv
from envs.vector import VecEnv


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """One registered environment name."""

    name: str
    factory: Callable[..., VecEnv]
    """called as factory(num_envs=..., seed=..., **options)"""
    fixed_options: dict[str, Any]
    """options the name implies; passing a different value for them is an error"""
    agents: tuple[str, ...]
    symmetric: bool
    """True when both seats play the same game (one shared policy can play either side)"""
    side_aliases: dict[str, str]
    """other names users may give a side, e.g. {"aggressor": "adversary_0"}"""
    description: str
    renderer: Renderer | None = None
    """draws one copy of the game (`envs.parallel.Renderer`); None for a game that cannot be drawn"""

    def resolve_side(self, side: str) -> str:
        """The agent name for an agent name or alias; a clear error for anything else."""
        if side in self.agents:
            return side
        if side in self.side_aliases:
            return self.side_aliases[side]
        choices = list(self.agents) + list(self.side_aliases)
        raise ValueError(f"{self.name} has no side {side!r}; choose one of {choices}")

    def other_side(self, agent: str) -> str:
        (other,) = [a for a in self.agents if a != self.resolve_side(agent)]
        return other


_REGISTRY: dict[str, EnvSpec] = {}


def register(spec: EnvSpec) -> None:
    if spec.name in _REGISTRY:
        raise ValueError(f"environment {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec


def names() -> list[str]:
    """Every registered environment name, sorted."""
    return sorted(_REGISTRY)


def spec(name: str) -> EnvSpec:
    """The `EnvSpec` registered as `name`, or a `KeyError` listing the names there are."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown environment {name!r}; registered: {', '.join(names())}") from None


def make_vec(name: str, num_envs: int, seed: int | None = None, **options: Any) -> VecEnv:
    """`num_envs` copies of environment `name`, stepped together."""
    env_spec = spec(name)
    for key, value in env_spec.fixed_options.items():
        if key in options and options[key] != value:
            raise ValueError(f"{name} fixes {key}={value!r}; got {key}={options[key]!r}")
    return env_spec.factory(num_envs=num_envs, seed=seed, **{**options, **env_spec.fixed_options})


def make(name: str, render_mode: str | None = None, **options: Any) -> VecParallelEnv:
    """One copy of environment `name` as a PettingZoo `ParallelEnv` (`render_mode`: None or "rgb_array")."""
    return VecParallelEnv(make_vec(name, num_envs=1, **options), render_mode=render_mode,
                          renderer=spec(name).renderer)
