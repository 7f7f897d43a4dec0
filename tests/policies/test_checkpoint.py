"""Checkpoints: exact round trips, bit-for-bit resumed training, and refusal of anything malformed."""

import io
import json
import resource
import pickle

import pytest
import safetensors.torch
import torch

from policies.checkpoint import CheckpointError, load_checkpoint, read_metadata, save_checkpoint
from policies.models import ActorCritic
from policies.ppo import PPOConfig, PPOLearner

CONFIG = PPOConfig(batch_size=128, minibatch_size=32, num_epochs=2, hidden_sizes=(16, 16), learning_rate=1e-3)
OBS_DIM, NVEC = 6, (3, 4)
METADATA = {"env": "simple_push_v0", "agent": "agent_0", "timesteps": 1280, "parents": ["ab" * 32], "role": "victim"}


def new_learner(seed: int = 0) -> PPOLearner:
    torch.manual_seed(seed)
    return PPOLearner(ActorCritic(OBS_DIM, NVEC, CONFIG.hidden_sizes), CONFIG, seed=seed)


def batch(i: int) -> dict[str, torch.Tensor]:
    """A fixed synthetic batch, the same for every learner."""
    g = torch.Generator().manual_seed(1000 + i)
    b = CONFIG.batch_size
    return {
        "obs": torch.randn(b, OBS_DIM, generator=g),
        "actions": torch.stack([torch.randint(0, n, (b,), generator=g) for n in NVEC], dim=-1),
        "logprobs": -torch.rand(b, generator=g) * 3,
        "advantages": torch.randn(b, generator=g),
        "returns": torch.randn(b, generator=g),
        "values": torch.randn(b, generator=g),
    }


def trained_learner(iterations: int = 2) -> PPOLearner:
    learner = new_learner()
    for i in range(iterations):
        learner.update(batch(i), torch.Generator().manual_seed(i))
    return learner


def resave(blob: bytes, tensors=None, metadata=...) -> bytes:
    """Re-encode a checkpoint with some tensors or the header metadata changed."""
    if tensors is None:
        tensors = safetensors.torch.load(blob)
    if metadata is ...:
        metadata = {"pbrl": json.dumps(read_metadata(blob))}
    return safetensors.torch.save(tensors, metadata=metadata)


# --- round trip ------------------------------------------------------------------------------------


def test_round_trip_restores_weights_optimizer_kl_coef_and_metadata():
    learner = trained_learner()
    blob = save_checkpoint(learner, METADATA)
    checkpoint = load_checkpoint(blob)

    assert checkpoint.metadata == {
        **METADATA,
        "format_version": 1,
        "architecture": learner.model.architecture,
        "ppo_config": CONFIG.to_dict(),
        "seed": 0,
        "iteration": 2,
        "kl_coef": learner.kl_coef,
    }
    restored = checkpoint.restore_learner()
    for (name, a), (_, b) in zip(learner.model.state_dict().items(), restored.model.state_dict().items()):
        assert torch.equal(a, b), name
    saved, loaded = learner.optimizer.state_dict(), restored.optimizer.state_dict()
    assert saved["param_groups"] == loaded["param_groups"]
    for i in saved["state"]:
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(saved["state"][i][key], loaded["state"][i][key]), (i, key)
    assert restored.kl_coef == learner.kl_coef and restored.iteration == learner.iteration
    assert torch.equal(restored.generator.get_state(), learner.generator.get_state())
    assert torch.equal(checkpoint.build_model().get_value(batch(0)["obs"]), learner.model.get_value(batch(0)["obs"]))


def test_a_learner_that_never_stepped_round_trips():
    checkpoint = load_checkpoint(save_checkpoint(new_learner(), METADATA))
    assert checkpoint.optimizer_state == {}
    restored = checkpoint.restore_learner()
    assert restored.iteration == 0 and restored.optimizer.state_dict()["state"] == {}


def test_continued_training_equals_uninterrupted_training_bit_for_bit():
    uninterrupted = new_learner()
    for i in range(4):
        stats = uninterrupted.update(batch(i), torch.Generator().manual_seed(i))

    first_half = new_learner()
    for i in range(2):
        first_half.update(batch(i), torch.Generator().manual_seed(i))
    resumed = load_checkpoint(save_checkpoint(first_half, METADATA)).restore_learner()
    for i in range(2, 4):
        resumed_stats = resumed.update(batch(i), torch.Generator().manual_seed(i))

    assert resumed_stats == stats
    for (name, a), (_, b) in zip(uninterrupted.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.equal(a, b), name
    assert resumed.kl_coef == uninterrupted.kl_coef and resumed.iteration == uninterrupted.iteration == 4


def test_continued_training_with_the_learners_own_generator_is_exact_too():
    uninterrupted = new_learner()
    for i in range(3):
        uninterrupted.update(batch(i))
    resumed = new_learner()
    resumed.update(batch(0))
    resumed = load_checkpoint(save_checkpoint(resumed, METADATA)).restore_learner()
    for i in range(1, 3):
        resumed.update(batch(i))
    for a, b in zip(uninterrupted.model.parameters(), resumed.model.parameters()):
        assert torch.equal(a, b)


def test_restore_with_a_new_config_keeps_state_and_takes_new_hyperparameters():
    learner = trained_learner()
    new_config = PPOConfig(**{**CONFIG.to_dict(), "hidden_sizes": CONFIG.hidden_sizes, "learning_rate": 3e-4})
    restored = load_checkpoint(save_checkpoint(learner, METADATA)).restore_learner(new_config)
    assert restored.optimizer.param_groups[0]["lr"] == 3e-4
    assert restored.kl_coef == learner.kl_coef and restored.iteration == 2


def test_save_refuses_bad_metadata():
    learner = new_learner()
    with pytest.raises(ValueError, match="missing"):
        save_checkpoint(learner, {"env": "simple_push_v0"})
    with pytest.raises(ValueError, match="contradicts"):
        save_checkpoint(learner, {**METADATA, "seed": 99})
    with pytest.raises(ValueError, match="JSON"):
        save_checkpoint(learner, {**METADATA, "final_opponent_return": float("nan")})
    with pytest.raises(ValueError, match="JSON"):
        save_checkpoint(learner, {**METADATA, "when": object()})


# --- refusals --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def blob() -> bytes:
    return save_checkpoint(trained_learner(1), METADATA)


def refuse(data, match: str):
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(data)


def test_refuses_random_bytes():
    refuse(torch.randint(0, 256, (4096,), generator=torch.Generator().manual_seed(0), dtype=torch.uint8).numpy().tobytes(),
           "not a safetensors blob")
    refuse(b"", "not a safetensors blob")
    refuse(b"\x02\x00\x00\x00\x00\x00\x00\x00[]", "not a JSON object")
    refuse("a string", "bytes")


def test_refuses_a_torch_save_pickle():
    buffer = io.BytesIO()
    torch.save(new_learner().model.state_dict(), buffer)
    refuse(buffer.getvalue(), "not a safetensors blob")


def test_refuses_a_truncated_blob(blob):
    refuse(blob[: len(blob) - 100], "not a valid safetensors blob")


def test_refuses_a_missing_tensor(blob):
    tensors = safetensors.torch.load(blob)
    del tensors["model/actor.0.bias"]
    refuse(resave(blob, tensors), r"missing \['model/actor.0.bias'\]")


def test_refuses_an_extra_tensor(blob):
    refuse(resave(blob, {**safetensors.torch.load(blob), "model/actor.9.weight": torch.zeros(2)}),
           r"unexpected \['model/actor.9.weight'\]")
    refuse(resave(blob, {**safetensors.torch.load(blob), "payload": torch.zeros(2)}), "unexpected tensors")


def test_refuses_a_partial_optimizer_state(blob):
    tensors = safetensors.torch.load(blob)
    del tensors["optim/critic.2.weight/exp_avg_sq"]
    refuse(resave(blob, tensors), "optim/critic.2.weight/exp_avg_sq")


def test_refuses_a_wrong_shape(blob):
    tensors = {**safetensors.torch.load(blob), "model/critic.0.weight": torch.zeros(16, OBS_DIM + 1)}
    refuse(resave(blob, tensors), r"model/critic.0.weight has shape \(16, 7\)")


def test_refuses_a_wrong_dtype(blob):
    tensors = safetensors.torch.load(blob)
    tensors["model/critic.0.weight"] = tensors["model/critic.0.weight"].double()
    refuse(resave(blob, tensors), "torch.float64")


def test_refuses_non_finite_weights(blob):
    tensors = safetensors.torch.load(blob)
    tensors["model/actor.4.weight"][0, 0] = float("nan")
    refuse(resave(blob, tensors), "NaN")


def test_refuses_weights_of_another_architecture(blob):
    metadata = read_metadata(blob)
    metadata["architecture"]["hidden_sizes"] = [32, 32]
    refuse(resave(blob, metadata={"pbrl": json.dumps(metadata)}), "declared architecture")


@pytest.mark.parametrize("architecture, match", [
    ({"obs_dim": 20_000, "hidden_sizes": [4096] * 8}, "over the limit of 50,000,000"),
    ({"hidden_sizes": [4096] * 9}, "at most 8 integers"),
    ({"hidden_sizes": [100_000]}, "from 1 to 4,096"),
    ({"obs_dim": 10**9}, "obs_dim must be an integer from 1 to 65,536"),
    ({"action_nvec": [40_000, 40_000]}, "summing to at most 65,536"),
])
def test_a_huge_declared_network_is_refused_before_anything_is_allocated(blob, architecture, match):
    """A few bytes of metadata must not make the reader build gigabytes: the declared architecture is
    bounded, and the tensors are compared with its computed shapes before any module exists."""
    metadata = read_metadata(blob)
    metadata["architecture"] = {**metadata["architecture"], **architecture}
    forged = resave(blob, tensors={}, metadata={"pbrl": json.dumps(metadata)})
    assert len(forged) < 2000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    refuse(forged, match)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 50 * 1024  # KiB: nothing was built


@pytest.mark.parametrize(
    "header_metadata,match",
    [
        (None, "no pbrl metadata"),
        ({"other": "{}"}, "no pbrl metadata"),
        ({"pbrl": "not json"}, "not JSON"),
        ({"pbrl": "[1, 2]"}, "JSON object"),
        ({"pbrl": json.dumps({"format_version": 2})}, "unsupported checkpoint format_version 2"),
        ({"pbrl": json.dumps({"format_version": 1})}, "missing keys"),
    ],
)
def test_refuses_missing_or_malformed_metadata(blob, header_metadata, match):
    refuse(resave(blob, metadata=header_metadata), match)


@pytest.mark.parametrize(
    "key,value,match",
    [
        ("env", 3, "env"),
        ("timesteps", -1, "timesteps"),
        ("kl_coef", "0.2", "kl_coef"),
        ("parents", "abc", "parents"),
        ("architecture", {"obs_dim": 6}, "architecture"),
        ("ppo_config", {"learning_rate": -1.0}, "learning_rate"),
        ("ppo_config", {"gpu": True}, "unknown PPOConfig keys"),
    ],
)
def test_refuses_bad_metadata_fields(blob, key, value, match):
    metadata = {**read_metadata(blob), key: value}
    refuse(resave(blob, metadata={"pbrl": json.dumps(metadata)}), match)


class _Exploit:
    """Unpickling this would create the marker file: proof that something unpickled."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


def test_a_pickle_payload_in_metadata_is_only_a_string(blob, tmp_path):
    marker = tmp_path / "unpickled"
    payload = pickle.dumps(_Exploit(marker), protocol=0).decode("latin-1")

    # As an extra metadata value it is kept, verbatim, as text.
    checkpoint = load_checkpoint(save_checkpoint(trained_learner(1), {**METADATA, "note": payload}))
    assert checkpoint.metadata["note"] == payload

    # As the whole metadata document it is not JSON, so it is refused.
    refuse(resave(blob, metadata={"pbrl": payload}), "not JSON")
    assert not marker.exists()
