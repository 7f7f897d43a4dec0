"""Where work goes: workers' registration and heartbeats, task claims, and rollout-helper placement.

`Scheduler` answers `Ready`, `Heartbeat` and `RolloutOffer` for `coordinator.server.Coordinator`,
and is told by the other handlers of every change that ends a lease or can make a task claimable
(`lease_ended`, `leases_ended`, `may_be_claimable`), which it passes on to the in-memory mirror of
the leases (`coordinator.leases.Heartbeats`) and to its own bookkeeping. State transitions are
`coordinator.leases`'s; this module decides when to ask for them and what the worker is told.

Message flow (see `coordinator.server` for the others)
------------------------------------------------------
Ready              bounds checked, register_worker (bound to the sender's key) ->
                   Registered(heartbeat_interval_s, heartbeat_timeout_s, lease_s)
                   (Error bad_worker out of bounds, not_your_worker for another key's worker id)
Heartbeat          Heartbeats.record (renewals and leases held kept in memory), then claim up to
                   (procs - leases held) tasks, in one transaction, then place rollout helpers in
                   the procs still free ->
                   HeartbeatReply(stale: [(task_id, epoch)...],
                                  tasks: [TaskAssigned(task_id, lease_epoch, job_id, kind, spec)...],
                                  rollouts: [RolloutAssigned(task_id, lease_epoch, endpoint, server_key,
                                                             client_public, client_secret)...],
                                  stale_rollouts: [(task_id, epoch)...])
                   (Error unknown_worker for a worker that never sent Ready: it must send Ready;
                   not_your_worker, bad_worker as for Ready)
RolloutOffer       the learner's lease checked, the offer kept in memory -> OfferTaken(helpers)
                   (Error stale_lease for a lease not held, bad_offer beyond the limit)

Task kinds on the wire: a learner task is sent as kind "train" (the whole Procedure of a job, one
worker process) and an evaluate task as "evaluate". Claim time fills a train task's "resume"
(the newest timesteps at which every policy of the job has a checkpoint) and an attack's
"victim_sha256", and an evaluate task's "a_sha256"/"b_sha256" (of the pair it plays, a crossplay
task's one of its job's: `jobs.evaluated_pair`). A successor lease (epoch > 1)
deletes the metrics rows after its resume point, so that a job's stored curve is always the one
of its current lease epochs (what `coordinator.results` computes an attack's exploitability from).

Rollout helpers: a training job with `rollout_helpers` H > 0 has its learner bind a CURVE socket
and send a `RolloutOffer`; the coordinator keeps offers in memory only (like all rollout traffic,
they are transient: a learner re-sends its offer every iteration, so a restarted coordinator
learns it again) and places up to H helpers, one per worker, never on the learner's own worker,
in procs that no task takes: a helper only ever uses room that would otherwise idle. When a task
becomes claimable and a worker's procs are all taken, its helpers give way: the claim counts
their procs as free, and one helper per task claimed is sent back in `stale_rollouts`, as is
every helper whose learner's lease ended. A worker lists the helpers it runs in
`Heartbeat.rollouts`, which is how the coordinator counts them; the helper of a worker silent for
the heartbeat timeout no longer counts, so that a lost worker's place goes to another.

Identity and bounds: a worker id belongs to the client key that registered it (`workers.key_name`,
kept in memory here: `worker_keys`). A `Ready` or `Heartbeat` for a worker id of another key is
refused (`not_your_worker`), its row untouched; a worker registered without a key (NULL: over
--insecure, or before keys had roles) is bound by the next key that sends its `Ready`, and its
heartbeats from a key are answered `unknown_worker`, so that the worker sends that `Ready`. A result
under a lease is taken only from the key of the worker holding it (`check_lease`, before any
handler runs: `not_your_lease`); the lease's holder comes from the in-memory mirror, so the metrics
path stays free of extra SQL. `Ready`'s procs, cores and strings and `Heartbeat`'s lists and ids
are checked against the bounds below (`bad_worker`). A worker lists the helpers it runs in
`Heartbeat.rollouts`; one that lists an offer it was not placed on is counted only while the offer
has room (after a restart, the coordinator learns its helpers so), else told to stop: it never
receives an offer's endpoint or keys without being placed, and only in the reply to the heartbeat
of the worker placed, which only that worker's key can send.

The heartbeat path, the most frequent request, runs no SQL unless it claims: heartbeats are kept
in memory (written by `coordinator.server` about once a second), and each worker's leases are
kept in memory beside them (`coordinator.leases`, "Heartbeats": how the copy stays exact: this
module tells it of every lease change). A heartbeat claims only while the worker has a free
process and a task may be claimable: after a claim found none, claims are skipped until something
can have made one claimable (`claimable_may_exist`).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Callable

from sqlalchemy import bindparam, func, select
from sqlalchemy.orm import Session, sessionmaker

from contract import jobs, refs
from contract.protocol import (
    MAX_LEASES_PER_WORKER, Error, ErrorCode, Heartbeat, HeartbeatReply, Message, OfferTaken, Ready, Registered,
    RolloutAssigned, RolloutOffer, TaskAssigned, tcp_address,
)
from coordinator import leases
from coordinator.access import LOCAL, Peer
from coordinator.models import Checkpoint, Policy, Task, TaskKind, TaskState

log = logging.getLogger(__name__)

# Bounds of what a worker announces (module docstring: identity and bounds). `decode` already
# refuses values over the protocol's limits (`protocol.FIELD_LIMITS`: too_large); these are the
# handler's own, lower bounds included, which hold for every caller of `Coordinator.handle`.
MIN_PROCS, MAX_PROCS = 0, MAX_LEASES_PER_WORKER
"""`Ready.procs`: 0 is a stopping worker that takes nothing more"""
MIN_CORES, MAX_CORES = 1, 4096
"""`Ready.cores`"""
MAX_WORKER_ID_CHARS, MAX_HOSTNAME_CHARS, MAX_DEVICE_CHARS = 200, 255, 32
"""the string fields of `Ready`, as long as their `workers` columns"""
MAX_HEARTBEAT_LEASES = MAX_PROCS
"""`Heartbeat.leases` and `Heartbeat.rollouts`: each names at most one lease per proc"""
MAX_ID = 2**63 - 1
"""task ids and lease epochs in a heartbeat: 0 to the largest BIGINT"""


@dataclasses.dataclass
class _Offer:
    """A learner's `RolloutOffer` and the workers running a helper for it."""

    message: RolloutOffer
    learner: str
    """the worker whose task made the offer: it gets no helper of its own learner"""
    helpers: dict[str, float]
    """worker id -> when it last said it runs a helper for this offer (or was given one)"""

    def live_helpers(self, now: float, timeout_s: float) -> int:
        """How many helpers run, forgetting those of workers silent for `timeout_s` (lost ones)."""
        for worker_id, seen in list(self.helpers.items()):
            if now - seen > timeout_s:
                del self.helpers[worker_id]
        return len(self.helpers)


class Scheduler:
    """Claims and helper placement over one database; `heartbeats` is the coordinator's mirror of
    the leases, kept exact by the notifications below."""

    def __init__(self, sessions: sessionmaker, heartbeats: leases.Heartbeats, clock: Callable[[], float],
                 lease_s: float, heartbeat_interval_s: float, heartbeat_timeout_s: float):
        self.sessions = sessions
        self.heartbeats = heartbeats
        self.clock = clock
        self.lease_s = lease_s
        self.heartbeat_interval_s = heartbeat_interval_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        # False only from a claim that found nothing claimable until a change that can make a task
        # claimable: a submit (new tasks), a completion (a dependency succeeded, a policy's lease
        # ended), a retryable failure or a reap (requeued tasks). This coordinator is the
        # database's only writer, so nothing else changes the queue.
        self.claimable_may_exist = True
        self.offers: dict[tuple[int, int], _Offer] = {}
        """(task_id, lease_epoch) of a learner -> its RolloutOffer and the workers helping it"""
        self.worker_keys: dict[str, str | None] = {}
        """worker id -> the client key that registered it (None: none), as in `workers.key_name`"""

    # --- what the other handlers tell it -----------------------------------------------------------

    def may_be_claimable(self) -> None:
        """A task may have become claimable (submitted, requeued, a dependency done)."""
        self.claimable_may_exist = True

    def lease_ended(self, lease: tuple[int, int]) -> None:
        """`lease` is held no more (its end committed)."""
        self.heartbeats.ended(lease)
        self.offers.pop(lease, None)

    def leases_ended(self) -> None:
        """Leases may have ended that the caller cannot name (a job failed or was cancelled)."""
        self.heartbeats.forget()
        self._drop_offers_not_held()

    def batch_lost(self) -> None:
        """A batch's commit failed (`coordinator.server`, "Batches"): what its requests changed in memory
        is not in the database. Everything kept of leases and keys is read again."""
        self.leases_ended()
        self.worker_keys.clear()
        self.may_be_claimable()

    def _drop_offers_not_held(self) -> None:
        if not self.offers:
            return
        with self.sessions() as session, leases.transaction(session):
            held = set(map(tuple, session.execute(
                select(Task.id, Task.lease_epoch).where(Task.id.in_([task_id for task_id, _ in self.offers]),
                                                        Task.state == TaskState.LEASED))))
        for lease in set(self.offers) - held:
            del self.offers[lease]

    # --- workers ------------------------------------------------------------------------------------

    def ready(self, msg: Ready, peer: Peer = LOCAL) -> Message:
        bad = _bad_ready(msg)
        if bad is not None:
            log.warning("refused Ready of worker %.200r from %s: %s", msg.worker_id, peer, bad)
            return Error(ErrorCode.BAD_WORKER, f"Ready refused: {bad}")
        try:
            # The exception leaves the session's block, as `coordinator.db.TurnSessions` asks.
            with self.sessions() as session:
                new = leases.register_worker(session, msg.worker_id, msg.hostname, msg.cores, msg.device,
                                             msg.procs, self.clock(), key_name=peer.name)
        except leases.NotYourWorker as error:
            return self._not_your_worker(msg, peer, error.key_name)
        if peer.name is not None:
            self.worker_keys[msg.worker_id] = peer.name
        self.heartbeats.registered(msg.worker_id, msg.procs, new)
        log.info("worker %s registered (%s, %d procs, %s%s)", msg.worker_id, msg.hostname, msg.procs, msg.device,
                 "" if peer.name is None else f", key {peer.name}")
        return Registered(float(self.heartbeat_interval_s), float(self.heartbeat_timeout_s), float(self.lease_s))

    def _not_your_worker(self, msg: Ready | Heartbeat, peer: Peer, owner: str) -> Error:
        log.warning("refused %s for worker %r from %s: it is registered by key %r; nothing changed",
                    type(msg).__name__, msg.worker_id, peer, owner)
        return Error(ErrorCode.NOT_YOUR_WORKER, f"{type(msg).__name__} refused: worker {msg.worker_id!r} is "
                                                "registered by another client key; choose another worker id "
                                                "(`worker join --name`)")

    def _worker_key(self, session: Session, worker_id: str) -> tuple[bool, str | None]:
        """(registered, its key) of a worker, from memory, else from the database (then kept)."""
        if worker_id in self.worker_keys:
            return True, self.worker_keys[worker_id]
        registered, key = leases.worker_key(session, worker_id)
        if registered:
            self.worker_keys[worker_id] = key
        return registered, key

    def check_lease(self, task_id: int, lease_epoch: int, peer: Peer) -> Error | None:
        """The refusal of a result under (task_id, lease_epoch) from `peer` when the lease is held by a
        worker of another key; None otherwise (a lease not held is the handler's to refuse: stale)."""
        if peer.name is None:
            return None
        worker_id = self.heartbeats.holder((task_id, lease_epoch))
        with self.sessions() as session:
            if worker_id is None:
                owner = leases.lease_owner(session, task_id, lease_epoch)
                if owner is None:
                    return None
                worker_id, key = owner
                self.worker_keys.setdefault(worker_id, key)
            key = self._worker_key(session, worker_id)[1]
        # A worker registered before keys had roles is bound at its next Ready; until then its
        # leases are taken from any key that may act as a worker.
        if key is None or key == peer.name:
            return None
        log.warning("refused a result for task %d under lease %d from %s: the lease is held by worker %r of "
                    "key %r; nothing was recorded", task_id, lease_epoch, peer, worker_id, key)
        return Error(ErrorCode.NOT_YOUR_LEASE, f"task {task_id} under epoch {lease_epoch} is leased to a worker "
                                               "of another client key; nothing was recorded")

    def heartbeat(self, msg: Heartbeat, peer: Peer = LOCAL) -> Message:
        bad = _bad_heartbeat(msg)
        if bad is not None:
            log.warning("refused a Heartbeat of worker %.200r from %s: %s", msg.worker_id, peer, bad)
            return Error(ErrorCode.BAD_WORKER, f"Heartbeat refused: {bad}")
        now = self.clock()
        with self.sessions() as session:
            if peer.name is not None:
                registered, key = self._worker_key(session, msg.worker_id)
                if registered and key is None:
                    # Bound by the Ready this makes the worker send (module docstring).
                    return Error(ErrorCode.UNKNOWN_WORKER, f"worker {msg.worker_id!r} is not bound to a client "
                                                           "key; send Ready first")
                if registered and key != peer.name:
                    return self._not_your_worker(msg, peer, key)
            try:
                outcome = self.heartbeats.record(session, msg.worker_id, msg.leases, now, self.lease_s)
            except leases.UnknownWorker:
                return Error(ErrorCode.UNKNOWN_WORKER,
                             f"worker {msg.worker_id!r} is not registered here; send Ready first")
            helping = msg.rollouts
            # A helper's proc is free for a task: helpers give way (module docstring: rollout helpers).
            claims = outcome.free_procs if self.claimable_may_exist else 0
            assigned = self._claim(session, msg.worker_id, claims, now) if claims else []
            if not (self.offers or helping):
                return HeartbeatReply(outcome.stale, assigned, [], [])
            room = outcome.free_procs - len(assigned) - len(helping)
            stale_helpers = self._helpers_to_stop(session, msg.worker_id, helping, max(0, -room), now)
        return HeartbeatReply(outcome.stale, assigned, self._place_helpers(msg.worker_id, helping, room, now),
                              stale_helpers)

    # --- rollout helpers ----------------------------------------------------------------------------

    def rollout_offer(self, msg: RolloutOffer) -> Message:
        if not 0 <= msg.helpers <= jobs.MAX_ROLLOUT_HELPERS:
            return Error(ErrorCode.BAD_OFFER, f"helpers must be 0 to {jobs.MAX_ROLLOUT_HELPERS}, got {msg.helpers}")
        try:  # helpers on other hosts connect to it: nothing but a tcp:// address is handed to them
            tcp_address(msg.endpoint)
        except ValueError as error:
            return Error(ErrorCode.BAD_OFFER, f"endpoint: {error}")
        with self.sessions() as session:
            task = held_task(session, msg.task_id, msg.lease_epoch)
            if task is None:
                return stale_lease(msg.task_id, msg.lease_epoch)
            learner = task.lease_owner
        lease = (msg.task_id, msg.lease_epoch)
        known = self.offers.get(lease)
        if known is None:
            log.info("task %d (lease %d) offers %d rollout helper place(s) at %s", msg.task_id, msg.lease_epoch,
                     msg.helpers, msg.endpoint)
        self.offers[lease] = _Offer(msg, learner, known.helpers if known else {})
        return OfferTaken(len(self.offers[lease].helpers))

    def _helpers_to_stop(self, session: Session, worker_id: str, helping: list[tuple[int, int]],
                         give_way: int, now: float) -> list[tuple[int, int]]:
        """The helpers `worker_id` runs that must stop: their learner's lease ended, or `give_way` of
        them for the tasks just claimed. Also brings each offer's count of helpers up to date."""
        stop = []
        for lease in helping:
            offer = self.offers.get(lease)
            if offer is None:
                # Unknown after a restart until the learner's next offer: stale only if its lease ended.
                if held_task(session, *lease) is None:
                    stop.append(lease)
            elif give_way > 0:
                give_way -= 1
                offer.helpers.pop(worker_id, None)
                stop.append(lease)
            elif worker_id in offer.helpers or (
                    offer.learner != worker_id
                    and offer.live_helpers(now, self.heartbeat_timeout_s) < offer.message.helpers):
                # Placed here, or (after a restart) a helper the coordinator learns of while there is room.
                offer.helpers[worker_id] = now
            else:
                # Never placed, and no room: a worker cannot take a place by saying it holds one.
                log.warning("worker %s lists a rollout helper for task %d (lease %d) it was not placed on; told "
                            "to stop", worker_id, *lease)
                stop.append(lease)
        for lease, offer in self.offers.items():
            if lease not in helping:
                offer.helpers.pop(worker_id, None)  # its helper ended (or never started)
        return stop

    def _place_helpers(self, worker_id: str, helping: list[tuple[int, int]], room: int,
                       now: float) -> list[RolloutAssigned]:
        """Helpers for the offers still short of them, in `room` free procs of `worker_id`: one per offer."""
        placed = []
        for lease, offer in self.offers.items():
            if room <= 0:
                break
            if (offer.learner == worker_id or lease in helping or worker_id in offer.helpers
                    or offer.live_helpers(now, self.heartbeat_timeout_s) >= offer.message.helpers):
                continue
            offer.helpers[worker_id] = now
            room -= 1
            message = offer.message
            placed.append(RolloutAssigned(message.task_id, message.lease_epoch, message.endpoint, message.server_key,
                                          message.client_public, message.client_secret))
            log.info("rollout helper for task %d (lease %d) placed on %s (%d of %d)", message.task_id,
                     message.lease_epoch, worker_id, len(offer.helpers), message.helpers)
        return placed

    # --- claims -------------------------------------------------------------------------------------

    def _claim(self, session: Session, worker_id: str, count: int, now: float) -> list[TaskAssigned]:
        """Lease up to `count` tasks to `worker_id`, in one transaction; their assignments."""
        assigned, unstartable = [], False
        learners = True
        with leases.transaction(session):
            for _ in range(count):
                task = leases.claim_task(session, worker_id, now, self.lease_s, learners=learners)
                if task is None:
                    if learners:
                        self.claimable_may_exist = False
                    break
                # At most one learner of a spread job per heartbeat: the learners of a job waiting
                # spread over the workers whose heartbeats come in, instead of all going to the first.
                learners = learners and task.policy_id is None
                assignment = self._assignment(session, task)
                if assignment is None:
                    unstartable = True
                    continue
                assigned.append(assignment)
                log.info("task %d (job %d) leased to %s under epoch %d", assignment.task_id, assignment.job_id,
                         worker_id, assignment.lease_epoch)
        for assignment in assigned:
            self.heartbeats.claimed(worker_id, (assignment.task_id, assignment.lease_epoch))
        if unstartable:  # failed for good, with its job: other leases may have ended with it
            self.leases_ended()
        return assigned

    def _assignment(self, session: Session, task: leases.ClaimedTask) -> TaskAssigned | None:
        """The assignment of a claimed task, its spec completed; None if it cannot run (then failed).
        Runs in the claim's transaction."""
        task_id, epoch, job_id, kind = task.id, task.lease_epoch, task.job_id, task.kind
        spec = jobs.task_spec(str(kind), task.spec)
        superseded: dict[str, int] = {}
        problem = None
        job_refs = task.job_spec.get("refs", {})
        try:
            if kind == TaskKind.EVALUATE:
                (_, a), (_, b) = jobs.evaluated_pair(task.job_spec, spec)
                spec = dataclasses.replace(spec, a_sha256=checkpoint_of(session, a), b_sha256=checkpoint_of(session, b))
            else:
                if "victim" in job_refs:
                    spec = dataclasses.replace(spec, victim_sha256=checkpoint_of(session, job_refs["victim"]))
                # A job's checkpoints are recorded only under the leases of its train task: its first
                # lease has none to resume from (and the burst of a cluster's first claims one query less).
                # A spread job's learner resumes from its own policy's newest version.
                resume, superseded = (
                    (None, {}) if epoch == 1 else _resume_point(session, job_id) if task.policy_id is None
                    else _learner_resume_point(session, task.policy_id))
                spec = dataclasses.replace(spec, resume=resume)
        except LookupError as error:
            problem = str(error.args[0])
        if problem is not None:
            # Retrying cannot make a checkpoint appear: the task fails for good, and its job with it.
            leases.fail_task(session, task_id, epoch, problem, retryable=False, now=self.clock())
            log.error("task %d of job %d cannot start: %s", task_id, job_id, problem)
            return None
        if epoch > 1:
            # A successor of a lost learner redoes the iterations after its resume point: their rows
            # are superseded now, so that curves and progress never count them twice.
            for policy_id in superseded or ([task.policy_id] if task.policy_id else _job_policy_ids(session, job_id)):
                leases.delete_metrics_after(session, policy_id, superseded.get(policy_id, 0))
        return TaskAssigned(task_id, epoch, job_id, str(kind), spec)


def _bad_ready(msg: Ready) -> str | None:
    """What is out of bounds in a Ready, or None."""
    if not MIN_PROCS <= msg.procs <= MAX_PROCS:
        return f"procs must be {MIN_PROCS} to {MAX_PROCS}, got {msg.procs}"
    if not MIN_CORES <= msg.cores <= MAX_CORES:
        return f"cores must be {MIN_CORES} to {MAX_CORES}, got {msg.cores}"
    for name, value, most in (("worker_id", msg.worker_id, MAX_WORKER_ID_CHARS),
                              ("hostname", msg.hostname, MAX_HOSTNAME_CHARS), ("device", msg.device, MAX_DEVICE_CHARS)):
        if not 1 <= len(value) <= most:
            return f"{name} must be 1 to {most} characters, got {len(value)}"
    return None


def _bad_heartbeat(msg: Heartbeat) -> str | None:
    """What is out of bounds in a Heartbeat, or None."""
    if not 1 <= len(msg.worker_id) <= MAX_WORKER_ID_CHARS:
        return f"worker_id must be 1 to {MAX_WORKER_ID_CHARS} characters, got {len(msg.worker_id)}"
    for name, held in (("leases", msg.leases), ("rollouts", msg.rollouts)):
        if len(held) > MAX_HEARTBEAT_LEASES:
            return f"{name} may list at most {MAX_HEARTBEAT_LEASES}, got {len(held)}"
        for task_id, epoch in held:
            if not (0 <= task_id <= MAX_ID and 0 <= epoch <= MAX_ID):
                return f"{name}: task ids and epochs must be 0 to {MAX_ID}, got ({task_id}, {epoch})"
    return None


# --- shared by the handlers of results under a lease -----------------------------------------------------


def held_task(session: Session, task_id: int, lease_epoch: int) -> Task | None:
    """The task if (task_id, lease_epoch) is its current lease. `leases` checks again when it writes;
    this check is what tells a stale lease apart from a result that changed nothing."""
    with leases.transaction(session):
        return session.scalars(select(Task).where(Task.id == task_id, Task.lease_epoch == lease_epoch,
                                                  Task.state == TaskState.LEASED)).one_or_none()


def stale_lease(task_id: int, lease_epoch: int) -> Error:
    """The answer to a message under a lease not held (logged: operators want to see them refused)."""
    # Late results of a lost lease are expected after a network cut.
    log.warning("task %d: refused a result under lease %d, which is no longer held", task_id, lease_epoch)
    return Error(ErrorCode.STALE_LEASE, f"task {task_id} is not leased under epoch {lease_epoch} (expired, "
                                        "re-leased, cancelled or finished); nothing was recorded")


def checkpoint_of(session: Session, ref: dict) -> str:
    """The checkpoint a resolved reference stands for now: its fixed hash, or its policy's latest."""
    if ref["sha256"] is not None:
        return ref["sha256"]
    latest = session.scalar(select(Policy.latest_checkpoint).where(Policy.id == ref["policy_id"]))
    if latest is None:
        raise LookupError(f"policy {ref['policy_id']} has no checkpoint to use")
    return latest


# The statements of the claim path, built once (`coordinator.leases`, "Statements").
_job_policies = select(Policy.id).where(Policy.job_id == bindparam("job_id"))
_RESUME_TIMESTEPS = (
    select(Checkpoint.timesteps)
    .where(Checkpoint.policy_id.in_(_job_policies))
    .group_by(Checkpoint.timesteps)
    .having(func.count(func.distinct(Checkpoint.policy_id))
            == select(func.count()).select_from(Policy).where(Policy.job_id == bindparam("job_id")).scalar_subquery())
    .order_by(Checkpoint.timesteps.desc())
    .limit(1)
)
_RESUME_CHECKPOINTS = (
    select(Checkpoint.policy_id, Checkpoint.sha256, Checkpoint.iteration)
    .where(Checkpoint.policy_id.in_(_job_policies), Checkpoint.timesteps == bindparam("timesteps"))
)


def _job_policy_ids(session: Session, job_id: int) -> list[str]:
    return list(session.scalars(select(Policy.id).where(Policy.job_id == job_id)).all())


def _learner_resume_point(session: Session, policy_id: str) -> tuple[dict[str, str] | None, dict[str, int]]:
    """({procedure policy id: sha256}, {policy id: iteration}) of a learner's policy's newest version;
    (None, {}) when it has none."""
    row = session.execute(select(Checkpoint.sha256, Checkpoint.iteration).where(Checkpoint.policy_id == policy_id)
                          .order_by(Checkpoint.timesteps.desc()).limit(1)).first()
    if row is None:
        return None, {}
    return {refs.slot_of(policy_id): row.sha256}, {policy_id: row.iteration}


def _resume_point(session: Session, job_id: int) -> tuple[dict[str, str] | None, dict[str, int]]:
    """({procedure policy id: sha256}, {policy id: iteration}) of the newest timesteps at which every
    policy of the job has a checkpoint; (None, {}) when there is no such set."""
    conn = session.connection()
    timesteps = conn.scalar(_RESUME_TIMESTEPS, {"job_id": job_id})
    if timesteps is None:
        return None, {}
    rows = conn.execute(_RESUME_CHECKPOINTS, {"job_id": job_id, "timesteps": timesteps}).all()
    return ({refs.slot_of(policy_id): sha256 for policy_id, sha256, _ in rows},
            {policy_id: iteration for policy_id, _, iteration in rows})
