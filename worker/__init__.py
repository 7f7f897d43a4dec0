"""The worker: `worker join`, and the training procedures it runs (rollouts, PPO learners).

- `worker.procedures`: the three procedures of the paper — self-play, PBRL and attack — as library
  classes that run in one process; `worker.training`: the one loop around them (resume,
  checkpoints, metrics), with a sink of files for `pbrl train` and of a lease for the service.
- `worker.rollout`, `worker.evaluation`: their parts.
- `worker.rollout_service`: rollout processes that play a learner's rollouts (`--rollout-procs`),
  and rollout helpers that play them from other workers (`--rollout-helpers`).
- `worker.agent` (the `worker join` main process: registration, heartbeats, reconnects) and
  `worker.task` (what runs in a task process), `worker.lease` (a task's messages under its lease:
  retries, stale leases, checkpoint fetches) and `worker.processes` (log format, stopping processes).

Imports: `envs`, `policies` and `contract`; never the coordinator.
"""
