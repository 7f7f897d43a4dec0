"""ppo_loss against hand-worked numbers, the KL rule, PPOConfig, and PPOLearner.update."""

import json
import math

import pytest
import torch

from policies.models import ActorCritic
from policies.ppo import PPOConfig, PPOLearner, adapt_kl_coef, ppo_loss

LN2 = math.log(2.0)


def controlled_model(value: float = 1.0) -> ActorCritic:
    """No hidden layers and zero weights: uniform policy over 2 actions, V(s) = `value` for every s."""
    model = ActorCritic(obs_dim=1, action_nvec=(2,), hidden_sizes=())
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        model.critic[-1].bias.fill_(value)
    return model


def hand_minibatch() -> dict[str, torch.Tensor]:
    # The new policy gives every action probability 0.5, so ratio = 0.5 / p_old:
    #   sample 0: p_old = 0.25 -> ratio 2.0,  A = +1
    #   sample 1: p_old = 0.5  -> ratio 1.0,  A = -2
    #   sample 2: p_old = 1.0  -> ratio 0.5,  A = +1
    # The critic says V = 1.0 everywhere; old values and returns:
    #   sample 0: V_old 0.0, R 3.0;  sample 1: V_old 1.2, R 1.0;  sample 2: V_old 2.0, R 0.0
    return {
        "obs": torch.zeros(3, 1),
        "actions": torch.tensor([0, 1, 0]),
        "logprobs": torch.log(torch.tensor([0.25, 0.5, 1.0])),
        "advantages": torch.tensor([1.0, -2.0, 1.0]),
        "returns": torch.tensor([3.0, 1.0, 0.0]),
        "values": torch.tensor([0.0, 1.2, 2.0]),
    }


def test_hand_computed_loss():
    # clip_coef 0.3: the ratio is clipped to [0.7, 1.3].
    # Policy loss, max(-A * r, -A * clip(r)):
    #   sample 0: max(-2.0, -1.3) = -1.3   (clipping active: the gain is capped)
    #   sample 1: max( 2.0,  2.0) =  2.0
    #   sample 2: max(-0.5, -0.7) = -0.5   (ratio outside the range, but the unclipped term is the pessimistic one)
    #   pg_loss = (-1.3 + 2.0 - 0.5) / 3 = 0.2 / 3
    # clipfrac: |r - 1| > 0.3 for samples 0 and 2 -> 2/3
    # approx_kl, (r - 1) - log r: (1 - ln 2) + 0 + (-0.5 + ln 2) = 0.5 -> 0.5 / 3
    # Value loss with vf_clip 0.5, V_clipped = V_old + clip(V - V_old, -0.5, 0.5):
    #   sample 0: V_clipped 0.5: max((1 - 3)^2, (0.5 - 3)^2) = max(4, 6.25) = 6.25  (clipping active)
    #   sample 1: V_clipped 1.0: max(0, 0) = 0
    #   sample 2: V_clipped 1.5: max((1 - 0)^2, (1.5 - 0)^2) = max(1, 2.25) = 2.25 (clipping active)
    #   v_loss = 0.5 * (6.25 + 0 + 2.25) / 3 = 8.5 / 6
    # Entropy of a fair coin: ln 2.
    # loss = 0.2/3 + 0.5 * 8.5/6 - 0.01 * ln 2 + 0.2 * 0.5/3 = 0.80140186...
    loss, stats = ppo_loss(
        controlled_model(), hand_minibatch(),
        clip_coef=0.3, clip_vloss=True, vf_clip=0.5, vf_coef=0.5, ent_coef=0.01, kl_coef=0.2,
    )
    expected = {
        "pg_loss": 0.2 / 3,
        "clipfrac": 2 / 3,
        "approx_kl": 0.5 / 3,
        "v_loss": 8.5 / 6,
        "entropy": LN2,
        "loss": 0.2 / 3 + 0.5 * 8.5 / 6 - 0.01 * LN2 + 0.2 * 0.5 / 3,
    }
    for name, value in expected.items():
        assert stats[name].item() == pytest.approx(value, rel=1e-6), name
    assert loss.item() == pytest.approx(0.80140186, rel=1e-6)
    assert not any(v.requires_grad for v in stats.values())


def test_unclipped_value_loss():
    # 0.5 * mean((1 - 3)^2, (1 - 1)^2, (1 - 0)^2) = 0.5 * 5 / 3
    _, stats = ppo_loss(
        controlled_model(), hand_minibatch(),
        clip_coef=0.3, clip_vloss=False, vf_clip=0.5, vf_coef=1.0, ent_coef=0.0, kl_coef=0.0,
    )
    assert stats["v_loss"].item() == pytest.approx(2.5 / 3, rel=1e-6)


def test_clipped_samples_give_no_policy_gradient():
    model = controlled_model()
    mb = hand_minibatch()
    terms = dict(clip_coef=0.3, clip_vloss=True, vf_clip=0.5, vf_coef=0.0, ent_coef=0.0, kl_coef=0.0)

    # Sample 0 alone: ratio 2.0 with A > 0 is clipped, so the surrogate is flat in the policy.
    only_clipped = {k: v[:1] for k, v in mb.items()}
    loss, _ = ppo_loss(model, only_clipped, **terms)
    loss.backward()
    assert torch.all(model.actor[-1].bias.grad == 0)

    # Sample 1 alone: ratio 1.0 is inside the range. d(-A r)/d logit_1 = -A * r * (1 - p_1) = 2 * 0.5 = 1.0,
    # and d/d logit_0 = -A * r * (-p_0) = -1.0.
    model.zero_grad()
    loss, _ = ppo_loss(model, {k: v[1:2] for k, v in mb.items()}, **terms)
    loss.backward()
    torch.testing.assert_close(model.actor[-1].bias.grad, torch.tensor([-1.0, 1.0]))


def test_kl_penalty_term():
    # With every other coefficient at zero and zero advantages, loss = kl_coef * approx_kl.
    mb = {**hand_minibatch(), "advantages": torch.zeros(3)}
    terms = dict(clip_coef=0.3, clip_vloss=True, vf_clip=0.5, vf_coef=0.0, ent_coef=0.0)
    loss, stats = ppo_loss(controlled_model(), mb, kl_coef=0.7, **terms)
    assert loss.item() == pytest.approx(0.7 * 0.5 / 3, rel=1e-6)
    loss_off, _ = ppo_loss(controlled_model(), mb, kl_coef=0.0, **terms)
    assert loss_off.item() == 0.0
    # k3 is zero exactly when the policy has not moved.
    same = {**mb, "logprobs": torch.full((3,), -LN2)}
    _, stats = ppo_loss(controlled_model(), same, kl_coef=0.7, **terms)
    assert stats["approx_kl"].item() == pytest.approx(0.0, abs=1e-7)


def test_multidiscrete_logprob_is_the_sum_of_factor_logprobs():
    # Zero weights, nvec (2, 4): every joint action has probability 1/2 * 1/4, entropy ln 2 + ln 4.
    model = ActorCritic(obs_dim=1, action_nvec=(2, 4), hidden_sizes=())
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        # Make factor 1 non-uniform: logits (ln 1, ln 1, ln 2, ln 4) -> probabilities (1, 1, 2, 4) / 8.
        model.actor[-1].bias[2:] = torch.log(torch.tensor([1.0, 1.0, 2.0, 4.0]))
    actions = torch.tensor([[0, 3], [1, 2], [1, 0]])
    _, logprob, entropy, _ = model.get_action_and_value(torch.zeros(3, 1), actions)
    expected = torch.log(torch.tensor([0.5 * 4 / 8, 0.5 * 2 / 8, 0.5 * 1 / 8]))
    torch.testing.assert_close(logprob, expected)
    p = torch.tensor([1.0, 1.0, 2.0, 4.0]) / 8
    torch.testing.assert_close(entropy, torch.full((3,), LN2 - (p * p.log()).sum().item()))


def test_kl_coefficient_adaptation_rule():
    target = 0.01
    assert adapt_kl_coef(0.2, 0.03, target) == pytest.approx(0.3)  # kl > 2 * target: * 1.5
    assert adapt_kl_coef(0.2, 0.004, target) == pytest.approx(0.1)  # kl < 0.5 * target: * 0.5
    assert adapt_kl_coef(0.2, 0.01, target) == 0.2
    assert adapt_kl_coef(0.2, 0.02, target) == 0.2  # the thresholds themselves leave it alone
    assert adapt_kl_coef(0.2, 0.005, target) == 0.2
    assert adapt_kl_coef(0.0, 1.0, target) == 0.0  # 0 disables the penalty for good


# --- PPOConfig -----------------------------------------------------------------------------------


def test_config_defaults_are_valid_and_round_trip_through_json():
    config = PPOConfig(hidden_sizes=(64, 32), max_grad_norm=0.5)
    config.validate()
    assert PPOConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_config_validate_lists_every_bad_field():
    bad = PPOConfig(learning_rate=0.0, num_epochs=0, minibatch_size=6000, gamma=1.5, clip_coef=-1.0,
                    activation="gelu", hidden_sizes=(0,), max_grad_norm=-1.0, norm_adv=1)
    with pytest.raises(ValueError) as excinfo:
        bad.validate()
    message = str(excinfo.value)
    for field in ("learning_rate", "num_epochs", "minibatch_size", "gamma", "clip_coef",
                  "activation", "hidden_sizes", "max_grad_norm", "norm_adv"):
        assert field in message, field


def test_config_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown PPOConfig keys \\['lr'\\]"):
        PPOConfig.from_dict({"lr": 1e-3})


# --- PPOLearner ----------------------------------------------------------------------------------

SMALL = PPOConfig(batch_size=256, minibatch_size=64, num_epochs=3, hidden_sizes=(32, 32), learning_rate=1e-3)


def synthetic_batch(model: ActorCritic, batch_size: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch_size, model.obs_dim, generator=g)
    actions, logprobs, values = model.act(obs, g)
    return {
        "obs": obs,
        "actions": actions,
        "logprobs": logprobs,
        "values": values,
        "advantages": torch.randn(batch_size, generator=g),
        "returns": values + torch.randn(batch_size, generator=g),
    }


def test_update_changes_parameters_and_reports_finite_stats():
    model = ActorCritic(8, (5, 50), SMALL.hidden_sizes)
    learner = PPOLearner(model, SMALL, seed=0)
    before = [p.detach().clone() for p in model.parameters()]
    stats = learner.update(synthetic_batch(model, SMALL.batch_size, seed=1), torch.Generator().manual_seed(2))

    assert all(not torch.equal(b, p) for b, p in zip(before, model.parameters()))
    assert set(stats) == {"loss", "pg_loss", "v_loss", "entropy", "approx_kl", "clipfrac",
                          "explained_variance", "kl_coef", "learning_rate"}
    assert all(isinstance(v, float) and math.isfinite(v) for v in stats.values())
    assert stats["kl_coef"] == SMALL.kl_coef and stats["learning_rate"] == SMALL.learning_rate
    assert learner.iteration == 1
    # The KL coefficient is adapted after the update, from the update's mean approx_kl.
    assert learner.kl_coef == adapt_kl_coef(SMALL.kl_coef, stats["approx_kl"], SMALL.kl_target)


def test_update_is_reproducible_and_uses_the_generator():
    def run(shuffle_seed):
        torch.manual_seed(0)
        model = ActorCritic(8, (3,), SMALL.hidden_sizes)
        learner = PPOLearner(model, SMALL, seed=0)
        learner.update(synthetic_batch(model, SMALL.batch_size, seed=1), torch.Generator().manual_seed(shuffle_seed))
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    assert torch.equal(run(5), run(5))
    assert not torch.equal(run(5), run(6))


def test_stats_are_averaged_over_all_minibatches(monkeypatch):
    import policies.ppo

    seen = []

    def recording_ppo_loss(*args, **kwargs):
        loss, stats = ppo_loss(*args, **kwargs)
        seen.append({k: v.item() for k, v in stats.items()})
        return loss, stats

    monkeypatch.setattr(policies.ppo, "ppo_loss", recording_ppo_loss)
    model = ActorCritic(8, (3,), SMALL.hidden_sizes)
    stats = PPOLearner(model, SMALL, seed=0).update(synthetic_batch(model, SMALL.batch_size, seed=1))

    assert len(seen) == SMALL.num_epochs * SMALL.batch_size // SMALL.minibatch_size
    for name in ("loss", "pg_loss", "v_loss", "entropy", "approx_kl", "clipfrac"):
        assert stats[name] == pytest.approx(sum(s[name] for s in seen) / len(seen), rel=1e-5), name
    # The first minibatch sees the untouched policy, so the average differs from the last one's.
    assert seen[0]["approx_kl"] == pytest.approx(0.0, abs=1e-6)
    assert stats["approx_kl"] != pytest.approx(seen[-1]["approx_kl"])


@pytest.mark.parametrize("key,stat", [("advantages", "pg_loss"), ("returns", "v_loss")])
def test_non_finite_loss_raises_before_any_step(key, stat):
    model = ActorCritic(8, (3,), SMALL.hidden_sizes)
    learner = PPOLearner(model, SMALL, seed=0)
    batch = synthetic_batch(model, SMALL.batch_size, seed=1)
    batch[key] = batch[key].clone()
    batch[key][7] = float("nan")
    before = [p.detach().clone() for p in model.parameters()]
    with pytest.raises(FloatingPointError, match=stat):
        learner.update(batch)
    assert all(torch.equal(b, p) for b, p in zip(before, model.parameters()))
    assert learner.iteration == 0


def test_update_rejects_an_incomplete_batch():
    model = ActorCritic(8, (3,), SMALL.hidden_sizes)
    batch = synthetic_batch(model, 16, seed=1)
    del batch["values"]
    with pytest.raises(ValueError, match="values"):
        PPOLearner(model, SMALL, seed=0).update(batch)
