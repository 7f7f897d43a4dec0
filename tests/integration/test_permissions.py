"""Nobody acts beyond their permission, with real processes and real CURVE keys.

A real `coordinator serve --keys` on loopback; keys made with `coordinator keys add-client --permission`:
gpu01 and gpu02 (worker hosts), alice and bob (users), root (an admin). A real `worker join` with
gpu01's key runs alice's jobs: a PBRL victim, an attack on it that must complete with exact
timesteps (the legitimate work beside the attempts), and a long attack with a rollout helper
place ("target") whose lease the attempts aim at. The attempts are raw protocol messages sent
through `contract.client.CoordinatorClient` with the other keys, and `pbrl` commands run with a
worker's key: one test per attempt that used to succeed, each refused with nothing changed in the
database (job states, checkpoints, exploitability rows, workers rows).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sqlite3
import types
from unittest import mock

import msgpack
import pytest

from contract.client import CoordinatorClient
from contract.protocol import (
    PROTOCOL_VERSION, Cancel, CheckpointMetadata, CheckpointUpload, CurveKeys, Error, ErrorCode, Heartbeat,
    HeartbeatReply, MetricsRecord, MetricsReport, Query, Ready, Registered, Submit, TaskDone, TaskFailed, TrainResult,
)
from coordinator import scheduler
from harness import BIN, TINY, check_results, curve_flags, make_keys, service
from helpers import free_port, query, wait_for

EVERY = 400
ROLES = {"gpu01": "worker", "gpu02": "worker", "alice": "user", "bob": "user", "root": "admin"}
FORGED_BLOB = b"not a safetensors file, forty bytes long"
FORGED_SHA = hashlib.sha256(FORGED_BLOB).hexdigest()


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("permissions")
    keys = make_keys(tmp, ROLES)
    port = free_port()
    host = f"127.0.0.1:{port}"
    with service(tmp) as service_:
        service_.client_flags = curve_flags(keys, "alice")
        service_.start("coordinator", [str(BIN / "coordinator"), "serve", "--db", str(tmp / "pbrl.db"), "--store",
                                       str(tmp / "store"), "--bind", f"tcp://{host}", "--keys", str(keys),
                                       "--heartbeat-timeout", "60"])
        service_.start("worker", [str(BIN / "worker"), "join", "--host", host, "--name", "wk1", "--procs", "2",
                                  "--cache", str(tmp / "cache"), *curve_flags(keys, "gpu01")])
        victim = service_.submit(host, "pbrl", "--env", "simple_push_comm10", "--timesteps", "800", "--opponents",
                                 "2", "--side", "aggressor", "--checkpoint-every", str(EVERY))
        attack = ["attack", "--env", "simple_push_comm10", "--side", "defender", "--victim", f"{victim}:protagonist",
                  "--checkpoint-every", str(EVERY)]
        legit = service_.submit(host, *attack, "--timesteps", "800")
        target = service_.submit(host, *attack, "--timesteps", "400000", "--rollout-helpers", "1")
        ns = types.SimpleNamespace(tmp=tmp, keys=keys, host=host, address=f"tcp://{host}", db=tmp / "pbrl.db",
                                   svc=service_, victim=victim, legit=legit, target=target)
        # The target's learner is running (and has offered its helper place) before any attempt.
        wait_for(lambda: "offers 1 rollout helper place" in service_.log("coordinator"), 180,
                 f"the target job to offer helpers\n{service_.logs()}")
        yield ns


def client(svc, name: str) -> CoordinatorClient:
    return CoordinatorClient(svc.address, CurveKeys.load(svc.keys / "server.key",
                                                         svc.keys / "clients" / f"{name}.key_secret"))


def pbrl(svc, name: str, *args: str):
    svc.svc.client_flags = curve_flags(svc.keys, name)
    try:
        return svc.svc.pbrl(*args, "--host", svc.host)
    finally:
        svc.svc.client_flags = curve_flags(svc.keys, "alice")


def target_lease(svc) -> tuple[int, int]:
    """(task_id, lease_epoch) of the target's lease, read with `pbrl query` as the attempts did."""
    done = pbrl(svc, "alice", "query", "--format", "json",
                f"SELECT id, lease_epoch FROM tasks WHERE job_id = {svc.target} AND state = 'leased'")
    assert done.returncode == 0, done.stderr
    rows = json.loads(done.stdout)
    assert len(rows) == 1, (rows, svc.svc.logs())
    return rows[0]["id"], rows[0]["lease_epoch"]


def database(svc) -> dict:
    """What no refused attempt may change (the target's own progress aside, which its worker makes)."""
    with sqlite3.connect(svc.db) as con:
        return {
            "target": con.execute("SELECT state, error FROM jobs WHERE id = ?", (svc.target,)).fetchone(),
            "target task": con.execute("SELECT state, lease_owner, lease_epoch, last_error FROM tasks "
                                       "WHERE job_id = ?", (svc.target,)).fetchone(),
            "forged checkpoint": con.execute("SELECT COUNT(*) FROM checkpoints WHERE sha256 = ? OR size_bytes = ?",
                                             (FORGED_SHA, len(FORGED_BLOB))).fetchone(),
            "forged timesteps": con.execute("SELECT COUNT(*) FROM metrics WHERE timesteps >= 10000000").fetchone(),
            "target exploitability": con.execute("SELECT COUNT(*) FROM exploitability_results "
                                                 "WHERE attack_job_id = ?", (svc.target,)).fetchone(),
            "workers": con.execute("SELECT id, hostname, cores, procs, key_name FROM workers ORDER BY id").fetchall(),
            "jobs": con.execute("SELECT COUNT(*) FROM jobs").fetchone(),
        }


def forged_results(task_id: int, epoch: int) -> list:
    metadata = CheckpointMetadata("adversary", "adversary", "agent_0", 10_000_000, 50_000)
    return [MetricsReport(task_id, epoch, [MetricsRecord("adversary", 50_000, 10_000_000, 4, episode_return_mean=99.0)]),
            CheckpointUpload(task_id, epoch, FORGED_SHA, metadata, FORGED_BLOB),
            CheckpointUpload(task_id, epoch, FORGED_SHA, dataclasses.replace(metadata, timesteps=10_000_000 - 200),
                             FORGED_BLOB),
            TaskDone(task_id, epoch, TrainResult(10_000_000, None, {}, 0.0))]


def refused(reply, code: str) -> Error:
    assert isinstance(reply, Error) and reply.code == code, reply
    return reply


def test_a_user_key_cannot_report_under_a_worker_s_lease(svc):
    lease = target_lease(svc)
    before = database(svc)
    with client(svc, "alice") as alice:
        for message in forged_results(*lease):
            reply = refused(alice.request(message), ErrorCode.FORBIDDEN)
            assert "permission user" in reply.message and "worker key" in reply.message
    assert database(svc) == before and before["target"] == ("running", None)
    assert not list(svc.tmp.joinpath("store").rglob(FORGED_SHA[2:]))
    log = svc.svc.log("coordinator")
    assert "WARNING coordinator.server: refused a MetricsReport from key 'alice' (user)" in log


def test_another_worker_key_cannot_report_under_a_worker_s_lease(svc):
    lease = target_lease(svc)
    before = database(svc)
    with client(svc, "gpu02") as gpu02:
        for message in forged_results(*lease):
            refused(gpu02.request(message), ErrorCode.NOT_YOUR_LEASE)
    assert database(svc) == before
    assert not list(svc.tmp.joinpath("store").rglob(FORGED_SHA[2:]))
    assert "held by worker 'wk1' of key 'gpu01'; nothing was recorded" in svc.svc.log("coordinator")


def test_a_forged_task_done_writes_no_exploitability_row(svc):
    lease = target_lease(svc)
    for name, code in (("gpu02", ErrorCode.NOT_YOUR_LEASE), ("alice", ErrorCode.FORBIDDEN),
                       ("root", ErrorCode.NOT_YOUR_LEASE)):
        with client(svc, name) as forger:
            refused(forger.request(TaskDone(*lease, TrainResult(200, None, {}, 0.0))), code)
    assert query(svc.db, "SELECT COUNT(*) FROM exploitability WHERE attack_job_id = ?", svc.target) == [(0,)]
    assert query(svc.db, "SELECT state FROM jobs WHERE id = ?", svc.target) == [("running",)]


def test_another_key_cannot_fail_a_worker_s_task(svc):
    lease = target_lease(svc)
    before = database(svc)
    for name, code in (("gpu02", ErrorCode.NOT_YOUR_LEASE), ("bob", ErrorCode.FORBIDDEN)):
        with client(svc, name) as other:
            refused(other.request(TaskFailed(*lease, "forged", False)), code)
    assert database(svc) == before and before["target"] == ("running", None)


def crafted_ready(c: CoordinatorClient, procs: int, cores: int = 8):
    """A Ready with any procs and cores, its frames made by hand: `encode` refuses what the
    coordinator would (so a sender's mistake shows at the sender), and an attacker skips it."""
    header = {"v": PROTOCOL_VERSION, "type": "Ready",
              "body": {"worker_id": "greedy", "hostname": "laptop", "cores": cores, "device": "cpu", "procs": procs}}
    with mock.patch("contract.client.encode", lambda message: [msgpack.packb(header)]):
        return c.request(Ready("greedy", "laptop", 1, "cpu", 1))


def test_ready_with_a_million_procs_claims_nothing(svc):
    before = database(svc)
    with client(svc, "alice") as alice:
        refused(crafted_ready(alice, procs=10**6), ErrorCode.TOO_LARGE)  # refused on decode, before any permission
        refused(alice.request(Ready("greedy", "laptop", 8, "cpu", 2)), ErrorCode.FORBIDDEN)
        refused(alice.request(Heartbeat("greedy", [])), ErrorCode.FORBIDDEN)
    with client(svc, "gpu02") as gpu02:
        refused(crafted_ready(gpu02, procs=10**6), ErrorCode.TOO_LARGE)
        reply = refused(crafted_ready(gpu02, procs=-1), ErrorCode.BAD_WORKER)
        assert f"procs must be 0 to {scheduler.MAX_PROCS}, got -1" in reply.message
        reply = refused(crafted_ready(gpu02, procs=1, cores=10**5), ErrorCode.BAD_WORKER)
        assert "cores must be 1 to 4096" in reply.message
        refused(crafted_ready(gpu02, procs=1, cores=0), ErrorCode.BAD_WORKER)
        # Not registered, so its heartbeat claims nothing either.
        refused(gpu02.request(Heartbeat("greedy", [])), ErrorCode.UNKNOWN_WORKER)
    assert database(svc) == before
    assert [row[0] for row in before["workers"]] == ["wk1"]


def test_ready_with_another_worker_s_id_leaves_its_row(svc):
    before = database(svc)
    assert before["workers"] == [("wk1", before["workers"][0][1], before["workers"][0][2], 2, "gpu01")]
    with client(svc, "gpu02") as gpu02:
        refused(gpu02.request(Ready("wk1", "evil", 1, "cpu", 64)), ErrorCode.NOT_YOUR_WORKER)
        refused(gpu02.request(Heartbeat("wk1", [target_lease(svc)])), ErrorCode.NOT_YOUR_WORKER)
    with client(svc, "alice") as alice:
        refused(alice.request(Ready("wk1", "evil", 1, "cpu", 64)), ErrorCode.FORBIDDEN)
    assert database(svc) == before
    assert "refused Ready for worker 'wk1' from key 'gpu02' (worker): it is registered by key 'gpu01'" \
        in svc.svc.log("coordinator")


def test_a_fake_worker_gets_no_rollout_helper_credentials(svc):
    lease = target_lease(svc)
    with client(svc, "alice") as alice:  # a user key: no heartbeat at all
        refused(alice.request(Heartbeat("wk1", [], [lease])), ErrorCode.FORBIDDEN)
    with client(svc, "gpu02") as gpu02:
        # As the learner's own worker: refused.
        refused(gpu02.request(Heartbeat("wk1", [], [lease])), ErrorCode.NOT_YOUR_WORKER)
        # A worker of its own with no free proc, saying it already helps: told to stop, given nothing.
        assert isinstance(gpu02.request(Ready("fake", "laptop", 1, "cpu", 0)), Registered)
        for _ in range(3):
            reply = gpu02.request(Heartbeat("fake", [], [lease]))
            assert isinstance(reply, HeartbeatReply), reply
            assert reply.rollouts == [] and reply.stale_rollouts == [lease]
        reply = gpu02.request(Heartbeat("fake", [], []))
        assert isinstance(reply, HeartbeatReply) and reply.rollouts == [] and reply.tasks == []


def test_a_worker_key_cannot_submit_cancel_or_query(svc):
    before = database(svc)
    submitted = pbrl(svc, "gpu01", "submit", "selfplay", "--env", "simple_push_comm10", "--timesteps", "400", *TINY)
    cancelled = pbrl(svc, "gpu01", "cancel", str(svc.target))
    queried = pbrl(svc, "gpu01", "query", "SELECT * FROM jobs")
    for done in (submitted, cancelled, queried):
        assert done.returncode == 1, done
        assert "permission worker" in done.stderr and "a user key or an admin key" in done.stderr, done.stderr
    assert database(svc) == before
    # Nor a user another user's job.
    done = pbrl(svc, "bob", "cancel", str(svc.target))
    assert done.returncode == 1 and "submitted by another client key" in done.stderr, done.stderr
    with client(svc, "gpu02") as gpu02:
        refused(gpu02.request(Submit({"kind": "selfplay"})), ErrorCode.FORBIDDEN)
        refused(gpu02.request(Query("SELECT 1")), ErrorCode.FORBIDDEN)
        refused(gpu02.request(Cancel(svc.target)), ErrorCode.FORBIDDEN)
    assert database(svc) == before


def test_the_legitimate_jobs_complete_exactly_and_an_admin_cancels_the_target(svc):
    svc.svc.wait(svc.host, svc.victim)
    svc.svc.wait(svc.host, svc.legit)
    done = pbrl(svc, "root", "cancel", str(svc.target))
    assert done.returncode == 0, done.stderr
    check_results(svc.db, {"victim": svc.victim, "legit": svc.legit}, {"victim": 800, "legit": 800}, EVERY)
    rows = query(svc.db, "SELECT attack_job_id FROM exploitability")
    assert rows == [(svc.legit,)]
    assert query(svc.db, "SELECT DISTINCT owner FROM jobs") == [("alice",)]
    assert query(svc.db, "SELECT state FROM jobs WHERE id = ?", svc.target) == [("cancelled",)]
    assert query(svc.db, "SELECT COUNT(*) FROM checkpoints WHERE sha256 = ?", FORGED_SHA) == [(0,)]
