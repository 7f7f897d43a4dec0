"""The contract every registered game keeps: PettingZoo's API, seeding, the vectorized
contract of `envs.vector`, zero-sum rewards by default, and clear errors for bad input."""

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo.test import parallel_api_test, parallel_seed_test

import envs

NAMES = envs.names()


def random_actions(vec, rng):
    out = {}
    for agent in vec.possible_agents:
        space = vec.action_space(agent)
        if isinstance(space, spaces.Discrete):
            out[agent] = rng.integers(0, space.n, size=vec.num_envs)
        else:
            out[agent] = rng.integers(0, space.nvec, size=(vec.num_envs, len(space.nvec)))
    return out


def test_registry_lists_both_games():
    assert {"laser_tag", "simple_push", "simple_push_comm10", "simple_push_comm25", "simple_push_comm50",
            "simple_push_comm100"} <= set(NAMES)


@pytest.mark.filterwarnings("ignore:.*ignores reset options")  # PettingZoo's test probes with a dummy option
@pytest.mark.parametrize("name", NAMES)
def test_pettingzoo_parallel_api(name):
    parallel_api_test(envs.make(name), num_cycles=1100)


@pytest.mark.parametrize("name", NAMES)
def test_pettingzoo_seeding(name):
    parallel_seed_test(lambda: envs.make(name))


@pytest.mark.parametrize("name", NAMES)
def test_vectorized_contract(name):
    vec = envs.make_vec(name, num_envs=7, seed=3)
    rng = np.random.default_rng(0)
    obs, _ = vec.reset(seed=3)
    for agent in vec.possible_agents:
        space = vec.observation_space(agent)
        assert obs[agent].shape == (7, *space.shape) and obs[agent].dtype == np.float32
    returns = {a: np.zeros(7) for a in vec.possible_agents}
    length = np.zeros(7, dtype=np.int64)
    finished = 0
    for _ in range(1100 if name == "laser_tag" else 60):
        obs, rewards, terminations, truncations, infos = vec.step(random_actions(vec, rng))
        length += 1
        for agent in vec.possible_agents:
            returns[agent] += rewards[agent]
            assert obs[agent].shape == (7, *vec.observation_space(agent).shape)
            assert rewards[agent].shape == terminations[agent].shape == truncations[agent].shape == (7,)
        done = infos["done"]
        np.testing.assert_array_equal(done, truncations[vec.possible_agents[0]] | terminations[vec.possible_agents[0]])
        for i in np.flatnonzero(done):
            finished += 1
            assert infos["episode_length"][i] == length[i]
            for agent in vec.possible_agents:
                assert infos["episode_return"][agent][i] == pytest.approx(returns[agent][i])
                assert infos["final_observation"][agent][i] in vec.observation_space(agent)
        length[done] = 0
        for agent in vec.possible_agents:
            returns[agent][done] = 0.0
    assert finished >= 7


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_run_and_zero_sum(name):
    def run(seed):
        vec = envs.make_vec(name, num_envs=5, seed=seed)
        rng = np.random.default_rng(1)
        trace = [vec.reset(seed=seed)[0]]
        for _ in range(40):
            obs, rewards, *_ = vec.step(random_actions(vec, rng))
            a, b = vec.possible_agents
            np.testing.assert_array_equal(rewards[a], -rewards[b])
            trace.append(obs)
        return trace

    first, again, other = run(11), run(11), run(12)
    for x, y in zip(first, again):
        for agent in x:
            np.testing.assert_array_equal(x[agent], y[agent])
    assert any(not np.array_equal(x[a], y[a]) for x, y in zip(first, other) for a in x)


def test_unknown_names_and_options_are_explained():
    with pytest.raises(KeyError, match="unknown environment 'laser_tagg'.*laser_tag"):
        envs.make_vec("laser_tagg", num_envs=1)
    with pytest.raises(ValueError, match="comm_tokens"):
        envs.make_vec("simple_push_comm50", num_envs=1, comm_tokens=10)
    for name in ("laser_tag", "simple_push"):
        with pytest.raises((TypeError, ValueError), match="no_such_option"):
            envs.make_vec(name, num_envs=1, no_such_option=1)
    with pytest.raises(ValueError, match="num_envs"):
        envs.make_vec("laser_tag", num_envs=0)


@pytest.mark.parametrize("name", ["laser_tag", "simple_push", "simple_push_comm50"])
def test_bad_actions_are_explained(name):
    vec = envs.make_vec(name, num_envs=3, seed=0)
    vec.reset()
    good = random_actions(vec, np.random.default_rng(0))
    a, b = vec.possible_agents
    with pytest.raises(KeyError, match="missing"):
        vec.step({a: good[a]})
    with pytest.raises(ValueError, match="shape"):
        vec.step({a: good[a][:2], b: good[b]})
    too_big = good[a].copy()
    too_big[...] = 10_000
    with pytest.raises(ValueError, match="out of range"):
        vec.step({a: too_big, b: good[b]})
    with pytest.raises(TypeError, match="integers"):
        vec.step({a: good[a] + 0.5, b: good[b]})
