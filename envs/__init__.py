"""The games of pbrl as fast vectorized numpy environments, with PettingZoo views.

    import envs
    envs.names()                                   # every registered name
    vec = envs.make_vec("simple_push_comm50", num_envs=1024, seed=0)
    env = envs.make("laser_tag")                   # a pettingzoo.ParallelEnv of one copy

The vectorized contract is documented in `envs.vector`; each game's card (agents, spaces,
options, how it matches its reference) is the docstring of its package. No torch here.
"""

from envs.registry import EnvSpec, make, make_vec, names, spec
from envs.vector import VecEnv

# Importing the games registers them.
import envs.laser_tag  # noqa: E402,F401
import envs.simple_push  # noqa: E402,F401

__all__ = ["EnvSpec", "VecEnv", "make", "make_vec", "names", "spec"]
