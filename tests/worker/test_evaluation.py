"""`worker.evaluation.evaluate`: A against B, on the rock-paper-scissors test game and a real one."""

import math

import pytest
import torch

import envs
from policies import ActorCritic, PPOConfig, PPOLearner, save_checkpoint
from worker.evaluation import evaluate

CONFIG = PPOConfig(batch_size=64, minibatch_size=32, num_envs=8, hidden_sizes=(8,))


def always(action: int, agent: str) -> bytes:
    """A test_rps checkpoint for `agent` that (almost) always plays `action`."""
    model = ActorCritic(obs_dim=1, action_nvec=(3,), hidden_sizes=(8,))
    with torch.no_grad():
        head = model.actor[-1]
        head.weight.zero_()
        head.bias.copy_(torch.tensor([8.0 if a == action else 0.0 for a in range(3)]))
    return save_checkpoint(PPOLearner(model, CONFIG, seed=0), {"env": "test_rps", "agent": agent, "timesteps": 0})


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
