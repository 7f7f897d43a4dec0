"""The phase protocol of spread jobs: their policies' versions, the barrier between the phases,
pruning, and the learners that hold a phase up.

A spread job (`jobs.is_spread`) has one learner task per policy (`worker.procedures.Learner`).
Each learner publishes every version of its policy as a checkpoint (a `CheckpointUpload` under its
lease, recorded by `coordinator.results`): its initial weights as version 0, then one after each
update, the metrics record of that iteration sent first. Before each of its steps it asks for the
versions of the other policies that the step plays (`VersionRequest`):

- PBRL iteration i, phase 1: opponent k asks for the protagonist's version i;
- phase 2: the protagonist asks for every opponent's version i + 1, published at the end of their
  phase 1, so it starts once all n opponents have updated;
- two-policy self-play: each seat asks for the other's version i (the seats run in lockstep).

The barrier is the checkpoints table itself: a version exists when its row does. Nothing of it is
in memory but who is waiting, so it survives a restart of the coordinator (a waiting learner asks
again, the reply it waited for lost with the process).

Waiting: a request for a version not recorded yet is parked, its reply held, for at most
`protocol.VERSION_WAIT_S`; it is answered `VersionReady` when the upload of that version is
recorded (`published`), else `VersionPending` (`expire`), and the learner asks again. At most
`MAX_PARKED` requests are held in all and `MAX_PARKED_PER_PEER` per connection; beyond, a request
is answered `VersionPending` at once. A caller of `Coordinator.handle` (tests, tools) is answered at
once.

Pruning: every iteration's weights would fill the store (PBRL-80 on Laser Tag writes 81 per
iteration). Once every policy of the job has published version m, no learner can ask for a version
below m of any policy again, a resumed one included: an opponent at version v next asks for the
protagonist's v, the protagonist at v for the opponents' v + 1, and a learner resumes from its own
latest. So with each recorded version the rows below the job's lowest latest version are deleted,
with their blobs, except those the job's checkpoint cadence keeps (the upload's metadata says
"keep": every `checkpoint_every` timesteps and the last): what a job of placement "one" would have.

Stale learners: a version that a job has waited for longer than `STALE_AFTER_S` is logged at
WARNING with the state of the learner that owes it (queued for want of a free process, its
worker lost, ...), and `VersionPending` tells the waiting learners the same, which they log.

Imports sqlalchemy and the coordinator's own modules; never torch.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import time
from typing import Any, Callable

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, sessionmaker

from contract import refs
from contract.protocol import (VERSION_WAIT_S, Error, ErrorCode, Message, VersionPending, VersionReady,
                               VersionRequest)
from contract.store import BlobStore
from coordinator import leases
from coordinator.models import Checkpoint, Policy, Task
from coordinator.scheduler import held_task, stale_lease

log = logging.getLogger(__name__)

MAX_PARKED = 10_000
"""requests held in all: a PBRL-256 job's 256 opponents wait for one version at a time each"""
MAX_PARKED_PER_PEER = 16
"""requests held for one connection (a learner asks for one version at a time)"""
STALE_AFTER_S = 60.0
"""how long a job may wait for one version before the learner that owes it is reported stale"""
FORGET_AFTER_S = 4 * VERSION_WAIT_S
"""a version nobody has asked for this long is forgotten (when it was first waited for): a learner
that waits asks again as soon as it is answered VersionPending, every `VERSION_WAIT_S`"""


@dataclasses.dataclass
class _Parked:
    reply_to: list[bytes]
    request: VersionRequest
    deadline: float
    """monotonic time by which it is answered VersionPending"""


class Phases:
    """The versions of spread jobs over one database; holds the requests that wait for one."""

    def __init__(self, sessions: sessionmaker, store: BlobStore, clock: Callable[[], float]):
        self.sessions = sessions
        self.store = store
        self.clock = clock
        self._parked: dict[tuple[str, int], list[_Parked]] = {}
        """(database policy id, version) -> the requests waiting for it"""
        self._per_peer: collections.Counter[bytes] = collections.Counter()
        self._waiting_since: dict[tuple[str, int], float] = {}
        """(policy id, version) -> when a learner first asked for it (clock time), until it is published
        or nobody asked for it for `FORGET_AFTER_S`"""
        self._asked_at: dict[tuple[str, int], float] = {}
        """(policy id, version) -> when a learner last asked for it (clock time)"""
        self._next_forget = -float("inf")
        self._reported_stale: set[tuple[str, int]] = set()
        self._next_deadline = float("inf")
        """the earliest deadline of a held request (monotonic): `expire` looks at none before it"""
        self.send: Callable[[list[bytes], Message], None] | None = None
        """how a held request's reply goes to its envelope: the serving loop's (none, none is held)"""

    def __len__(self) -> int:
        """Requests held."""
        return sum(len(waiting) for waiting in self._parked.values())

    # --- requests ---------------------------------------------------------------------------------

    def version_request(self, msg: VersionRequest, reply_to: list[bytes] | None = None) -> Message | None:
        """The reply to a VersionRequest, or None when it is held until its version is recorded (only
        with `reply_to`, the envelope its reply will go to)."""
        with self.sessions() as session, leases.transaction(session):
            task = held_task(session, msg.task_id, msg.lease_epoch)
            if task is None:
                return stale_lease(msg.task_id, msg.lease_epoch)
            if task.policy_id is None:
                return Error(ErrorCode.BAD_VERSION_REQUEST, f"task {task.id} runs its job's whole procedure; only the "
                                                    "learners of a spread job ask for versions")
            policy_id = refs.policy_id(task.job_id, msg.policy_id)
            if policy_id == task.policy_id or session.scalar(select(Policy.job_id).where(Policy.id == policy_id)) \
                    != task.job_id:
                return Error(ErrorCode.BAD_VERSION_REQUEST, f"job {task.job_id} has no other policy {msg.policy_id!r} for "
                                                    f"task {task.id} to play")
            found = session.execute(select(Checkpoint.sha256, Checkpoint.meta).where(
                Checkpoint.policy_id == policy_id, Checkpoint.iteration == msg.iteration)).first()
            if found is not None:
                return _ready(msg.policy_id, msg.iteration, found.sha256, found.meta)
            latest = session.scalar(select(func.max(Checkpoint.iteration)).where(Checkpoint.policy_id == policy_id))
            if latest is not None and latest > msg.iteration:
                return Error(ErrorCode.BAD_VERSION_REQUEST, f"{policy_id} version {msg.iteration} was pruned: every policy "
                                                    f"of job {task.job_id} is past it (the newest is {latest})")
            key = (policy_id, msg.iteration)
            self._forget_unasked()
            since = self._waiting_since.setdefault(key, self.clock())
            self._asked_at[key] = self.clock()
            if reply_to is None or self.send is None or len(self) >= MAX_PARKED or self._per_peer[reply_to[0]] >= MAX_PARKED_PER_PEER:
                return VersionPending(msg.policy_id, msg.iteration, self._waiting(session, key, since))
        deadline = time.monotonic() + VERSION_WAIT_S
        self._parked.setdefault(key, []).append(_Parked(reply_to, msg, deadline))
        self._next_deadline = min(self._next_deadline, deadline)
        self._per_peer[reply_to[0]] += 1
        return None

    def published(self, policy_id: str, iteration: int, sha256: str, metadata: dict[str, Any]) -> None:
        """A version was recorded (and committed): the requests that waited for it are answered."""
        key = (policy_id, iteration)
        self._waiting_since.pop(key, None)
        self._asked_at.pop(key, None)
        self._reported_stale.discard(key)
        for parked in self._parked.pop(key, []):
            self._release(parked)
            self.send(parked.reply_to, _ready(parked.request.policy_id, iteration, sha256, metadata))

    def expire(self) -> None:
        """Answer VersionPending to the requests held `VERSION_WAIT_S`, reporting stale learners."""
        now = time.monotonic()
        if now < self._next_deadline:  # every turn of the loop comes here: nothing to do, at once
            return
        self._next_deadline = min((p.deadline for waiting in self._parked.values() for p in waiting
                                   if p.deadline > now), default=float("inf"))
        due = {key: [p for p in waiting if p.deadline <= now] for key, waiting in self._parked.items()}
        due = {key: expired for key, expired in due.items() if expired}
        if not due:
            return
        replies = []
        with self.sessions() as session, leases.transaction(session):
            for key, expired in due.items():
                self._parked[key] = [p for p in self._parked[key] if p.deadline > now]
                if not self._parked[key]:
                    del self._parked[key]
                waiting = self._waiting(session, key, self._waiting_since.get(key, self.clock()))
                for parked in expired:
                    self._release(parked)
                    replies.append((parked.reply_to, VersionPending(parked.request.policy_id, key[1], waiting)))
        for reply_to, reply in replies:
            self.send(reply_to, reply)

    def _forget_unasked(self) -> None:
        """Drop what is kept of the versions nobody asked for within `FORGET_AFTER_S` (a learner that
        stopped waiting, or asked for a version that never came): at most once per that time, so that
        a request costs nothing once it is answered and not asked again."""
        now = self.clock()
        if now < self._next_forget:
            return
        self._next_forget = now + FORGET_AFTER_S
        for key in [key for key, asked in self._asked_at.items()
                    if now - asked >= FORGET_AFTER_S and key not in self._parked]:
            del self._asked_at[key]
            self._waiting_since.pop(key, None)
            self._reported_stale.discard(key)

    def forget(self) -> None:
        """Drop every held request (the loop stops: their peers ask again of the next coordinator)."""
        self._parked.clear()
        self._per_peer.clear()

    def _release(self, parked: _Parked) -> None:
        identity = parked.reply_to[0]
        self._per_peer[identity] -= 1
        if self._per_peer[identity] <= 0:
            del self._per_peer[identity]

    def _waiting(self, session: Session, key: tuple[str, int], since: float) -> str:
        """What holds version `key` up, for people; logged once it is stale."""
        policy_id, version = key
        waited = self.clock() - since
        latest = session.scalar(select(func.max(Checkpoint.iteration)).where(Checkpoint.policy_id == policy_id))
        task = session.execute(select(Task.id, Task.state, Task.lease_owner, Task.last_error)
                               .where(Task.policy_id == policy_id).order_by(Task.id.desc())).first()
        where = "none published yet" if latest is None else f"its newest is version {latest}"
        if task is None:
            holder = "it has no learner task"
        elif task.state == "leased":
            holder = f"its learner, task {task.id}, runs on worker {task.lease_owner}"
        elif task.state == "queued":
            holder = (f"its learner, task {task.id}, is queued for a worker with a free process (a spread job needs "
                      f"one per policy at once)" + (f"; it last ended: {task.last_error[:200]}" if task.last_error
                                                     else ""))
        else:
            holder = f"its learner, task {task.id}, is {task.state}"
        text = f"{policy_id} version {version}: {where}; {holder}; waited {waited:.0f} s"
        if waited >= STALE_AFTER_S and key not in self._reported_stale:
            self._reported_stale.add(key)
            log.warning("a spread job waits at its barrier: %s", text)
        return text

    # --- pruning ----------------------------------------------------------------------------------

    def prune(self, session: Session, job_id: int) -> list[str]:
        """Delete the versions of job `job_id` that no learner can ask for again and its checkpoint
        cadence does not keep (module docstring); their blob hashes, for `delete_blobs` once the
        transaction committed. Runs in the caller's transaction, the one that recorded a version."""
        latest = (select(Checkpoint.policy_id, func.max(Checkpoint.iteration).label("latest"))
                  .join(Policy, Policy.id == Checkpoint.policy_id).where(Policy.job_id == job_id)
                  .group_by(Checkpoint.policy_id).subquery())
        policies = session.scalar(select(func.count()).select_from(Policy).where(Policy.job_id == job_id))
        counted, lowest = session.execute(select(func.count(), func.min(latest.c.latest))).one()
        if counted < policies or lowest is None:
            return []
        # The lowest latest version rises by at most one per recorded version: what it leaves behind is
        # below it by one (two, after a prune lost with a transaction that failed).
        candidates = session.execute(
            select(Checkpoint.sha256, Checkpoint.meta).join(Policy, Policy.id == Checkpoint.policy_id)
            .where(Policy.job_id == job_id, Checkpoint.iteration < lowest, Checkpoint.iteration >= lowest - 2)).all()
        pruned = [row.sha256 for row in candidates if not (row.meta or {}).get("keep")]
        if pruned:
            session.execute(delete(Checkpoint).where(Checkpoint.sha256.in_(pruned))
                            .execution_options(synchronize_session=False))
        return pruned

    def delete_blobs(self, pruned: list[str]) -> None:
        """The blobs of pruned versions, deleted from the store (after their rows' deletion committed)."""
        for sha256 in pruned:
            self.store.delete(sha256)


def _ready(policy_id: str, iteration: int, sha256: str, metadata: dict[str, Any] | None) -> VersionReady:
    value = (metadata or {}).get("episode_return_mean")
    return VersionReady(policy_id, iteration, sha256, float(value) if isinstance(value, (int, float)) else None)
