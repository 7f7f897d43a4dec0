"""No request can stall or exhaust the coordinator: one test per case measured against a real
`coordinator serve` on loopback (README, "Faults and bad input"), each showing the request is now
refused or bounded, and, last, a legitimate job beside them that completes.

One coordinator serves the whole module (`--query-timeout 2 --store-quota 100M`). A fake worker (a
plain client sending Ready and Heartbeat) holds the lease of one job, so that uploads can be tried
under a real lease; its job is failed afterwards, and a real `worker join` then runs the legitimate
job to the end. The 64 MiB upload beside heartbeats has a coordinator of its own (`roomy`: room in
its store).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zmq

from contract.client import CoordinatorClient, NoReply
from contract.protocol import (
    PROTOCOL_VERSION, Ack, CheckpointMetadata, CheckpointRequest, CheckpointUpload, Error, ErrorCode, Heartbeat,
    HeartbeatReply, Query, QueryResult, Ready, Registered, Submit, TaskFailed, decode, encode,
)
from contract.store import BlobStore
from harness import TINY, check_results, service
from helpers import free_port, wait_for

QUERY_TIMEOUT_S = 2.0
QUOTA = 100 * 1024**2
MiB = 1024**2
SPEC = {"kind": "selfplay", "env": "simple_push_comm10", "timesteps": 200,
        "overrides": {"batch_size": 200, "minibatch_size": 100, "num_envs": 8, "num_epochs": 2,
                      "hidden_sizes": [32, 32]}}


def rss_bytes(pid: int, field: str = "VmRSS") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise AssertionError(field)


class Live:
    def __init__(self, svc, host):
        self.svc, self.host, self.address = svc, host, f"tcp://{host}"
        self.client = CoordinatorClient(self.address)
        self.worker = CoordinatorClient(self.address)
        self.lease = None

    @property
    def pid(self) -> int:
        return self.svc.procs["coordinator"].pid

    def request(self, message, timeout_s: float = 30.0):
        return self.client.request(message, timeout_s=timeout_s)

    def heartbeat(self):
        leases = [self.lease] if self.lease else []
        return self.worker.request(Heartbeat("fake-worker", leases), timeout_s=10)

    def store_files(self) -> list[Path]:
        return [p for p in (self.svc.tmp / "store").glob("??/*") if not p.name.startswith(".")]


@contextlib.contextmanager
def serving(tmp: Path, extra: list[str]):
    """A `coordinator serve` with `extra` flags, and a fake worker holding the lease of one job."""
    host = f"127.0.0.1:{free_port()}"
    with service(tmp) as svc:
        svc.coordinator(f"tcp://{host}", extra=extra)
        live = Live(svc, host)

        def answers():
            try:
                return isinstance(live.request(Query("SELECT 1"), timeout_s=1), QueryResult)
            except NoReply:
                return False

        wait_for(answers, 60, "the coordinator to answer")
        # The fake worker takes the lease of one job, for the upload cases.
        assert isinstance(live.worker.request(Ready("fake-worker", "here", 1, "cpu", 1)), Registered)
        submitted = live.request(Submit(dict(SPEC, name="held-by-the-fake-worker")))
        live.held_job = submitted.job_id

        def claimed():
            reply = live.heartbeat()
            return reply.tasks[0] if isinstance(reply, HeartbeatReply) and reply.tasks else None

        task = wait_for(claimed, 30, "the fake worker to claim a task")
        live.lease = (task.task_id, task.lease_epoch)
        yield live
        live.client.close()
        live.worker.close()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    with serving(tmp_path_factory.mktemp("heavy"),
                 ["--query-timeout", str(QUERY_TIMEOUT_S), "--store-quota", "100M"]) as live:
        yield live


@pytest.fixture
def roomy(tmp_path):
    with serving(tmp_path, []) as live:
        yield live


def timed(fn):
    start = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - start


# --- queries ---------------------------------------------------------------------------------------

RECURSIVE = "WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM c) SELECT count(*) FROM c"


def test_a_recursive_cte_is_interrupted_and_others_are_answered_meanwhile(live):
    replies = []
    heavy = [threading.Thread(target=lambda: replies.append(CoordinatorClient(live.address).request(
        Query(RECURSIVE), timeout_s=30))) for _ in range(2)]
    for thread in heavy:
        thread.start()
    time.sleep(0.3)
    # `pbrl jobs` and heartbeats stay fast while the heavy queries run.
    listing = live.svc.pbrl("jobs", "--host", live.host, timeout_s=30)
    assert listing.returncode == 0, listing.stderr
    worst = 0.0
    for _ in range(10):
        reply, elapsed = timed(live.heartbeat)
        assert isinstance(reply, HeartbeatReply)
        worst = max(worst, elapsed)
        time.sleep(0.05)
    print(f"heartbeat latency while 2 recursive CTEs ran: worst {worst * 1000:.1f} ms")
    assert worst < 0.5
    for thread in heavy:
        thread.join(30)
    assert len(replies) == 2
    for reply in replies:
        assert isinstance(reply, Error) and reply.code == ErrorCode.BAD_QUERY, reply
        assert "interrupted" in reply.message and "--query-timeout" in reply.message


def test_pipelined_queries_beyond_the_limit_are_refused_busy(live):
    context = zmq.Context.instance()
    dealer = context.socket(zmq.DEALER)
    dealer.linger = 0
    dealer.connect(live.address)
    for _ in range(5):
        dealer.send_multipart(encode(Query(RECURSIVE)))
    replies = []
    while len(replies) < 5 and dealer.poll(30_000):
        replies.append(decode(dealer.recv_multipart()))
    dealer.close()
    codes = sorted(r.code for r in replies)
    assert codes.count(ErrorCode.BUSY) == 3 and codes.count(ErrorCode.BAD_QUERY) == 2, replies


def test_a_huge_value_fails_fast_without_growing_memory(live):
    before = rss_bytes(live.pid)
    reply, elapsed = timed(lambda: live.request(Query("SELECT hex(randomblob(300000000))")))
    assert isinstance(reply, Error) and reply.code == ErrorCode.BAD_QUERY, reply
    assert "too big" in reply.message
    assert elapsed < 1.0
    assert rss_bytes(live.pid) - before < 50 * MiB


def test_a_big_result_is_cut_at_the_size_budget(live):
    reply = live.request(Query("WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM c LIMIT 100000) "
                               "SELECT x, hex(randomblob(500)) FROM c"))
    assert isinstance(reply, QueryResult) and reply.truncated and reply.note


# --- messages ----------------------------------------------------------------------------------------


def raw_request(live, type_name: str, body: dict):
    """A message the encoder would refuse, packed by hand as a hostile client would."""
    header = msgpack.packb({"v": PROTOCOL_VERSION, "type": type_name, "body": body}, use_bin_type=True)
    context = zmq.Context.instance()
    dealer = context.socket(zmq.DEALER)
    dealer.linger = 0
    dealer.connect(live.address)
    try:
        start = time.perf_counter()
        dealer.send_multipart([header])
        assert dealer.poll(30_000), "no reply"
        return decode(dealer.recv_multipart()), time.perf_counter() - start
    finally:
        dealer.close()


@pytest.mark.parametrize("count", [20_000, 600_000])
def test_a_heartbeat_listing_huge_rollouts_is_refused_before_any_handler(live, count):
    reply, elapsed = raw_request(live, "Heartbeat", {"worker_id": "fake-worker", "leases": [],
                                                     "rollouts": [[1, 1]] * count})
    assert isinstance(reply, Error) and reply.code in (ErrorCode.TOO_LARGE, ErrorCode.BAD_MSGPACK), reply
    assert elapsed < 0.5


def test_a_huge_worker_id_is_refused(live):
    reply, _ = raw_request(live, "Ready", {"worker_id": "w" * (7 * MiB // 8), "hostname": "h", "cores": 1,
                                           "device": "cpu", "procs": 1})
    assert isinstance(reply, Error) and reply.code == ErrorCode.TOO_LARGE, reply
    assert "Ready.worker_id" in reply.message


@pytest.mark.parametrize("field, value", [("timesteps", 10**19), ("seed", 2**64 - 1)])
def test_integers_beyond_64_bits_are_a_validation_error(live, field, value):
    reply, _ = raw_request(live, "Submit", {"spec": dict(SPEC, **{field: value})})
    assert isinstance(reply, Error) and reply.code == ErrorCode.BAD_VALUE, reply
    assert "64-bit" in reply.message and "internal" not in reply.message


# --- specs -------------------------------------------------------------------------------------------


def job_count(live) -> int:
    return live.request(Query("SELECT count(*) FROM jobs")).rows[0][0]


def test_a_huge_population_is_refused_and_nothing_written(live):
    before = job_count(live)
    done = live.svc.pbrl("submit", "pbrl", "--env", "simple_push_comm10", "--timesteps", "200", "--opponents",
                         "100000", "--side", "aggressor", "--host", live.host, *TINY, timeout_s=30)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "opponents" in done.stderr and "256" in done.stderr
    assert job_count(live) == before


def test_an_experiment_expanding_past_the_limit_is_refused_at_once(live, tmp_path):
    before = job_count(live)
    spec = {"kind": "experiment", "env": "simple_push_comm10", "victim_timesteps": 200, "selfplay": True,
            "victim_seeds": list(range(200)), "adversary_seeds": list(range(200)), "victim_side": "agent_0",
            "overrides": SPEC["overrides"]}
    reply, elapsed = timed(lambda: live.request(Submit(spec)))
    assert isinstance(reply, Error) and reply.code == ErrorCode.INVALID_SPEC, reply
    assert "40,200 jobs" in reply.message and "over the limit of 250" in reply.message
    assert elapsed < 1.0 and job_count(live) == before


def test_the_largest_allowed_experiment_is_written_quickly(live):
    # 5 x (1 + 9) victims, each attacked by 4 adversaries: 250 jobs training 1,245 policies, the
    # largest of both limits (jobs.MAX_EXPERIMENT_JOBS, MAX_EXPERIMENT_POLICIES) at once.
    spec = {"kind": "experiment", "env": "simple_push_comm10", "victim_timesteps": 200, "selfplay": True,
            "pbrl_opponents": list(range(18, 27)), "victim_seeds": list(range(5)),
            "adversary_seeds": list(range(4)), "victim_side": "agent_0", "overrides": SPEC["overrides"]}
    reply, elapsed = timed(lambda: live.request(Submit(spec)))
    assert reply.__class__.__name__ == "Submitted" and len(reply.children) == 250, reply
    print(f"the largest allowed experiment (250 jobs) was answered in {elapsed * 1000:.0f} ms")
    assert elapsed < 1.0
    # Not to be run: cancelled at once, so that the worker of the last test takes the legitimate job.
    # One set-based transaction (leases.cancel_job): it took seconds when the jobs were ended one by one.
    from contract.protocol import Cancel
    cancelled, elapsed = timed(lambda: live.request(Cancel(reply.job_id)))
    assert cancelled.__class__.__name__ == "Cancelled" and cancelled.cancelled, cancelled
    print(f"and cancelled in {elapsed * 1000:.0f} ms")
    assert elapsed < 1.0
    states = live.request(Query(f"SELECT DISTINCT state FROM jobs WHERE id = {reply.job_id} OR parent_id = "
                                f"{reply.job_id}")).rows
    assert states == [["cancelled"]]


@pytest.mark.parametrize("changes, expected", [
    ({"timesteps": 10**18}, "timesteps: must be an integer from 1 to 1,000,000,000,000"),
    ({"overrides": dict(SPEC["overrides"], hidden_sizes=[100_000] * 3)}, "hidden_sizes must be 1 to 8 layers"),
    ({"overrides": dict(SPEC["overrides"], num_epochs=10**9)}, "num_epochs must be an integer from 1 to 1,000"),
    ({"seed": 2**40}, "seed: must be an integer from 0 to 4294967295"),
    ({"name": "ok\n\x1b[31mred"}, "name: must be at most 200 printable characters"),
])
def test_out_of_range_specs_are_refused(live, changes, expected):
    reply = live.request(Submit(dict(SPEC, **changes)))
    assert isinstance(reply, Error) and reply.code == ErrorCode.INVALID_SPEC, reply
    assert expected in reply.message, reply.message
    assert "\x1b" not in reply.message and "\n" not in reply.message


# --- uploads and checkpoints ----------------------------------------------------------------------------


def upload(live, blob: bytes, **metadata):
    meta = CheckpointMetadata(**{"policy_id": "agent_0", "role": "agent_0", "side": "agent_0", "timesteps": 200,
                                 "iteration": 1, **metadata})
    live.heartbeat()
    return live.worker.request(CheckpointUpload(*live.lease, hashlib.sha256(blob).hexdigest(), meta, blob),
                               timeout_s=60)


def test_an_upload_for_a_policy_the_task_does_not_train_leaves_no_blob(live):
    before = live.store_files()
    reply = upload(live, os.urandom(1 * MiB), policy_id="opponent_7")
    assert isinstance(reply, Error) and reply.code == ErrorCode.BAD_CHECKPOINT, reply
    assert "nothing was stored" in reply.message
    assert live.store_files() == before


@pytest.mark.parametrize("metadata", [{"timesteps": -5}, {"timesteps": 10**18}, {"iteration": -1}])
def test_checkpoint_metadata_out_of_range_is_refused_before_the_blob_is_written(live, metadata):
    before = live.store_files()
    reply = upload(live, os.urandom(1 * MiB), **metadata)
    assert isinstance(reply, Error) and reply.code == ErrorCode.BAD_CHECKPOINT, reply
    assert live.store_files() == before


def test_uploads_past_the_quota_are_refused_and_unread_checkpoints_are_bounded(live):
    blob = os.urandom(40 * MiB)
    assert isinstance(upload(live, blob), Ack)
    before = live.store_files()
    reply = upload(live, os.urandom(70 * MiB), timesteps=400, iteration=2)
    assert isinstance(reply, Error) and reply.code == ErrorCode.STORE_FULL, reply
    assert "--store-quota" in reply.message
    assert live.store_files() == before

    # Ten CheckpointRequests whose replies are never read: a bounded number of blobs is held.
    rss_before = rss_bytes(live.pid)
    context = zmq.Context.instance()
    dealer = context.socket(zmq.DEALER)
    dealer.linger = 0
    dealer.setsockopt(zmq.RCVHWM, 1)
    dealer.connect(live.address)
    for _ in range(10):
        dealer.send_multipart(encode(CheckpointRequest(hashlib.sha256(blob).hexdigest())))
    time.sleep(2.0)
    assert isinstance(live.request(Query("SELECT 1")), QueryResult)  # still serving
    grown = rss_bytes(live.pid) - rss_before
    print(f"coordinator RSS grew by {grown / MiB:.0f} MiB with 10 unread 40-MiB CheckpointRequests "
          f"(unbounded: 400 MiB)")
    dealer.close()
    assert grown < 200 * MiB


def test_heartbeats_are_answered_while_a_64_mib_upload_is_hashed_and_written(roomy, tmp_path):
    """The blob of an upload is hashed, checked and written off the loop (coordinator.server, "Off
    the loop"): heartbeats sent meanwhile are answered in a small part of the blob's time."""
    blob = os.urandom(64 * MiB)
    sha = hashlib.sha256(blob).hexdigest()
    # The blob's work, here: what held the loop for every upload before it moved off.
    start = time.perf_counter()
    BlobStore(tmp_path / "here").verify_put(sha, blob)
    blob_s = time.perf_counter() - start
    message = CheckpointUpload(*roomy.lease, sha, CheckpointMetadata("agent_0", "agent_0", "agent_0", 200, 1), blob)
    outcome = {}

    def send():
        with CoordinatorClient(roomy.address) as uploader:
            start = time.perf_counter()
            outcome["reply"] = uploader.request(message, timeout_s=120)
            outcome["s"] = time.perf_counter() - start

    roomy.heartbeat()
    uploading = threading.Thread(target=send)
    latencies = []
    uploading.start()
    while uploading.is_alive():
        reply, elapsed = timed(roomy.heartbeat)
        assert isinstance(reply, HeartbeatReply), reply
        latencies.append(elapsed)
        time.sleep(0.01)
    uploading.join()
    assert outcome["reply"] == Ack("leased"), outcome
    worst = max(latencies)
    print(f"64 MiB upload answered in {outcome['s'] * 1000:.0f} ms (its blob's hash, check and write alone: "
          f"{blob_s * 1000:.0f} ms here); {len(latencies)} heartbeats meanwhile, median "
          f"{sorted(latencies)[len(latencies) // 2] * 1000:.1f} ms, worst {worst * 1000:.1f} ms")
    assert len(latencies) >= 3
    assert worst < 1.0 and worst < max(blob_s / 2, 0.1)
    assert roomy.request(Query("SELECT size_bytes FROM checkpoints")).rows == [[64 * MiB]]


def test_a_deeply_nested_safetensors_header_is_a_checkpoint_error():
    from policies.checkpoint import CheckpointError, read_metadata

    header = b"[" * 200_000 + b"]" * 200_000
    with pytest.raises(CheckpointError, match="nested deeper"):
        read_metadata(len(header).to_bytes(8, "little") + header)


# --- and a legitimate job beside them --------------------------------------------------------------------


def test_a_legitimate_job_beside_them_completes(live):
    assert isinstance(live.worker.request(TaskFailed(*live.lease, "made way for the real worker", False)), Ack)
    live.lease = None
    live.svc.worker("worker", live.host)
    job = live.svc.submit(live.host, "selfplay", "--env", "simple_push_comm10", "--timesteps", "400",
                          "--checkpoint-every", "200", "--name", "legitimate")
    live.svc.wait(live.host, job)
    check_results(live.svc.tmp / "pbrl.db", {"legitimate": job}, {"legitimate": 400}, 200)
