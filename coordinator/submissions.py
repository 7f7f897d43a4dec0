"""`Submit` and `Cancel`: jobs in and out, for the `pbrl` commands.

Message flow (see `coordinator.server` for the others)
------------------------------------------------------
Submit             validate, then job(s), policies, tasks, dependencies in one transaction ->
                   Submitted(job_id, children) or Error invalid_spec (nothing written)
Cancel             cancel_job -> Cancelled(cancelled, state), or Error not_found; Error forbidden for
                   a job of another key (`jobs.owner`), or one without an owner, unless the sender is
                   an admin key (or no key: --insecure)

Every job is stored with the name of the key that submitted it (`jobs.owner`; an experiment's
children with the experiment's), NULL without a key.

Spec checks are `contract.jobs`'s (validated inside the transaction that writes, so that what
was checked is what is written), state transitions `coordinator.leases`'s; new tasks and ended
leases are told to the `coordinator.scheduler.Scheduler`.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

from sqlalchemy import insert, select
from sqlalchemy.orm import Session, sessionmaker

from contract import jobs, refs
from contract.protocol import Cancel, Cancelled, Error, ErrorCode, Message, Submit, Submitted
from coordinator import leases
from coordinator.access import LOCAL, Peer, Permission
from coordinator.models import Checkpoint, Job, JobDependency, JobKind, Policy, Task, TaskKind
from coordinator.scheduler import Scheduler

log = logging.getLogger(__name__)


class Submissions:
    """The handlers of `Submit` and `Cancel` over one database."""

    def __init__(self, sessions: sessionmaker, scheduler: Scheduler, clock: Callable[[], float]):
        self.sessions = sessions
        self.scheduler = scheduler
        self.clock = clock

    def submit(self, msg: Submit, peer: Peer = LOCAL) -> Message:
        with self.sessions() as session:
            with session.begin():
                spec, errors = jobs.validate_spec(msg.spec, _SessionLookup(session))
                if errors:
                    return Error(ErrorCode.INVALID_SPEC, f"the job spec has {len(errors)} error(s): " + "; ".join(errors), errors)
                job_id, children = self._create_job(session, spec, parent_id=None, owner=peer.name)
        self.scheduler.may_be_claimable()
        log.info("job %d (%s) submitted%s%s", job_id, spec["kind"], f" with children {children}" if children else "",
                 "" if peer.name is None else f" by key {peer.name}")
        return Submitted(job_id, children)

    def _create_job(self, session: Session, spec: dict[str, Any], parent_id: int | None,
                    owner: str | None) -> tuple[int, list[int]]:
        """Add a validated job, its policies, tasks, dependencies and (an experiment) children; (id, child ids)."""
        job = Job(kind=JobKind(spec["kind"]), name=spec.get("name"), spec=spec, parent_id=parent_id,
                  timesteps_total=spec.get("timesteps"), created_at=self.clock(), owner=owner)
        session.add(job)
        session.flush()
        session.add_all(Policy(id=refs.policy_id(job.id, slot), job_id=job.id, slot=slot, side=side,
                               seed=spec["seed"], env=spec["env"]) for slot, side in jobs.job_policies(spec))
        session.add_all(JobDependency(job_id=job.id, depends_on_job_id=other) for other in jobs.waits_for(spec))
        session.flush()
        # One bulk INSERT: a crossplay job has up to `jobs.MAX_CROSSPLAY_PAIRS` tasks.
        tasks = _task_rows(job.id, spec, self.clock())
        if tasks:
            session.connection().execute(insert(Task.__table__), tasks)
        children: list[int] = []
        if spec["kind"] == "experiment":
            children = self._create_children(session, jobs.expand_experiment(spec), job.id, owner)
        return job.id, children

    def _create_children(self, session: Session, expanded: list[jobs.ChildJob], parent_id: int,
                         owner: str | None) -> list[int]:
        """An experiment's children (victims, attacks each depending on its victim, a crossplay on them
        all; each with its policies and tasks), written as a few bulk INSERTs (Core, RETURNING the ids
        in order), so that the largest experiment allowed (`jobs.MAX_EXPERIMENT_JOBS`) costs a few
        statements rather than one ORM flush per job on the event loop. A child is
        inserted in a batch after those of the siblings it refers to, whose ids its spec names."""
        now = self.clock()
        batches: list[list[jobs.ChildJob]] = []
        start = 0
        for index, child in enumerate(expanded):
            if not batches or any(sibling >= start for sibling in child.siblings):
                batches.append([])
                start = index
            batches[-1].append(child)
        ids: list[int] = []
        specs: list[dict[str, Any]] = []
        for batch in batches:
            batch_specs = [child.with_siblings(ids) for child in batch]
            rows = [{"kind": JobKind(s["kind"]), "name": s.get("name"), "spec": s, "parent_id": parent_id,
                     "timesteps_total": s.get("timesteps"), "created_at": now, "owner": owner} for s in batch_specs]
            ids.extend(_insert_jobs(session, rows))
            specs.extend(batch_specs)
        policies = [{"id": refs.policy_id(job_id, slot), "job_id": job_id, "slot": slot, "side": side,
                     "seed": s["seed"], "env": s["env"]}
                    for job_id, s in zip(ids, specs) for slot, side in jobs.job_policies(s)]
        dependencies = [{"job_id": job_id, "depends_on_job_id": other}
                        for job_id, s in zip(ids, specs) for other in jobs.waits_for(s)]
        tasks = [row for job_id, s in zip(ids, specs) for row in _task_rows(job_id, s, now)]
        for model, rows in ((Policy, policies), (JobDependency, dependencies), (Task, tasks)):
            if rows:
                session.connection().execute(insert(model.__table__), rows)
        return ids

    def cancel(self, msg: Cancel, peer: Peer = LOCAL) -> Message:
        with self.sessions() as session:
            with session.begin():
                job = session.get(Job, msg.job_id)
                exists, owner = job is not None, None if job is None else job.owner
            if not exists:
                return Error(ErrorCode.NOT_FOUND, f"job {msg.job_id} does not exist")
            if peer.permission != Permission.ADMIN and owner != peer.name:
                log.warning("refused to cancel job %d for %s: it was submitted %s", msg.job_id, peer,
                            "without a key" if owner is None else f"by key {owner!r}")
                whose = ("it was submitted without a client key (before keys had roles, or over --insecure): only "
                         "an admin key may cancel it") if owner is None else \
                    "it was submitted by another client key: only that key or an admin key may cancel it"
                return Error(ErrorCode.FORBIDDEN, f"Cancel refused: job {msg.job_id}: {whose}")
            cancelled = leases.cancel_job(session, msg.job_id, self.clock())
            if cancelled:
                self.scheduler.leases_ended()  # the leases of its tasks, and of its children's
            with session.begin():
                state = session.get(Job, msg.job_id, populate_existing=True).state
        if cancelled:
            log.info("job %d cancelled", msg.job_id)
        return Cancelled(cancelled, str(state))


def _task_rows(job_id: int, spec: dict[str, Any], now: float) -> list[dict[str, Any]]:
    """The tasks table rows of a validated job's tasks (`jobs.job_tasks`), for a bulk INSERT; a
    learner's names its policy (one lease per policy at a time)."""
    return [{"job_id": job_id, "kind": TaskKind(kind), "spec": jobs.stored_task_spec(task), "created_at": now,
             "policy_id": refs.policy_id(job_id, task.learner) if getattr(task, "learner", None) else None}
            for kind, task in jobs.job_tasks(spec)]


def _insert_jobs(session: Session, rows: list[dict[str, Any]]) -> list[int]:
    """INSERT job rows in batches; their ids, in the order of `rows`.

    SQLAlchemy keeps RETURNING in parameter order (`sort_by_parameter_order`) by batching where the
    database promises an order, as PostgreSQL does, but on SQLite by inserting one row per
    statement: half the time of a 250-job Submit. SQLite numbers the rows of one INSERT ... VALUES
    in VALUES order (each the largest id so far + 1, and the transaction, BEGIN IMMEDIATE, writes
    alone), and a later batch after an earlier one, so the ids sorted are the rows' ids in order;
    only the order RETURNING hands them back in is not promised."""
    jobs_table = Job.__table__
    conn = session.connection()
    if conn.dialect.name != "sqlite":
        return list(conn.execute(insert(jobs_table).returning(jobs_table.c.id, sort_by_parameter_order=True),
                                 rows).scalars())
    ids = sorted(conn.execute(insert(jobs_table).returning(jobs_table.c.id), rows).scalars())
    if len(ids) != len(rows) or ids[-1] - ids[0] != len(rows) - 1:  # not one contiguous run: never seen
        raise RuntimeError(f"SQLite numbered {len(rows)} new jobs {ids[0]}..{ids[-1]}, not contiguously")
    return ids


class _SessionLookup:
    """`jobs.Lookup` on a session (inside the Submit transaction, so validation and writes agree)."""

    def __init__(self, session: Session):
        self.session = session

    def job(self, job_id: int) -> jobs.JobInfo | None:
        job = self.session.get(Job, job_id)
        if job is None:
            return None
        slots = self.session.scalars(select(Policy.slot).where(Policy.job_id == job_id).order_by(Policy.id)).all()
        return jobs.JobInfo(kind=str(job.kind), state=str(job.state), policies=tuple(slots))

    def policy(self, policy_id: str) -> jobs.PolicyInfo | None:
        policy = self.session.get(Policy, policy_id)
        return None if policy is None else jobs.PolicyInfo(job_id=policy.job_id, side=policy.side, env=policy.env)

    def checkpoint_policy(self, sha256: str) -> str | None:
        return self.session.scalar(select(Checkpoint.policy_id).where(Checkpoint.sha256 == sha256))
