"""ActorCritic: shapes, construction from spaces, reproducible sampling, log-probabilities, init."""

import json

import numpy as np
import pytest
import torch
from gymnasium import spaces

from policies.models import ActorCritic, StackedActors

OBS_DIM = 11


def obs(batch=8, seed=0):
    return torch.randn(batch, OBS_DIM, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("nvec,action_shape", [((7,), (8,)), ((5, 50), (8, 2)), ((2, 3, 4), (8, 3))])
def test_shapes(nvec, action_shape):
    model = ActorCritic(OBS_DIM, nvec, hidden_sizes=(32, 32))
    g = torch.Generator().manual_seed(0)
    action, logprob, entropy, value = model.get_action_and_value(obs(), generator=g)
    assert action.shape == action_shape and action.dtype == torch.int64
    assert logprob.shape == entropy.shape == value.shape == (8,)
    assert model.get_value(obs()).shape == (8,)
    action, logprob, value = model.act(obs(), g)
    assert action.shape == action_shape and logprob.shape == value.shape == (8,)
    assert not logprob.requires_grad and not value.requires_grad
    # Every sampled factor lies in its own range.
    columns = action.reshape(8, -1)
    for i, n in enumerate(nvec):
        assert columns[:, i].min() >= 0 and columns[:, i].max() < n


def test_from_spaces():
    box = spaces.Box(-1.0, 1.0, shape=(OBS_DIM,), dtype=np.float32)
    assert ActorCritic.from_spaces(box, spaces.Discrete(5)).action_nvec == (5,)
    model = ActorCritic.from_spaces(box, spaces.MultiDiscrete([5, 50]), hidden_sizes=(16,), activation="relu")
    assert model.architecture == {"obs_dim": OBS_DIM, "action_nvec": [5, 50], "hidden_sizes": [16], "activation": "relu"}


@pytest.mark.parametrize(
    "observation_space,action_space",
    [
        (spaces.Box(-1.0, 1.0, shape=(3, 4)), spaces.Discrete(2)),  # not flat
        (spaces.Discrete(3), spaces.Discrete(2)),
        (spaces.Box(-1.0, 1.0, shape=(4,)), spaces.Box(-1.0, 1.0, shape=(2,))),  # continuous actions
        (spaces.Box(-1.0, 1.0, shape=(4,)), spaces.Discrete(3, start=1)),
        (spaces.Box(-1.0, 1.0, shape=(4,)), spaces.MultiDiscrete([[2, 3], [4, 5]])),
        (spaces.Box(-1.0, 1.0, shape=(4,)), spaces.Tuple([spaces.Discrete(2)])),
    ],
)
def test_from_spaces_rejects_unsupported_spaces(observation_space, action_space):
    with pytest.raises(ValueError):
        ActorCritic.from_spaces(observation_space, action_space)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"obs_dim": 0, "action_nvec": (3,)},
        {"obs_dim": 4, "action_nvec": ()},
        {"obs_dim": 4, "action_nvec": (3, 0)},
        {"obs_dim": 4, "action_nvec": (3,), "hidden_sizes": (0,)},
        {"obs_dim": 4, "action_nvec": (3,), "activation": "sigmoid"},
    ],
)
def test_bad_architecture_is_rejected(kwargs):
    with pytest.raises(ValueError):
        ActorCritic(**kwargs)


def test_architecture_round_trips_through_json():
    model = ActorCritic(OBS_DIM, (5, 50), hidden_sizes=(64, 32))
    rebuilt = ActorCritic.from_architecture(json.loads(json.dumps(model.architecture)))
    assert rebuilt.architecture == model.architecture
    assert {k: v.shape for k, v in rebuilt.state_dict().items()} == {k: v.shape for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match="unknown"):
        ActorCritic.from_architecture({**model.architecture, "dropout": 0.1})


@pytest.mark.parametrize("nvec", [(7,), (5, 50)])
def test_same_generator_seed_same_actions(nvec):
    model = ActorCritic(OBS_DIM, nvec, hidden_sizes=(32,))
    # Make the policy far from uniform so that different seeds would visibly differ.
    with torch.no_grad():
        model.actor[-1].weight.mul_(300.0)
    x = obs(batch=64)
    first = model.act(x, torch.Generator().manual_seed(3))[0]
    again = model.act(x, torch.Generator().manual_seed(3))[0]
    other = model.act(x, torch.Generator().manual_seed(4))[0]
    assert torch.equal(first, again)
    assert not torch.equal(first, other)
    # get_action_and_value draws the same way as act.
    assert torch.equal(model.get_action_and_value(x, generator=torch.Generator().manual_seed(3))[0], first)


@pytest.mark.parametrize("nvec", [(7,), (5, 50), (2, 3, 4)])
def test_logprob_of_returned_action_matches_evaluation(nvec):
    model = ActorCritic(OBS_DIM, nvec, hidden_sizes=(32,))
    with torch.no_grad():
        model.actor[-1].weight.mul_(100.0)
    x = obs(batch=16)
    action, logprob, value = model.act(x, torch.Generator().manual_seed(0))
    _, logprob_eval, entropy, value_eval = model.get_action_and_value(x, action)
    torch.testing.assert_close(logprob, logprob_eval)
    torch.testing.assert_close(value, value_eval)

    # The joint distribution is the product of the factors: sums of log-probs and entropies.
    logits = model.actor(x).split(nvec, dim=-1)
    factors = [torch.distributions.Categorical(logits=l) for l in logits]
    columns = action.reshape(16, -1)
    torch.testing.assert_close(logprob_eval, sum(d.log_prob(columns[:, i]) for i, d in enumerate(factors)))
    torch.testing.assert_close(entropy, sum(d.entropy() for d in factors))


def test_actions_of_the_wrong_shape_are_rejected():
    model = ActorCritic(OBS_DIM, (5, 50), hidden_sizes=(8,))
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        model.get_action_and_value(obs(), torch.zeros(8, dtype=torch.int64))


def test_numpy_observations_are_accepted():
    model = ActorCritic(OBS_DIM, (3,), hidden_sizes=(8,))
    x = obs()
    action, _, value = model.act(x.numpy(), torch.Generator().manual_seed(0))
    torch.testing.assert_close(value, model.get_value(x).detach())


def test_init_follows_cleanrl():
    model = ActorCritic(OBS_DIM, (5, 50), hidden_sizes=(64, 64))
    for net, head_std in ((model.actor, 0.01), (model.critic, 1.0)):
        linears = [m for m in net if isinstance(m, torch.nn.Linear)]
        for layer, std in zip(linears, [np.sqrt(2)] * (len(linears) - 1) + [head_std]):
            assert torch.all(layer.bias == 0)
            # Orthogonal with gain std: the rows (fewer than the columns here) are orthogonal, of norm std.
            w = layer.weight if layer.weight.shape[0] <= layer.weight.shape[1] else layer.weight.T
            torch.testing.assert_close(w @ w.T, std**2 * torch.eye(w.shape[0]), atol=1e-5, rtol=1e-5)
    # Separate networks: no parameter is shared between actor and critic.
    assert not {id(p) for p in model.actor.parameters()} & {id(p) for p in model.critic.parameters()}


@pytest.mark.parametrize("nvec", [(7,), (5, 50)])
def test_sample_draws_what_act_draws(nvec):
    """A frozen seat plays with `sample` (no critic); the same generator state gives act's action."""
    model = ActorCritic(OBS_DIM, nvec, hidden_sizes=(32, 32))
    acted, _, _ = model.act(obs(), torch.Generator().manual_seed(3))
    sampled = model.sample(obs(), torch.Generator().manual_seed(3))
    torch.testing.assert_close(sampled, acted)


@pytest.mark.parametrize("nvec", [(7,), (5, 50)])
def test_stacked_actors_play_each_row_with_its_own_actor(nvec):
    models = []
    for seed in range(5):
        torch.manual_seed(seed)
        models.append(ActorCritic(OBS_DIM, nvec, hidden_sizes=(32, 16)))
    stack = StackedActors(models)
    assignment = torch.tensor([4, 0, 0, 2, 1, 3, 3, 4])
    stack.assign(assignment)
    x = obs()
    logits = stack.logits(x)
    for row, index in enumerate(assignment.tolist()):
        with torch.no_grad():
            torch.testing.assert_close(logits[row], models[index].actor(x[row:row + 1])[0], rtol=1e-5, atol=1e-6)
    action = stack.sample(x, torch.Generator().manual_seed(0))
    assert action.shape == ((8,) if len(nvec) == 1 else (8, len(nvec)))
    with pytest.raises(ValueError, match="one architecture"):
        StackedActors([models[0], ActorCritic(OBS_DIM, nvec, hidden_sizes=(8,))])
