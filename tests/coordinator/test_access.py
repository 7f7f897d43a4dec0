"""Who may send what (`coordinator.access`), through `Coordinator.handle(message, peer)` on a real
SQLite file: the permission matrix, job ownership, worker ids and leases bound to the key that holds
them, and the bounds of Ready and Heartbeat. Each refusal changes nothing in the database.

The real server, real keys and real processes: tests/integration/test_permissions.py.
"""

from __future__ import annotations

import hashlib

import pytest
from sqlalchemy import select

from contract.protocol import (
    Ack, Cancel, Cancelled, CheckpointRequest, CheckpointUpload, Disconnect, ErrorCode, Heartbeat,
    HeartbeatReply, MetricsReport, OfferTaken, Query, QueryResult, Ready, Registered, RolloutOffer, Submit, Submitted,
    TaskDone, TaskFailed,
)
from coordinator import access, scheduler
from coordinator.access import LOCAL, Peer, Permission
from coordinator.models import Checkpoint, ExploitabilityResult, Job, Metric, Task, Worker
from handling import meta, ok, record, refused, trained

LASER = {"agents": ["player_0", "player_1"], "symmetric": True}
SPEC = {"kind": "selfplay", "env": "laser_tag", "game": LASER, "timesteps": 20000}

GPU01 = Peer("gpu01", Permission.WORKER)
GPU02 = Peer("gpu02", Permission.WORKER)
ALICE = Peer("alice", Permission.USER)
BOB = Peer("bob", Permission.USER)
ROOT = Peer("root", Permission.ADMIN)
NOBODY = Peer("ghost", None)




def snapshot(coord):
    """Everything a refused message must leave as it was."""
    with coord.sessions() as session:
        return {
            "jobs": sorted((j.id, str(j.state), j.owner, j.timesteps_done) for j in session.scalars(select(Job))),
            "tasks": sorted((t.id, str(t.state), t.lease_owner, t.lease_epoch, t.lease_expires_at)
                            for t in session.scalars(select(Task))),
            "workers": sorted((w.id, w.hostname, w.cores, w.procs, w.key_name) for w in session.scalars(select(Worker))),
            "metrics": session.scalars(select(Metric.policy_id)).all(),
            "checkpoints": session.scalars(select(Checkpoint.sha256)).all(),
            "exploitability": session.scalars(select(ExploitabilityResult.attack_job_id)).all(),
        }


def leased(coord, worker=GPU01, worker_id="w1", owner=ALICE):
    """A job of `owner` leased to `worker_id`, registered by `worker`'s key: (job_id, assignment)."""
    job_id = ok(coord.handle(Submit(dict(SPEC)), owner), Submitted).job_id
    ok(coord.handle(Ready(worker_id, "host", 2, "cpu", 1), worker), Registered)
    reply = ok(coord.handle(Heartbeat(worker_id, []), worker), HeartbeatReply)
    assert [t.job_id for t in reply.tasks] == [job_id]
    return job_id, reply.tasks[0]


def results_under(task):
    blob = b"not a safetensors file, 40 bytes long.."
    return [
        MetricsReport(task.task_id, task.lease_epoch, [record("shared", 1, 10_000_000)]),
        CheckpointUpload(task.task_id, task.lease_epoch, hashlib.sha256(blob).hexdigest(),
                         meta("shared", 10_000_000, 1), blob),
        RolloutOffer(task.task_id, task.lease_epoch, "tcp://10.0.0.66:6000", b"s" * 40, b"p" * 40, b"c" * 40, 1),
        TaskDone(task.task_id, task.lease_epoch, trained(0.0)),
        TaskFailed(task.task_id, task.lease_epoch, "forged", False),
    ]


# --- the permission matrix ----------------------------------------------------------------------------------


WORKER_MESSAGES = [Ready("wx", "host", 2, "cpu", 1), Heartbeat("wx", []),
                   MetricsReport(1, 1, []), CheckpointUpload(1, 1, "0" * 64, meta("shared", 0, 0), b""), TaskDone(1, 1, trained()),
                   TaskFailed(1, 1, "x", True), RolloutOffer(1, 1, "tcp://h:1", b"", b"", b"", 1)]
USER_MESSAGES = [Submit(dict(SPEC)), Query("SELECT 1"), Cancel(1)]


@pytest.mark.parametrize("message", WORKER_MESSAGES, ids=lambda m: type(m).__name__)
def test_a_user_key_never_acts_as_a_worker(coord, message):
    before = snapshot(coord)
    reply = refused(coord.handle(message, ALICE), ErrorCode.FORBIDDEN)
    assert "permission user" in reply.message and "a worker key or an admin key" in reply.message
    assert snapshot(coord) == before


@pytest.mark.parametrize("message", USER_MESSAGES, ids=lambda m: type(m).__name__)
def test_a_worker_key_cannot_submit_query_or_cancel(coord, message):
    ok(coord.handle(Submit(dict(SPEC)), ALICE), Submitted)
    before = snapshot(coord)
    reply = refused(coord.handle(message, GPU01), ErrorCode.FORBIDDEN)
    assert "permission worker" in reply.message and "a user key or an admin key" in reply.message
    assert snapshot(coord) == before


def test_every_permission_may_fetch_a_checkpoint(coord):
    # A user renders and evaluates checkpoints of its results; a worker plays against them.
    sha = "0" * 64
    for peer in (ALICE, GPU01):
        reply = refused(coord.handle(CheckpointRequest(sha), peer), ErrorCode.NOT_FOUND)
        assert sha in reply.message


@pytest.mark.parametrize("message", [*WORKER_MESSAGES, CheckpointRequest("0" * 64), *USER_MESSAGES],
                         ids=lambda m: type(m).__name__)
def test_a_key_of_unknown_permission_may_do_nothing(coord, message):
    before = snapshot(coord)
    reply = refused(coord.handle(message, NOBODY), ErrorCode.FORBIDDEN)
    assert "unknown" in reply.message
    assert snapshot(coord) == before


def test_disconnect_is_anyone_s(coord):
    for peer in (GPU01, ALICE, ROOT, LOCAL):
        assert coord.handle(Disconnect("bye"), peer) is None


def test_the_matrix_covers_every_request_the_coordinator_takes(coord):
    assert set(access.MAY_SEND) == set(coord._handlers)


def test_a_refusal_is_logged_with_the_key_name(coord, caplog):
    with caplog.at_level("WARNING", logger="coordinator.server"):
        coord.handle(Query("SELECT 1"), GPU01)
    assert "refused a Query from key 'gpu01' (worker)" in caplog.text


# --- jobs belong to the key that submitted them -------------------------------------------------------


def test_jobs_record_their_owner_and_users_cancel_only_their_own(coord):
    mine = ok(coord.handle(Submit(dict(SPEC)), ALICE), Submitted).job_id
    experiment = ok(coord.handle(Submit({"kind": "experiment", "env": "simple_push", "victim_timesteps": 5000,
                                         "selfplay": True, "pbrl_opponents": [], "victim_seeds": [0],
                                         "adversary_seeds": [0], "victim_side": "agent_0",
                                         "game": {"agents": ["adversary_0", "agent_0"], "symmetric": False}}),
                                 ALICE), Submitted)
    legacy = ok(coord.handle(Submit(dict(SPEC))), Submitted).job_id  # no key: --insecure
    with coord.sessions() as session:
        owners = dict(session.execute(select(Job.id, Job.owner)).all())
    assert owners[mine] == "alice" and owners[legacy] is None
    assert all(owners[child] == "alice" for child in [experiment.job_id, *experiment.children])

    before = snapshot(coord)
    reply = refused(coord.handle(Cancel(mine), BOB), ErrorCode.FORBIDDEN)
    assert "another client key" in reply.message
    reply = refused(coord.handle(Cancel(legacy), ALICE), ErrorCode.FORBIDDEN)
    assert "only an admin key" in reply.message
    assert snapshot(coord) == before

    assert ok(coord.handle(Cancel(mine), ALICE), Cancelled).cancelled
    assert ok(coord.handle(Cancel(experiment.children[0]), ALICE), Cancelled).cancelled
    assert ok(coord.handle(Cancel(legacy), ROOT), Cancelled).cancelled
    other = ok(coord.handle(Submit(dict(SPEC)), BOB), Submitted).job_id
    assert ok(coord.handle(Cancel(other), ROOT), Cancelled).cancelled
    assert refused(coord.handle(Cancel(999), ALICE), ErrorCode.NOT_FOUND)


def test_a_user_queries_and_an_admin_does_everything(coord):
    assert ok(coord.handle(Query("SELECT 1"), ALICE), QueryResult).rows == [[1]]
    job_id, task = leased(coord, worker=ROOT, owner=ROOT)
    ok(coord.handle(MetricsReport(task.task_id, task.lease_epoch,
                                  [record("shared", 1, 20000)]), ROOT), Ack)
    assert ok(coord.handle(TaskDone(task.task_id, task.lease_epoch, trained()), ROOT), Ack) == Ack("succeeded")


# --- worker ids and leases belong to the key that holds them -------------------------------------------


def test_ready_and_heartbeat_for_another_key_s_worker_id_are_refused(coord):
    ok(coord.handle(Ready("w1", "host", 2, "cpu", 1), GPU01), Registered)
    before = snapshot(coord)
    assert before["workers"] == [("w1", "host", 2, 1, "gpu01")]
    for peer in (GPU02, ROOT):
        refused(coord.handle(Ready("w1", "evil", 4096, "cpu", 64), peer), ErrorCode.NOT_YOUR_WORKER)
        refused(coord.handle(Heartbeat("w1", []), peer), ErrorCode.NOT_YOUR_WORKER)
    assert snapshot(coord) == before
    ok(coord.handle(Ready("w1", "host", 4, "cpu", 2), GPU01), Registered)  # its own key re-registers it
    ok(coord.handle(Heartbeat("w1", []), GPU01), HeartbeatReply)


def test_a_worker_without_a_key_is_bound_by_the_first_key_that_registers_it(coord):
    ok(coord.handle(Ready("old", "host", 2, "cpu", 1)), Registered)  # before permissions, or --insecure
    # Its heartbeat from a key makes it register again, which binds it.
    refused(coord.handle(Heartbeat("old", []), GPU01), ErrorCode.UNKNOWN_WORKER)
    ok(coord.handle(Ready("old", "host", 2, "cpu", 1), GPU01), Registered)
    ok(coord.handle(Heartbeat("old", []), GPU01), HeartbeatReply)
    refused(coord.handle(Ready("old", "host", 2, "cpu", 1), GPU02), ErrorCode.NOT_YOUR_WORKER)


@pytest.mark.parametrize("peer", [GPU02, ROOT], ids=["another worker key", "an admin key"])
def test_results_under_another_key_s_lease_are_refused_and_record_nothing(coord, caplog, peer):
    job_id, task = leased(coord)
    before = snapshot(coord)
    with caplog.at_level("WARNING"):
        for message in results_under(task):
            reply = refused(coord.handle(message, peer), ErrorCode.NOT_YOUR_LEASE)
            assert "another client key" in reply.message
    assert snapshot(coord) == before
    assert coord.scheduler.offers == {}
    assert f"from key {peer.name!r}" in caplog.text and "held by worker 'w1' of key 'gpu01'" in caplog.text
    # After the mirror forgot its leases (a cancel, a failure, a reap), the database tells.
    coord.heartbeats.forget()
    refused(coord.handle(results_under(task)[0], peer), ErrorCode.NOT_YOUR_LEASE)
    # The lease's own key is served.
    ok(coord.handle(results_under(task)[0], GPU01), Ack)


def test_a_stale_lease_from_another_key_is_still_just_stale(coord):
    _, task = leased(coord)
    refused(coord.handle(TaskDone(task.task_id, task.lease_epoch + 1, trained()), GPU02), ErrorCode.STALE_LEASE)


def test_a_heartbeat_listing_another_worker_s_lease_renews_nothing(coord):
    _, task = leased(coord)
    ok(coord.handle(Ready("w2", "host", 2, "cpu", 1), GPU02), Registered)
    reply = ok(coord.handle(Heartbeat("w2", [(task.task_id, task.lease_epoch)]), GPU02), HeartbeatReply)
    assert reply.stale == [(task.task_id, task.lease_epoch)]


# --- rollout helpers --------------------------------------------------------------------------------------


def test_a_worker_cannot_take_a_helper_place_by_claiming_one(coord):
    _, task = leased(coord)
    lease = (task.task_id, task.lease_epoch)
    assert ok(coord.handle(RolloutOffer(*lease, "tcp://10.0.0.1:6000", b"s" * 40, b"p" * 40, b"c" * 40, 1), GPU01),
              OfferTaken)
    for name, peer in (("w2", GPU02), ("w3", GPU02)):
        ok(coord.handle(Ready(name, "host", 2, "cpu", 1), peer), Registered)
    # w2 says it helps without being placed: while the offer has room it is counted (a restart's case) ...
    reply = ok(coord.handle(Heartbeat("w2", [], [lease]), GPU02), HeartbeatReply)
    assert reply.rollouts == [] and reply.stale_rollouts == []
    # ... and once the offer is full, a second one that says so is told to stop, and gets no keys.
    reply = ok(coord.handle(Heartbeat("w3", [], [lease]), GPU02), HeartbeatReply)
    assert reply.rollouts == [] and reply.stale_rollouts == [lease]
    assert set(coord.scheduler.offers[lease].helpers) == {"w2"}


def test_helper_keys_go_only_to_the_worker_placed(coord):
    _, task = leased(coord)
    lease = (task.task_id, task.lease_epoch)
    ok(coord.handle(RolloutOffer(*lease, "tcp://10.0.0.1:6000", b"s" * 40, b"p" * 40, b"c" * 40, 1), GPU01), OfferTaken)
    ok(coord.handle(Ready("w2", "host", 2, "cpu", 1), GPU02), Registered)
    # A user key cannot heartbeat for the placed worker, nor can another worker key.
    refused(coord.handle(Heartbeat("w2", []), ALICE), ErrorCode.FORBIDDEN)
    ok(coord.handle(Ready("fake", "host", 2, "cpu", 1), ROOT), Registered)
    refused(coord.handle(Heartbeat("w2", []), ROOT), ErrorCode.NOT_YOUR_WORKER)
    reply = ok(coord.handle(Heartbeat("w2", []), GPU02), HeartbeatReply)
    assert [r.client_secret for r in reply.rollouts] == [b"c" * 40]
    # The place is taken: another worker asking gets nothing.
    assert ok(coord.handle(Heartbeat("fake", []), ROOT), HeartbeatReply).rollouts == []


# --- bounds -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("ready, says", [
    (Ready("w", "host", 2, "cpu", 10**6), f"procs must be 0 to {scheduler.MAX_PROCS}"),
    (Ready("w", "host", 2, "cpu", -1), f"procs must be 0 to {scheduler.MAX_PROCS}"),
    (Ready("w", "host", 0, "cpu", 1), "cores must be 1 to 4096"),
    (Ready("w", "host", 10**9, "cpu", 1), "cores must be 1 to 4096"),
    (Ready("", "host", 2, "cpu", 1), "worker_id must be 1 to 200"),
    (Ready("w" * 201, "host", 2, "cpu", 1), "worker_id must be 1 to 200"),
    (Ready("w", "h" * 256, 2, "cpu", 1), "hostname must be 1 to 255"),
    (Ready("w", "host", 2, "c" * 33, 1), "device must be 1 to 32"),
])
def test_ready_out_of_bounds_is_refused(coord, ready, says):
    ok(coord.handle(Submit(dict(SPEC)), ALICE), Submitted)
    before = snapshot(coord)
    for peer in (GPU01, LOCAL):
        reply = refused(coord.handle(ready, peer), ErrorCode.BAD_WORKER)
        assert says in reply.message
    assert snapshot(coord) == before


def test_ready_at_the_bounds_is_taken(coord):
    ok(coord.handle(Ready("w", "host", scheduler.MAX_CORES, "cpu", scheduler.MAX_PROCS), GPU01), Registered)
    ok(coord.handle(Ready("w", "host", scheduler.MIN_CORES, "cpu", scheduler.MIN_PROCS), GPU01), Registered)


@pytest.mark.parametrize("heartbeat, says", [
    (Heartbeat("w1", [(1, 1)] * (scheduler.MAX_PROCS + 1)), f"leases may list at most {scheduler.MAX_PROCS}"),
    (Heartbeat("w1", [], [(1, 1)] * (scheduler.MAX_PROCS + 1)), f"rollouts may list at most {scheduler.MAX_PROCS}"),
    (Heartbeat("w1", [(-1, 1)]), "task ids and epochs must be 0 to"),
    (Heartbeat("w1", [], [(1, 2**63)]), "task ids and epochs must be 0 to"),
])
def test_heartbeat_out_of_bounds_is_refused(coord, heartbeat, says):
    ok(coord.handle(Submit(dict(SPEC)), ALICE), Submitted)
    ok(coord.handle(Ready("w1", "host", 2, "cpu", 1), GPU01), Registered)
    before = snapshot(coord)
    reply = refused(coord.handle(heartbeat, GPU01), ErrorCode.BAD_WORKER)
    assert says in reply.message
    assert snapshot(coord) == before
