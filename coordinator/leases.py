"""Leases on tasks, and the results recorded under them: the coordinator's state transitions.

Owns every change of a task's or job's state, the fenced writes of results (metrics,
checkpoints), and the heartbeats received but not yet written (`Heartbeats`). Each public function
is one transaction of the `Session` it is given, or a part of the transaction that its caller
began with `session.begin()` (`transaction`), so that the steps of one request commit together;
`Heartbeats.flush` (which `reap_expired` calls first) always commits a transaction of its own, so
that what it clears from memory is written. Every function takes the time as `now` (UTC epoch
seconds), so that tests and a restarted coordinator control the clock. No sockets:
`coordinator.server` calls these. Imports sqlalchemy, the standard library and
`coordinator.models` only; never torch, `envs` or zmq.

The lease rules
---------------
- A claim leases the top queued task (priority, then id) whose job is runnable: the job is queued or
  running and every job it depends on succeeded. It bumps `lease_epoch`, the fencing token, and
  counts an attempt. Concurrent claimers never get the same task: on SQLite every transaction
  starts with BEGIN IMMEDIATE (`coordinator.db`), so claims run one at a time; on PostgreSQL the
  candidate row is taken with FOR UPDATE SKIP LOCKED, so a second claimer skips to the next task.
- A lease is held while the task is `leased` under that epoch. Time alone does not end it:
  `reap_expired` does, when the lease's expiry or its worker's heartbeat timeout has passed. So
  the coordinator decides when time counts (a restarted coordinator can give workers a heartbeat
  timeout to reconnect before reaping), and the fencing token keeps a reaped lease's late results
  out: every result carries (task_id, lease_epoch) and one whose epoch is not the task's current
  leased epoch is discarded, changing nothing.
- Reaped tasks, and tasks failed retryably, go back to the queue until they used `max_attempts`
  claims without progress; then they fail, and with them their job. A lease under which a
  checkpoint was recorded made progress: its task's count starts again from zero, since the next
  lease resumes from that checkpoint. So a fault that repeats (a NaN loss, a crash before the
  first checkpoint) is bounded, while a long job survives any number of worker losses. A failed job takes its remaining tasks and the jobs that depend on it down
  with it; an experiment ends when all its children ended.

Heartbeats
----------
Every worker heartbeats every second, and a heartbeat changes only two times: the worker's
`last_heartbeat` and the `lease_expires_at` of the leases it renews. `Heartbeats` keeps the two
times in memory; `Heartbeats.flush` writes all that were received in one transaction, which the
coordinator runs about once a second. Both times matter only to the reaper, and `reap_expired`
flushes before it decides, so it never acts on a time older than the heartbeats received. A
coordinator killed between flushes loses the heartbeats of at most that last second. That is safe
because after a start the reaper waits one heartbeat timeout before its first pass
(`coordinator.server`): a live worker heartbeats again within that wait, its heartbeat renews its
leases to at least the start plus the lease time, and it is flushed before the first pass decides;
a worker silent for the whole wait is lost anyway.

What a heartbeat's reply needs, the leases the worker holds and its processes, `Heartbeats.record`
reads in one SELECT at the worker's first heartbeat and then keeps in memory too, so that a
heartbeat that claims nothing runs no SQL at all. The copy stays exact because the coordinator is
the database's only writer and tells `Heartbeats` of every change to a lease: `claimed` after a
claim commits, `ended` after a completion commits, `registered` after a registration (a new
worker holds nothing), and `forget` (one worker, or all) for the rare changes whose reach is wider
(a failure, a cancellation, a reap), after which the next heartbeat of each worker forgotten reads
the database again.

Statements
----------
The statements of the frequent transitions (a heartbeat, a claim, a completion, a flush) are built
once, below, as SQLAlchemy Core statements with bound parameters, and run on the session's
connection: building a statement and running it through the ORM costs several times what the
database takes to execute it, and the coordinator answers everyone from one thread. They compare
`tasks.state` with constants (`state_literal`), which SQLite plans once. Tasks and jobs are read as
rows (named tuples), never as ORM objects, so that no object in a session can go stale while a
statement changes its row. Metrics and checkpoint rows, written far less often, use the ORM.

The metrics rule
----------------
A metrics row is keyed by (policy_id, iteration). When a learner dies, the iterations it recorded
after its last checkpoint are trained again by its successor, which resumes from that checkpoint
under a newer epoch of the same task. A record for a (policy_id, iteration) that already exists
replaces the row only if the row came from an older epoch of the same task: the successor's row
supersedes the dead learner's, so nothing is counted twice. A record re-sent under the same lease,
or one colliding with another task's row, changes nothing and is not counted. The coordinator
also calls `delete_metrics_after` when it resumes a learner, so that curves and progress do not
show the dead learner's iterations while they are redone. Checkpoints follow the same rule per
(policy_id, timesteps).
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Any, ContextManager, Iterable, Sequence

from sqlalchemy import Connection, Row, bindparam, delete, exists, func, insert, or_, select, update
from sqlalchemy.orm import Session, SessionTransactionOrigin, aliased

from contract.protocol import MetricsRecord
from coordinator.models import (
    TERMINAL_JOB_STATES,
    Checkpoint,
    Job,
    JobDependency,
    JobKind,
    JobState,
    LeaseRecord,
    Metric,
    Policy,
    Task,
    TaskKind,
    TaskState,
    Worker,
    WorkerState,
    state_literal,
)

HEARTBEAT_TIMEOUT_S = 30.0
"""a worker with no heartbeat for this long is lost and its leases are taken back (seconds)"""



_LEASED = state_literal(TaskState.LEASED)
_QUEUED = state_literal(TaskState.QUEUED)
_SUCCEEDED = state_literal(TaskState.SUCCEEDED)


class UnknownWorker(LookupError):
    """A worker that never registered (or whose row is gone) asked for work."""


def transaction(session: Session) -> ContextManager[Any]:
    """The transaction a step on `session` runs in: the one its caller began with `session.begin()`,
    else one of its own, committed when the step ends."""
    current = session.get_transaction()
    if current is not None and current.origin is SessionTransactionOrigin.BEGIN:
        return contextlib.nullcontext()
    # An autobegun transaction is nobody's to commit: session.begin() refuses it, as it should.
    return session.begin()


@dataclasses.dataclass(frozen=True, slots=True)
class ClaimedTask:
    """A task as its claim leased it: what the worker is sent, and what completing its spec needs."""

    id: int
    job_id: int
    kind: TaskKind
    policy_id: str | None
    lease_epoch: int
    attempts: int
    """claims so far, this one included: more than 1 means a predecessor's work is resumed"""
    spec: dict[str, Any]
    job_spec: dict[str, Any]
    """the spec of the task's job, as submitted"""


@dataclasses.dataclass(frozen=True, slots=True)
class Completion:
    """A task just completed: its job, and the job's state afterwards."""

    job_id: int
    job_kind: JobKind
    job_state: JobState


@dataclasses.dataclass(frozen=True, slots=True)
class HeartbeatOutcome:
    """What a heartbeat tells its worker."""

    stale: list[tuple[int, int]]
    """the (task_id, lease_epoch) it reported and no longer holds: reaped, re-claimed, cancelled or finished"""
    free_procs: int
    """how many more tasks it has room for"""


# --- statements built once (module docstring: statements) -------------------------------------------

# SET (and the INSERT's columns) from the parameters given.
_UPDATE_WORKER = update(Worker).where(Worker.id == bindparam("worker_id"))
_INSERT_WORKER = insert(Worker)

_WORKER_AND_ITS_LEASES = (
    select(Worker.procs, Task.id.label("task_id"), Task.lease_epoch)
    .select_from(Worker)
    .outerjoin(Task, (Task.lease_owner == Worker.id) & (Task.state == _LEASED))
    .where(Worker.id == bindparam("worker_id"))
)

# Guarded by the time: Ready writes a worker's row at once, and a heartbeat still in memory from
# before it must not set last_heartbeat back.
_WRITE_HEARD_AT = (
    update(Worker)
    .where(Worker.id == bindparam("worker_id"), Worker.last_heartbeat < bindparam("heard_at"))
    .values(last_heartbeat=bindparam("heard_at"), state=WorkerState.ALIVE)
)

_WRITE_LEASE_EXPIRY = (
    update(Task)
    .where(Task.id == bindparam("task_id"), Task.lease_epoch == bindparam("epoch"), Task.state == _LEASED,
           Task.lease_owner == bindparam("worker_id"))
    .values(lease_expires_at=bindparam("expires_at"))
)


def _of_the_job(column):
    """A column of the task's job, for a RETURNING clause of an UPDATE of tasks."""
    # On SQLite, SQLAlchemy writes the names in RETURNING unqualified, this subquery's too:
    # "WHERE id = job_id", where `id` is the job's and `job_id`, which jobs lack, the task's.
    job = aliased(Job)
    return select(getattr(job, column.key)).where(job.id == Task.job_id).scalar_subquery()


def _claim_statement(of_kinds: bool, learners: bool = True):
    """UPDATE ... RETURNING that leases the top runnable queued task (module docstring: the lease rules)."""
    # The candidate query reads `tasks` under an alias: a plain `Task` inside the UPDATE's WHERE
    # would be correlated to the updated table instead of being scanned.
    candidate = aliased(Task)
    dependency = aliased(Job)
    blocked = exists().where(
        JobDependency.job_id == candidate.job_id,
        dependency.id == JobDependency.depends_on_job_id,
        dependency.state != JobState.SUCCEEDED,
    )
    other = aliased(Task)
    policy_busy = exists().where(other.policy_id == candidate.policy_id, other.state == _LEASED)
    # A task of no policy (NULL: every task today) never waits for one; saying so first spares
    # PostgreSQL the search, which with statistics older than the last burst of claims scans every
    # leased task for each candidate, a cost that grows with the number of leases.
    policy_free = candidate.policy_id.is_(None) | ~policy_busy
    top = (
        select(candidate.id)
        .join(Job, Job.id == candidate.job_id)
        .where(candidate.state == _QUEUED,
               Job.state.in_([state_literal(JobState.QUEUED), state_literal(JobState.RUNNING)]),
               ~blocked, policy_free)
        .order_by(candidate.priority.desc(), candidate.id)
        .limit(1)
        # PostgreSQL: lock the chosen row and let concurrent claimers skip it. SQLite renders
        # nothing here; BEGIN IMMEDIATE already serializes the claim.
        .with_for_update(of=candidate, skip_locked=True)
    )
    if of_kinds:
        top = top.where(candidate.kind.in_(bindparam("kinds", expanding=True)))
    if not learners:
        top = top.where(candidate.policy_id.is_(None))
    registered = exists().where(Worker.id == bindparam("worker_id"))
    return (
        update(Task)
        # An unknown worker claims nothing (instead of violating the lease_owner foreign key).
        .where(Task.id == top.scalar_subquery(), registered)
        .values(state=TaskState.LEASED, lease_owner=bindparam("worker_id"), lease_epoch=Task.lease_epoch + 1,
                lease_expires_at=bindparam("expires_at"), attempts=Task.attempts + 1)
        # In the order of ClaimedTask's fields.
        .returning(Task.id, Task.job_id, Task.kind, Task.policy_id, Task.lease_epoch, Task.attempts, Task.spec,
                   _of_the_job(Job.spec))
    )


_CLAIM = _claim_statement(of_kinds=False)
_CLAIM_OF_KINDS = _claim_statement(of_kinds=True)
_CLAIM_NO_LEARNERS = _claim_statement(of_kinds=False, learners=False)

_parent = aliased(Job)
# The job, and the experiment it belongs to, start with their first claimed task.
_START_JOB = (
    update(Job)
    .where(Job.state == JobState.QUEUED,
           or_(Job.id == bindparam("job_id"),
               Job.id == select(_parent.parent_id).where(_parent.id == bindparam("job_id")).scalar_subquery()))
    .values(state=JobState.RUNNING, started_at=bindparam("now"))
)

_RECORD_LEASE = insert(LeaseRecord)
"""the lease's row in the history (`coordinator.models.LeaseRecord`), in the claim's transaction"""

_LEASED_TASK_COLUMNS = (Task.id, Task.job_id, Task.kind, Task.policy_id, Task.attempts, Task.max_attempts,
                        Task.lease_owner, Task.lease_epoch, Task.lease_expires_at)
"""what ending a lease needs to know of its task"""

_HELD_TASK = (
    select(*_LEASED_TASK_COLUMNS)
    .where(Task.id == bindparam("task_id"), Task.lease_epoch == bindparam("epoch"), Task.state == _LEASED)
    .with_for_update()
)

_COMPLETE_TASK = (
    update(Task)
    .where(Task.id == bindparam("task_id"), Task.lease_epoch == bindparam("epoch"), Task.state == _LEASED)
    .values(state=TaskState.SUCCEEDED, result=bindparam("task_result"), finished_at=bindparam("now"),
            lease_expires_at=None)
    .returning(Task.job_id, _of_the_job(Job.kind).label("job_kind"))
)

# A job succeeds with its last task.
_SUCCEED_JOB_WHEN_DONE = (
    update(Job)
    .where(Job.id == bindparam("job_id"),
           ~exists().where(Task.job_id == bindparam("job_id"), Task.state != _SUCCEEDED))
    .values(state=JobState.SUCCEEDED, error=None, finished_at=bindparam("now"))
    .returning(Job.parent_id)
)

_END_JOB = (
    update(Job)
    .where(Job.id == bindparam("job_id"))
    .values(state=bindparam("new_state"), error=bindparam("job_error"), finished_at=bindparam("now"))
    .returning(Job.parent_id)
)


# --- workers and heartbeats ----------------------------------------------------------------------


class NotYourWorker(LookupError):
    """A worker id that another client key registered (`workers.key_name`); `key_name` is that key's."""

    def __init__(self, worker_id: str, key_name: str):
        super().__init__(f"worker {worker_id!r} is registered by key {key_name!r}")
        self.key_name = key_name


_WORKER_KEY = select(Worker.key_name).where(Worker.id == bindparam("worker_id"))


def register_worker(session: Session, worker_id: str, hostname: str, cores: int, device: str, procs: int,
                    now: float, key_name: str | None = None) -> bool:
    """Record a worker's resources and mark it alive; a worker registering again updates its row.
    True if the worker is new (so it holds no lease).

    `key_name`, the client key registering it, binds the worker to that key: a worker registered by
    another key raises `NotYourWorker`, changing nothing; one registered without a key (NULL) is
    bound to this one. None (no key: --insecure) binds nothing and checks nothing.

    Leases it held before are not touched: a restarted worker's old leases are never renewed and
    expire, while one that only reconnected renews them with its next heartbeat.
    """
    values = {"hostname": hostname, "cores": cores, "device": device, "procs": procs, "last_heartbeat": now,
              "state": WorkerState.ALIVE}
    with transaction(session):
        conn = session.connection()
        if key_name is not None:
            bound = conn.execute(_WORKER_KEY, {"worker_id": worker_id}).one_or_none()
            if bound is not None and bound.key_name not in (None, key_name):
                raise NotYourWorker(worker_id, bound.key_name)
            values["key_name"] = key_name
        if conn.execute(_UPDATE_WORKER, {"worker_id": worker_id, **values}).rowcount:
            return False
        conn.execute(_INSERT_WORKER, {"id": worker_id, "registered_at": now, **values})
        return True


def worker_key(session: Session, worker_id: str) -> tuple[bool, str | None]:
    """(whether the worker is registered, the key that registered it or None)."""
    with transaction(session):
        row = session.connection().execute(_WORKER_KEY, {"worker_id": worker_id}).one_or_none()
    return (False, None) if row is None else (True, row.key_name)


_LEASE_OWNER = select(Task.lease_owner, Worker.key_name).join(Worker, Worker.id == Task.lease_owner).where(
    Task.id == bindparam("task_id"), Task.lease_epoch == bindparam("epoch"), Task.state == _LEASED)


def lease_owner(session: Session, task_id: int, lease_epoch: int) -> tuple[str, str | None] | None:
    """(worker id, its key name) of the worker holding the lease; None if the lease is not held."""
    with transaction(session):
        row = session.connection().execute(_LEASE_OWNER, {"task_id": task_id, "epoch": lease_epoch}).one_or_none()
    return None if row is None else (row.lease_owner, row.key_name)


class Heartbeats:
    """Heartbeats received and not yet written, and each worker's leases (module docstring: heartbeats)."""

    def __init__(self) -> None:
        self._heard_at: dict[str, float] = {}
        """worker id -> the time of its latest heartbeat"""
        self._lease_expiry: dict[tuple[int, int], tuple[str, float]] = {}
        """(task_id, lease_epoch) -> (the worker that renewed it, its new expiry)"""
        self._workers: dict[str, tuple[int, set[tuple[int, int]]]] = {}
        """worker id -> (its processes, the (task_id, lease_epoch) it holds), as in the database"""
        self._holders: dict[tuple[int, int], str] = {}
        """(task_id, lease_epoch) -> the worker in `_workers` that holds it"""

    def __len__(self) -> int:
        """How many rows the next flush writes."""
        return len(self._heard_at) + len(self._lease_expiry)

    def record(self, session: Session, worker_id: str, leases: Iterable[tuple[int, int]], now: float,
               lease_s: float) -> HeartbeatOutcome:
        """A heartbeat: the worker is alive, and the leases it reports and still holds last until
        `now + lease_s`. Written at the next flush; raises `UnknownWorker` for a worker that never
        registered. Reads the database only for a worker not known in memory."""
        known = self._workers.get(worker_id)
        if known is None:
            with transaction(session):
                rows = session.connection().execute(_WORKER_AND_ITS_LEASES, {"worker_id": worker_id}).all()
            if not rows:
                raise UnknownWorker(f"worker {worker_id!r} is not registered; register it before heartbeating")
            known = self._workers[worker_id] = (rows[0].procs, set())
            for row in rows:
                if row.task_id is not None:
                    self.claimed(worker_id, (row.task_id, row.lease_epoch))
        procs, held = known
        reported = list(leases)
        stale = []
        for lease in reported:
            if lease in held:
                self._lease_expiry[lease] = (worker_id, now + lease_s)
            else:
                stale.append(lease)
        self._heard_at[worker_id] = now
        # A task that has just reported its end still fills a slot until the worker reaps its
        # process, and the worker still lists its lease; a lease whose assignment never reached
        # the worker fills one until it expires: count what either side says is busy.
        busy = max(len(held), len(reported))
        return HeartbeatOutcome(stale, max(0, procs - busy))

    def registered(self, worker_id: str, procs: int, new: bool) -> None:
        """`worker_id` (re)registered with `procs` processes (its registration committed); `new`: it holds no lease."""
        self.forget(worker_id)
        if new:  # else its leases are read at its next heartbeat
            self._workers[worker_id] = (procs, set())

    def claimed(self, worker_id: str, lease: tuple[int, int]) -> None:
        """`worker_id` now holds `lease` (its claim committed)."""
        known = self._workers.get(worker_id)
        if known is not None:  # else its next heartbeat reads it
            known[1].add(lease)
            self._holders[lease] = worker_id

    def holder(self, lease: tuple[int, int]) -> str | None:
        """The worker known in memory to hold `lease`; None when not known here (ask the database)."""
        return self._holders.get(lease)

    def ended(self, lease: tuple[int, int]) -> None:
        """`lease` is held no more (its task's completion committed)."""
        worker_id = self._holders.pop(lease, None)
        if worker_id is not None:
            self._workers[worker_id][1].discard(lease)

    def forget(self, worker_id: str | None = None) -> None:
        """Drop what is kept of `worker_id`'s leases, or of every worker's: read again at its next heartbeat."""
        if worker_id is None:
            self._workers.clear()
            self._holders.clear()
            return
        _, held = self._workers.pop(worker_id, (0, set()))
        for lease in held:
            del self._holders[lease]

    def flush(self, session: Session) -> None:
        """Write every heartbeat received since the last flush, in a transaction of its own (the
        session must not be in one)."""
        if not len(self):
            return
        with session.begin():
            conn = session.connection()
            if self._heard_at:
                conn.execute(_WRITE_HEARD_AT, [{"worker_id": worker_id, "heard_at": heard_at}
                                               for worker_id, heard_at in self._heard_at.items()])
            if self._lease_expiry:
                # Changes nothing for a lease that ended since it was renewed: the epoch or the state differs.
                conn.execute(_WRITE_LEASE_EXPIRY, [
                    {"task_id": task_id, "epoch": epoch, "worker_id": worker_id, "expires_at": expires_at}
                    for (task_id, epoch), (worker_id, expires_at) in self._lease_expiry.items()])
        self._heard_at.clear()
        self._lease_expiry.clear()


# --- claiming -----------------------------------------------------------------------------------


def claim_task(session: Session, worker_id: str, now: float, lease_s: float,
               kinds: Sequence[TaskKind] | None = None, learners: bool = True) -> ClaimedTask | None:
    """Lease the top runnable queued task to `worker_id` until `now + lease_s`; None when there is none.

    `kinds` restricts the claim to those task kinds (a worker without room for a learner asks for
    evaluations only); `learners=False` to tasks of no policy (not a spread job's learners). Raises
    `UnknownWorker` for a worker that has not registered.
    """
    if kinds is not None and not learners:
        raise ValueError("a claim restricted to kinds takes learners too (no statement is built for both)")
    params: dict[str, Any] = {"worker_id": worker_id, "expires_at": now + lease_s}
    if kinds is not None:
        params["kinds"] = list(kinds)
    statement = _CLAIM_OF_KINDS if kinds is not None else _CLAIM if learners else _CLAIM_NO_LEARNERS
    with transaction(session):
        conn = session.connection()
        row = conn.execute(statement, params).one_or_none()
        if row is None:
            if not conn.scalar(select(exists().where(Worker.id == worker_id))):
                raise UnknownWorker(f"worker {worker_id!r} is not registered; register it before claiming work")
            return None
        task = ClaimedTask(*row)
        conn.execute(_START_JOB, {"job_id": task.job_id, "now": now})
        conn.execute(_RECORD_LEASE, {"task_id": task.id, "lease_epoch": task.lease_epoch, "worker_id": worker_id,
                                     "claimed_at": now})
    return task


# --- ending tasks -------------------------------------------------------------------------------


def complete_task(session: Session, task_id: int, lease_epoch: int, result: dict[str, Any] | None,
                  now: float) -> Completion | None:
    """Mark a task succeeded with the worker's `result`, and its job too if that was its last task;
    None, changing nothing, if the lease is not held."""
    with transaction(session):
        conn = session.connection()
        task = conn.execute(_COMPLETE_TASK, {"task_id": task_id, "epoch": lease_epoch, "task_result": result,
                                             "now": now}).one_or_none()
        if task is None:
            return None
        job = conn.execute(_SUCCEED_JOB_WHEN_DONE, {"job_id": task.job_id, "now": now}).one_or_none()
        if job is None:
            return Completion(task.job_id, task.job_kind, conn.scalar(select(Job.state).where(Job.id == task.job_id)))
        _carry_job_end(conn, task.job_id, job.parent_id, JobState.SUCCEEDED, now)
        return Completion(task.job_id, task.job_kind, JobState.SUCCEEDED)


def fail_task(session: Session, task_id: int, lease_epoch: int, error: str, retryable: bool,
              now: float) -> TaskState | None:
    """Record a task's failure: requeued if retryable and attempts remain, else failed with its job.

    Returns the task's new state, or None, changing nothing, if the lease is not held.
    """
    with transaction(session):
        conn = session.connection()
        task = _held_task(conn, task_id, lease_epoch)
        if task is None:
            return None
        return _release(conn, task, error, requeue=retryable, now=now)


def reap_expired(session: Session, heartbeats: Heartbeats, now: float,
                 heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S) -> list[int]:
    """Take back expired leases: workers silent for `heartbeat_timeout_s` become lost, and every task
    whose lease ran out or whose worker is lost is requeued, or failed once out of attempts.

    The `heartbeats` received are written first, so that nothing is decided on older times.
    Returns the ids of the tasks taken back.
    """
    heartbeats.flush(session)
    with transaction(session):
        conn = session.connection()
        conn.execute(
            update(Worker)
            .where(Worker.state == WorkerState.ALIVE, Worker.last_heartbeat < now - heartbeat_timeout_s)
            .values(state=WorkerState.LOST)
        )
        lost_workers = select(Worker.id).where(Worker.state == WorkerState.LOST)
        expired = conn.execute(
            select(*_LEASED_TASK_COLUMNS)
            .where(Task.state == _LEASED, or_(Task.lease_expires_at < now, Task.lease_owner.in_(lost_workers)))
            .order_by(Task.id)
            .with_for_update(skip_locked=True)
        ).all()
        reaped = []
        for task in expired:
            why = ("its lease expired" if task.lease_expires_at < now
                   else f"no heartbeat for {heartbeat_timeout_s:g} s")
            if _release(conn, task, f"lease lost: worker {task.lease_owner!r} held it and {why}", requeue=True,
                        now=now) is not None:
                reaped.append(task.id)
        return reaped


def cancel_job(session: Session, job_id: int, now: float) -> bool:
    """Cancel a job, its open tasks and (an experiment) its unfinished children; False if it already ended.

    Set-based, so that the statements do not grow with the children (an experiment of
    `jobs.MAX_EXPERIMENT_JOBS`): one UPDATE cancels the job and its unfinished children, one their
    open tasks (leased ones show up as stale at the next heartbeat). The rest is `_carry_job_end`'s
    rule, applied to the whole set: a job outside it that depends on one of them fails
    ("job N, which it depends on, cancelled"), with all that failure carries, and the job's parent
    ends once all its children did. A sibling of the set that depends on another (an attack on its
    experiment's victim) is in the set: it ends cancelled, as it did when the jobs were ended one by
    one (failed by its victim, then cancelled).
    """
    with transaction(session):
        conn = session.connection()
        row = conn.execute(select(Job.state, Job.parent_id).where(Job.id == job_id)).one_or_none()
        if row is None or row.state in TERMINAL_JOB_STATES:
            return False
        ended = [job_id, *conn.scalars(
            select(Job.id).where(Job.parent_id == job_id, Job.state.not_in(TERMINAL_JOB_STATES)).order_by(Job.id))]
        ids = bindparam("ids", ended, expanding=True)
        conn.execute(update(Job).where(Job.id.in_(ids))
                     .values(state=JobState.CANCELLED, error=None, finished_at=now))
        conn.execute(
            update(Task)
            .where(Task.job_id.in_(ids), Task.state.in_([TaskState.QUEUED, TaskState.LEASED]))
            .values(state=TaskState.CANCELLED, finished_at=now, lease_expires_at=None)
        )
        # Jobs outside the set waiting for one in it would wait forever (every job in it is ended now).
        # In the order in which ending the jobs one by one reached them: by the job depended on, then by id.
        dependents = conn.execute(
            select(Job.id, JobDependency.depends_on_job_id)
            .join(JobDependency, JobDependency.job_id == Job.id)
            .where(JobDependency.depends_on_job_id.in_(ids), Job.state.not_in(TERMINAL_JOB_STATES))
            .order_by(JobDependency.depends_on_job_id, Job.id)
        ).all()
        waiting: dict[int, list[int]] = {}
        for dependent, depended_on in dependents:
            waiting.setdefault(depended_on, []).append(dependent)
        for depended_on, group in waiting.items():
            # Those that the ends carried so far left open (a job outside the set waiting for two in it fails once).
            for dependent in conn.scalars(select(Job.id).where(Job.id.in_(group), Job.state.not_in(TERMINAL_JOB_STATES))
                                          .order_by(Job.id)):
                _end_job(conn, dependent, JobState.FAILED,
                         f"job {depended_on}, which it depends on, {JobState.CANCELLED}", now)
        # The children's parent is the job itself, ended; the job's own parent may end with it.
        _carry_job_end_to_parent(conn, row.parent_id, now)
    return True


_CHECKPOINTED_UNDER = select(
    exists().where(Checkpoint.task_id == bindparam("task_id"), Checkpoint.lease_epoch == bindparam("epoch")))


def _held_task(conn: Connection, task_id: int, lease_epoch: int) -> Row | None:
    """The task's row if it is leased under `lease_epoch` (row-locked on PostgreSQL), else None."""
    return conn.execute(_HELD_TASK, {"task_id": task_id, "epoch": lease_epoch}).one_or_none()


def _release(conn: Connection, task: Row, error: str, requeue: bool, now: float) -> TaskState | None:
    """End a lease that did not complete: back to the queue while attempts remain, else fail task and job.

    Returns the task's new state, or None if it is no longer leased (a sibling failing for good
    just ended its job, and with it this task).
    """
    values: dict[str, Any] = {"state": TaskState.QUEUED, "last_error": error, "lease_expires_at": None}
    if requeue and conn.scalar(_CHECKPOINTED_UNDER, {"task_id": task.id, "epoch": task.lease_epoch}):
        # The lease moved the task forward, so the next lease resumes later: the attempt was not
        # wasted. Without this, a job longer than `max_attempts` worker losses could never finish.
        values["attempts"] = 0
    elif not (requeue and task.attempts < task.max_attempts):
        values.update(state=TaskState.FAILED, finished_at=now)
    released = conn.execute(update(Task).where(Task.id == task.id, Task.state == _LEASED).values(**values))
    if released.rowcount == 0:
        return None
    if values["state"] == TaskState.FAILED:
        what = f"{task.kind} task {task.id}" + (f" of policy {task.policy_id}" if task.policy_id else "")
        _end_job(conn, task.job_id, JobState.FAILED, f"{what} failed after {task.attempts} attempt(s): {error}", now)
    return values["state"]


def _end_job(conn: Connection, job_id: int, state: JobState, error: str | None, now: float) -> None:
    """Put a job in a terminal state and carry the consequences to its tasks, dependents and parent."""
    parent_id = conn.scalar(_END_JOB, {"job_id": job_id, "new_state": state, "job_error": error, "now": now})
    _carry_job_end(conn, job_id, parent_id, state, now)


def _carry_job_end(conn: Connection, job_id: int, parent_id: int | None, state: JobState, now: float) -> None:
    """Carry a job's end in `state` to its tasks, the jobs that depend on it and its parent."""
    if state != JobState.SUCCEEDED:
        # Its open tasks can no longer be useful; leased ones show up as stale at the next heartbeat.
        # (A job succeeds only once all its tasks did: then none is open.)
        conn.execute(
            update(Task)
            .where(Task.job_id == job_id, Task.state.in_([TaskState.QUEUED, TaskState.LEASED]))
            .values(state=TaskState.CANCELLED, finished_at=now, lease_expires_at=None)
        )
        # A job waiting for this one would wait forever.
        dependents = conn.scalars(
            select(Job.id)
            .join(JobDependency, JobDependency.job_id == Job.id)
            .where(JobDependency.depends_on_job_id == job_id, Job.state.not_in(TERMINAL_JOB_STATES))
            .order_by(Job.id)
        ).all()
        for dependent in dependents:
            _end_job(conn, dependent, JobState.FAILED, f"job {job_id}, which it depends on, {state}", now)
    _carry_job_end_to_parent(conn, parent_id, now)


def _carry_job_end_to_parent(conn: Connection, parent_id: int | None, now: float) -> None:
    """A child of `parent_id` just ended: end the parent too once all its children ended (succeeded
    if they all succeeded, else failed, naming those that did not)."""
    if parent_id is None or conn.scalar(select(Job.state).where(Job.id == parent_id)) in TERMINAL_JOB_STATES:
        return
    children = conn.execute(select(Job.id, Job.state).where(Job.parent_id == parent_id).order_by(Job.id)).all()
    if all(child_state in TERMINAL_JOB_STATES for _, child_state in children):
        unsuccessful = [f"{child_id} {child_state}" for child_id, child_state in children
                        if child_state != JobState.SUCCEEDED]
        if unsuccessful:
            _end_job(conn, parent_id, JobState.FAILED, f"child jobs did not succeed: {', '.join(unsuccessful)}", now)
        else:
            _end_job(conn, parent_id, JobState.SUCCEEDED, None, now)


# --- results ------------------------------------------------------------------------------------


def record_metrics(session: Session, task_id: int, lease_epoch: int, records: Iterable[MetricsRecord],
                   now: float) -> int:
    """Store metrics records produced under a lease, each named by its database policy id.

    Returns how many rows were written: 0 for a lease not held; records already stored under this
    lease are not counted again (module docstring: the metrics rule). Raises ValueError, writing
    nothing, for a record that is malformed or names a policy the task does not train.
    """
    with transaction(session):
        task = _held_task(session.connection(), task_id, lease_epoch)
        if task is None:
            return 0
        written = 0
        policy_ids = set()
        for record in records:
            values = dataclasses.asdict(record)
            check_policy(session, task, values["policy_id"])
            policy_ids.add(values["policy_id"])
            row = session.get(Metric, (values["policy_id"], values["iteration"]), populate_existing=True)
            if row is None:
                row = Metric(policy_id=values["policy_id"], iteration=values["iteration"])
                session.add(row)
            elif row.task_id != task.id or row.lease_epoch >= lease_epoch:
                continue
            for key, value in values.items():
                setattr(row, key, value)
            row.job_id, row.task_id, row.lease_epoch, row.recorded_at = task.job_id, task.id, lease_epoch, now
            written += 1
        _update_progress(session, task.job_id, policy_ids)
    return written


def check_policy(session: Session, task: Row, policy_id: str) -> None:
    """A task writes results only for the policy it trains (or, training none, for its job's policies)."""
    if task.policy_id is not None:
        ok = policy_id == task.policy_id
    else:
        ok = session.scalar(select(Policy.job_id).where(Policy.id == policy_id)) == task.job_id
    if not ok:
        raise ValueError(f"task {task.id} does not train policy {policy_id!r}")


def _update_progress(session: Session, job_id: int, policy_ids: Iterable[str]) -> None:
    """Recompute the policies' timesteps from their metrics, and the job's timesteps_done from its policies."""
    for policy_id in policy_ids:
        latest = select(func.coalesce(func.max(Metric.timesteps), 0)).where(Metric.policy_id == policy_id)
        session.execute(update(Policy).where(Policy.id == policy_id).values(timesteps=latest.scalar_subquery())
                        .execution_options(synchronize_session="fetch"))
    slowest = select(func.coalesce(func.min(Policy.timesteps), 0)).where(Policy.job_id == job_id)
    session.execute(update(Job).where(Job.id == job_id).values(timesteps_done=slowest.scalar_subquery())
                    .execution_options(synchronize_session="fetch"))


def delete_metrics_after(session: Session, policy_id: str, iteration: int) -> int:
    """Delete a policy's metrics rows past `iteration` (its resume checkpoint's); returns how many."""
    with transaction(session):
        deleted = session.execute(
            delete(Metric).where(Metric.policy_id == policy_id, Metric.iteration > iteration)
            .execution_options(synchronize_session="fetch")
        ).rowcount
        job_id = session.scalar(select(Policy.job_id).where(Policy.id == policy_id))
        if job_id is not None:
            _update_progress(session, job_id, [policy_id])
    return deleted


def record_checkpoint(session: Session, task_id: int, lease_epoch: int, *, sha256: str, policy_id: str,
                      timesteps: int, iteration: int, size_bytes: int, metadata: dict[str, Any],
                      now: float) -> bool:
    """Record a checkpoint blob already in the store, produced under a lease; it becomes the policy's
    latest if it has the most timesteps.

    True if the checkpoint is recorded (now or by an earlier call with the same blob); False,
    changing nothing, for a lease not held or a (policy_id, timesteps) already taken by another
    blob that this one may not replace (module docstring). Raises ValueError for a policy the task
    does not train.
    """
    with transaction(session):
        task = _held_task(session.connection(), task_id, lease_epoch)
        if task is None:
            return False
        check_policy(session, task, policy_id)
        same_blob = session.get(Checkpoint, sha256, populate_existing=True)
        if same_blob is not None:
            # Content-addressed: the same bytes are the same checkpoint (a re-sent upload).
            return same_blob.policy_id == policy_id and same_blob.timesteps == timesteps
        same_slot = session.scalars(
            select(Checkpoint).where(Checkpoint.policy_id == policy_id, Checkpoint.timesteps == timesteps)
        ).one_or_none()
        if same_slot is not None:
            if same_slot.task_id != task.id or same_slot.lease_epoch >= lease_epoch:
                return False
            session.delete(same_slot)
            session.flush()
        session.add(Checkpoint(sha256=sha256, policy_id=policy_id, timesteps=timesteps, iteration=iteration,
                               size_bytes=size_bytes, meta=metadata, created_at=now, task_id=task.id,
                               lease_epoch=lease_epoch))
        session.flush()
        latest = (select(Checkpoint.sha256).where(Checkpoint.policy_id == policy_id)
                  .order_by(Checkpoint.timesteps.desc()).limit(1))
        session.execute(update(Policy).where(Policy.id == policy_id)
                        .values(latest_checkpoint=latest.scalar_subquery())
                        .execution_options(synchronize_session="fetch"))
    return True
