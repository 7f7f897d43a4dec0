"""The worker: `worker join`, and the training procedures it runs (rollouts, PPO learners).

`worker.training` holds the three procedures of the paper — self-play, PBRL and attack — as
library functions that run in one process; the service runs exactly this code.
Imports: `envs`, `policies`, and from `coordinator` only its protocol module.
"""
