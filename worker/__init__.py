"""The worker: `worker join`, and the training procedures it runs (rollouts, PPO learners).

- `worker.training`: the three procedures of the paper — self-play, PBRL and attack — as library
  functions that run in one process (`pbrl train`); the service runs exactly this code.
- `worker.rollout`, `worker.presets`, `worker.evaluation`: their parts.
- `worker.rollout_service`: rollout processes that play a learner's rollouts (`--rollout-procs`),
  and rollout helpers that play them from other workers (`--rollout-helpers`).
- `worker.agent` (the `worker join` main process: registration, heartbeats, reconnects) and
  `worker.task` (what runs in a task process, under a lease).

Imports: `envs`, `policies`, and from `coordinator` only the wire (`protocol`, `transport`) and `store`.
"""
