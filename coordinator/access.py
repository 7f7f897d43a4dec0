"""Who may send what: the permissions of client keys, the peer behind each message, and the permission matrix.

CURVE (`coordinator.keys`) says *which* key a connection holds; this module says what that key may
do. Every authorized key has a permission (stored with it in the key directory, `coordinator.keys`):

| message                                                          | worker | user        | admin |
|------------------------------------------------------------------|--------|-------------|-------|
| Ready, Heartbeat (its own worker ids only)                       | yes    | no          | yes   |
| MetricsReport, CheckpointUpload, TaskDone, TaskFailed,           | yes    | no          | yes   |
| RolloutOffer, VersionRequest (under a lease of its own workers   |        |             |       |
| only; a version of its own job's policies only)                  |        |             |       |
| CheckpointRequest                                                | yes    | yes         | yes   |
| Submit, Query                                                    | no     | yes         | yes   |
| Cancel                                                           | no     | its own jobs| any   |
| Disconnect                                                       | yes    | yes         | yes   |

The bindings hold for every key, an admin's included: a worker id belongs to the key that
registered it (`workers.key_name`), and a lease to its worker, so that a result is taken only from
the key of the worker holding the lease (`coordinator.scheduler`). A job belongs to the key that
submitted it (`jobs.owner`); a job without an owner (submitted before permissions existed, or over
`--insecure`) is cancelled by an admin only.

`LOCAL` is the peer of a coordinator serving `--insecure` (plaintext on loopback: no key, so no
identity) and of tests calling `Coordinator.handle` directly: it may do everything, as before
permissions existed, and no binding is checked for it.

Imports the standard library and `contract.protocol` only.
"""

from __future__ import annotations

import dataclasses
import enum

from contract.protocol import (
    Cancel, CheckpointRequest, CheckpointUpload, Disconnect, Error, ErrorCode, Heartbeat, Message, MetricsReport,
    Query, Ready, RolloutOffer, Submit, TaskDone, TaskFailed, VersionRequest,
)


class Permission(str, enum.Enum):
    """What a client key may do (module docstring)."""

    WORKER = "worker"
    """a worker host: `worker join` and its task processes"""
    USER = "user"
    """a person with the `pbrl` commands: submits, queries, cancels its own jobs"""
    ADMIN = "admin"
    """an operator: everything, cancelling anyone's jobs included"""

    def __str__(self) -> str:
        return self.value


DEFAULT_PERMISSION = Permission.USER
"""the permission of a key issued without --permission, and of every key issued before permissions existed"""


@dataclasses.dataclass(frozen=True, slots=True)
class Peer:
    """Who sent a message: the client key's name and its permission."""

    name: str | None
    """the key's name in the key directory; None when there is no key (`LOCAL`)"""
    permission: Permission | None
    """its permission; None for a key whose permission is unknown, which may do nothing"""

    def __str__(self) -> str:
        return "an unauthenticated local peer" if self.name is None else f"key {self.name!r} ({self.permission})"


LOCAL = Peer(None, Permission.ADMIN)
"""no key at all: `--insecure` on loopback, or a test calling `Coordinator.handle` directly"""

_WORKERS = frozenset({Permission.WORKER, Permission.ADMIN})
_USERS = frozenset({Permission.USER, Permission.ADMIN})
_ANYONE = frozenset(Permission)

MAY_SEND: dict[type, frozenset[Permission]] = {
    Ready: _WORKERS, Heartbeat: _WORKERS, RolloutOffer: _WORKERS, MetricsReport: _WORKERS,
    CheckpointUpload: _WORKERS, TaskDone: _WORKERS, TaskFailed: _WORKERS, VersionRequest: _WORKERS,
    # A checkpoint is a result, as readable to a user as the rows that name it (`pbrl render`).
    CheckpointRequest: _ANYONE,
    Submit: _USERS, Query: _USERS, Cancel: _USERS,
    Disconnect: _ANYONE,
}
"""message type -> the permissions that may send it (types missing here: nobody)"""

LEASE_BOUND = (MetricsReport, CheckpointUpload, TaskDone, TaskFailed, RolloutOffer, VersionRequest)
"""the messages sent under a lease (task_id, lease_epoch), taken only from the key of the lease's worker"""


def _who_may(permissions: frozenset[Permission]) -> str:
    names = [str(permission) for permission in Permission if permission in permissions]
    return " or ".join(f"a {name} key" if name != "admin" else "an admin key" for name in names)


def forbidden(message: Message, peer: Peer) -> Error | None:
    """The refusal of `message` for `peer`'s permission, or None if the permission may send it."""
    permissions = MAY_SEND.get(type(message), frozenset())
    if peer.permission in permissions:
        return None
    what = type(message).__name__
    if peer.permission is None:
        return Error(ErrorCode.FORBIDDEN, f"{what} refused: the permission of key {peer.name!r} is unknown to the "
                                          "coordinator; its operator can set one with `coordinator keys set-permission`")
    return Error(ErrorCode.FORBIDDEN, f"{what} refused: key {peer.name!r} has the permission {peer.permission}, and only "
                                      f"{_who_may(permissions)} may send it (`coordinator keys set-permission NAME PERMISSION` "
                                      "changes a key's permission)")
