"""Leases on tasks, and the results recorded under them: the coordinator's state transitions.

Owns every change of a task's or job's state and the fenced writes of results (metrics,
checkpoints). Each public function is one transaction of the `Session` it is given (which must not
be in a transaction already) and takes the time as `now` (UTC epoch seconds), so that tests and a
restarted coordinator control the clock. No sockets: `coordinator.server` calls these. Imports
sqlalchemy, the standard library and `coordinator.models` only; never torch, `envs` or zmq.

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
- Reaped tasks go back to the queue until they used `max_attempts` claims; then they fail, and
  with them their job. A failed job takes its remaining tasks and the jobs that depend on it down
  with it; an experiment ends when all its children ended.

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

import math
from typing import Any, Iterable, Sequence

from sqlalchemy import delete, exists, func, or_, select, update
from sqlalchemy.orm import Session, aliased

from coordinator.models import (
    TERMINAL_JOB_STATES,
    Checkpoint,
    Job,
    JobDependency,
    JobState,
    Metric,
    Policy,
    Task,
    TaskKind,
    TaskState,
    Worker,
    WorkerState,
)

HEARTBEAT_TIMEOUT_S = 30.0
"""a worker with no heartbeat for this long is lost and its leases are taken back (seconds)"""

_METRIC_FLOATS = ("episode_return_mean", "episode_length_mean", "opponent_return_mean", "pg_loss", "v_loss",
                  "entropy", "approx_kl", "clipfrac", "explained_variance", "kl_coef", "steps_per_s",
                  "rollout_s", "learn_s")
"""the optional float fields of a metrics record (`worker.training.update`) that are stored; other keys are ignored"""


class UnknownWorker(LookupError):
    """A worker that never registered (or whose row is gone) asked for work."""


# --- workers ------------------------------------------------------------------------------------


def register_worker(session: Session, worker_id: str, hostname: str, cores: int, device: str, procs: int,
                    now: float) -> Worker:
    """Record a worker's resources and mark it alive; a worker registering again updates its row.

    Leases it held before are not touched: a restarted worker's old leases are never renewed and
    expire, while one that only reconnected renews them with its next heartbeat.
    """
    with session.begin():
        worker = session.get(Worker, worker_id, populate_existing=True)
        if worker is None:
            worker = Worker(id=worker_id, registered_at=now)
            session.add(worker)
        worker.hostname, worker.cores, worker.device, worker.procs = hostname, cores, device, procs
        worker.last_heartbeat, worker.state = now, WorkerState.ALIVE
    return worker


def renew_leases(session: Session, worker_id: str, leases: Iterable[tuple[int, int]], now: float,
                 lease_s: float) -> list[tuple[int, int]]:
    """A heartbeat: mark the worker alive and extend the leases it still holds to `now + lease_s`.

    Returns the (task_id, lease_epoch) pairs it no longer holds (reaped, re-claimed by another
    worker, cancelled, finished): the worker must stop that work and drop its results. An unknown
    worker holds nothing.
    """
    stale = []
    with session.begin():
        _touch_worker(session, worker_id, now)
        for task_id, lease_epoch in leases:
            renewed = session.execute(
                update(Task)
                .where(Task.id == task_id, Task.lease_epoch == lease_epoch, Task.state == TaskState.LEASED,
                       Task.lease_owner == worker_id)
                .values(lease_expires_at=now + lease_s)
                .execution_options(synchronize_session="fetch")
            )
            if renewed.rowcount == 0:
                stale.append((task_id, lease_epoch))
    return stale


def _touch_worker(session: Session, worker_id: str, now: float) -> bool:
    """Any message from a worker counts as a heartbeat (as in the zguide's Paranoid Pirate)."""
    touched = session.execute(
        update(Worker).where(Worker.id == worker_id).values(last_heartbeat=now, state=WorkerState.ALIVE)
        .execution_options(synchronize_session="fetch")
    )
    return touched.rowcount == 1


# --- claiming -----------------------------------------------------------------------------------


def claim_task(session: Session, worker_id: str, now: float, lease_s: float,
               kinds: Sequence[TaskKind] | None = None) -> Task | None:
    """Lease the top runnable queued task to `worker_id` until `now + lease_s`; None when there is none.

    `kinds` restricts the claim to those task kinds (a worker without room for a learner asks for
    evaluations only). Raises `UnknownWorker` for a worker that has not registered. The task stays
    attached to the session, so later calls on it refresh its attributes: read what the reply
    needs (id, lease_epoch, spec) before making them.
    """
    with session.begin():
        if not _touch_worker(session, worker_id, now):
            raise UnknownWorker(f"worker {worker_id!r} is not registered; register it before claiming work")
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
        policy_busy = exists().where(other.policy_id == candidate.policy_id, other.state == TaskState.LEASED)
        top = (
            select(candidate.id)
            .join(Job, Job.id == candidate.job_id)
            .where(candidate.state == TaskState.QUEUED, Job.state.in_([JobState.QUEUED, JobState.RUNNING]),
                   ~blocked, ~policy_busy)
            .order_by(candidate.priority.desc(), candidate.id)
            .limit(1)
            # PostgreSQL: lock the chosen row and let concurrent claimers skip it. SQLite renders
            # nothing here; BEGIN IMMEDIATE already serializes the claim.
            .with_for_update(of=candidate, skip_locked=True)
        )
        if kinds is not None:
            top = top.where(candidate.kind.in_(list(kinds)))
        task = session.scalars(
            update(Task)
            .where(Task.id == top.scalar_subquery())
            .values(state=TaskState.LEASED, lease_owner=worker_id, lease_epoch=Task.lease_epoch + 1,
                    lease_expires_at=now + lease_s, attempts=Task.attempts + 1)
            .returning(Task)
            .execution_options(populate_existing=True)
        ).one_or_none()
        if task is None:
            return None
        # The job, and the experiment it belongs to, start with their first claimed task.
        job = session.get(Job, task.job_id, populate_existing=True)
        parent = session.get(Job, job.parent_id, populate_existing=True) if job.parent_id is not None else None
        for started in (job, parent):
            if started is not None and started.state == JobState.QUEUED:
                started.state, started.started_at = JobState.RUNNING, now
    return task


# --- ending tasks -------------------------------------------------------------------------------


def complete_task(session: Session, task_id: int, lease_epoch: int, result: dict[str, Any] | None,
                  now: float) -> bool:
    """Mark a task succeeded with the worker's `result`; False, changing nothing, if the lease is not held."""
    with session.begin():
        task = _held_task(session, task_id, lease_epoch)
        if task is None:
            return False
        task.state, task.result, task.finished_at, task.lease_expires_at = TaskState.SUCCEEDED, result, now, None
        session.flush()
        unfinished = session.scalar(
            select(func.count()).select_from(Task).where(Task.job_id == task.job_id, Task.state != TaskState.SUCCEEDED)
        )
        if unfinished == 0:
            _end_job(session, session.get(Job, task.job_id, populate_existing=True), JobState.SUCCEEDED, None, now)
    return True


def fail_task(session: Session, task_id: int, lease_epoch: int, error: str, retryable: bool,
              now: float) -> TaskState | None:
    """Record a task's failure: requeued if retryable and attempts remain, else failed with its job.

    Returns the task's new state, or None, changing nothing, if the lease is not held.
    """
    with session.begin():
        task = _held_task(session, task_id, lease_epoch)
        if task is None:
            return None
        _release(session, task, error, requeue=retryable, now=now)
        return task.state


def reap_expired(session: Session, now: float, heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S) -> list[int]:
    """Take back expired leases: workers silent for `heartbeat_timeout_s` become lost, and every task
    whose lease ran out or whose worker is lost is requeued, or failed once out of attempts.

    Returns the ids of the tasks taken back.
    """
    with session.begin():
        session.execute(
            update(Worker)
            .where(Worker.state == WorkerState.ALIVE, Worker.last_heartbeat < now - heartbeat_timeout_s)
            .values(state=WorkerState.LOST)
            .execution_options(synchronize_session="fetch")
        )
        lost_workers = select(Worker.id).where(Worker.state == WorkerState.LOST)
        expired = session.scalars(
            select(Task)
            .where(Task.state == TaskState.LEASED,
                   or_(Task.lease_expires_at < now, Task.lease_owner.in_(lost_workers)))
            .order_by(Task.id)
            .with_for_update(skip_locked=True)
            .execution_options(populate_existing=True)
        ).all()
        for task in expired:
            why = ("its lease expired" if task.lease_expires_at < now
                   else f"no heartbeat for {heartbeat_timeout_s:g} s")
            _release(session, task, f"lease lost: worker {task.lease_owner!r} held it and {why}", requeue=True, now=now)
        return [task.id for task in expired]


def cancel_job(session: Session, job_id: int, now: float) -> bool:
    """Cancel a job, its open tasks and (an experiment) its unfinished children; False if it already ended."""
    with session.begin():
        job = session.get(Job, job_id, populate_existing=True)
        if job is None or job.state in TERMINAL_JOB_STATES:
            return False
        _end_job(session, job, JobState.CANCELLED, None, now)
        children = session.scalars(
            select(Job).where(Job.parent_id == job_id, Job.state.not_in(TERMINAL_JOB_STATES))
            .execution_options(populate_existing=True)
        ).all()
        for child in children:
            _end_job(session, child, JobState.CANCELLED, None, now)
    return True


def _held_task(session: Session, task_id: int, lease_epoch: int) -> Task | None:
    """The task if it is leased under `lease_epoch` (row-locked on PostgreSQL), else None."""
    return session.scalars(
        select(Task)
        .where(Task.id == task_id, Task.lease_epoch == lease_epoch, Task.state == TaskState.LEASED)
        .with_for_update()
        .execution_options(populate_existing=True)
    ).one_or_none()


def _release(session: Session, task: Task, error: str, requeue: bool, now: float) -> None:
    """End a lease that did not complete: back to the queue while attempts remain, else fail task and job."""
    task.last_error, task.lease_expires_at = error, None
    if requeue and task.attempts < task.max_attempts:
        task.state = TaskState.QUEUED
        return
    task.state, task.finished_at = TaskState.FAILED, now
    session.flush()
    what = f"{task.kind} task {task.id}" + (f" of policy {task.policy_id}" if task.policy_id else "")
    job = session.get(Job, task.job_id, populate_existing=True)
    _end_job(session, job, JobState.FAILED, f"{what} failed after {task.attempts} attempt(s): {error}", now)


def _end_job(session: Session, job: Job, state: JobState, error: str | None, now: float) -> None:
    """Put a job in a terminal state and carry the consequences to its tasks, dependents and parent."""
    job.state, job.error, job.finished_at = state, error, now
    # Its open tasks can no longer be useful; leased ones show up as stale at the next heartbeat.
    session.execute(
        update(Task)
        .where(Task.job_id == job.id, Task.state.in_([TaskState.QUEUED, TaskState.LEASED]))
        .values(state=TaskState.CANCELLED, finished_at=now, lease_expires_at=None)
        .execution_options(synchronize_session="fetch")
    )
    if state != JobState.SUCCEEDED:
        # A job waiting for this one would wait forever.
        dependents = session.scalars(
            select(Job)
            .join(JobDependency, JobDependency.job_id == Job.id)
            .where(JobDependency.depends_on_job_id == job.id, Job.state.not_in(TERMINAL_JOB_STATES))
            .execution_options(populate_existing=True)
        ).all()
        for dependent in dependents:
            _end_job(session, dependent, JobState.FAILED, f"job {job.id}, which it depends on, {state}", now)
    if job.parent_id is None:
        return
    parent = session.get(Job, job.parent_id, populate_existing=True)
    if parent.state in TERMINAL_JOB_STATES:
        return
    session.flush()
    children = session.execute(select(Job.id, Job.state).where(Job.parent_id == parent.id).order_by(Job.id)).all()
    if all(child_state in TERMINAL_JOB_STATES for _, child_state in children):
        unsuccessful = [f"{child_id} {child_state}" for child_id, child_state in children
                        if child_state != JobState.SUCCEEDED]
        if unsuccessful:
            _end_job(session, parent, JobState.FAILED, f"child jobs did not succeed: {', '.join(unsuccessful)}", now)
        else:
            _end_job(session, parent, JobState.SUCCEEDED, None, now)


# --- results ------------------------------------------------------------------------------------


def record_metrics(session: Session, task_id: int, lease_epoch: int, records: Iterable[dict[str, Any]],
                   now: float) -> int:
    """Store metrics records (`worker.training.update`'s dicts) produced under a lease.

    Returns how many rows were written: 0 for a lease not held; records already stored under this
    lease are not counted again (module docstring: the metrics rule). Raises ValueError, writing
    nothing, for a record that is malformed or names a policy the task does not train.
    """
    with session.begin():
        task = _held_task(session, task_id, lease_epoch)
        if task is None:
            return 0
        written = 0
        policy_ids = set()
        for record in records:
            values = _metric_values(record)
            _check_policy(session, task, values["policy_id"])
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


def _metric_values(record: dict[str, Any]) -> dict[str, Any]:
    """The columns of a metrics row from a record, type-checked; non-finite floats become NULL."""
    try:
        values: dict[str, Any] = {"policy_id": str(record["policy_id"]), "iteration": int(record["iteration"]),
                                  "timesteps": int(record["timesteps"]),
                                  "episode_count": int(record.get("episode_count", 0))}
        for key in _METRIC_FLOATS:
            value = record.get(key)
            values[key] = float(value) if value is not None and math.isfinite(float(value)) else None
    except KeyError as error:
        raise ValueError(f"metrics record lacks {error.args[0]!r}: {record!r}") from None
    except (TypeError, ValueError) as error:
        raise ValueError(f"malformed metrics record ({error}): {record!r}") from None
    return values


def _check_policy(session: Session, task: Task, policy_id: str) -> None:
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
    with session.begin():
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
    with session.begin():
        task = _held_task(session, task_id, lease_epoch)
        if task is None:
            return False
        _check_policy(session, task, policy_id)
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
