"""The coordinator's database schema: SQLAlchemy models and the SQL views. This is the schema reference.

Owns the table definitions, the state enums and the view definitions (`VIEWS`), nothing else:
engines and table creation are in `coordinator.db`, the transitions between states in
`coordinator.leases`. Imports sqlalchemy and the standard library only; never torch, `envs` or zmq.

Conventions, chosen so that `sqlite3 pbrl.db`, pandas or psql read everything with no pbrl code:

- Times are UTC epoch seconds as floats (`time.time()`); SQLite would drop a datetime's tzinfo.
- States and kinds are `str` enums (`StrEnum`) stored as their lowercase string values (VARCHAR, no native
  enum type, no CHECK constraint: a new member needs no migration).
- Portable types only (JSON, Integer, BigInteger, Float, String, Text), so the same models run on
  SQLite and PostgreSQL. Timesteps and byte sizes are BigInteger: long runs pass 2**31.

Tables
------
jobs                what the user submitted: kind, name, state, the validated spec (JSON), parent_id
                    (an experiment's children point to it), timesteps_total/timesteps_done (progress,
                    of the policy the job reports), times, error, owner (the submitting key's name).
job_dependencies    (job_id, depends_on_job_id): a job's tasks are claimable only once every job it
                    depends on succeeded (an attack waits for its victim).
tasks               the leased unit of work. A training job is one "train" task that runs all the
                    job's policies for as long as the job runs (policy_id NULL); a spread job's
                    learner, which trains a single policy, names it in policy_id. Lease columns: lease_owner
                    (worker id), lease_epoch (fencing token, +1 at every claim), lease_expires_at.
                    At most one leased task per policy (a partial unique index).
workers             one row per `worker join`: resources, last_heartbeat, alive|lost, key_name (the
                    client key that registered it).
policies            one row per trained policy, id "<job_id>:<slot>"; timesteps of its latest metrics
                    row, sha256 of its latest checkpoint.
checkpoints         content-addressed blobs in the store (sha256 primary key), one per (policy_id,
                    timesteps), with the lease that produced it and the upload's metadata.
metrics             one row per (policy_id, iteration): the record returned by the training loop's
                    `update` (returns, PPO diagnostics, speed) and the lease it was produced under.
evaluations         one row per evaluate task: checkpoint A vs B for `episodes` episodes, both mean
                    returns with their 95% intervals (an evaluate job has one task, a crossplay job
                    one per pair).
exploitability_results
                    one row per finished attack: victim, its kind and population size (copied here at
                    write time, so the view needs no dialect-specific JSON extraction), threshold
                    and timesteps_to_exploit, first and held (NULL when never exploited).
coordinator_lock    at most one row: the coordinator serving the database (host, pid, token, started_at,
                    heartbeat_at); a second coordinator on the same database is refused.
lease_history       one row per lease ever granted, (task_id, lease_epoch): the worker that held it and
                    when it was claimed (a task keeps only its current owner).

Task and job lifecycles
-----------------------
task: queued -> leased -> succeeded | failed | cancelled; leased -> queued again when its lease is
reaped or it fails retryably (until attempts reaches max_attempts, then failed; a lease that
recorded a checkpoint starts the count again).
job: queued -> running (first task claimed) -> succeeded (all tasks succeeded; an experiment: all
children succeeded) | failed (a task failed for good, a dependency or a child failed) | cancelled.

Views (created by `coordinator.db.init_db`; SQL in `VIEWS`)
-----------------------------------------------------------
learning_curves(job_id, policy_id, slot, side, seed, timesteps, episode_return_mean, iteration)
    every metrics row with its policy's slot, side and seed.
exploitability(attack_job_id, victim_job_id, victim_kind, population_size, adversary_seed, threshold,
               timesteps_to_exploit, timesteps_to_exploit_held, victim_policy_id, victim_seed, env, side,
               attack_timesteps, experiment_id)
    one row per finished attack; population_size is NULL for self-play victims.
job_progress(job_id, kind, name, state, timesteps_done, timesteps_total, parent_id, created_at,
             started_at, finished_at)
crossplay(job_id, a_ref, b_ref, a_return_mean, a_return_ci_low, a_return_ci_high, b_return_mean,
          b_return_ci_low, b_return_ci_high, episodes, a_policy_id, b_policy_id, experiment_id)
    one row per pair a crossplay job played; experiment_id is the job's parent (NULL when submitted
    alone).
"""

from __future__ import annotations

import enum
import sys
import time
from typing import Any

from sqlalchemy import (JSON, BigInteger, CheckConstraint, ColumnElement, Enum, Float, ForeignKey, Index, String, Text,
                        UniqueConstraint, literal_column, text)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


if sys.version_info >= (3, 11):
    StrEnum = enum.StrEnum
else:  # Python 3.10: the same behaviour for our use (values are the lowercase names)

    class StrEnum(str, enum.Enum):
        def __str__(self) -> str:
            return self.value


class JobKind(StrEnum):
    SELFPLAY = "selfplay"
    PBRL = "pbrl"
    ATTACK = "attack"
    EVALUATE = "evaluate"
    CROSSPLAY = "crossplay"
    EXPERIMENT = "experiment"


class JobState(StrEnum):
    # submitted; none of its tasks has been claimed yet (it may be waiting on a dependency)
    QUEUED = "queued"
    # at least one of its tasks has been claimed
    RUNNING = "running"
    # every task (an experiment: every child job) succeeded
    SUCCEEDED = "succeeded"
    # a task failed for good, or a dependency or child failed; `error` says which and why
    FAILED = "failed"
    # cancelled by the user; its open tasks were cancelled with it
    CANCELLED = "cancelled"


# a job in one of these states never changes again
TERMINAL_JOB_STATES = (JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED)


class TaskKind(StrEnum):
    # runs a selfplay, pbrl or attack job's procedure, all its policies, until its timesteps are reached
    TRAIN = "train"
    # plays two checkpoints against each other
    EVALUATE = "evaluate"


class TaskState(StrEnum):
    # waiting for a worker: new, or requeued after a lost lease or a retryable failure
    QUEUED = "queued"
    # held by `lease_owner` under `lease_epoch` until `lease_expires_at`, renewed by heartbeats
    LEASED = "leased"
    # completed under a current lease; `result` holds what the worker reported
    SUCCEEDED = "succeeded"
    # failed for good (not retryable, or `max_attempts` used up); `last_error` says why
    FAILED = "failed"
    # its job ended (cancelled, or failed elsewhere) before it did
    CANCELLED = "cancelled"


def state_literal(state: StrEnum) -> ColumnElement[str]:
    """A state written into the SQL as a constant ('leased'), for the statements run most often.
    Compared with `tasks.state`, a bound parameter makes SQLite plan the statement anew at every
    execution, since its value decides whether the partial index uq_tasks_leased_policy applies; and
    a list of bound parameters, IN (...), makes SQLAlchemy rewrite the statement at every execution."""
    return literal_column(f"'{state.value}'")


class WorkerState(StrEnum):
    # heartbeating within the timeout
    ALIVE = "alive"
    # no heartbeat within the timeout; its leases were taken back
    LOST = "lost"


def _enum(cls: type[StrEnum]) -> Enum:
    """Store an enum as its string value: VARCHAR(32), readable by plain SQL, no native enum type."""
    return Enum(cls, native_enum=False, length=32, values_callable=lambda members: [m.value for m in members],
                validate_strings=True)


class Base(DeclarativeBase):
    # none_as_null: a Python None in a JSON column is SQL NULL, not the JSON text 'null'.
    type_annotation_map = {dict[str, Any]: JSON(none_as_null=True), float: Float, str: String}


class Job(Base):
    __tablename__ = "jobs"

    # sequential job id, what the CLI prints and takes
    id: Mapped[int] = mapped_column(primary_key=True)
    # which procedure the job runs
    kind: Mapped[JobKind] = mapped_column(_enum(JobKind))
    # a label for people (`--name`); not unique
    name: Mapped[str | None] = mapped_column(String(200), index=True)
    # where the job is in its lifecycle (module docstring)
    state: Mapped[JobState] = mapped_column(_enum(JobState), default=JobState.QUEUED, index=True)
    # the validated job spec, resolved config included, as submitted
    spec: Mapped[dict[str, Any]]
    # the experiment that expanded into this job, if any
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id"), index=True)
    # submission time
    created_at: Mapped[float] = mapped_column(default=time.time)
    # when its first task was claimed
    started_at: Mapped[float | None]
    # when it reached a terminal state
    finished_at: Mapped[float | None]
    # why it failed (the failing task's error, or which dependency/child failed)
    error: Mapped[str | None] = mapped_column(Text)
    # timesteps each of its policies must reach (PBRL: every agent's, the protagonist's reported); NULL for
    # evaluate/crossplay/experiment
    timesteps_total: Mapped[int | None] = mapped_column(BigInteger)
    # the fewest timesteps any of its policies has recorded metrics for: progress towards timesteps_total
    timesteps_done: Mapped[int] = mapped_column(BigInteger, default=0)
    # the name of the client key that submitted it (an experiment's children: the experiment's); NULL
    # without one (--insecure, or submitted before keys had roles): then only an admin key cancels it.
    # Nullable, so that an existing database takes it with ALTER TABLE ADD COLUMN
    owner: Mapped[str | None] = mapped_column(String(64))


class JobDependency(Base):
    __tablename__ = "job_dependencies"
    __table_args__ = (CheckConstraint("job_id <> depends_on_job_id", name="ck_job_dependencies_not_self"),)

    # the waiting job
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), primary_key=True)
    # the job that must succeed first; indexed to find a failed job's dependents
    depends_on_job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), primary_key=True, index=True)


class Worker(Base):
    __tablename__ = "workers"

    # chosen by the worker and kept across its reconnects
    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    # the machine it runs on, for people
    hostname: Mapped[str] = mapped_column(String(255))
    # CPU cores it offers
    cores: Mapped[int]
    # "cpu" or "cuda[:N]": where its learners and rollouts run
    device: Mapped[str] = mapped_column(String(32))
    # size of its process pool (learner + rollout processes)
    procs: Mapped[int]
    # first registration
    registered_at: Mapped[float] = mapped_column(default=time.time)
    # last heartbeat (or registration); `reap_expired` compares it with the timeout. Heartbeats are
    # written in batches, about once a second (`leases.Heartbeats`), so it may lag by that much
    last_heartbeat: Mapped[float] = mapped_column(default=time.time)
    # alive or lost (module docstring)
    state: Mapped[WorkerState] = mapped_column(_enum(WorkerState), default=WorkerState.ALIVE)
    # the name of the client key that registered it: only that key may send its Ready and Heartbeat,
    # and results under its leases. NULL without one (--insecure, or registered before keys had
    # roles): the first key to register it again binds it. Nullable, for ALTER TABLE ADD COLUMN
    key_name: Mapped[str | None] = mapped_column(String(64))


class Policy(Base):
    __tablename__ = "policies"

    # "<job_id>:<slot>", the REF that `--victim 12:protagonist` names
    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    # the job that trains it
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), index=True)
    # protagonist | opponent_<i> | adversary | shared | <agent name> (self-play, one per seat)
    slot: Mapped[str] = mapped_column(String(64))
    # the seat (agent name) it plays; a shared self-play policy: its first seat
    side: Mapped[str] = mapped_column(String(64))
    # the run seed its training derives its random streams from
    seed: Mapped[int]
    # environment registry name, e.g. "simple_push_comm50"
    env: Mapped[str] = mapped_column(String(64))
    # timesteps of its latest metrics row (0 before the first iteration)
    timesteps: Mapped[int] = mapped_column(BigInteger, default=0)
    # sha256 of its checkpoint with the most timesteps; no foreign key because checkpoints
    # reference policies (a cycle); `leases.record_checkpoint` keeps it in step
    latest_checkpoint: Mapped[str | None] = mapped_column(String(64))


class Task(Base):
    __tablename__ = "tasks"
    __table_args__ = (
        # One policy is trained by one learner at a time: a second lease on it would fork its
        # weights and double its timesteps. NULL policy_ids (evaluate tasks) are distinct.
        Index("uq_tasks_leased_policy", "policy_id", unique=True,
              sqlite_where=text("state = 'leased'"), postgresql_where=text("state = 'leased'")),
        # the claim's scan: queued tasks by priority (highest first), then id. The DESC must match
        # the claim's ORDER BY, or SQLite sorts every queued task before taking the first.
        Index("ix_tasks_claim", "state", text("priority DESC"), "id"),
        # every heartbeat reads the leases its worker holds
        Index("ix_tasks_lease_owner", "lease_owner", "state"),
    )

    # sequential task id
    id: Mapped[int] = mapped_column(primary_key=True)
    # the job it belongs to
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), index=True)
    # what a worker runs for it
    kind: Mapped[TaskKind] = mapped_column(_enum(TaskKind))
    # the policy it trains (learner tasks); NULL for tasks that train nothing
    policy_id: Mapped[str | None] = mapped_column(ForeignKey("policies.id"))
    # where it is in its lifecycle (module docstring)
    state: Mapped[TaskState] = mapped_column(_enum(TaskState), default=TaskState.QUEUED)
    # what the worker needs to run it (the job's spec narrowed to this task)
    spec: Mapped[dict[str, Any]]
    # higher is claimed first; ties go to the older task
    priority: Mapped[int] = mapped_column(default=0)
    # claims since the task last made progress (a checkpoint recorded under its lease), this one included
    attempts: Mapped[int] = mapped_column(default=0)
    # claims without progress allowed before a lost lease or retryable failure fails it for good
    max_attempts: Mapped[int] = mapped_column(default=3)
    # the worker holding the lease, or that held it last (kept for the error messages and debugging)
    lease_owner: Mapped[str | None] = mapped_column(ForeignKey("workers.id"))
    # fencing token: +1 at every claim; a result carrying an older epoch is discarded
    lease_epoch: Mapped[int] = mapped_column(default=0)
    # when the lease runs out unless renewed; NULL when not leased. Renewals are written in batches,
    # like workers.last_heartbeat
    lease_expires_at: Mapped[float | None]
    # the most recent failure or lost lease, kept across retries
    last_error: Mapped[str | None] = mapped_column(Text)
    # what the worker reported on completion
    result: Mapped[dict[str, Any] | None]
    # creation time
    created_at: Mapped[float] = mapped_column(default=time.time)
    # when it reached a terminal state
    finished_at: Mapped[float | None]


class Checkpoint(Base):
    __tablename__ = "checkpoints"
    __table_args__ = (UniqueConstraint("policy_id", "timesteps", name="uq_checkpoints_policy_timesteps"),)

    # SHA-256 of the blob, hex: its name in the store
    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    # the policy whose learner wrote it
    policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id"))
    # the policy's timesteps when it was written
    timesteps: Mapped[int] = mapped_column(BigInteger)
    # the policy's PPO iteration when it was written
    iteration: Mapped[int]
    # blob size
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    # when it was recorded
    created_at: Mapped[float] = mapped_column(default=time.time)
    # the upload's metadata: policy_id, role, side, timesteps, iteration (the blob's own header,
    # `policies.checkpoint`, holds the rest: env, agent, parents, final opponent return, ...)
    meta: Mapped[dict[str, Any]] = mapped_column("metadata")
    # the task whose lease produced it
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"))
    # that lease's epoch: a checkpoint at the same timesteps from a newer epoch replaces it
    lease_epoch: Mapped[int]


class Metric(Base):
    __tablename__ = "metrics"

    # the policy that was updated
    policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id"), primary_key=True)
    # its PPO iteration after this update (1 for the first)
    iteration: Mapped[int] = mapped_column(primary_key=True)
    # the policy's job, so that curves are selected without a join
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), index=True)
    # the policy's env steps after this update
    timesteps: Mapped[int] = mapped_column(BigInteger)
    # mean return of the episodes that ended in this iteration's rollouts; NULL when none ended
    episode_return_mean: Mapped[float | None]
    # episodes that ended in this iteration's rollouts
    episode_count: Mapped[int]
    # their mean length in env steps; NULL when none ended
    episode_length_mean: Mapped[float | None]
    # mean return of its opponents in those episodes (asymmetric attack threshold); NULL when none ended
    opponent_return_mean: Mapped[float | None]
    # PPO diagnostics averaged over all minibatches; NULL when not finite
    pg_loss: Mapped[float | None]
    # value loss
    v_loss: Mapped[float | None]
    # mean policy entropy
    entropy: Mapped[float | None]
    # approximate KL between the old and new policy
    approx_kl: Mapped[float | None]
    # fraction of samples whose ratio was clipped
    clipfrac: Mapped[float | None]
    # of the value function on the batch; NULL for a constant return
    explained_variance: Mapped[float | None]
    # the adaptive KL penalty coefficient used
    kl_coef: Mapped[float | None]
    # the iteration's wall rate, the same in all its rows: env steps of all its rollouts (PBRL-n: n + 1
    # batches; self-play and attack: one) over its wall seconds (every rollout and every policy's update)
    steps_per_s: Mapped[float | None]
    # seconds collecting this policy's samples (a rollout shared by k trained policies: 1/k of it each)
    rollout_s: Mapped[float | None]
    # seconds in this policy's PPO update
    learn_s: Mapped[float | None]
    # when the coordinator stored it
    recorded_at: Mapped[float] = mapped_column(default=time.time)
    # the task whose lease produced it
    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"))
    # that lease's epoch: a row from an older epoch of the same task is replaced (`leases.record_metrics`)
    lease_epoch: Mapped[int]


class Evaluation(Base):
    __tablename__ = "evaluations"

    # sequential id
    id: Mapped[int] = mapped_column(primary_key=True)
    # the evaluate or crossplay job
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), index=True)
    # checkpoint A, as the user named it (policy REF or sha256)
    a_ref: Mapped[str] = mapped_column(String(200))
    # checkpoint B
    b_ref: Mapped[str] = mapped_column(String(200))
    # episodes played
    episodes: Mapped[int]
    # A's mean return over them
    a_return_mean: Mapped[float]
    # B's mean return over them
    b_return_mean: Mapped[float]
    # when it was recorded
    created_at: Mapped[float] = mapped_column(default=time.time)
    # The columns below are nullable so that a database made before them takes them with ALTER TABLE
    # ADD COLUMN (`coordinator.db`'s migration rule); its older rows read NULL in them.
    # the task that played it: a crossplay job's rows are one per task (pair)
    task_id: Mapped[int | None] = mapped_column(ForeignKey("tasks.id"), index=True)
    # the policy A's checkpoint belongs to (A's REF, or the policy of A's hash)
    a_policy_id: Mapped[str | None] = mapped_column(ForeignKey("policies.id"))
    # the policy of B's checkpoint
    b_policy_id: Mapped[str | None] = mapped_column(ForeignKey("policies.id"))
    # the sample standard deviation (ddof 1) of A's per-episode returns (`worker.evaluation`); NULL for
    # one episode
    a_return_std: Mapped[float | None]
    # of B's
    b_return_std: Mapped[float | None]
    # the 95% Student-t interval of A's mean return (`worker.evaluation`); NULL for one episode
    a_return_ci_low: Mapped[float | None]
    a_return_ci_high: Mapped[float | None]
    # of B's mean return
    b_return_ci_low: Mapped[float | None]
    b_return_ci_high: Mapped[float | None]


class ExploitabilityResult(Base):
    __tablename__ = "exploitability_results"

    # the attack job
    attack_job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), primary_key=True)
    # the job that trained the victim
    victim_job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), index=True)
    # the victim policy
    victim_policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id"))
    # the frozen victim checkpoint that was attacked
    victim_checkpoint: Mapped[str] = mapped_column(ForeignKey("checkpoints.sha256"))
    # the victim job's kind: selfplay or pbrl (copied from jobs.kind at write time)
    victim_kind: Mapped[JobKind] = mapped_column(_enum(JobKind))
    # the victim's population size n (PBRL); NULL for self-play (copied from the victim's spec)
    population_size: Mapped[int | None]
    # the seat the adversary played
    side: Mapped[str] = mapped_column(String(64))
    # the adversary policy
    adversary_policy_id: Mapped[str] = mapped_column(ForeignKey("policies.id"))
    # the attack's run seed
    adversary_seed: Mapped[int]
    # mean training return the adversary had to exceed (0 in a symmetric game)
    threshold: Mapped[float]
    # adversary timesteps at the first iteration above the threshold; NULL when never exploited
    timesteps_to_exploit: Mapped[int | None] = mapped_column(BigInteger)
    # adversary timesteps at the first of 3 consecutive iterations above the threshold (a crossing that
    # held, `contract.crossings`); NULL when none held
    timesteps_to_exploit_held: Mapped[int | None] = mapped_column(BigInteger)
    # the adversary's total timesteps (typically 2x the victim's)
    attack_timesteps: Mapped[int] = mapped_column(BigInteger)
    # when it was recorded
    created_at: Mapped[float] = mapped_column(default=time.time)


class LeaseRecord(Base):
    """One row per lease ever granted: which worker held each (task, epoch), written by the claim in
    its transaction. `tasks.lease_owner` is only the current one; this is the history that `pbrl
    show` and the dashboard list."""

    __tablename__ = "lease_history"

    task_id: Mapped[int] = mapped_column(ForeignKey("tasks.id"), primary_key=True)
    lease_epoch: Mapped[int] = mapped_column(primary_key=True)
    worker_id: Mapped[str] = mapped_column(ForeignKey("workers.id"))
    # when the claim leased it
    claimed_at: Mapped[float]


class CoordinatorLock(Base):
    """One row while a coordinator serves the database, none otherwise: a second `coordinator serve` on the
    same database is refused while the row is live (`coordinator.db.DatabaseLock`)."""

    __tablename__ = "coordinator_lock"
    __table_args__ = (CheckConstraint("id = 1", name="ck_coordinator_lock_one_row"),)

    # always 1: the table holds at most one row
    id: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    # the holder's hostname, for people
    host: Mapped[str] = mapped_column(String(255))
    # the holder's process id
    pid: Mapped[int]
    # hostname, boot id and pid namespace: a coordinator with the same scope may check whether `pid` still lives
    pid_scope: Mapped[str] = mapped_column(String(400))
    # random per coordinator: its heartbeats and its release touch the row only while it is still its own
    token: Mapped[str] = mapped_column(String(64))
    # when the holder took the lock
    started_at: Mapped[float]
    # the holder's latest heartbeat (every `coordinator.db.LOCK_HEARTBEAT_INTERVAL_S`); older than
    # `LOCK_TIMEOUT_S`, the lock is taken over by the next coordinator to start
    heartbeat_at: Mapped[float]


# Plain SQL that SQLite and PostgreSQL both accept (no JSON extraction, no dialect functions), so
# the views read the same everywhere. `coordinator.db.init_db` drops and recreates them, which
# also replaces a definition changed by a newer pbrl.
VIEWS: dict[str, str] = {
    "learning_curves": """
        SELECT m.job_id, m.policy_id, p.slot, p.side, p.seed, m.timesteps, m.episode_return_mean, m.iteration
        FROM metrics AS m JOIN policies AS p ON p.id = m.policy_id
    """,
    "exploitability": """
        SELECT e.attack_job_id, e.victim_job_id, e.victim_kind, e.population_size, e.adversary_seed,
               e.threshold, e.timesteps_to_exploit, e.timesteps_to_exploit_held, e.victim_policy_id,
               v.seed AS victim_seed, v.env,
               e.side, e.attack_timesteps, a.parent_id AS experiment_id
        FROM exploitability_results AS e
        JOIN policies AS v ON v.id = e.victim_policy_id
        JOIN jobs AS a ON a.id = e.attack_job_id
    """,
    "job_progress": """
        SELECT id AS job_id, kind, name, state, timesteps_done, timesteps_total, parent_id,
               created_at, started_at, finished_at
        FROM jobs
    """,
    "crossplay": f"""
        SELECT e.job_id, e.a_ref, e.b_ref, e.a_return_mean, e.a_return_ci_low, e.a_return_ci_high,
               e.b_return_mean, e.b_return_ci_low, e.b_return_ci_high, e.episodes, e.a_policy_id,
               e.b_policy_id, j.parent_id AS experiment_id
        FROM evaluations AS e JOIN jobs AS j ON j.id = e.job_id
        WHERE j.kind = '{JobKind.CROSSPLAY.value}'
    """,
}
