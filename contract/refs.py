"""Policy references: how a user, a job spec and the database name a trained policy.

A policy reference is `JOB:SLOT`, the policy in slot SLOT of job JOB (`12:protagonist`,
`12:opponent_3`, `40:adversary`), or the SHA-256 of one of its checkpoints (64 lowercase hex
digits). `JOB:SLOT` is also the policy's id in the database (`policies.id`), and a slot alone is
how a worker names its policies (`worker.procedures`). `PolicyRef` is the one parser and the one
formatter of the `JOB:SLOT` form; `parse_ref` tells the two forms apart.
"""

from __future__ import annotations

import dataclasses
import re

_SLOT = re.compile(r"[A-Za-z0-9_]+")
_JOB_SLOT = re.compile(r"(\d+):([A-Za-z0-9_]+)")
_SHA256 = re.compile(r"[0-9a-f]{64}")

FORMS = '"JOB:SLOT" (e.g. "12:protagonist") or a 64-hex checkpoint hash'
"""the two forms, for error messages"""


@dataclasses.dataclass(frozen=True)
class PolicyRef:
    """The policy in slot `slot` of job `job_id`."""

    job_id: int
    slot: str

    def __post_init__(self):
        if type(self.job_id) is not int or self.job_id < 0:
            raise ValueError(f"a policy's job id must be a non-negative integer, got {self.job_id!r}")
        if not isinstance(self.slot, str) or not _SLOT.fullmatch(self.slot):
            raise ValueError(f"a policy slot is letters, digits and _, got {self.slot!r}")

    @classmethod
    def parse(cls, text: str) -> PolicyRef:
        """`"12:protagonist"` -> PolicyRef(12, "protagonist"); ValueError for anything else."""
        match = _JOB_SLOT.fullmatch(text) if isinstance(text, str) else None
        if match is None:
            raise ValueError(f'a policy reference is "JOB:SLOT" (e.g. "12:protagonist"), got {text!r}')
        return cls(int(match[1]), match[2])

    def format(self) -> str:
        """The reference as text, and the policy's id in the database: `"12:protagonist"`."""
        return f"{self.job_id}:{self.slot}"

    def __str__(self) -> str:
        return self.format()


def is_sha256(text: object) -> bool:
    """True for a checkpoint hash: 64 lowercase hex digits."""
    return isinstance(text, str) and _SHA256.fullmatch(text) is not None


def parse_ref(text: str) -> PolicyRef | str:
    """A reference in either form: a `PolicyRef`, or a checkpoint's SHA-256 (returned as given).
    ValueError naming both forms for anything else."""
    if is_sha256(text):
        return text
    try:
        return PolicyRef.parse(text)
    except ValueError:
        raise ValueError(f"must be a policy reference {FORMS}, got {text!r}") from None


def policy_id(job_id: int, slot: str) -> str:
    """The database id of the policy in slot `slot` of job `job_id` (`PolicyRef(...).format()`)."""
    return PolicyRef(job_id, slot).format()


def slot_of(policy_id: str) -> str:
    """The slot of a database policy id: `"12:opponent_3"` -> `"opponent_3"`."""
    return PolicyRef.parse(policy_id).slot
