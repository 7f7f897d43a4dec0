"""The learning side of pbrl: the actor-critic network, PPO, and checkpoints.

    model = ActorCritic.from_spaces(vec.observation_space(agent), vec.action_space(agent))
    action, logprob, value = model.act(obs, generator)             # rollouts
    advantages, returns = compute_gae(rewards, values, next_values, terminated, episode_end, gamma, gae_lambda)
    learner = PPOLearner(model, PPOConfig(), seed=0)
    stats = learner.update(batch, generator)                        # one PPO iteration
    blob = save_checkpoint(learner, {"env": ..., "agent": ..., "timesteps": ...})
    learner = load_checkpoint(blob).restore_learner()

`policies.models` owns the network and its action distributions, `policies.ppo` the config, GAE,
loss and update, `policies.checkpoint` the safetensors blob format. The package imports torch,
numpy and safetensors, and reads gymnasium spaces from `envs`; it must not import sockets,
databases or the coordinator, so one policy's training runs in a plain process (the library tests
and benchmarks do exactly that) and the service runs the same code.
"""

from policies.checkpoint import Checkpoint, CheckpointError, load_checkpoint, read_metadata, save_checkpoint
from policies.models import ActorCritic, StackedActors, layer_init
from policies.ppo import PPOConfig, PPOLearner, adapt_kl_coef, compute_gae, explained_variance, ppo_loss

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
