"""The learning side of pbrl: the actor-critic network, PPO, its settings, and checkpoints.

    model = ActorCritic.from_spaces(vec.observation_space(agent), vec.action_space(agent))
    action, logprob, value = model.act(obs, generator)             # rollouts
    advantages, returns = compute_gae(rewards, values, next_values, terminated, episode_end, gamma, gae_lambda)
    learner = PPOLearner(model, PPOConfig(), seed=0)
    stats = learner.update(batch, generator)                        # one PPO iteration
    blob = save_checkpoint(learner, {"env": ..., "agent": ..., "timesteps": ...})
    learner = load_checkpoint(blob).restore_learner()

`policies.settings` owns `PPOConfig` and the named presets (`preset_config`), in plain Python;
`policies.models` the network and its action distributions, `policies.ppo` GAE, loss and update,
`policies.checkpoint` the safetensors blob format. Those three import torch, numpy and
safetensors, and read gymnasium spaces from `envs`; nothing here imports sockets, databases or the
coordinator, so one policy's training runs in a plain process (the library tests and benchmarks
do exactly that) and the service runs the same code.

Importing the package imports nothing heavy: the torch-based names below are imported on first
use (PEP 562), so `import policies.settings` (the coordinator does) never imports torch, while
`from policies import ActorCritic, PPOConfig` works as it always did.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from policies.settings import PPOConfig

if TYPE_CHECKING:
    from policies.checkpoint import Checkpoint, CheckpointError, load_checkpoint, read_metadata, save_checkpoint
    from policies.models import ActorCritic, StackedActors, layer_init
    from policies.ppo import PPOLearner, adapt_kl_coef, compute_gae, explained_variance, ppo_loss

_LAZY = {
    "Checkpoint": "policies.checkpoint",
    "CheckpointError": "policies.checkpoint",
    "load_checkpoint": "policies.checkpoint",
    "read_metadata": "policies.checkpoint",
    "save_checkpoint": "policies.checkpoint",
    "ActorCritic": "policies.models",
    "StackedActors": "policies.models",
    "layer_init": "policies.models",
    "PPOLearner": "policies.ppo",
    "adapt_kl_coef": "policies.ppo",
    "compute_gae": "policies.ppo",
    "explained_variance": "policies.ppo",
    "ppo_loss": "policies.ppo",
}
"""the torch-based names, by the module that defines them"""

__all__ = [
    "ActorCritic",
    "StackedActors",
    "Checkpoint",
    "CheckpointError",
    "PPOConfig",
    "PPOLearner",
    "adapt_kl_coef",
    "compute_gae",
    "explained_variance",
    "layer_init",
    "load_checkpoint",
    "ppo_loss",
    "read_metadata",
    "save_checkpoint",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'policies' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once imported, found without this hook
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
