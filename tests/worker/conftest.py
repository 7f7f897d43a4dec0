"""A tiny game for training tests: rock-paper-scissors as a one-step `VecEnv`.

Its optimum is known, so a learner can be checked to find it: against a victim that always
plays rock, the best response (paper) earns +1 per episode.
"""

import numpy as np
import pytest
from gymnasium import spaces

import envs
from envs.registry import EnvSpec, register
from envs.vector import VecEnv

# PAYOFF[row action, col action] = row's reward; 0 rock, 1 paper, 2 scissors.
PAYOFF = np.array([[0, -1, 1], [1, 0, -1], [-1, 1, 0]], dtype=np.float64)


class RockPaperScissors(VecEnv):
    name = "test_rps"
    possible_agents = ("row", "col")

    def __init__(self, num_envs, seed=None):
        self._observation_spaces = {a: spaces.Box(0.0, 1.0, (1,), np.float32) for a in self.possible_agents}
        self._action_spaces = {a: spaces.Discrete(3) for a in self.possible_agents}
        super().__init__(num_envs, seed)

    def _reset_copies(self, idx, options):
        if options:
            raise ValueError(f"unknown options {sorted(options)}")
        return {}

    def _step_copies(self, actions):
        row = PAYOFF[actions["row"], actions["col"]]
        done = np.ones(self.num_envs, dtype=bool)
        return {"row": row, "col": -row}, done, np.zeros_like(done), {}

    def _observe(self):
        ones = np.ones((self.num_envs, 1), dtype=np.float32)
        return {"row": ones, "col": ones.copy()}


if "test_rps" not in envs.names():
    register(EnvSpec(name="test_rps", factory=RockPaperScissors, fixed_options={}, agents=("row", "col"),
                     symmetric=True, side_aliases={}, description="rock-paper-scissors, for tests"))


@pytest.fixture
def rps():
    return envs.spec("test_rps")
