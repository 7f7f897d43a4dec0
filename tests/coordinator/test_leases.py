"""Leases and fenced results (`coordinator.leases`) on real database files.

Every test runs on a SQLite file in tmp_path and, when PBRL_TEST_POSTGRES_URL names a PostgreSQL
database that the tests may empty, on it too.
"""

import threading
import time

import pytest
from sqlalchemy import event, select

from contract import metrics
from coordinator import leases
from coordinator.db import make_engine, session_factory
from coordinator.models import (
    Checkpoint,
    Job,
    JobDependency,
    JobKind,
    JobState,
    Metric,
    Policy,
    Task,
    TaskKind,
    TaskState,
    Worker,
    WorkerState,
)

LEASE_S = 10.0




@pytest.fixture
def session(engine):
    with session_factory(engine)() as session:
        leases.register_worker(session, "w1", "host1", 2, "cpu", 2, now=0.0)
        leases.register_worker(session, "w2", "host2", 2, "cpu", 2, now=0.0)
        yield session


def add_job(session, kind=JobKind.SELFPLAY, roles=("shared",), priority=0, max_attempts=3, depends_on=(),
            parent_id=None) -> tuple[int, list[int]]:
    """A job with one learner task per role; returns (job id, task ids)."""
    with session.begin():
        job = Job(kind=kind, spec={"kind": str(kind)}, timesteps_total=1000, parent_id=parent_id)
        session.add(job)
        session.flush()
        session.add_all(JobDependency(job_id=job.id, depends_on_job_id=other) for other in depends_on)
        tasks = []
        for role in roles:
            policy = Policy(id=f"{job.id}:{role}", job_id=job.id, slot=role, side="agent_0", seed=0, env="test_rps")
            session.add(policy)
            session.flush()
            tasks.append(Task(job_id=job.id, kind=TaskKind.TRAIN, policy_id=policy.id, spec={},
                              priority=priority, max_attempts=max_attempts))
        session.add_all(tasks)
        session.flush()
        return job.id, [task.id for task in tasks]


def get(session, cls, key):
    """A fresh read of one row, outside any transaction the test keeps open."""
    with session.begin():
        return session.get(cls, key, populate_existing=True)


def renew(session, worker_id, reported, now):
    """A heartbeat, written at once (as the coordinator's next flush writes it); the stale leases."""
    heartbeats = leases.Heartbeats()
    stale = heartbeats.record(session, worker_id, reported, now, LEASE_S).stale
    heartbeats.flush(session)
    return stale


def reap(session, now, **kwargs):
    """`reap_expired` with no heartbeat pending: these tests write heartbeats when received (`renew`)."""
    return leases.reap_expired(session, leases.Heartbeats(), now, **kwargs)


def record(policy_id, iteration, timesteps, episode_return_mean=0.0):
    """A metrics record as a learner sends it: `worker.procedures.update`'s dict (the fields that
    matter here) as `contract.metrics.record_of` makes it a MetricsRecord."""
    return metrics.record_of({"policy_id": policy_id, "role": "shared", "side": "agent_0", "iteration": iteration,
            "timesteps": timesteps, "episode_return_mean": episode_return_mean, "episode_count": 4,
            "pg_loss": -0.01, "v_loss": 0.5, "entropy": 1.0, "approx_kl": 0.01, "clipfrac": 0.1,
            "explained_variance": float("nan"), "kl_coef": 0.2, "learning_rate": 3e-4, "rollout_s": 0.5,
            "learn_s": 0.1, "steps_per_s": 1000.0})


# --- claiming -----------------------------------------------------------------------------------


def test_claim_takes_highest_priority_then_oldest_and_starts_the_job(session):
    job_low, (low,) = add_job(session)
    _, (high_old,) = add_job(session, priority=5)
    _, (high_new,) = add_job(session, priority=5)

    claimed = [leases.claim_task(session, "w1", now=1.0, lease_s=LEASE_S) for _ in range(4)]

    assert [t.id for t in claimed[:3]] == [high_old, high_new, low]
    assert claimed[3] is None
    first = get(session, Task, claimed[0].id)
    assert (first.state, first.lease_owner, first.lease_epoch, first.attempts, first.lease_expires_at) == (
        TaskState.LEASED, "w1", 1, 1, 1.0 + LEASE_S)
    job = get(session, Job, job_low)
    assert (job.state, job.started_at) == (JobState.RUNNING, 1.0)


def test_claim_filters_by_kind(session):
    add_job(session)
    assert leases.claim_task(session, "w1", 1.0, LEASE_S, kinds=[TaskKind.EVALUATE]) is None
    assert leases.claim_task(session, "w1", 1.0, LEASE_S, kinds=[TaskKind.TRAIN]) is not None


def test_unregistered_worker_cannot_claim(session):
    add_job(session)
    with pytest.raises(leases.UnknownWorker, match="not registered"):
        leases.claim_task(session, "stranger", 1.0, LEASE_S)


def test_two_claimers_never_get_the_same_task(engine, session):
    task_ids = []
    for _ in range(30):
        task_ids += add_job(session)[1]
    url = engine.url.render_as_string(hide_password=False)
    start = threading.Barrier(2)
    claims: dict[str, list[int]] = {"w1": [], "w2": []}
    errors = []

    def claimer(worker_id):
        # Its own engine: its own connections, as a second coordinator process would have.
        own_engine = make_engine(url)
        try:
            with session_factory(own_engine)() as own_session:
                start.wait()
                while (task := leases.claim_task(own_session, worker_id, 1.0, LEASE_S)) is not None:
                    claims[worker_id].append(task.id)
        except Exception as error:  # reported below: an exception in a thread would pass silently
            errors.append(error)
        finally:
            own_engine.dispose()

    threads = [threading.Thread(target=claimer, args=(w,)) for w in claims]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert not errors
    assert not set(claims["w1"]) & set(claims["w2"])
    assert sorted(claims["w1"] + claims["w2"]) == sorted(task_ids)
    with session.begin():
        epochs = session.scalars(select(Task.lease_epoch)).all()
    assert set(epochs) == {1}


def test_task_waits_until_its_dependencies_succeeded(session):
    victim_job, (victim_task,) = add_job(session)
    attack_job, (attack_task,) = add_job(session, kind=JobKind.ATTACK, roles=("adversary",), priority=10,
                                         depends_on=[victim_job])

    claimed = leases.claim_task(session, "w1", 1.0, LEASE_S)
    assert claimed.id == victim_task  # the attack has the higher priority but must wait
    assert leases.claim_task(session, "w2", 1.0, LEASE_S) is None

    assert leases.complete_task(session, victim_task, claimed.lease_epoch, {"timesteps": 1000}, now=2.0)
    assert get(session, Job, victim_job).state == JobState.SUCCEEDED
    assert leases.claim_task(session, "w2", 3.0, LEASE_S).id == attack_task


def test_dependents_of_a_failed_job_fail(session):
    victim_job, (victim_task,) = add_job(session)
    attack_job, (attack_task,) = add_job(session, kind=JobKind.ATTACK, roles=("adversary",), depends_on=[victim_job])
    claimed = leases.claim_task(session, "w1", 1.0, LEASE_S)

    leases.fail_task(session, victim_task, claimed.lease_epoch, "NaN loss", retryable=False, now=2.0)

    attack = get(session, Job, attack_job)
    assert attack.state == JobState.FAILED
    assert f"job {victim_job}" in attack.error
    assert get(session, Task, attack_task).state == TaskState.CANCELLED


def test_one_policy_is_never_leased_twice(session):
    job_id, (first,) = add_job(session)
    with session.begin():
        second = Task(job_id=job_id, kind=TaskKind.TRAIN, policy_id=f"{job_id}:shared", spec={})
        session.add(second)
    assert leases.claim_task(session, "w1", 1.0, LEASE_S).id == first
    assert leases.claim_task(session, "w2", 1.0, LEASE_S) is None


# --- renewing and reaping -----------------------------------------------------------------------


def test_renew_leases_extends_held_leases_and_reports_the_rest(session):
    add_job(session)
    add_job(session)
    mine = leases.claim_task(session, "w1", 0.0, LEASE_S)
    theirs = leases.claim_task(session, "w2", 0.0, LEASE_S)

    stale = renew(session, "w1", [(mine.id, 1), (theirs.id, 1), (mine.id, 7)], now=8.0)

    assert stale == [(theirs.id, 1), (mine.id, 7)]
    assert get(session, Task, mine.id).lease_expires_at == 18.0
    assert get(session, Task, theirs.id).lease_expires_at == 10.0
    assert get(session, Worker, "w1").last_heartbeat == 8.0
    assert reap(session, now=15.0) == [theirs.id]  # w1's renewed lease survives
    with pytest.raises(leases.UnknownWorker, match="not registered"):
        renew(session, "stranger", [(mine.id, 1)], 9.0)


def test_heartbeats_reach_the_database_only_when_flushed(session):
    add_job(session)
    task = leases.claim_task(session, "w1", 0.0, LEASE_S)
    heartbeats = leases.Heartbeats()

    outcome = heartbeats.record(session, "w1", [(task.id, task.lease_epoch)], now=8.0, lease_s=LEASE_S)

    assert outcome == leases.HeartbeatOutcome(stale=[], free_procs=1)  # w1 has 2 procs, 1 lease
    assert len(heartbeats) == 2  # one worker row, one lease
    assert get(session, Worker, "w1").last_heartbeat == 0.0
    assert get(session, Task, task.id).lease_expires_at == LEASE_S
    heartbeats.flush(session)
    assert len(heartbeats) == 0
    assert get(session, Worker, "w1").last_heartbeat == 8.0
    assert get(session, Task, task.id).lease_expires_at == 8.0 + LEASE_S


def test_reap_expired_writes_the_pending_heartbeats_before_it_decides(session):
    _, (kept,) = add_job(session)
    _, (lost,) = add_job(session)
    leases.claim_task(session, "w1", 0.0, LEASE_S)
    leases.claim_task(session, "w2", 0.0, LEASE_S)
    heartbeats = leases.Heartbeats()
    heartbeats.record(session, "w1", [(kept, 1)], now=9.0, lease_s=LEASE_S)  # in memory only

    # Both leases ran out at 10 in the database; w1's heartbeat at 9 renewed its own to 19.
    assert leases.reap_expired(session, heartbeats, now=15.0, heartbeat_timeout_s=12.0) == [lost]

    assert get(session, Task, kept).state == TaskState.LEASED
    assert get(session, Worker, "w1").state == WorkerState.ALIVE
    assert get(session, Worker, "w2").state == WorkerState.LOST


def test_a_flushed_heartbeat_changes_neither_a_newer_registration_nor_an_ended_lease(session):
    add_job(session)
    add_job(session)
    done = leases.claim_task(session, "w1", 0.0, LEASE_S)
    moved = leases.claim_task(session, "w1", 0.0, LEASE_S)
    heartbeats = leases.Heartbeats()
    heartbeats.record(session, "w1", [(done.id, 1), (moved.id, 1)], now=3.0, lease_s=LEASE_S)
    # Before the flush: w1 registers again, one task completes, the other is reaped and re-leased.
    leases.register_worker(session, "w1", "host1", 2, "cpu", 2, now=5.0)
    leases.complete_task(session, done.id, 1, {}, now=5.0)
    leases.reap_expired(session, leases.Heartbeats(), now=LEASE_S + 1)
    leases.claim_task(session, "w2", LEASE_S + 1, LEASE_S)

    heartbeats.flush(session)

    assert get(session, Worker, "w1").last_heartbeat == 5.0
    assert get(session, Task, done.id).lease_expires_at is None
    again = get(session, Task, moved.id)
    assert (again.lease_owner, again.lease_epoch, again.lease_expires_at) == ("w2", 2, 2 * LEASE_S + 1)


def test_a_heartbeat_counts_as_busy_what_either_side_holds(session):
    add_job(session)
    add_job(session)
    task = leases.claim_task(session, "w1", 0.0, LEASE_S)
    heartbeats = leases.Heartbeats()
    # A lease the worker never heard of (its reply was lost) fills a process until it expires ...
    assert heartbeats.record(session, "w1", [], 1.0, LEASE_S).free_procs == 1
    # ... and so does a task that just finished, while the worker still lists it.
    leases.complete_task(session, task.id, task.lease_epoch, {}, now=2.0)
    heartbeats.ended((task.id, task.lease_epoch))  # as the coordinator tells it
    outcome = heartbeats.record(session, "w1", [(task.id, task.lease_epoch)], 3.0, LEASE_S)
    assert outcome == leases.HeartbeatOutcome(stale=[(task.id, task.lease_epoch)], free_procs=1)


def test_expired_lease_is_requeued_and_its_epoch_bumped_at_the_next_claim(session):
    _, (task_id,) = add_job(session)
    first_epoch = leases.claim_task(session, "w1", 0.0, LEASE_S).lease_epoch
    renew(session, "w2", [], now=5.0)  # w2 stays alive

    assert reap(session, now=5.0) == []
    assert reap(session, now=LEASE_S + 1) == [task_id]

    task = get(session, Task, task_id)
    assert (task.state, task.lease_expires_at) == (TaskState.QUEUED, None)
    assert "lease expired" in task.last_error and "'w1'" in task.last_error
    second = get(session, Task, leases.claim_task(session, "w2", LEASE_S + 2, LEASE_S).id)
    assert (second.id, second.lease_epoch, second.attempts, second.lease_owner) == (task_id, 2, 2, "w2")
    # w1 comes back late: its results are discarded and the new lease is untouched
    assert not leases.complete_task(session, task_id, first_epoch, {}, now=LEASE_S + 3)
    assert renew(session, "w1", [(task_id, first_epoch)], LEASE_S + 3) == [(task_id, 1)]
    assert get(session, Task, task_id).state == TaskState.LEASED


def test_lost_worker_leases_are_requeued(session):
    _, (task_id,) = add_job(session)
    leases.claim_task(session, "w1", 0.0, lease_s=1000.0)  # the lease itself is far from expiring

    assert reap(session, now=20.0, heartbeat_timeout_s=30.0) == []
    assert reap(session, now=31.0, heartbeat_timeout_s=30.0) == [task_id]

    assert get(session, Worker, "w1").state == WorkerState.LOST
    task = get(session, Task, task_id)
    assert task.state == TaskState.QUEUED and "no heartbeat for 30 s" in task.last_error
    # a heartbeat brings the worker back, but not its lease
    assert renew(session, "w1", [(task_id, 1)], 32.0) == [(task_id, 1)]
    assert get(session, Worker, "w1").state == WorkerState.ALIVE


# --- completing and failing ---------------------------------------------------------------------


def test_stale_epoch_is_rejected_everywhere(session):
    job_id, (task_id,) = add_job(session)
    task = leases.claim_task(session, "w1", 0.0, LEASE_S)
    policy_id = task.policy_id
    stale = task.lease_epoch - 1

    assert not leases.complete_task(session, task_id, stale, {"x": 1}, now=1.0)
    assert leases.fail_task(session, task_id, stale, "boom", retryable=False, now=1.0) is None
    assert leases.record_metrics(session, task_id, stale, [record(policy_id, 1, 100)], now=1.0) == 0
    assert not leases.record_checkpoint(session, task_id, stale, sha256="a" * 64, policy_id=policy_id,
                                        timesteps=100, iteration=1, size_bytes=10, metadata={}, now=1.0)

    task = get(session, Task, task_id)
    assert (task.state, task.result, task.last_error) == (TaskState.LEASED, None, None)
    with session.begin():
        assert session.scalars(select(Metric)).all() == []
        assert session.scalars(select(Checkpoint)).all() == []
    assert get(session, Job, job_id).state == JobState.RUNNING


def test_completing_the_last_task_succeeds_the_job(session):
    job_id, task_ids = add_job(session, kind=JobKind.PBRL, roles=("protagonist", "opponent_0"))
    claimed = [leases.claim_task(session, w, 0.0, LEASE_S) for w in ("w1", "w2")]

    assert leases.complete_task(session, claimed[0].id, 1, {"timesteps": 1000}, now=1.0)
    assert get(session, Job, job_id).state == JobState.RUNNING
    assert leases.complete_task(session, claimed[1].id, 1, None, now=2.0)

    job = get(session, Job, job_id)
    assert (job.state, job.finished_at, job.error) == (JobState.SUCCEEDED, 2.0, None)
    assert get(session, Task, claimed[0].id).result == {"timesteps": 1000}
    assert not leases.complete_task(session, claimed[0].id, 1, {}, now=3.0)  # once only


def test_max_attempts_fails_the_task_and_its_job_with_the_error(session):
    job_id, (task_id, sibling_id) = add_job(session, roles=("agent_0", "adversary_0"), max_attempts=2)
    other_job, (other_task,) = add_job(session)

    first = leases.claim_task(session, "w1", 0.0, LEASE_S, kinds=[TaskKind.TRAIN])
    assert first.id == task_id
    assert leases.fail_task(session, task_id, 1, "non-finite PPO loss", retryable=True, now=1.0) == TaskState.QUEUED
    assert get(session, Job, job_id).state == JobState.RUNNING
    second = leases.claim_task(session, "w1", 2.0, LEASE_S)
    assert (second.id, second.attempts) == (task_id, 2)
    assert leases.fail_task(session, task_id, 2, "non-finite PPO loss", retryable=True, now=3.0) == TaskState.FAILED

    job = get(session, Job, job_id)
    assert job.state == JobState.FAILED
    assert "failed after 2 attempt(s): non-finite PPO loss" in job.error and f"policy {job_id}:agent_0" in job.error
    assert get(session, Task, sibling_id).state == TaskState.CANCELLED
    # the other jobs go on
    assert leases.claim_task(session, "w2", 4.0, LEASE_S).id == other_task
    assert get(session, Job, other_job).state == JobState.RUNNING


def test_expired_lease_at_max_attempts_fails_the_job(session):
    job_id, (task_id,) = add_job(session, max_attempts=1)
    leases.claim_task(session, "w1", 0.0, LEASE_S)
    renew(session, "w1", [], now=LEASE_S + 1)  # alive, but the lease was not renewed

    assert reap(session, now=LEASE_S + 1) == [task_id]

    assert get(session, Task, task_id).state == TaskState.FAILED
    job = get(session, Job, job_id)
    assert job.state == JobState.FAILED and "lease expired" in job.error


def test_a_lease_that_checkpointed_does_not_use_up_the_attempts(session):
    job_id, (task_id,) = add_job(session, max_attempts=2)
    for epoch in range(1, 6):  # five worker losses, each after some progress: the task goes on
        task = leases.claim_task(session, "w1", 10.0 * epoch, LEASE_S)
        assert (task.id, task.lease_epoch, task.attempts) == (task_id, epoch, 1)
        assert leases.record_checkpoint(session, task_id, epoch, sha256=f"{epoch:064x}", policy_id=f"{job_id}:shared",
                                        timesteps=100 * epoch, iteration=epoch, size_bytes=1, metadata={},
                                        now=10.0 * epoch + 1)
        assert reap(session, now=10.0 * epoch + LEASE_S + 1) == [task_id]
        assert get(session, Task, task_id).state == TaskState.QUEUED
    # Losses without progress count again, up to max_attempts.
    leases.claim_task(session, "w1", 100.0, LEASE_S)
    assert reap(session, now=100.0 + LEASE_S + 1) == [task_id]
    leases.claim_task(session, "w1", 200.0, LEASE_S)
    assert reap(session, now=200.0 + LEASE_S + 1) == [task_id]
    assert get(session, Task, task_id).state == TaskState.FAILED
    assert "failed after 2 attempt(s)" in get(session, Job, job_id).error


def test_non_retryable_failure_fails_at_once(session):
    job_id, (task_id,) = add_job(session, max_attempts=5)
    leases.claim_task(session, "w1", 0.0, LEASE_S)
    assert leases.fail_task(session, task_id, 1, "bad checkpoint abc", retryable=False, now=1.0) == TaskState.FAILED
    assert "bad checkpoint abc" in get(session, Job, job_id).error


def test_cancel_job_stops_its_tasks(session):
    job_id, (leased_id, queued_id) = add_job(session, roles=("agent_0", "adversary_0"))
    leased = leases.claim_task(session, "w1", 0.0, LEASE_S)

    assert leases.cancel_job(session, job_id, now=1.0)
    assert not leases.cancel_job(session, job_id, now=2.0)

    assert get(session, Job, job_id).state == JobState.CANCELLED
    assert get(session, Task, queued_id).state == TaskState.CANCELLED
    assert renew(session, "w1", [(leased_id, leased.lease_epoch)], 2.0) == [(leased_id, 1)]
    assert leases.claim_task(session, "w2", 2.0, LEASE_S) is None


def test_cancelling_a_large_experiment_takes_a_few_statements(session):
    # 50 victims and 200 attacks (4 per victim), as an experiment expands (contract.jobs), one victim
    # succeeded and one leased; outside it, a job waiting for one of its victims.
    with session.begin():
        experiment = Job(kind=JobKind.EXPERIMENT, spec={}, name="sweep")
        session.add(experiment)
    victims = [add_job(session, parent_id=experiment.id, priority=1)[0] for _ in range(50)]
    attacks = [add_job(session, kind=JobKind.ATTACK, roles=("adversary",), parent_id=experiment.id,
                       depends_on=[victim])[0] for victim in victims for _ in range(4)]
    outside, _ = add_job(session, kind=JobKind.EVALUATE, roles=(), depends_on=[victims[7]])
    done = leases.claim_task(session, "w1", 1.0, LEASE_S)
    leases.complete_task(session, done.id, done.lease_epoch, None, now=1.5)
    leased = leases.claim_task(session, "w1", 2.0, LEASE_S)
    assert (done.job_id, leased.job_id) == (victims[0], victims[1])

    statements = []

    def count(conn, cursor, statement, *rest):
        statements.append(statement)

    engine = session.get_bind()
    event.listen(engine, "before_cursor_execute", count)
    try:
        start = time.perf_counter()
        assert leases.cancel_job(session, experiment.id, now=3.0)
        elapsed = time.perf_counter() - start
    finally:
        event.remove(engine, "before_cursor_execute", count)
    # A few statements, whatever the number of children (ending them one by one took ~7 per child),
    # and the one job outside, failed with all a failure carries, a few more.
    assert len(statements) <= 20, statements
    assert elapsed < 5.0

    with session.begin():
        states = dict(session.execute(select(Job.id, Job.state).where(Job.parent_id == experiment.id)).all())
        assert states == {**{job: JobState.CANCELLED for job in victims[1:] + attacks}, victims[0]: JobState.SUCCEEDED}
        assert session.scalars(select(Job.error).where(Job.parent_id == experiment.id)).all() == [None] * 250
        assert set(session.scalars(select(Task.state).where(Task.job_id.in_(victims[1:] + attacks)))) == {
            TaskState.CANCELLED}
        assert set(session.scalars(select(Task.finished_at).where(Task.job_id.in_(victims[1:] + attacks)))) == {3.0}
    parent = get(session, Job, experiment.id)
    assert (parent.state, parent.error, parent.finished_at) == (JobState.CANCELLED, None, 3.0)
    waiting = get(session, Job, outside)
    assert waiting.state == JobState.FAILED and waiting.error == f"job {victims[7]}, which it depends on, cancelled"
    # The leased task's lease is over: stale at its worker's next heartbeat.
    assert renew(session, "w1", [(leased.id, leased.lease_epoch)], 4.0) == [(leased.id, leased.lease_epoch)]
    assert leases.claim_task(session, "w2", 4.0, LEASE_S) is None


def test_cancelling_a_child_ends_its_experiment_when_it_was_the_last(session):
    with session.begin():
        experiment = Job(kind=JobKind.EXPERIMENT, spec={}, name="sweep")
        session.add(experiment)
    first, _ = add_job(session, parent_id=experiment.id)
    second, _ = add_job(session, parent_id=experiment.id)
    task = leases.claim_task(session, "w1", 1.0, LEASE_S)
    leases.complete_task(session, task.id, task.lease_epoch, None, now=2.0)
    assert get(session, Job, experiment.id).state == JobState.RUNNING

    assert leases.cancel_job(session, second, now=3.0)
    parent = get(session, Job, experiment.id)
    assert parent.state == JobState.FAILED and parent.error == f"child jobs did not succeed: {second} cancelled"


def test_experiment_runs_and_ends_with_its_children(session):
    with session.begin():
        experiment = Job(kind=JobKind.EXPERIMENT, spec={}, name="sweep")
        session.add(experiment)
    victim_job, _ = add_job(session, parent_id=experiment.id)
    attack_job, _ = add_job(session, kind=JobKind.ATTACK, roles=("adversary",), parent_id=experiment.id,
                            depends_on=[victim_job])

    victim = leases.claim_task(session, "w1", 1.0, LEASE_S)
    assert get(session, Job, experiment.id).state == JobState.RUNNING
    leases.complete_task(session, victim.id, 1, None, now=2.0)
    assert get(session, Job, experiment.id).state == JobState.RUNNING
    attack = leases.claim_task(session, "w1", 3.0, LEASE_S)
    leases.fail_task(session, attack.id, 1, "adversary diverged", retryable=False, now=4.0)

    parent = get(session, Job, experiment.id)
    assert parent.state == JobState.FAILED
    assert parent.error == f"child jobs did not succeed: {attack_job} failed"


# --- results ------------------------------------------------------------------------------------


def test_metrics_of_a_dead_learner_are_superseded_not_double_counted(session):
    job_id, (task_id,) = add_job(session)
    policy_id = f"{job_id}:shared"
    dead_epoch = leases.claim_task(session, "w1", 0.0, LEASE_S).lease_epoch
    assert leases.record_metrics(session, task_id, dead_epoch,
                                 [record(policy_id, i, 100 * i, episode_return_mean=-1.0) for i in (1, 2, 3)],
                                 now=1.0) == 3
    assert leases.record_checkpoint(session, task_id, dead_epoch, sha256="c" * 64, policy_id=policy_id,
                                    timesteps=200, iteration=2, size_bytes=10, metadata={"iteration": 2}, now=1.0)
    assert get(session, Job, job_id).timesteps_done == 300
    # w1 dies after iteration 3; its successor resumes from the checkpoint (iteration 2)
    reap(session, now=LEASE_S + 1)
    successor_epoch = leases.claim_task(session, "w2", LEASE_S + 1, LEASE_S).lease_epoch
    assert leases.record_metrics(session, task_id, successor_epoch,
                                 [record(policy_id, i, 100 * i, episode_return_mean=1.0) for i in (3, 4)],
                                 now=LEASE_S + 2) == 2
    # a re-sent batch and the dead learner's late iteration 4 change nothing
    assert leases.record_metrics(session, task_id, successor_epoch, [record(policy_id, 4, 400)],
                                 now=LEASE_S + 3) == 0
    assert leases.record_metrics(session, task_id, dead_epoch, [record(policy_id, 4, 400, -1.0)],
                                 now=LEASE_S + 3) == 0

    with session.begin():
        rows = session.execute(select(Metric.iteration, Metric.timesteps, Metric.lease_epoch,
                                      Metric.episode_return_mean, Metric.explained_variance)
                               .order_by(Metric.iteration)).all()
    assert rows == [(1, 100, 1, -1.0, None), (2, 200, 1, -1.0, None), (3, 300, 2, 1.0, None), (4, 400, 2, 1.0, None)]
    assert get(session, Policy, policy_id).timesteps == 400
    assert get(session, Job, job_id).timesteps_done == 400


def test_delete_metrics_after_rewinds_progress_to_the_checkpoint(session):
    job_id, (task_id,) = add_job(session)
    policy_id = f"{job_id}:shared"
    leases.claim_task(session, "w1", 0.0, LEASE_S)
    leases.record_metrics(session, task_id, 1, [record(policy_id, i, 100 * i) for i in (1, 2, 3)], now=1.0)

    assert leases.delete_metrics_after(session, policy_id, iteration=1) == 2

    with session.begin():
        assert session.scalars(select(Metric.iteration)).all() == [1]
    assert get(session, Policy, policy_id).timesteps == 100
    assert get(session, Job, job_id).timesteps_done == 100


def test_record_metrics_rejects_a_policy_the_task_does_not_train(session):
    job_id, (task_id, _) = add_job(session, roles=("agent_0", "adversary_0"))
    leases.claim_task(session, "w1", 0.0, LEASE_S)
    with pytest.raises(ValueError, match="does not train"):
        leases.record_metrics(session, task_id, 1, [record(f"{job_id}:agent_0", 1, 100),
                                                    record(f"{job_id}:adversary_0", 1, 100)], now=1.0)
    with session.begin():
        assert session.scalars(select(Metric)).all() == []  # the valid first record was rolled back too


def test_checkpoints_are_recorded_once_and_the_latest_tracked(session):
    job_id, (task_id,) = add_job(session)
    policy_id = f"{job_id}:shared"
    leases.claim_task(session, "w1", 0.0, LEASE_S)

    def checkpoint(sha, timesteps, epoch=1):
        return leases.record_checkpoint(session, task_id, epoch, sha256=sha, policy_id=policy_id,
                                        timesteps=timesteps, iteration=timesteps // 100, size_bytes=123,
                                        metadata={"timesteps": timesteps}, now=1.0)

    assert checkpoint("a" * 64, 100)
    assert checkpoint("b" * 64, 200)
    assert checkpoint("b" * 64, 200)  # a re-sent upload of the same blob
    assert not checkpoint("c" * 64, 200)  # another blob for a slot this lease already filled

    assert get(session, Policy, policy_id).latest_checkpoint == "b" * 64
    row = get(session, Checkpoint, "a" * 64)
    assert (row.timesteps, row.iteration, row.size_bytes, row.meta, row.lease_epoch) == (100, 1, 123, {"timesteps": 100}, 1)
    # a successor writing a different blob at the same timesteps replaces the dead learner's
    reap(session, now=LEASE_S + 1)
    leases.claim_task(session, "w2", LEASE_S + 1, LEASE_S)
    assert checkpoint("d" * 64, 200, epoch=2)
    with session.begin():
        assert session.scalars(select(Checkpoint.sha256).order_by(Checkpoint.timesteps)).all() == ["a" * 64, "d" * 64]
    assert get(session, Policy, policy_id).latest_checkpoint == "d" * 64
