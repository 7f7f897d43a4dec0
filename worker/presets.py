"""Named PPO settings: `paper` (the reference's RLlib PPO) and `fast` (least wall-clock time).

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

from policies import PPOConfig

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


def family(env_name: str) -> str:
    """The game an env name belongs to ("simple_push_comm50" -> "simple_push")."""
    for name in ("simple_push", "laser_tag"):
        if env_name == name or env_name.startswith(name + "_"):
            return name
    raise KeyError(f"no PPO presets for environment {env_name!r}")


def preset_config(preset: str, env_name: str, overrides: dict | None = None) -> PPOConfig:
    """The PPOConfig of `preset` for `env_name`, with `overrides` (field -> value) applied."""
    if preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    settings = dict(PRESETS[preset][family(env_name)])
    fields = {f.name for f in dataclasses.fields(PPOConfig)}
    unknown = sorted(set(overrides or {}) - fields)
    if unknown:
        raise KeyError(f"unknown PPO setting(s) {', '.join(unknown)}; settings are {', '.join(sorted(fields))}")
    # Overrides often come from JSON (job specs, --set), where tuples arrive as lists.
    settings.update({k: tuple(v) if isinstance(v, list) else v for k, v in (overrides or {}).items()})
    config = PPOConfig(**settings)
    config.validate()
    return config
