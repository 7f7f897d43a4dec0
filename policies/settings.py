"""PPO's settings: the `PPOConfig` of one policy, and the named presets `paper` and `fast`.

No torch here (plain Python): the coordinator validates a job's PPO settings with this module
(`preset_config`) when the job is submitted, and `pbrl submit` runs where torch is not installed.
`policies.ppo` (the learner) takes its config from here.

Presets
-------
`paper` mirrors the settings Czempin & Gleave (2022) used with RLlib's PPO: Adam at lr 5e-5,
10 epochs, clip 0.3, value clip 10, a KL penalty starting at 0.2 that adapts to a target of
0.01, lambda 1.0, gamma 0.99, two hidden layers of 256 tanh units and a separate value network.
Batches: Simple Push 5000 env steps in minibatches of 1000 (200 copies x one 25-step episode);
Laser Tag 20000 env steps in minibatches of 20000 (20 copies x one 1000-step episode, as the
reference's 20 envs per rollout worker).

`fast` keeps the model and batch but trains harder per sample: see `FAST`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

MAX_HIDDEN_LAYERS = 8
"""the most hidden layers of the actor (and of the critic)"""
MAX_HIDDEN_SIZE = 4096
"""the widest hidden layer"""
MAX_NUM_EPOCHS = 1000
"""the most passes over a batch per update"""
MAX_BATCH_SIZE = 10**7
"""the largest batch (and minibatch) of env steps per iteration"""
MAX_NUM_ENVS = 100_000
"""the most env copies stepped together"""
MAX_LEARNING_RATE = 1.0
"""the largest learning rate: beyond, Adam diverges at once"""

ACTIVATION_NAMES = ("relu", "tanh")
"""the hidden-layer nonlinearities an architecture may name (`policies.models.ACTIVATIONS` has one
module for each; a test keeps the two the same)"""


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _finite(x: int | float) -> bool:
    try:
        return math.isfinite(x)
    except OverflowError:  # an int too large for a float
        return False


def _show(value: Any) -> str:
    """A value for an error message, cut short: it may come from a job spec of any size."""
    text = repr(value)
    return text if len(text) <= 80 else text[:80] + "..."


class PPOConfigError(ValueError):
    """An invalid PPOConfig; `problems` holds every bad field's message, "NAME must ..., got VALUE"."""

    def __init__(self, problems: list[str]):
        super().__init__("invalid PPOConfig:\n  " + "\n  ".join(problems))
        self.problems = list(problems)


# --- config ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters for one policy. Defaults are RLlib's PPO defaults."""

    learning_rate: float = 5e-5
    """the Adam learning rate (constant; RLlib `lr`)"""
    num_epochs: int = 10
    """passes over each batch per update (RLlib `num_sgd_iter`)"""
    batch_size: int = 5000
    """samples collected per policy per iteration (RLlib `train_batch_size`)"""
    minibatch_size: int = 1000
    """samples per gradient step; a last, smaller minibatch takes the remainder (RLlib `sgd_minibatch_size`)"""
    gamma: float = 0.99
    """the discount factor"""
    gae_lambda: float = 1.0
    """the lambda of generalized advantage estimation (1.0: Monte-Carlo returns with a value baseline)"""
    clip_coef: float = 0.3
    """the surrogate clipping coefficient epsilon (RLlib `clip_param`)"""
    clip_vloss: bool = True
    """clip the value prediction to within `vf_clip` of the old value (PPO2 / CleanRL `clip_vloss`)"""
    vf_clip: float = 10.0
    """how far the value prediction may move from the old value when `clip_vloss` (RLlib `vf_clip_param`)"""
    vf_coef: float = 1.0
    """the weight of the value loss, which carries CleanRL's factor 0.5 (RLlib's has none: its
    `vf_loss_coeff` c is vf_coef 2c here; with separate networks under Adam the scale barely matters)"""
    ent_coef: float = 0.0
    """the weight of the entropy bonus (RLlib `entropy_coeff`)"""
    kl_coef: float = 0.2
    """the initial coefficient of the KL penalty, adapted after every update; 0 disables it (RLlib `kl_coeff`)"""
    kl_target: float = 0.01
    """the KL the adaptive penalty steers towards (RLlib `kl_target`)"""
    norm_adv: bool = True
    """standardize advantages over the whole batch before the epochs (RLlib `standardize_fields`)"""
    max_grad_norm: float | None = None
    """clip the global gradient norm to this value; None: no clipping (RLlib `grad_clip`)"""
    adam_eps: float = 1e-8
    """Adam's epsilon: torch's default, which RLlib's torch PPO uses (CleanRL uses 1e-5)"""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """widths of the hidden layers of the actor and of the critic (RLlib `fcnet_hiddens`)"""
    activation: str = "tanh"
    """the hidden-layer nonlinearity (RLlib `fcnet_activation`)"""
    num_envs: int = 100
    """environment copies stepped together by the rollout code (not used by PPO itself)"""

    def validate(self) -> None:
        """Raise ValueError listing every bad field, not just the first."""
        errors = self.problems()
        if errors:
            raise PPOConfigError(errors)

    def problems(self) -> list[str]:
        """Every bad field as "NAME must ..., got VALUE" (empty when the config is valid): the type of
        every field is checked (a bool is not a number, a float not an integer), then its range."""
        errors = []

        def number(name: str, low: float, high: float = math.inf, low_open: bool = False) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not _finite(value):
                errors.append(f"{name} must be a finite number, got {value!r}")
            elif value < low or (low_open and value == low) or value > high:
                interval = f"{'(' if low_open else '['}{low}, {high}]"
                errors.append(f"{name} must be in {interval}, got {value!r}")

        def integer(name: str, low: int, high: int) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                errors.append(f"{name} must be an integer from {low} to {high:,}, got {_show(value)}")

        def boolean(name: str) -> None:
            if not isinstance(getattr(self, name), bool):
                errors.append(f"{name} must be a bool, got {getattr(self, name)!r}")

        number("learning_rate", 0.0, MAX_LEARNING_RATE, low_open=True)
        integer("num_epochs", 1, MAX_NUM_EPOCHS)
        integer("batch_size", 1, MAX_BATCH_SIZE)
        integer("minibatch_size", 1, MAX_BATCH_SIZE)
        if _is_int(self.minibatch_size) and _is_int(self.batch_size):
            if self.minibatch_size > self.batch_size:
                errors.append(f"minibatch_size ({self.minibatch_size}) must be <= batch_size ({self.batch_size})")
        number("gamma", 0.0, 1.0)
        number("gae_lambda", 0.0, 1.0)
        number("clip_coef", 0.0, low_open=True)
        boolean("clip_vloss")
        number("vf_clip", 0.0, low_open=True)
        number("vf_coef", 0.0)
        number("ent_coef", 0.0)
        number("kl_coef", 0.0)
        number("kl_target", 0.0, low_open=True)
        boolean("norm_adv")
        if self.max_grad_norm is not None:
            number("max_grad_norm", 0.0, low_open=True)
        number("adam_eps", 0.0, low_open=True)
        if (not isinstance(self.hidden_sizes, tuple) or not 1 <= len(self.hidden_sizes) <= MAX_HIDDEN_LAYERS
                or not all(_is_int(h) and 1 <= h <= MAX_HIDDEN_SIZE for h in self.hidden_sizes)):
            errors.append(f"hidden_sizes must be 1 to {MAX_HIDDEN_LAYERS} layers of 1 to {MAX_HIDDEN_SIZE} units, "
                          f"got {_show(self.hidden_sizes)}")
        if not isinstance(self.activation, str) or self.activation not in ACTIVATION_NAMES:
            errors.append(f"activation must be one of {sorted(ACTIVATION_NAMES)}, got {self.activation!r}")
        integer("num_envs", 1, MAX_NUM_ENVS)
        return errors

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (tuples become lists); `from_dict` inverts it."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PPOConfig":
        """Build from a (JSON) dict; missing keys take their defaults, unknown keys are an error.

        The result is not validated; call `validate()`.
        """
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown PPOConfig keys {unknown}; known keys are {sorted(known)}")
        kwargs = dict(d)
        if isinstance(kwargs.get("hidden_sizes"), list):
            kwargs["hidden_sizes"] = tuple(kwargs["hidden_sizes"])
        return cls(**kwargs)


# --- presets -----------------------------------------------------------------------------------

PAPER_COMMON = dict(
    learning_rate=5e-5, num_epochs=10, clip_coef=0.3, clip_vloss=True, vf_clip=10.0, kl_coef=0.2, kl_target=0.01,
    gae_lambda=1.0, gamma=0.99, hidden_sizes=(256, 256), activation="tanh", ent_coef=0.0, vf_coef=1.0,
)
PAPER = {
    "simple_push": dict(PAPER_COMMON, batch_size=5000, minibatch_size=1000, num_envs=200),
    "laser_tag": dict(PAPER_COMMON, batch_size=20000, minibatch_size=20000, num_envs=20),
}
# Higher learning rate, fewer epochs, GAE lambda 0.95 and no KL penalty: each iteration costs
# less than half the learner time of `paper`, and the larger steps reach a given return sooner.
FAST_COMMON = dict(
    PAPER_COMMON, learning_rate=3e-4, num_epochs=4, clip_coef=0.2, kl_coef=0.0, gae_lambda=0.95, max_grad_norm=0.5,
    vf_coef=0.5,
)
FAST = {
    "simple_push": dict(FAST_COMMON, batch_size=5000, minibatch_size=1250, num_envs=200),
    "laser_tag": dict(FAST_COMMON, batch_size=20000, minibatch_size=5000, num_envs=20),
}
PRESETS = {"paper": PAPER, "fast": FAST}
"""the presets by name, the one list of them (`pbrl train|submit --preset`, job specs)"""
DEFAULT_PRESET = "paper"


def family(env_name: str) -> str:
    """The game an env name belongs to ("simple_push_comm50" -> "simple_push")."""
    for name in ("simple_push", "laser_tag"):
        if env_name == name or env_name.startswith(name + "_"):
            return name
    raise KeyError(f"no PPO presets for environment {env_name!r}")


def preset_config(preset: str, env_name: str, overrides: dict | None = None) -> PPOConfig:
    """The PPOConfig of `preset` for `env_name`, with `overrides` (field -> value) applied.

    Raises KeyError for an unknown preset, env family or setting name, and `PPOConfigError` (a
    ValueError) naming every setting whose value is wrong, by type or by range."""
    if preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    settings = dict(PRESETS[preset][family(env_name)])
    fields = {f.name for f in dataclasses.fields(PPOConfig)}
    unknown = sorted(set(overrides or {}) - fields, key=str)
    if unknown:
        raise KeyError(f"unknown PPO setting(s) {', '.join(map(str, unknown))}; "
                       f"settings are {', '.join(sorted(fields))}")
    # Overrides often come from JSON (job specs, --set), where tuples arrive as lists.
    settings.update({k: tuple(v) if k == "hidden_sizes" and isinstance(v, list) else v
                     for k, v in (overrides or {}).items()})
    config = PPOConfig(**settings)
    config.validate()
    return config
