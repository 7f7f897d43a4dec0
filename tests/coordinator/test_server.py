"""The coordinator's request handling (`coordinator.server.Coordinator.handle`) on a real SQLite file.

No sockets here (tests/coordinator/test_cli.py runs the real server): messages go straight to
`handle` / `handle_frames`, with a clock the tests move.
"""

import contextlib
import hashlib
import random

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy import event, func, inspect, select, text, update
from sqlalchemy.exc import OperationalError

from contract.protocol import (
    PROTOCOL_VERSION, Cancel, CheckpointRequest, CheckpointUpload, CheckpointData, Error, Heartbeat, MetricsReport,
    Ack, Cancelled, ErrorCode, HeartbeatReply, OfferTaken, Query, Ready, Registered, RolloutAssigned,
    RolloutOffer, Submit, Submitted, TaskDone, TaskFailed, TrainTask, decode, encode,
)
from coordinator import leases
from coordinator.models import (Checkpoint, ExploitabilityResult, Job, JobDependency, LeaseRecord, Metric, Policy, Task,
                                Worker)
from coordinator.results import fill_held_crossings
from handling import TIMEOUT_S, meta, ok, record, start_coordinator, trained
from pbrl.progress import job_details

PUSH = {"agents": ["adversary_0", "agent_0"], "symmetric": False}
LASER = {"agents": ["player_0", "player_1"], "symmetric": True}


def submit(coord, **spec):
    return ok(coord.handle(Submit(spec)), Submitted).job_id


def join(coord, worker_id="w1", procs=1):
    ok(coord.handle(Ready(worker_id, "host", 2, "cpu", procs)), Registered)


def heartbeat(coord, worker_id="w1", leases=(), rollouts=()):
    return ok(coord.handle(Heartbeat(worker_id, list(leases), list(rollouts))), HeartbeatReply)


def idle(stale=()):
    """The reply to a heartbeat that is told of no task and no helper."""
    return HeartbeatReply(list(stale), [], [], [])


def count(coord, model):
    with coord.sessions() as session:
        return session.scalar(select(func.count()).select_from(model))


def row(coord, model, key):
    with coord.sessions() as session:
        return session.get(model, key)


@contextlib.contextmanager
def statements(coord):
    """The SQL statements the coordinator runs inside the block."""
    seen = []

    def record(conn, cursor, statement, *args):
        seen.append(statement)

    event.listen(coord.engine, "before_cursor_execute", record)
    try:
        yield seen
    finally:
        event.remove(coord.engine, "before_cursor_execute", record)


def blob_and_hash(content: bytes):
    return content, hashlib.sha256(content).hexdigest()


def upload(coord, task, policy_id, timesteps, iteration, content=None, epoch=None):
    blob, sha = blob_and_hash(content or f"{task.job_id}-{policy_id}-{timesteps}".encode())
    return coord.handle(CheckpointUpload(task.task_id, task.lease_epoch if epoch is None else epoch, sha,
                                         meta(policy_id, timesteps, iteration), blob)), sha


def test_ready_and_heartbeat_assign_a_train_task_with_its_spec(coord):
    job_id = submit(coord, kind="pbrl", env="simple_push", game=PUSH, timesteps=10000, opponents=2, side="agent_0",
                    seed=3, checkpoint_every=5000)
    with coord.sessions() as session:
        policies = {p.id: (p.slot, p.side, p.seed) for p in session.scalars(select(Policy))}
    assert policies == {f"{job_id}:protagonist": ("protagonist", "agent_0", 3),
                        f"{job_id}:opponent_0": ("opponent_0", "adversary_0", 3),
                        f"{job_id}:opponent_1": ("opponent_1", "adversary_0", 3)}
    reply = ok(coord.handle(Ready("w1", "host", 2, "cpu", 2)))
    assert reply == Registered(heartbeat_interval_s=1.0, heartbeat_timeout_s=TIMEOUT_S, lease_s=TIMEOUT_S)
    body = heartbeat(coord)
    assert body.stale == []
    (task,) = body.tasks
    assert task.job_id == job_id and task.kind == "train" and task.lease_epoch == 1
    assert task.spec == TrainTask(procedure="pbrl", env="simple_push", env_options={}, timesteps=10000, seed=3,
                                  preset="paper", overrides={}, opponents=2, side="agent_0", checkpoint_every=5000,
                                  rollout_helpers=0, learner=None, victim_sha256=None, resume=None)
    # the lease is renewed, nothing new to claim; a lease it does not hold is reported stale
    assert heartbeat(coord, leases=[(task.task_id, 1), (task.task_id, 7)]) == idle([(task.task_id, 7)])


def test_heartbeat_claims_only_as_many_tasks_as_free_procs(coord):
    for seed in range(3):
        submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000, seed=seed)
    join(coord, procs=2)
    assert len(heartbeat(coord).tasks) == 2
    assert heartbeat(coord).tasks == []


def test_heartbeats_are_written_at_the_flush_and_when_the_coordinator_stops(tmp_path, clock):
    coord = start_coordinator(tmp_path, clock)
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord)
    (task,) = heartbeat(coord).tasks
    clock.now += 2
    heartbeat(coord, leases=[(task.task_id, task.lease_epoch)])
    assert row(coord, Worker, "w1").last_heartbeat == 1000.0  # still the registration's
    assert row(coord, Task, task.task_id).lease_expires_at == 1000.0 + TIMEOUT_S
    coord.flush_heartbeats()
    assert row(coord, Worker, "w1").last_heartbeat == 1002.0
    assert row(coord, Task, task.task_id).lease_expires_at == 1002.0 + TIMEOUT_S
    clock.now += 2
    heartbeat(coord, leases=[(task.task_id, task.lease_epoch)])
    coord.close()
    restarted = start_coordinator(tmp_path, clock)
    try:
        assert row(restarted, Worker, "w1").last_heartbeat == 1004.0
    finally:
        restarted.close()


def test_a_worker_keeps_its_lease_across_a_coordinator_killed_between_flushes(tmp_path, clock):
    crashed = start_coordinator(tmp_path, clock)
    submit(crashed, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    submit(crashed, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(crashed, "w1")
    join(crashed, "w2")
    (kept,) = heartbeat(crashed, "w1").tasks
    (lost,) = heartbeat(crashed, "w2").tasks
    clock.now += TIMEOUT_S - 1
    heartbeat(crashed, "w1", [(kept.task_id, kept.lease_epoch)])
    # Killed before its next flush: that heartbeat never reached the database.
    crashed.heartbeats = leases.Heartbeats()
    crashed.close()
    clock.now += 2
    restarted = start_coordinator(tmp_path, clock)
    try:
        started_at = clock.now
        # By the database, both leases have run out; w1 reconnects and heartbeats, w2 does not.
        assert row(restarted, Task, kept.task_id).lease_expires_at < started_at
        clock.now += 1
        assert heartbeat(restarted, "w1", [(kept.task_id, kept.lease_epoch)]) == idle()
        # The reaper's first pass, one heartbeat timeout after the start (as `serve` runs it).
        clock.now = started_at + TIMEOUT_S
        assert restarted.reap() == [lost.task_id]
        assert heartbeat(restarted, "w1", [(kept.task_id, kept.lease_epoch)]).stale == []
    finally:
        restarted.close()


def test_a_claim_is_skipped_while_nothing_can_be_claimable(coord, clock):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    for worker_id in ("w1", "w2", "w3"):
        join(coord, worker_id)
    (first,) = heartbeat(coord, "w1").tasks
    assert heartbeat(coord, "w2").tasks == []  # this claim found the queue empty ...
    with statements(coord) as seen:
        assert heartbeat(coord, "w3").tasks == []
    assert not [sql for sql in seen if sql.startswith("UPDATE tasks")]  # ... so this one is not tried
    # A submit makes a task claimable again ...
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    (second,) = heartbeat(coord, "w2").tasks
    assert heartbeat(coord, "w3").tasks == []
    # ... and so does a requeue: w1 falls silent, w2 and w3 do not.
    clock.now += TIMEOUT_S + 1
    heartbeat(coord, "w2", [(second.task_id, second.lease_epoch)])
    heartbeat(coord, "w3")
    assert coord.reap() == [first.task_id]
    (again,) = heartbeat(coord, "w3").tasks
    assert (again.task_id, again.lease_epoch) == (first.task_id, 2)


def test_a_retryable_failure_makes_its_task_claimable_again(coord):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord, "w1")
    join(coord, "w2")
    (task,) = heartbeat(coord, "w1").tasks
    assert heartbeat(coord, "w2").tasks == []
    assert coord.handle(TaskFailed(task.task_id, task.lease_epoch, "out of memory", True)) == Ack("queued")
    (again,) = heartbeat(coord, "w2").tasks
    assert (again.task_id, again.lease_epoch) == (task.task_id, 2)


def test_a_database_made_before_an_index_existed_gets_it_at_the_start(tmp_path, clock):
    coord = start_coordinator(tmp_path, clock)
    with coord.engine.begin() as conn:
        conn.execute(text("DROP INDEX ix_tasks_lease_owner"))
    coord.close()
    restarted = start_coordinator(tmp_path, clock)
    try:
        assert "ix_tasks_lease_owner" in {index["name"] for index in inspect(restarted.engine).get_indexes("tasks")}
    finally:
        restarted.close()


def test_an_unregistered_worker_is_told_to_send_ready(coord):
    reply = coord.handle(Heartbeat("ghost", []))
    assert isinstance(reply, Error) and reply.code == "unknown_worker"


def test_results_under_a_stale_epoch_are_rejected_and_not_recorded(coord, clock):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord)
    (task,) = heartbeat(coord).tasks
    stale = task.lease_epoch + 1
    reply = coord.handle(MetricsReport(task.task_id, stale, [record("shared", 1, 20000)]))
    assert isinstance(reply, Error) and reply.code == "stale_lease"
    reply, sha = upload(coord, task, "shared", 20000, 1, epoch=stale)
    assert isinstance(reply, Error) and reply.code == "stale_lease"
    assert not coord.store.has(sha)
    for message in (TaskDone(task.task_id, stale, trained()), TaskFailed(task.task_id, stale, "boom", True)):
        assert coord.handle(message).code == "stale_lease"
    assert count(coord, Metric) == 0 and count(coord, Checkpoint) == 0
    # under the current epoch the same results are recorded
    assert coord.handle(MetricsReport(task.task_id, task.lease_epoch, [record("shared", 1, 20000)])) == Ack("leased")
    assert count(coord, Metric) == 1
    assert upload(coord, task, "shared", 20000, 1)[0] == Ack("leased")
    with coord.sessions() as session:
        assert session.get(Policy, f"{task.job_id}:shared").latest_checkpoint == sha
    assert coord.handle(TaskDone(task.task_id, task.lease_epoch, trained())) == Ack("succeeded")
    assert coord.handle(Query("SELECT state FROM jobs")).rows == [["succeeded"]]


def test_a_checkpoint_whose_hash_does_not_match_is_rejected(coord):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord)
    (task,) = heartbeat(coord).tasks
    _, other_sha = blob_and_hash(b"other bytes")
    reply = coord.handle(CheckpointUpload(task.task_id, task.lease_epoch, other_sha,
                                          meta("shared", 20000, 1), b"payload"))
    assert isinstance(reply, Error) and reply.code == "hash_mismatch" and other_sha in reply.message
    assert count(coord, Checkpoint) == 0 and not coord.store.has(other_sha)
    reply = coord.handle(CheckpointUpload(task.task_id, task.lease_epoch, "not-a-hash",
                                          meta("shared", 20000, 1), b"payload"))
    assert reply.code == "bad_hash"


def test_metrics_out_of_range_are_refused_and_nothing_of_the_report_is_recorded(coord):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord)
    (task,) = heartbeat(coord).tasks
    for records in ([record("shared", 1, 10_000), record("shared", 2, int(9e18))],
                    [record("shared", -5, 10_000)], [record("shared", 2, 20_000), record("shared", 1, 10_000)]):
        reply = coord.handle(MetricsReport(task.task_id, task.lease_epoch, records))
        assert reply.code == ErrorCode.BAD_RECORD and "nothing was recorded" in reply.message, reply
    assert count(coord, Metric) == 0


def test_a_refused_upload_leaves_no_blob_and_the_quota_counts_recorded_checkpoints(coord):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord)
    (task,) = heartbeat(coord).tasks
    reply, sha = upload(coord, task, "shared", 20000, 1, content=b"recorded")
    assert reply == Ack("leased")
    used = coord.store.used_bytes
    for _ in range(3):  # another checkpoint at the same timesteps: refused after its blob was stored
        reply, other = upload(coord, task, "shared", 20000, 1, content=b"in conflict")
        assert reply.code == ErrorCode.CHECKPOINT_CONFLICT and "was not recorded" in reply.message
        assert not coord.store.has(other) and coord.store.used_bytes == used
    assert coord.store.has(sha) and count(coord, Checkpoint) == 1


def test_checkpoints_are_served_from_the_store(coord):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord)
    (task,) = heartbeat(coord).tasks
    _, sha = upload(coord, task, "shared", 20000, 1, content=b"weights")
    assert coord.handle(CheckpointRequest(sha)) == CheckpointData(sha, b"weights")
    assert coord.handle(CheckpointRequest("0" * 64)).code == "not_found"


def test_a_requeued_task_resumes_from_the_last_complete_set_of_checkpoints(coord, clock):
    job_id = submit(coord, kind="selfplay", env="simple_push", game=PUSH, timesteps=20000)
    join(coord, "w1")
    (task,) = heartbeat(coord, "w1").tasks
    lease = (task.task_id, task.lease_epoch)
    ok(coord.handle(MetricsReport(*lease, [record(p, i, 5000 * i) for i in (1, 2, 3)
                                           for p in ("adversary_0", "agent_0")])))
    resume = {}
    for policy in ("adversary_0", "agent_0"):
        reply, resume[policy] = upload(coord, task, policy, 5000, 1)
        ok(reply, Ack)
    upload(coord, task, "agent_0", 10000, 2)  # the worker died before adversary_0's at 10000
    # w1 goes silent: after the heartbeat timeout the reaper takes its lease back
    clock.now += TIMEOUT_S + 1
    assert coord.reap() == [task.task_id]
    join(coord, "w2")
    (again,) = heartbeat(coord, "w2").tasks
    assert again.task_id == task.task_id and again.lease_epoch == task.lease_epoch + 1
    assert again.spec.resume == resume
    # metrics past the resume point are superseded: the successor redoes iterations 2 and 3
    rows = coord.handle(Query("SELECT policy_id, iteration FROM metrics ORDER BY policy_id, iteration")).rows
    assert rows == [[f"{job_id}:adversary_0", 1], [f"{job_id}:agent_0", 1]]
    assert coord.handle(Query("SELECT timesteps_done FROM jobs")).rows == [[5000]]
    # the dead worker's late results are discarded
    assert coord.handle(MetricsReport(*lease, [record("agent_0", 2, 10000)])).code == "stale_lease"
    assert heartbeat(coord, "w1", [lease]).stale == [lease]


def test_an_attack_waits_for_its_victim_and_records_exploitability(coord):
    victim_job = submit(coord, kind="pbrl", env="laser_tag", game=LASER, timesteps=20000, opponents=1,
                        side="player_0")
    attack_job = submit(coord, kind="attack", env="laser_tag", game=LASER, timesteps=40000, side="player_1",
                        victim=f"{victim_job}:protagonist", seed=7)
    with coord.sessions() as session:
        assert session.scalars(select(JobDependency.depends_on_job_id)).all() == [victim_job]
    join(coord, procs=2)
    (task,) = heartbeat(coord).tasks  # only the victim is runnable
    assert task.job_id == victim_job
    _, sha = upload(coord, task, "protagonist", 20000, 1)
    upload(coord, task, "opponent_0", 20000, 1)
    ok(coord.handle(TaskDone(task.task_id, task.lease_epoch, trained())))
    (attack,) = heartbeat(coord).tasks
    assert attack.job_id == attack_job and attack.spec.victim_sha256 == sha
    bad = coord.handle(TaskDone(attack.task_id, attack.lease_epoch, trained()))
    assert bad.code == ErrorCode.BAD_RESULT and "threshold" in bad.message
    # No metrics stored: never exploited, whatever the result claims.
    ok(coord.handle(TaskDone(attack.task_id, attack.lease_epoch,
                             trained(0.0))), Ack)
    view = coord.handle(Query("SELECT attack_job_id, victim_job_id, victim_kind, population_size, adversary_seed, "
                              "threshold, timesteps_to_exploit, attack_timesteps FROM exploitability"))
    assert view.rows == [[attack_job, victim_job, "pbrl", 1, 7, 0.0, None, 40000]]


def curve_record(iteration, timesteps, mean_return):
    return record("adversary", iteration, timesteps, mean_return, 0 if mean_return is None else 4)


def exploited_at(coord, attack_job):
    """[[first crossing, held crossing]] of the attack's exploitability row"""
    return coord.handle(Query(f"SELECT timesteps_to_exploit, timesteps_to_exploit_held FROM exploitability_results "
                              f"WHERE attack_job_id = {attack_job}")).rows


def start_attack(coord):
    """A finished self-play victim and its attack, leased to w1 under its first epoch; (attack job, lease)."""
    victim_job = submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    attack_job = submit(coord, kind="attack", env="laser_tag", game=LASER, timesteps=40000, side="player_1",
                        victim=f"{victim_job}:shared")
    join(coord, "w1")
    (victim,) = heartbeat(coord, "w1").tasks
    upload(coord, victim, "shared", 20000, 1)
    ok(coord.handle(TaskDone(victim.task_id, victim.lease_epoch, trained())), Ack)
    (first,) = heartbeat(coord, "w1").tasks
    assert first.job_id == attack_job
    return attack_job, first


def lose_and_release(coord, clock, lost):
    """w1 falls silent with `lost`'s lease; w2 takes the task under the next epoch."""
    clock.now += TIMEOUT_S + 1
    assert coord.reap() == [lost.task_id]
    join(coord, "w2")
    (again,) = heartbeat(coord, "w2").tasks
    assert (again.task_id, again.lease_epoch) == (lost.task_id, lost.lease_epoch + 1)
    assert again.spec.resume is not None
    return again


def test_timesteps_to_exploit_is_computed_from_the_stored_curve_of_the_current_leases(coord, clock):
    attack_job, first = start_attack(coord)
    # The first lease crosses the threshold (0.5 > 0.25) at 20000 and checkpoints at 10000, then is
    # lost: its rows after the checkpoint (iterations 2 and 3) are superseded, the crossing with them.
    ok(coord.handle(MetricsReport(first.task_id, first.lease_epoch,
                                  [curve_record(1, 10000, None), curve_record(2, 20000, 0.5),
                                   curve_record(3, 30000, 0.1)])), Ack)
    upload(coord, first, "adversary", 10000, 1)
    again = lose_and_release(coord, clock, first)
    ok(coord.handle(MetricsReport(again.task_id, again.lease_epoch,
                                  [curve_record(2, 20000, 0.2), curve_record(3, 30000, 0.3),
                                   curve_record(4, 40000, 0.9)])), Ack)
    # A result cannot claim a crossing (TrainResult has no such field): the row holds the stored
    # curve's first crossing; it held two iterations, not three.
    ok(coord.handle(TaskDone(again.task_id, again.lease_epoch, trained(0.25))), Ack)
    assert exploited_at(coord, attack_job) == [[30000, None]]


def test_timesteps_to_exploit_counts_a_crossing_before_the_resume_point(coord, clock):
    attack_job, first = start_attack(coord)
    # Crossed at 10000, checkpointed at 20000, lost: the successor resumes after the crossing and
    # never sees it; the stored curve keeps it.
    ok(coord.handle(MetricsReport(first.task_id, first.lease_epoch,
                                  [curve_record(1, 10000, 1.0), curve_record(2, 20000, -1.0)])), Ack)
    upload(coord, first, "adversary", 20000, 2)
    again = lose_and_release(coord, clock, first)
    ok(coord.handle(MetricsReport(again.task_id, again.lease_epoch,
                                  [curve_record(3, 30000, -1.0), curve_record(4, 40000, -1.0)])), Ack)
    ok(coord.handle(TaskDone(again.task_id, again.lease_epoch, trained(0.0))),
       Ack)
    assert exploited_at(coord, attack_job) == [[10000, None]]


def test_the_held_crossing_is_stored_and_filled_in_for_rows_recorded_before_it(coord, clock):
    attack_job, lease = start_attack(coord)
    # Crosses at 10000 and falls back; crosses again at 30000 and holds through 50000. The iteration
    # without episodes (40000) neither counts nor ends the run.
    curve = [(10000, 0.5), (20000, -0.5), (30000, 0.6), (40000, None), (50000, 0.7), (60000, 0.8)]
    ok(coord.handle(MetricsReport(lease.task_id, lease.lease_epoch,
                                  [curve_record(i, t, r) for i, (t, r) in enumerate(curve, 1)])), Ack)
    ok(coord.handle(TaskDone(lease.task_id, lease.lease_epoch, trained(0.0))), Ack)
    assert exploited_at(coord, attack_job) == [[10000, 30000]]
    # A database of a pbrl before the held crossing: its migration adds the column empty.
    with coord.sessions.begin() as session:
        session.execute(update(ExploitabilityResult).values(timesteps_to_exploit_held=None))
    assert fill_held_crossings(coord.sessions) == 1
    assert exploited_at(coord, attack_job) == [[10000, 30000]]
    assert fill_held_crossings(coord.sessions) == 0


def test_an_experiment_expands_into_jobs_with_dependencies(coord):
    body = ok(coord.handle(Submit({"kind": "experiment", "name": "sweep", "env": "simple_push", "game": PUSH,
                                   "victim_timesteps": 5000, "selfplay": True, "pbrl_opponents": [2],
                                   "victim_seeds": [0, 1], "adversary_seeds": [0, 1], "victim_side": "agent_0"})))
    assert len(body.children) == 4 + 8
    assert count(coord, Job) == 13 and count(coord, Task) == 12 and count(coord, JobDependency) == 8
    rows = coord.handle(Query("SELECT spec FROM jobs WHERE kind = 'attack' ORDER BY id LIMIT 1")).rows
    assert f'"victim": "{body.children[0]}:agent_0"' in rows[0][0]
    ok(coord.handle(Cancel(body.job_id)), Cancelled)
    assert coord.handle(Query("SELECT DISTINCT state FROM jobs")).rows == [["cancelled"]]


def test_an_invalid_spec_writes_nothing_and_names_the_field(coord):
    reply = coord.handle(Submit({"kind": "pbrl", "env": "simple_push", "game": PUSH, "timesteps": 0, "opponents": 0,
                                 "side": "agent_0"}))
    assert isinstance(reply, Error) and reply.code == "invalid_spec"
    assert "timesteps:" in reply.message and "opponents:" in reply.message
    reply = coord.handle(Submit({"kind": "attack", "env": "simple_push", "game": PUSH, "timesteps": 5000,
                                 "side": "adversary_0", "victim": "41:protagonist"}))
    assert reply.code == "invalid_spec" and "victim: job 41 does not exist" in reply.message
    assert count(coord, Job) == 0 and count(coord, Policy) == 0 and count(coord, Task) == 0


class FakeRouter:
    """What `Coordinator._drain` uses of a ROUTER socket: queued (identity, message) pairs come in as
    frames; the replies sent are kept as (identity, reply type). `arrive_after` maps a reply's
    index to messages that arrive once it is sent (while the loop is busy with the next one)."""

    def __init__(self, *messages, arrive_after=None):
        self.waiting = [self.frames(identity, message) for identity, message in messages]
        self.arrive_after = arrive_after or {}
        self.sent = []
        self.replies = []

    @staticmethod
    def frames(identity, message):
        import zmq
        return [zmq.Frame(identity), *(zmq.Frame(bytes(frame)) for frame in encode(message))]

    def getsockopt(self, option):
        import zmq
        assert option == zmq.EVENTS
        return zmq.POLLIN if self.waiting else 0

    def recv_multipart(self, flags=0, copy=True):
        import zmq
        if not self.waiting:
            raise zmq.Again()
        return self.waiting.pop(0)

    def send_multipart(self, frames, copy=True):
        reply = decode([bytes(frame) for frame in frames[1:]])
        self.sent.append((frames[0], type(reply).__name__))
        self.replies.append((frames[0], reply))
        for identity, message in self.arrive_after.get(len(self.sent), ()):
            self.waiting.append(self.frames(identity, message))


def test_a_drain_answers_submit_and_cancel_after_the_rest(coord):
    spec = {"kind": "selfplay", "env": "laser_tag", "game": LASER, "timesteps": 20000}
    socket = FakeRouter((b"a", Submit(spec)), (b"b", Query("SELECT 1")), (b"a", Query("SELECT 2")),
                        (b"c", Cancel(999)), (b"d", Query("SELECT 3")),
                        # the worker heartbeats while the Submit is written: answered before the Cancel
                        arrive_after={3: [(b"e", Query("SELECT 4"))]})
    coord._drain(socket)
    # a's Query waits behind its own Submit (each peer's replies keep the order of its requests), and
    # goes as soon as it is answered; the Cancel waits its turn, since other requests keep coming.
    assert socket.sent == [(b"b", "QueryResult"), (b"d", "QueryResult"), (b"a", "Submitted"),
                           (b"a", "QueryResult"), (b"e", "QueryResult")]
    coord.fairness.not_before = 0.0  # the loop's time has come for it
    coord._drain(socket)
    assert socket.sent[5:] == [(b"c", "Error")]


@contextlib.contextmanager
def commits(coord, fail_first=False):
    """The COMMITs the coordinator's engine runs inside the block; `fail_first`: the first one fails,
    as a full disk would fail it."""
    seen = []

    def on_commit(conn):
        seen.append(conn)
        if fail_first and len(seen) == 1:
            raise OperationalError("COMMIT", {}, Exception("disk I/O error"))

    event.listen(coord.engine, "commit", on_commit)
    try:
        yield seen
    finally:
        event.remove(coord.engine, "commit", on_commit)


@pytest.fixture
def unhurried_batches(coord):
    """Batches that end only when nothing more waits, however slow this machine is today."""
    coord.batches.max_s = 60.0


def selfplay_jobs(coord, count):
    return [submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000) for _ in range(count)]


def test_a_burst_of_claims_and_completions_is_answered_in_one_transaction(coord, unhurried_batches):
    jobs = selfplay_jobs(coord, 4)
    workers = [f"w{i}".encode() for i in range(4)]
    socket = FakeRouter(*((w, Ready(w.decode(), "host", 2, "cpu", 1)) for w in workers))
    with commits(coord) as seen:
        coord._drain(socket)
    assert len(seen) == 1 and [kind for _, kind in socket.sent] == ["Registered"] * 4
    socket = FakeRouter(*((w, Heartbeat(w.decode(), [])) for w in workers))
    with commits(coord) as seen:
        coord._drain(socket)
    tasks = {w: reply.tasks[0] for w, reply in socket.replies}
    assert len(seen) == 1 and sorted(task.job_id for task in tasks.values()) == jobs
    # Completions and the heartbeats after them, interleaved: still one transaction, and the
    # heartbeats see the completions made before them in it.
    socket = FakeRouter(*((w, message) for w in workers for message in (
        TaskDone(tasks[w].task_id, tasks[w].lease_epoch, trained()),
        Heartbeat(w.decode(), [(tasks[w].task_id, tasks[w].lease_epoch)]))))
    with commits(coord) as seen:
        coord._drain(socket)
    assert len(seen) == 1
    assert [(w, kind) for w, kind in socket.sent] == [(w, kind) for w in workers for kind in ("Ack", "HeartbeatReply")]
    assert all(reply.stale for _, reply in socket.replies[1::2])  # the lease each reported is over
    with coord.sessions() as session:
        assert set(session.scalars(select(Job.state))) == {"succeeded"}


def test_a_request_with_none_waiting_behind_it_is_answered_at_once(coord, unhurried_batches):
    # Each heartbeat arrives only once the one before was answered: nothing to batch with, so each
    # is its own transaction and its reply leaves before the next comes in.
    selfplay_jobs(coord, 2)
    join(coord, "w0")
    join(coord, "w1")
    socket = FakeRouter((b"w0", Heartbeat("w0", [])), arrive_after={1: [(b"w1", Heartbeat("w1", []))]})
    with commits(coord) as seen:
        coord._drain(socket)
    assert len(seen) == 2 and [len(reply.tasks) for _, reply in socket.replies] == [1, 1]


def test_a_result_refused_in_a_batch_rolls_back_alone(coord, unhurried_batches):
    attack_job, attack = start_attack(coord)
    other = selfplay_jobs(coord, 1)[0]
    join(coord, "w2")
    socket = FakeRouter((b"w1", TaskDone(attack.task_id, attack.lease_epoch, trained())),
                        (b"w2", Heartbeat("w2", [])))
    coord._drain(socket)
    (_, refused), (_, claimed) = socket.replies
    assert refused.code == ErrorCode.BAD_RESULT and "threshold" in refused.message
    assert [task.job_id for task in claimed.tasks] == [other]
    # The refused completion changed nothing; the claim beside it is recorded, and the memory of both
    # workers' leases agrees with the database.
    assert row(coord, Task, attack.task_id).state == "leased" and row(coord, Job, attack_job).state == "running"
    assert row(coord, Task, claimed.tasks[0].task_id).lease_owner == "w2"
    assert heartbeat(coord, "w1", [lease_of(attack)]) == idle()
    assert heartbeat(coord, "w2", [lease_of(claimed.tasks[0])]) == idle()


def test_a_batch_whose_commit_fails_is_answered_one_request_at_a_time(coord, unhurried_batches):
    jobs = selfplay_jobs(coord, 3)
    for worker in ("w0", "w1", "w2"):
        join(coord, worker)
    socket = FakeRouter(*((w.encode(), Heartbeat(w, [])) for w in ("w0", "w1", "w2")))
    with commits(coord, fail_first=True) as seen:
        coord._drain(socket)
    # The batch's commit failed: each heartbeat was handled again in transactions of its own (the
    # leases kept in memory read again first), and its reply is what those recorded.
    assert len(seen) >= 1 + 3
    claimed = {w.decode(): reply.tasks[0] for w, reply in socket.replies}
    assert sorted(task.job_id for task in claimed.values()) == jobs
    for worker, task in claimed.items():
        assert row(coord, Task, task.task_id).lease_owner == worker
        assert heartbeat(coord, worker, [lease_of(task)]) == idle()


def test_heavy_requests_run_back_to_back_when_nothing_else_comes(coord):
    spec = {"kind": "selfplay", "env": "laser_tag", "game": LASER, "timesteps": 20000}
    socket = FakeRouter(*((bytes([i]), Submit(spec)) for i in range(3)))
    coord._drain(socket)
    assert [kind for _, kind in socket.sent] == ["Submitted"] * 3


def test_cancel(coord):
    job_id = submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    assert coord.handle(Cancel(job_id)) == Cancelled(cancelled=True, state="cancelled")
    assert coord.handle(Cancel(job_id)) == Cancelled(cancelled=False, state="cancelled")
    assert coord.handle(Cancel(999)).code == "not_found"


@pytest.mark.parametrize("sql", [
    "UPDATE jobs SET state = 'failed'",
    "DELETE FROM jobs",
    "INSERT INTO workers (id) VALUES ('x')",
    "DROP TABLE jobs",
    "ATTACH DATABASE 'other.db' AS other",
    "PRAGMA query_only = OFF",
    "WITH doomed AS (SELECT id FROM jobs) DELETE FROM jobs WHERE id IN (SELECT id FROM doomed)",
    "SELECT 1; DELETE FROM jobs",
    "/* hidden */ DELETE FROM jobs",
    "SELECT * FROM no_such_table",
])
def test_query_is_read_only(coord, sql, tmp_path):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    reply = coord.handle(Query(sql))
    assert isinstance(reply, Error) and reply.code == "bad_query", reply
    assert coord.handle(Query("SELECT id, state FROM jobs")).rows == [[1, "queued"]]
    assert not (tmp_path / "other.db").exists()


def test_query_returns_columns_and_caps_rows(coord, monkeypatch):
    body = ok(coord.handle(Query("-- a comment\nWITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n "
                                 "WHERE i < 20) SELECT i, 'x' AS label FROM n")))
    assert body.columns == ["i", "label"] and len(body.rows) == 20 and body.truncated is False and body.note is None
    monkeypatch.setattr("coordinator.queries.MAX_QUERY_ROWS", 5)
    body = ok(coord.handle(Query("WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < 20) "
                                 "SELECT i FROM n")))
    assert body.rows == [[1], [2], [3], [4], [5]] and body.truncated is True and "5 rows" in body.note


def test_garbage_frames_get_an_error_and_the_server_keeps_serving(coord):
    for frames in ([b"garbage"], [b""],
                   [msgpack.packb({"v": PROTOCOL_VERSION + 1, "type": "Query", "body": {"sql": "SELECT 1"}})],
                   [msgpack.packb({"v": PROTOCOL_VERSION, "type": "Nope", "body": {}})],
                   [msgpack.packb({"v": PROTOCOL_VERSION, "type": "Submit", "body": {"spec": 5}})],
                   [encode(Query("SELECT 1"))[0], b"unreferenced"]):
        reply = decode(coord.handle_frames(frames))
        assert isinstance(reply, Error), frames
    assert decode(coord.handle_frames(encode(Query("SELECT 1 AS one")))).rows == [[1]]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=st.lists(st.binary(max_size=64), min_size=1, max_size=3))
def test_random_frames_never_crash_or_write(coord, frames):
    reply = coord.handle_frames(frames)
    assert reply is None or isinstance(decode(reply), Error)
    assert count(coord, Job) == 0


def test_a_plain_heartbeat_runs_no_sql(coord):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord)
    (task,) = heartbeat(coord).tasks
    with statements(coord) as seen:
        assert heartbeat(coord, leases=[(task.task_id, task.lease_epoch)]) == idle()
    assert seen == []


def test_every_lease_is_kept_in_the_history_with_its_worker(coord, clock):
    # The task keeps only its current owner; the history keeps every epoch's, shown by `pbrl show`
    # and the dashboard even for a lease that recorded nothing.
    job = submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=40000)
    join(coord, "w1")
    (first,) = heartbeat(coord, "w1").tasks
    clock.now += TIMEOUT_S + 1  # w1 falls silent
    join(coord, "w2")
    coord.reap()
    (second,) = heartbeat(coord, "w2").tasks
    with coord.sessions() as session:
        rows = session.execute(select(LeaseRecord.task_id, LeaseRecord.lease_epoch, LeaseRecord.worker_id,
                                      LeaseRecord.claimed_at).order_by(LeaseRecord.lease_epoch)).all()
    assert [tuple(r) for r in rows] == [(first.task_id, 1, "w1", 1000.0), (second.task_id, 2, "w2", clock.now)]
    def rows_of(sql):
        reply = coord.handle(Query(sql))
        return [dict(zip(reply.columns, row)) for row in reply.rows]

    leases = job_details(rows_of, job)["leases"]
    assert [(lease["lease_epoch"], lease["worker"], lease["first_iteration"]) for lease in leases] == [
        (1, "w1", None), (2, "w2", None)]


def test_a_first_claim_looks_for_no_resume_point(coord, clock):
    # A job's checkpoints are recorded only under its train task's leases: the first has none to
    # resume from, and a successor's resume point is still looked up (and found).
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=40000)
    join(coord)
    with statements(coord) as seen:
        (first,) = heartbeat(coord).tasks
    assert first.spec.resume is None and not any("checkpoints" in statement for statement in seen)
    upload(coord, first, "shared", 20000, 1)
    ok(coord.handle(TaskFailed(first.task_id, first.lease_epoch, "lost", True)), Ack)
    (second,) = heartbeat(coord).tasks
    assert second.lease_epoch == 2 and set(second.spec.resume) == {"shared"}


@pytest.mark.parametrize("seed", range(4))
def test_heartbeat_replies_match_the_database_through_every_kind_of_lease_change(coord, clock, seed):
    """The leases a heartbeat is answered from are kept in memory (`leases.Heartbeats`): after a
    random walk of claims, completions, failures, cancellations, re-registrations and reaps, every
    heartbeat's reply must still be what the database says."""
    rng = random.Random(seed)
    jobs = [submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000, seed=i) for i in range(40)]
    procs = {worker_id: rng.randint(1, 3) for worker_id in ("w1", "w2", "w3")}
    for worker_id, count in procs.items():
        join(coord, worker_id, count)
    given: dict[str, list[tuple[int, int]]] = {worker_id: [] for worker_id in procs}  # every lease ever handed out

    def held_in_database(worker_id):
        with coord.sessions() as session:
            return set(map(tuple, session.execute(select(Task.id, Task.lease_epoch).where(
                Task.lease_owner == worker_id, Task.state == "leased"))))

    for _ in range(150):
        worker_id = rng.choice(sorted(procs))
        step = rng.random()
        if step < 0.5:  # a heartbeat reporting some of the leases it was ever given
            reported = [lease for lease in given[worker_id] if rng.random() < 0.7]
            held = held_in_database(worker_id)
            room = max(0, procs[worker_id] - max(len(held), len(reported)))
            with coord.sessions() as session:
                queued = session.scalar(select(func.count()).select_from(Task).where(Task.state == "queued"))
            body = heartbeat(coord, worker_id, reported)
            assert sorted(map(tuple, body.stale)) == sorted(set(reported) - held)
            assert len(body.tasks) == min(room, queued)
            given[worker_id] += [(task.task_id, task.lease_epoch) for task in body.tasks]
        elif step < 0.65 and given[worker_id]:
            task_id, epoch = rng.choice(given[worker_id])
            coord.handle(TaskDone(task_id, epoch, trained(timesteps=20000)))
        elif step < 0.75 and given[worker_id]:
            task_id, epoch = rng.choice(given[worker_id])
            coord.handle(TaskFailed(task_id, epoch, "injected", rng.random() < 0.5))
        elif step < 0.8:
            coord.handle(Cancel(rng.choice(jobs)))
        elif step < 0.85:
            procs[worker_id] = rng.randint(1, 3)
            join(coord, worker_id, procs[worker_id])
        elif step < 0.9:
            clock.now += rng.choice([1.0, TIMEOUT_S + 1])
            for other in procs:  # all but one stay alive; the silent one's leases are reaped
                if other != worker_id:
                    heartbeat(coord, other, [lease for lease in given[other] if lease in held_in_database(other)])
            coord.reap()


# --- rollout helpers ----------------------------------------------------------------------------------


def offer(coord, task, helpers=2):
    return coord.handle(RolloutOffer(task.task_id, task.lease_epoch, "tcp://10.0.0.1:4000", "S" * 40, "P" * 40,
                                     "X" * 40, helpers))


def lease_of(task):
    return (task.task_id, task.lease_epoch)


def test_rollout_helpers_are_placed_on_other_workers_one_each_until_the_learner_ends(coord):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000, rollout_helpers=2)
    join(coord, "w1")
    join(coord, "w2", procs=2)
    join(coord, "w3")
    join(coord, "w4")
    (task,) = heartbeat(coord, "w1").tasks
    assert offer(coord, task) == OfferTaken(0)
    lease = lease_of(task)
    assert heartbeat(coord, "w1", [lease]).rollouts == []  # never on the learner's own worker
    (placed,) = heartbeat(coord, "w2").rollouts  # one per worker, though it has room for two
    assert placed == RolloutAssigned(task_id=lease[0], lease_epoch=lease[1], endpoint="tcp://10.0.0.1:4000",
                                     server_key="S" * 40, client_public="P" * 40, client_secret="X" * 40)
    assert heartbeat(coord, "w2", rollouts=[lease]) == idle()
    assert len(heartbeat(coord, "w3").rollouts) == 1
    assert heartbeat(coord, "w4").rollouts == []  # the two asked for are placed
    assert offer(coord, task) == OfferTaken(2)  # offered again every iteration: nothing changes
    # w3's helper ended: its place is free again, and w3 the first to have room
    assert len(ok(coord.handle(Heartbeat("w3", [], []))).rollouts) == 1
    assert heartbeat(coord, "w4").rollouts == []
    ok(coord.handle(TaskDone(task.task_id, task.lease_epoch, trained(timesteps=20000))))
    body = ok(coord.handle(Heartbeat("w2", [], [lease])))
    assert body.stale_rollouts == [lease] and body.rollouts == []
    assert offer(coord, task) == Error("stale_lease", offer(coord, task).message)


def test_a_claimable_task_takes_a_helpers_place(coord):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000, rollout_helpers=1)
    join(coord, "w1")
    join(coord, "w2")
    (task,) = heartbeat(coord, "w1").tasks
    ok(offer(coord, task, helpers=1))
    lease = lease_of(task)
    assert len(heartbeat(coord, "w2").rollouts) == 1
    assert ok(coord.handle(Heartbeat("w2", [], [lease]))).tasks == []  # nothing else to do: it helps
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    body = ok(coord.handle(Heartbeat("w2", [], [lease])))
    assert len(body.tasks) == 1 and body.stale_rollouts == [lease] and body.rollouts == []


def test_a_restarted_coordinator_keeps_helpers_whose_learner_holds_its_lease(tmp_path, clock):
    first = start_coordinator(tmp_path, clock)
    submit(first, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000, rollout_helpers=1)
    join(first, "w1")
    join(first, "w2")
    (task,) = heartbeat(first, "w1").tasks
    ok(offer(first, task, helpers=1))
    assert len(heartbeat(first, "w2").rollouts) == 1
    first.close()
    again = start_coordinator(tmp_path, clock)  # offers are memory only: this one knows none
    try:
        lease = lease_of(task)
        assert ok(again.handle(Heartbeat("w2", [], [lease]))).stale_rollouts == []
        assert offer(again, task, helpers=1) == OfferTaken(0)
        assert ok(again.handle(Heartbeat("w2", [], [lease]))).rollouts == []  # counted, not placed again
        assert offer(again, task, helpers=1) == OfferTaken(1)
        ok(again.handle(TaskFailed(task.task_id, task.lease_epoch, "lost", False)))
        assert ok(again.handle(Heartbeat("w2", [], [lease]))).stale_rollouts == [lease]
    finally:
        again.close()


def test_an_offer_beyond_the_limit_is_refused(coord):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord)
    (task,) = heartbeat(coord).tasks
    reply = offer(coord, task, helpers=65)
    assert isinstance(reply, Error) and reply.code == "bad_offer" and "0 to 64" in reply.message



@pytest.mark.parametrize("endpoint", ["ipc:///tmp/learner.sock", "inproc://x", "tcp://*:6000", "tcp://0.0.0.0:6000",
                                      "tcp://10.0.0.1", "tcp://10.0.0.1:0", "tcp://10.0.0.1:x", "tcp://a;10.0.0.1:6000",
                                      "tcp://:6000", "udp://10.0.0.1:6000"])
def test_an_offer_whose_endpoint_is_no_tcp_address_to_connect_to_is_refused(coord, endpoint):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000)
    join(coord)
    (task,) = heartbeat(coord).tasks
    reply = coord.handle(RolloutOffer(task.task_id, task.lease_epoch, endpoint, "s" * 40, "p" * 40, "c" * 40, 1))
    assert isinstance(reply, Error) and reply.code == "bad_offer" and "tcp://HOST:PORT" in reply.message, reply
    assert offer(coord, task, helpers=1) == OfferTaken(0)  # a tcp:// address is taken


def test_a_silent_workers_helper_place_goes_to_another_worker(coord, clock):
    submit(coord, kind="selfplay", env="laser_tag", game=LASER, timesteps=20000, rollout_helpers=1)
    for worker_id in ("w1", "w2", "w3"):
        join(coord, worker_id)
    (task,) = heartbeat(coord, "w1").tasks
    ok(offer(coord, task, helpers=1))
    assert len(heartbeat(coord, "w2").rollouts) == 1
    assert heartbeat(coord, "w3").rollouts == []
    clock.now += TIMEOUT_S / 2
    assert heartbeat(coord, "w3").rollouts == []  # w2 is still in time
    clock.now += TIMEOUT_S  # w2 is lost, with the helper it ran
    assert len(heartbeat(coord, "w3").rollouts) == 1
