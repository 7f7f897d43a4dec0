"""`policies.settings`: PPOConfig's checks of every field's type, and the presets."""

import pytest

from policies import settings
from policies.models import ACTIVATIONS
from policies.settings import PPOConfig, PPOConfigError, preset_config


def test_the_activation_names_are_the_models():
    assert set(settings.ACTIVATION_NAMES) == set(ACTIVATIONS)


@pytest.mark.parametrize("field, value", [
    ("learning_rate", "banana"), ("learning_rate", True), ("learning_rate", None), ("learning_rate", [1e-3]),
    ("learning_rate", float("nan")), ("adam_eps", 10**400), ("gamma", False), ("num_epochs", 2.0),
    ("num_epochs", True), ("batch_size", "5000"), ("minibatch_size", None), ("clip_vloss", 1), ("norm_adv", "yes"),
    ("max_grad_norm", "0.5"), ("max_grad_norm", True), ("hidden_sizes", "x"), ("hidden_sizes", [64, 64]),
    ("hidden_sizes", (64, 2.0)), ("hidden_sizes", (True,)), ("activation", ["tanh"]), ("activation", 1),
    ("activation", "gelu"), ("num_envs", 1.5),
])
def test_every_field_is_checked_by_type(field, value):
    config = PPOConfig(**{field: value})
    problems = config.problems()
    assert len(problems) == 1 and problems[0].startswith(f"{field} must ") and repr(value) in problems[0]
    with pytest.raises(ValueError) as raised:  # PPOConfigError is a ValueError, with the message it always had
        config.validate()
    assert isinstance(raised.value, PPOConfigError) and raised.value.problems == problems
    assert str(raised.value) == "invalid PPOConfig:\n  " + problems[0]


def test_preset_config_applies_overrides_and_checks_them_by_value():
    config = preset_config("fast", "simple_push_comm50", {"hidden_sizes": [64, 64], "learning_rate": 1e-3})
    assert config.hidden_sizes == (64, 64) and config.learning_rate == 1e-3 and config.batch_size == 5000
    assert preset_config("paper", "laser_tag").batch_size == 20000
    with pytest.raises(PPOConfigError) as raised:
        preset_config("paper", "simple_push", {"learning_rate": "banana", "hidden_sizes": "x", "gamma": True})
    assert sorted(p.split(" ")[0] for p in raised.value.problems) == ["gamma", "hidden_sizes", "learning_rate"]
    with pytest.raises(KeyError, match="unknown PPO setting"):
        preset_config("paper", "simple_push", {"lr": 1e-3, 1: 2})
    with pytest.raises(KeyError, match="unknown preset"):
        preset_config("slow", "simple_push")
    with pytest.raises(KeyError, match="no PPO presets"):
        preset_config("paper", "chess")


def test_every_preset_is_valid_for_every_family():
    for name, families in settings.PRESETS.items():
        for family in families:
            preset_config(name, family).validate()
    assert settings.DEFAULT_PRESET in settings.PRESETS
