"""A metrics record: what a learner reports after each PPO update, and what of it is stored.

`worker.procedures.update` makes one record (a dict) per policy per iteration. `pbrl train` writes
it to `metrics.jsonl` whole; the service sends it as a `contract.protocol.MetricsRecord`
(`record_of`), which the coordinator stores as a row of `metrics`
(`coordinator.leases.record_metrics`). Every key of a learner's record is a field of
`MetricsRecord` or a key of `NOT_STORED`, left out on purpose for the reason given there
(tests/worker/test_metric_fields.py checks it on real records).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

from contract.jobs import MAX_TIMESTEPS
from contract.protocol import MetricsRecord

_HINTS = typing.get_type_hints(MetricsRecord)
FIELDS = tuple(field.name for field in dataclasses.fields(MetricsRecord))
KEYS = tuple(name for name in FIELDS if _HINTS[name] != float | None)
"""required: the row's key (policy, iteration), its env steps, and how many episodes ended"""
FLOATS = tuple(name for name in FIELDS if _HINTS[name] == float | None)
"""optional floats, each a column of `metrics` of the same name; NULL when missing or not finite"""

NOT_STORED = {
    "role": "the policy's part in its procedure, which its slot names (`policies.slot`)",
    "side": "the seat it plays; the policies table has it (`policies.side`)",
    "loss": "the total PPO loss, pg_loss - ent_coef * entropy + vf_coef * v_loss: it follows from the stored parts",
    "learning_rate": "a setting, not a measurement: the job's PPO config (its spec and every checkpoint) has it",
}
"""keys of a learner's record the database leaves out, and why: each is stored elsewhere or follows
from what is"""


def record_of(record: dict[str, Any]) -> MetricsRecord:
    """The `MetricsRecord` of a learner's record: its stored keys, a float that is missing or not
    finite as None. KeyError for a missing key of `KEYS`."""
    floats = {}
    for name in FLOATS:
        value = record.get(name)
        floats[name] = float(value) if value is not None and math.isfinite(value) else None
    return MetricsRecord(**{name: record[name] for name in KEYS}, **floats)


def problems(records: list[MetricsRecord]) -> list[str]:
    """What is out of range in a report's records, as the coordinator refuses it: a record's
    iteration from 1 to its timesteps, its timesteps and episode count at most `MAX_TIMESTEPS`, and
    each policy's records in training order (iterations and timesteps rising)."""
    found, last = [], {}
    for index, record in enumerate(records):
        where = f"record {index} ({record.policy_id!r}, iteration {record.iteration})"
        if not 1 <= record.iteration <= record.timesteps <= MAX_TIMESTEPS:
            found.append(f"{where}: needs 1 <= iteration <= timesteps <= {MAX_TIMESTEPS:,}, "
                         f"got timesteps {record.timesteps}")
        if not 0 <= record.episode_count <= MAX_TIMESTEPS:
            found.append(f"{where}: episode_count {record.episode_count} is out of range")
        before = last.get(record.policy_id)
        if before is not None and not (record.iteration > before.iteration and record.timesteps > before.timesteps):
            found.append(f"{where}: after iteration {before.iteration} at {before.timesteps} timesteps; a policy's "
                         "records come in training order")
        last[record.policy_id] = record
    return found
