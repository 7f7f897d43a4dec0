"""What a task sends under its lease, recorded: metrics, checkpoints, and how the task ended.

`Results` answers the messages a task process sends (and serves the checkpoints it fetches) for
`coordinator.server.Coordinator`. Every write is fenced by the lease (`coordinator.leases` checks
it in the statement that writes); a message under a lease not held records nothing and is
answered `Error(stale_lease)`. Blobs are `contract.store`'s, verified by their SHA-256 before
anything is recorded. Lease ends are told to the `coordinator.scheduler.Scheduler`.

Message flow (see `coordinator.server` for the others)
------------------------------------------------------
MetricsReport      record_metrics with policy ids "<job_id>:<procedure id>" -> Ack("leased")
CheckpointUpload   metadata, lease and policy checked (`accept_upload`), hash verified and blob
                   stored within the quota (`store_upload`), record_checkpoint (`record_upload`)
                   -> Ack("leased")
CheckpointRequest  -> CheckpointData, or Error not_found / corrupt_checkpoint
TaskDone           complete_task and, for an attack, its exploitability_results row, for an evaluate
                   task (of an evaluate or crossplay job) its evaluations row, in one transaction
                   -> Ack("succeeded")
TaskFailed         fail_task -> Ack("queued" to be retried, or "failed")
                   (results of a lease not held: Error stale_lease, nothing recorded)

Checkpoints in three steps: `checkpoint_upload` runs them in a row, for a caller of
`Coordinator.handle`; the socket loop runs the first and the last itself (the database's, short)
and hands the middle one, the blob's (SHA-256 of up to `protocol.MAX_FRAME_BYTES`, a write and an
fsync: about a second at 256 MiB), to its blob thread, as it hands it `checkpoint_request`
(`coordinator.server`, "Off the loop"). Nothing is recorded before the blob is verified and stored;
nothing is written to the store before the first step passed. The record is fenced by the lease
when it is made: an upload whose lease ended while its blob was written is refused stale_lease, its
blob left unrecorded in the store (as one refused for a conflict is: content-addressed, the same
bytes may be another checkpoint's).

An attack's timesteps-to-exploit is computed here, from the adversary's metrics rows as stored
(`contract.crossings`): the rows of the current lease epochs, since a successor lease
deleted the superseded ones when it was claimed, in iteration order. Never from the result: a
resumed attack's process saw only the iterations after its resume point. The threshold is the
result's (the mean return the victim's training opponents reached, which the worker reads from the
victim's checkpoint).
"""

from __future__ import annotations

import collections
import logging
from dataclasses import asdict, dataclass, replace
from typing import Callable

from sqlalchemy import delete, exists, select
from sqlalchemy.orm import Session, sessionmaker

from contract import jobs, metrics, refs
from contract.crossings import crossings
from contract.protocol import (
    Ack, CheckpointData, CheckpointMetadata, CheckpointRequest, CheckpointUpload, Error, ErrorCode, EvaluationResult,
    Message, MetricsReport, TaskDone, TaskFailed, TrainResult,
)
from contract.store import (
    BlobNotFoundError, BlobStore, CorruptBlobError, HashMismatchError, InvalidHashError, StoreFullError,
)
from coordinator import leases
from coordinator.models import (Checkpoint, Evaluation, ExploitabilityResult, Job, JobKind, Metric, Policy, Task,
                                TaskState)
from coordinator.phases import Phases
from coordinator.scheduler import Scheduler, checkpoint_of, held_task, stale_lease

log = logging.getLogger(__name__)

_LEASED = str(TaskState.LEASED)


@dataclass(frozen=True)
class AcceptedUpload:
    """A CheckpointUpload that passed the checks made before its blob is written (`accept_upload`):
    what `record_upload` records once the blob is stored. Holds no reference to the blob."""

    task_id: int
    lease_epoch: int
    sha256: str
    policy_id: str
    size_bytes: int
    metadata: CheckpointMetadata


class Results:
    """The handlers of a task's messages, over one database and one checkpoint store."""

    def __init__(self, sessions: sessionmaker, store: BlobStore, scheduler: Scheduler, phases: Phases,
                 clock: Callable[[], float]):
        self.sessions = sessions
        self.store = store
        self.scheduler = scheduler
        self.phases = phases
        self.clock = clock
        self._unrecorded: collections.Counter[str] = collections.Counter()
        """SHA-256 -> uploads of that blob accepted and not yet recorded or refused (the blob thread may
        be writing it): an upload refused after its blob was written deletes the blob only when none"""

    def metrics(self, msg: MetricsReport) -> Message:
        with self.sessions() as session:
            task = held_task(session, msg.task_id, msg.lease_epoch)
            if task is None:
                return stale_lease(msg.task_id, msg.lease_epoch)
            wrong = metrics.problems(msg.records)
            if wrong:
                return Error(ErrorCode.BAD_RECORD, "; ".join(wrong)[:1000] + "; nothing was recorded")
            try:
                records = [replace(record, policy_id=refs.policy_id(task.job_id, record.policy_id))
                           for record in msg.records]
                leases.record_metrics(session, msg.task_id, msg.lease_epoch, records, self.clock())
            except ValueError as error:
                return Error(ErrorCode.BAD_RECORD, str(error)[:1000])
        return Ack(_LEASED)

    def checkpoint_upload(self, msg: CheckpointUpload) -> Message:
        """CheckpointUpload, the three steps here and now (module docstring)."""
        accepted = self.accept_upload(msg)
        if isinstance(accepted, Error):
            return accepted
        return self.record_upload(accepted, self.store_upload(msg))

    def accept_upload(self, msg: CheckpointUpload) -> AcceptedUpload | Error:
        """The checks of an upload made before its blob is written (metadata, lease, policy): a refused
        upload leaves nothing in the store. Reads the database; never touches the blob."""
        meta = msg.metadata
        out_of_range = [f"{name} {getattr(meta, name)}" for name in ("timesteps", "iteration")
                        if not 0 <= getattr(meta, name) <= jobs.MAX_TIMESTEPS]
        if out_of_range or len(meta.policy_id) > 200:
            return Error(ErrorCode.BAD_CHECKPOINT,
                         f"checkpoint metadata out of range: {', '.join(out_of_range) or 'policy_id too long'} "
                         f"(timesteps and iteration are 0 to {jobs.MAX_TIMESTEPS:,}); nothing was stored")
        with self.sessions() as session:
            task = held_task(session, msg.task_id, msg.lease_epoch)
            if task is None:
                return stale_lease(msg.task_id, msg.lease_epoch)
            try:
                policy_id = refs.policy_id(task.job_id, meta.policy_id)
                with leases.transaction(session):
                    leases.check_policy(session, task, policy_id)
            except ValueError as error:
                return Error(ErrorCode.BAD_CHECKPOINT, f"{error}; nothing was stored")
        self._unrecorded[msg.sha256] += 1
        return AcceptedUpload(msg.task_id, msg.lease_epoch, msg.sha256, policy_id, len(msg.blob), meta)

    def store_upload(self, msg: CheckpointUpload) -> Error | None:
        """The blob of an accepted upload verified by its hash and written, if it fits the quota: None;
        or the Error that refuses it, nothing stored. Touches the store only (the blob thread's work)."""
        try:
            self.store.verify_put(msg.sha256, msg.blob)
        except InvalidHashError as error:
            return Error(ErrorCode.BAD_HASH, str(error))
        except HashMismatchError as error:
            log.warning("task %d: %s", msg.task_id, error)
            return Error(ErrorCode.HASH_MISMATCH, str(error))
        except StoreFullError as error:
            log.error("task %d: %s", msg.task_id, error)
            return Error(ErrorCode.STORE_FULL, str(error))
        return None

    def upload_ended(self, upload: AcceptedUpload) -> None:
        """An accepted upload will not be recorded: its blob was refused, or never reached the blob thread."""
        self._unrecorded[upload.sha256] -= 1
        if not self._unrecorded[upload.sha256]:
            del self._unrecorded[upload.sha256]

    def record_upload(self, upload: AcceptedUpload, refused: Error | None = None) -> Message:
        """Record an accepted upload whose blob is stored (`refused`: the Error that kept it from the
        store), fenced by its lease: Ack, or the Error that says why nothing was recorded. A blob
        stored for an upload that is then refused is deleted, unless a recorded checkpoint or another
        upload under way has it: the store holds, and its quota counts, recorded checkpoints only. A
        spread job's learner publishes a version so: the requests waiting for it are answered, and the
        versions it leaves behind pruned (`coordinator.phases`)."""
        self.upload_ended(upload)
        if refused is not None:
            return refused
        reply = self._record(upload)
        if isinstance(reply, Error):
            self._drop_unrecorded_blob(upload.sha256)
        return reply

    def _drop_unrecorded_blob(self, sha256: str) -> None:
        if self._unrecorded[sha256]:
            return  # another upload of the same blob is under way
        with self.sessions() as session:
            recorded = session.scalar(select(exists().where(Checkpoint.sha256 == sha256)))
        if not recorded:
            freed = self.store.delete(sha256)
            log.info("deleted the blob %s (%d bytes) of a refused upload: no checkpoint records it", sha256, freed)

    def _record(self, upload: AcceptedUpload) -> Message:
        meta = asdict(upload.metadata)
        with self.sessions() as session, leases.transaction(session):
            try:
                recorded = leases.record_checkpoint(
                    session, upload.task_id, upload.lease_epoch, sha256=upload.sha256, policy_id=upload.policy_id,
                    timesteps=meta["timesteps"], iteration=meta["iteration"], size_bytes=upload.size_bytes,
                    metadata=meta, now=self.clock())
            except ValueError as error:
                return Error(ErrorCode.BAD_CHECKPOINT, str(error))
            if not recorded:
                if held_task(session, upload.task_id, upload.lease_epoch) is None:
                    return stale_lease(upload.task_id, upload.lease_epoch)
                return Error(ErrorCode.CHECKPOINT_CONFLICT,
                             f"policy {upload.policy_id} already has another checkpoint at {meta['timesteps']} "
                             f"timesteps; this one was not recorded")
            learner_of = session.scalar(select(Task.job_id).where(Task.id == upload.task_id,
                                                                  Task.policy_id.is_not(None)))
            pruned = self.phases.prune(session, learner_of) if learner_of is not None else []
        if learner_of is not None:
            self.phases.delete_blobs(pruned)
            self.phases.published(upload.policy_id, meta["iteration"], upload.sha256, meta)
        return Ack(_LEASED)

    def checkpoint_request(self, msg: CheckpointRequest) -> Message:
        try:
            return CheckpointData(msg.sha256, self.store.get(msg.sha256))
        except InvalidHashError as error:
            return Error(ErrorCode.BAD_HASH, str(error))
        except BlobNotFoundError as error:
            return Error(ErrorCode.NOT_FOUND, str(error))
        except CorruptBlobError as error:
            log.error("%s", error)
            return Error(ErrorCode.CORRUPT_CHECKPOINT, str(error))

    def task_done(self, msg: TaskDone) -> Message:
        now = self.clock()
        try:
            # One transaction: an attack's or evaluation's result row is recorded exactly when its
            # task succeeds (rows are keyed by their job, an evaluation's by its task, so a re-run's
            # replaces the first). A stale lease writes nothing; a result that cannot be recorded
            # rolls all back (the exception leaves the session's block, as
            # `coordinator.db.TurnSessions` asks).
            with self.sessions() as session, leases.transaction(session):
                done = leases.complete_task(session, msg.task_id, msg.lease_epoch, asdict(msg.result), now)
                if done is None:
                    return stale_lease(msg.task_id, msg.lease_epoch)
                evaluated = done.job_kind in (JobKind.EVALUATE, JobKind.CROSSPLAY)
                if not isinstance(msg.result, EvaluationResult if evaluated else TrainResult):
                    expected = "EvaluationResult" if evaluated else "TrainResult"
                    raise ValueError(f"a {done.job_kind} job's task reports a {expected}, "
                                     f"not a {type(msg.result).__name__}")
                if done.job_kind == JobKind.ATTACK:
                    _write_exploitability(session, session.get(Job, done.job_id), msg.result, now)
                elif done.job_kind in (JobKind.EVALUATE, JobKind.CROSSPLAY):
                    _write_evaluation(session, session.get(Job, done.job_id), session.get(Task, msg.task_id),
                                      msg.result, now)
        except (LookupError, ValueError) as error:
            return Error(ErrorCode.BAD_RESULT, str(error.args[0]))
        self.scheduler.lease_ended((msg.task_id, msg.lease_epoch))
        self.scheduler.may_be_claimable()
        log.info("task %d of job %d done; job %s", msg.task_id, done.job_id, done.job_state)
        return Ack(str(TaskState.SUCCEEDED))

    def task_failed(self, msg: TaskFailed) -> Message:
        with self.sessions() as session:
            state = leases.fail_task(session, msg.task_id, msg.lease_epoch, msg.error, msg.retryable, self.clock())
        if state is None:
            return stale_lease(msg.task_id, msg.lease_epoch)
        if state == TaskState.QUEUED:
            self.scheduler.lease_ended((msg.task_id, msg.lease_epoch))
            self.scheduler.may_be_claimable()
        else:  # failed for good, with its job: other leases may have ended with it
            self.scheduler.leases_ended()
        log.warning("task %d failed (%s, now %s): %s", msg.task_id,
                    "retryable" if msg.retryable else "not retryable", state, msg.error[:500])
        return Ack(str(state))


def _write_exploitability(session: Session, job: Job, result: TrainResult | EvaluationResult, now: float) -> None:
    """The attack's exploitability_results row (replacing one written before for the same job), its
    timesteps-to-exploit computed from the adversary's stored curve (module docstring)."""
    if not isinstance(result, TrainResult) or result.threshold is None:
        raise ValueError(f"an attack's result must be a TrainResult with its threshold, got {str(result)[:200]}")
    threshold = result.threshold
    adversary = refs.policy_id(job.id, "adversary")
    ref = job.spec["refs"]["victim"]
    victim = session.get(Policy, ref["policy_id"])
    victim_job = session.get(Job, victim.job_id)
    row = session.get(ExploitabilityResult, job.id) or ExploitabilityResult(attack_job_id=job.id)
    row.victim_job_id, row.victim_policy_id = victim_job.id, victim.id
    row.victim_checkpoint = checkpoint_of(session, ref)
    row.victim_kind = victim_job.kind
    row.population_size = victim_job.spec.get("opponents") if victim_job.kind == JobKind.PBRL else None
    row.side, row.adversary_policy_id = job.spec["side"], adversary
    row.adversary_seed, row.threshold = job.spec["seed"], threshold
    _store_crossings(session, row)
    row.attack_timesteps, row.created_at = job.spec["timesteps"], now
    session.add(row)


def _store_crossings(session: Session, row: ExploitabilityResult) -> None:
    """Both timesteps-to-exploit of `row`, from its adversary's curve as stored (module docstring)."""
    curve = session.execute(select(Metric.timesteps, Metric.episode_return_mean)
                            .where(Metric.policy_id == row.adversary_policy_id).order_by(Metric.iteration)).all()
    found = crossings(curve, row.threshold)
    row.timesteps_to_exploit, row.timesteps_to_exploit_held = found.first, found.held


def fill_held_crossings(sessions: sessionmaker[Session]) -> int:
    """Compute the held crossing of the rows that may lack it, at every start; how many it filled.

    A database written by a pbrl before the held crossing gains its column empty (`coordinator.db`'s
    migration rule), which would read "never held" for attacks that did exploit. Those rows are the
    ones with a first crossing and no held one; recomputing them from their stored curves is
    idempotent, so a row that truly never held is only computed again, never changed."""
    with sessions.begin() as session:
        rows = session.scalars(select(ExploitabilityResult).where(
            ExploitabilityResult.timesteps_to_exploit.is_not(None),
            ExploitabilityResult.timesteps_to_exploit_held.is_(None))).all()
        filled = 0
        for row in rows:
            _store_crossings(session, row)
            filled += row.timesteps_to_exploit_held is not None
    if filled:
        log.info("computed the held crossing of %d attack(s) recorded before it was stored", filled)
    return filled


def _write_evaluation(session: Session, job: Job, task: Task, result: TrainResult | EvaluationResult,
                      now: float) -> None:
    """The evaluations row of an evaluate task (replacing one written before for the same task): the
    pair it played (`jobs.evaluated_pair`), and each side's statistics as `worker.evaluation` computed
    them, checked to be consistent."""
    if not isinstance(result, EvaluationResult):
        raise ValueError(f"an evaluate task's result must be an EvaluationResult, got {type(result).__name__}")
    episodes = result.episodes
    if episodes <= 0:
        raise ValueError(f"result.episodes must be an integer > 0, got {episodes!r}")
    (a_ref, a), (b_ref, b) = jobs.evaluated_pair(job.spec, jobs.task_spec("evaluate", task.spec))
    values = {"a_policy_id": a["policy_id"], "b_policy_id": b["policy_id"]}
    for side in ("a", "b"):
        values.update(_return_statistics(result, side))
    session.execute(delete(Evaluation).where(Evaluation.task_id == task.id))
    session.add(Evaluation(job_id=job.id, task_id=task.id, a_ref=a_ref, b_ref=b_ref, episodes=episodes,
                           created_at=now, **values))


def _return_statistics(result: EvaluationResult, side: str) -> dict[str, float | None]:
    """One side's mean return, standard deviation and interval from an evaluation's result: the last
    three all None (one episode) or all numbers, std >= 0 and low <= mean <= high."""
    names = [f"{side}_return_{statistic}" for statistic in ("mean", "std", "ci_low", "ci_high")]
    mean = getattr(result, names[0])
    spread = [getattr(result, name) for name in names[1:]]
    if spread.count(None) not in (0, 3):
        raise ValueError(f"result.{', '.join(names[1:])} must be all numbers or all null, got {spread}")
    std, low, high = spread
    if std is not None and not (std >= 0 and low <= mean <= high):
        raise ValueError(f"result.{names[0]} {mean!r} must lie in [{names[2]}, {names[3]}] = [{low!r}, {high!r}], "
                         f"and {names[1]} {std!r} must be >= 0")
    return dict(zip(names, [mean, *spread]))
