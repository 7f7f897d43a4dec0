"""A metrics record: what a learner reports after each PPO update, and what of it is stored.

`worker.procedures.update` makes one record per policy per iteration; `pbrl train` writes it to
`metrics.jsonl` whole, and the service sends it in a `MetricsReport`, whose records the
coordinator stores as rows of `metrics` (`coordinator.leases.record_metrics`). Every key of a
record is in exactly one of the three tuples or the map below (tests/worker/test_metric_fields.py
checks it on real records): stored as a key, stored as a float column, or left out on purpose.
"""

KEYS = ("policy_id", "iteration", "timesteps", "episode_count")
"""required: the row's key (policy, iteration), its env steps, and how many episodes ended"""

FLOATS = ("episode_return_mean", "episode_length_mean", "opponent_return_mean", "pg_loss", "v_loss",
          "entropy", "approx_kl", "clipfrac", "explained_variance", "kl_coef", "steps_per_s",
          "rollout_s", "learn_s")
"""optional floats, each a column of `metrics` of the same name; NULL when missing or not finite"""

NOT_STORED = {
    "role": "the policy's part in its procedure; the policies table has the slot (`policies.role`)",
    "side": "the seat it plays; the policies table has it (`policies.side`)",
    "loss": "the total PPO loss, pg_loss - ent_coef * entropy + vf_coef * v_loss: computed from the stored parts",
    "learning_rate": "a setting, not a measurement: the job's PPO config (its spec and every checkpoint) has it",
}
"""keys of a record the database leaves out, and why: each is stored elsewhere or follows from what is"""
