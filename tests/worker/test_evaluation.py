"""`worker.evaluation.evaluate`: A against B, on the rock-paper-scissors test game and a real one."""

import math

import numpy as np
import pytest
import torch

import envs
from policies import ActorCritic, PPOConfig, PPOLearner, save_checkpoint
from worker.evaluation import _statistics, evaluate
from worker_helpers import rps_checkpoint

CONFIG = PPOConfig(batch_size=64, minibatch_size=32, num_envs=8, hidden_sizes=(8,))


def always(action: int, agent: str) -> bytes:
    """A test_rps checkpoint for `agent` that (almost) always plays `action`."""
    return rps_checkpoint(CONFIG, agent, [8.0 if a == action else 0.0 for a in range(3)])


def uniform(agent: str) -> bytes:
    """A test_rps checkpoint for `agent` that plays each action with probability 1/3."""
    return rps_checkpoint(CONFIG, agent, [0.0, 0.0, 0.0])


ROCK, PAPER = 0, 1


def test_paper_beats_rock(rps):
    result = evaluate("test_rps", always(PAPER, "row"), always(ROCK, "col"), episodes=300, seed=0)
    assert result["episodes"] == 300
    assert (result["a_side"], result["b_side"]) == ("row", "col")
    # Both play their action with probability e^8 / (e^8 + 2) ~ 0.9993.
    assert result["a_return_mean"] > 0.99
    assert result["b_return_mean"] == pytest.approx(-result["a_return_mean"])


def test_symmetric_game_seats_b_opposite_a(rps):
    result = evaluate("test_rps", always(ROCK, "col"), always(PAPER, "col"), episodes=10, seed=0)
    assert (result["a_side"], result["b_side"]) == ("col", "row")
    assert result["b_return_mean"] > 0.9


def test_deterministic_for_a_seed_on_simple_push():
    def fresh(agent: str, seed: int) -> bytes:
        env = envs.make_vec("simple_push", num_envs=1)
        torch.manual_seed(seed)
        model = ActorCritic.from_spaces(env.observation_space(agent), env.action_space(agent), (8,))
        return save_checkpoint(PPOLearner(model, CONFIG, seed=0), {"env": "simple_push", "agent": agent, "timesteps": 0})

    a, b = fresh("agent_0", 1), fresh("adversary_0", 2)
    runs = [evaluate("simple_push", a, b, episodes=6, seed=s) for s in (3, 3, 4)]
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]
    assert all(math.isfinite(r["a_return_mean"]) and math.isfinite(r["b_return_mean"]) for r in runs)


def test_bad_requests_are_explained(rps):
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        evaluate("test_rps", always(ROCK, "row"), always(ROCK, "col"), episodes=0, seed=0)
    with pytest.raises(ValueError, match="trained on 'test_rps', not 'simple_push'"):
        evaluate("simple_push", always(ROCK, "row"), always(ROCK, "col"), episodes=1, seed=0)
    with pytest.raises(ValueError, match="not a safetensors blob"):
        evaluate("test_rps", b"junk", always(ROCK, "col"), episodes=1, seed=0)


def test_each_side_gets_the_spread_and_the_student_t_interval_of_its_mean(rps):
    result = evaluate("test_rps", always(PAPER, "row"), uniform("col"), episodes=300, seed=0)
    for side in ("a", "b"):
        mean, std = result[f"{side}_return_mean"], result[f"{side}_return_std"]
        assert 0.7 < std < 0.9  # returns -1, 0 and 1, a third each: a standard deviation of sqrt(2/3)
        half_width = 1.967929669 * std / math.sqrt(300)  # t(0.975, 299), from a table
        assert result[f"{side}_return_ci_low"] == pytest.approx(mean - half_width, rel=1e-9)
        assert result[f"{side}_return_ci_high"] == pytest.approx(mean + half_width, rel=1e-9)
    one = evaluate("test_rps", always(PAPER, "row"), always(ROCK, "col"), episodes=1, seed=0)
    assert [one[f"a_return_{name}"] for name in ("std", "ci_low", "ci_high")] == [None, None, None]


def test_the_statistics_are_those_of_the_episodes_returns():
    stats = _statistics("a", np.array([1.0, 2.0, 6.0]))
    assert stats["a_return_mean"] == 3.0
    assert stats["a_return_std"] == pytest.approx(math.sqrt(7.0))  # ((4 + 1 + 9) / 2) ** 0.5
    half_width = 4.302652730 * math.sqrt(7.0) / math.sqrt(3)  # t(0.975, 2)
    assert (stats["a_return_ci_low"], stats["a_return_ci_high"]) == pytest.approx((3.0 - half_width, 3.0 + half_width))
    # every episode alike: no spread, the interval is the point
    assert _statistics("b", np.array([2.0, 2.0])) == {"b_return_mean": 2.0, "b_return_std": 0.0,
                                                      "b_return_ci_low": 2.0, "b_return_ci_high": 2.0}
