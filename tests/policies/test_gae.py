"""compute_gae: hand-worked numbers, a plain-loop reference, truncation (bootstrap) and termination."""

import pytest
import torch

from policies.ppo import compute_gae


def reference_gae(rewards, values, next_values, terminated, episode_end, gamma, gae_lambda):
    """The textbook recursion, one environment and one step at a time, in plain Python floats."""
    T, N = len(rewards), len(rewards[0])
    advantages = [[0.0] * N for _ in range(T)]
    for n in range(N):
        following = 0.0  # A_{t+1}, within the same episode
        for t in reversed(range(T)):
            bootstrap = 0.0 if terminated[t][n] else gamma * next_values[t][n]
            delta = rewards[t][n] + bootstrap - values[t][n]
            if episode_end[t][n]:
                following = 0.0
            advantages[t][n] = delta + gamma * gae_lambda * following
            following = advantages[t][n]
    returns = [[advantages[t][n] + values[t][n] for n in range(N)] for t in range(T)]
    return advantages, returns


def column(*xs, dtype=torch.float64):
    """A (T, 1) tensor: one environment."""
    return torch.tensor(xs, dtype=dtype).unsqueeze(-1)


# T = 3, N = 1, gamma = 0.5, lambda = 0.5, so gamma * lambda = 0.25.
REWARDS = column(1.0, 2.0, 3.0)
VALUES = column(0.5, 1.0, 1.5)
NO = column(False, False, False, dtype=torch.bool)


def test_hand_computed_no_episode_end():
    # next_values inside the episode are values[t + 1]; after the last step, V(s_3) = 2.0.
    #   delta_0 = 1 + 0.5 * 1.0 - 0.5 = 1.0
    #   delta_1 = 2 + 0.5 * 1.5 - 1.0 = 1.75
    #   delta_2 = 3 + 0.5 * 2.0 - 1.5 = 2.5
    #   A_2 = 2.5
    #   A_1 = 1.75 + 0.25 * 2.5   = 2.375
    #   A_0 = 1.0  + 0.25 * 2.375 = 1.59375
    #   returns = A + V = 2.09375, 3.375, 4.0
    advantages, returns = compute_gae(REWARDS, VALUES, column(1.0, 1.5, 2.0), NO, NO, gamma=0.5, gae_lambda=0.5)
    torch.testing.assert_close(advantages, column(1.59375, 2.375, 2.5))
    torch.testing.assert_close(returns, column(2.09375, 3.375, 4.0))


def test_truncation_bootstraps_from_final_value_and_cuts_the_recursion():
    # The episode hits its time limit at t = 1; its final observation is worth 4.0, and
    # values[2] = 1.5 belongs to the next episode's first observation.
    #   delta_1 = 2 + 0.5 * 4.0 - 1.0 = 3.0     (bootstrapped from the final observation)
    #   A_2 = 2.5
    #   A_1 = 3.0                              (A_2 does not flow across the episode end)
    #   A_0 = 1.0 + 0.25 * 3.0 = 1.75
    ended = column(False, True, False, dtype=torch.bool)
    advantages, returns = compute_gae(REWARDS, VALUES, column(1.0, 4.0, 2.0), NO, ended, gamma=0.5, gae_lambda=0.5)
    torch.testing.assert_close(advantages, column(1.75, 3.0, 2.5))
    torch.testing.assert_close(returns, column(2.25, 4.0, 4.0))


def test_termination_does_not_bootstrap():
    # The episode really ends at t = 1: next_values[1] (NaN here) must be ignored.
    #   delta_1 = 2 - 1.0 = 1.0
    #   A_2 = 2.5, A_1 = 1.0, A_0 = 1.0 + 0.25 * 1.0 = 1.25
    ended = column(False, True, False, dtype=torch.bool)
    next_values = column(1.0, float("nan"), 2.0)
    advantages, returns = compute_gae(REWARDS, VALUES, next_values, ended, ended, gamma=0.5, gae_lambda=0.5)
    torch.testing.assert_close(advantages, column(1.25, 1.0, 2.5))
    torch.testing.assert_close(returns, column(1.75, 2.0, 4.0))


def test_lambda_one_gives_discounted_returns_plus_bootstrap():
    # With lambda = 1 the return is the discounted reward sum plus gamma^k * V(s_T).
    _, returns = compute_gae(REWARDS, VALUES, column(1.0, 1.5, 2.0), NO, NO, gamma=0.5, gae_lambda=1.0)
    torch.testing.assert_close(returns, column(1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 2.0, 2 + 0.5 * 3 + 0.25 * 2.0, 3 + 0.5 * 2.0))


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("gamma,gae_lambda", [(0.99, 0.95), (0.9, 1.0), (1.0, 0.0)])
def test_matches_plain_loop_reference(seed, gamma, gae_lambda):
    g = torch.Generator().manual_seed(seed)
    T, N = 23, 4
    rewards = torch.randn(T, N, generator=g, dtype=torch.float64)
    values = torch.randn(T, N, generator=g, dtype=torch.float64)
    next_values = torch.randn(T, N, generator=g, dtype=torch.float64)
    terminated = torch.rand(T, N, generator=g) < 0.1
    truncated = torch.rand(T, N, generator=g) < 0.1
    episode_end = terminated | truncated

    advantages, returns = compute_gae(rewards, values, next_values, terminated, episode_end, gamma, gae_lambda)
    ref_adv, ref_ret = reference_gae(
        rewards.tolist(), values.tolist(), next_values.tolist(), terminated.tolist(), episode_end.tolist(), gamma, gae_lambda
    )
    torch.testing.assert_close(advantages, torch.tensor(ref_adv, dtype=torch.float64))
    torch.testing.assert_close(returns, torch.tensor(ref_ret, dtype=torch.float64))


def test_float32_in_float32_out_and_inputs_untouched():
    rewards, values = REWARDS.float(), VALUES.float()
    before = values.clone()
    advantages, returns = compute_gae(rewards, values, column(1.0, 1.5, 2.0).float(), NO, NO, 0.5, 0.5)
    assert advantages.dtype == returns.dtype == torch.float32
    assert torch.equal(values, before)


def test_shape_mismatch_is_rejected():
    with pytest.raises(ValueError, match="next_values"):
        compute_gae(REWARDS, VALUES, torch.zeros(3, 2, dtype=torch.float64), NO, NO, 0.5, 0.5)
