"""Work handed off the coordinator's loop (`coordinator.offload`, `coordinator.replies.LaterReplies`).

`Offload`'s bounds on their own; then a real `Coordinator.serve` loop in a thread, on a loopback
socket, whose blob thread is held at a gate: a CheckpointUpload and a CheckpointRequest are
answered once their blob work is done, and heartbeats meanwhile; one connection's third upload in
hand is refused busy; the record is made on the loop after the blob is stored, fenced by the lease
as it is then. (tests/integration/test_heavy_clients.py measures a 64 MiB upload against a real
`coordinator serve`.)
"""

from __future__ import annotations

import dataclasses
import hashlib
import threading
import time

import pytest
import zmq
from sqlalchemy import func, select

from contract.client import CoordinatorClient
from contract.protocol import (
    Ack, CheckpointData, CheckpointRequest, CheckpointUpload, Error, ErrorCode, Heartbeat, HeartbeatReply, Ready,
    Registered, Submit, Submitted, TaskDone, TaskFailed, decode, encode,
)
from coordinator.models import Checkpoint
from coordinator.offload import Offload
from coordinator.server import Coordinator
from handling import meta, trained
from helpers import free_address

LASER = {"agents": ["player_0", "player_1"], "symmetric": True}


# --- Offload ------------------------------------------------------------------------------------------


def collect():
    results, arrived = [], threading.Semaphore(0)

    def done(result):
        results.append(result)
        arrived.release()

    return results, arrived, done


def test_an_offload_refuses_busy_past_its_cost_and_per_peer_bounds():
    offload = Offload("test", threads=1, max_in_flight=100, max_per_peer=2, what="uploads", unit="bytes")
    gate = threading.Event()
    results, arrived, done = collect()
    try:
        assert offload.submit(lambda: gate.wait(10) and "a", "p", done, cost=60) is None
        # 60 + 50 > 100: refused, as is a third of one peer, whatever its cost
        refused = offload.submit(lambda: "b", "q", done, cost=50)
        assert isinstance(refused, Error) and refused.code == ErrorCode.BUSY
        assert "60 bytes of uploads are running or waiting" in refused.message
        assert "at most 2 per connection and 100 bytes in all" in refused.message
        assert offload.submit(lambda: "c", "p", done, cost=10) is None
        refused = offload.submit(lambda: "d", "p", done, cost=0)
        assert refused.code == ErrorCode.BUSY and "this connection has 2 uploads running or waiting" in refused.message
        assert offload.in_flight == 70
        gate.set()
        assert arrived.acquire(timeout=10) and arrived.acquire(timeout=10)
        assert results == ["a", "c"] and offload.in_flight == 0
        # With nothing in hand, one piece is taken whatever its cost.
        assert offload.submit(lambda: "e", "q", done, cost=1000) is None
        assert arrived.acquire(timeout=10) and results[-1] == "e"
    finally:
        gate.set()
        offload.close()


def test_work_that_raises_is_answered_internal_and_frees_its_place():
    offload = Offload("test", threads=1, max_in_flight=1, max_per_peer=1, what="queries")
    results, arrived, done = collect()
    try:
        assert offload.submit(lambda: 1 / 0, "p", done) is None
        assert arrived.acquire(timeout=10)
        (reply,) = results
        assert isinstance(reply, Error) and reply.code == ErrorCode.INTERNAL and "ZeroDivisionError" in reply.message
        assert offload.in_flight == 0 and offload.submit(lambda: 2, "p", done) is None
        assert arrived.acquire(timeout=10) and results[-1] == 2
    finally:
        offload.close()


# --- the served loop ------------------------------------------------------------------------------------


class Served:
    """A coordinator serving in a thread; `leased()` gives a fake worker's lease on a fresh job."""

    def __init__(self, tmp_path):
        self.address = free_address()
        self.coord = Coordinator(f"sqlite:///{tmp_path / 'pbrl.db'}", str(tmp_path / "store"), bind=self.address,
                                 insecure=True)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.coord.serve, args=(self.stop,), daemon=True)
        self.thread.start()
        self.client = CoordinatorClient(self.address)

    def request(self, message, timeout_s=10.0):
        return self.client.request(message, timeout_s=timeout_s)

    def leased(self):
        assert isinstance(self.request(Ready("w1", "host", 1, "cpu", 1)), Registered)
        assert isinstance(self.request(Submit({"kind": "selfplay", "env": "laser_tag", "game": LASER,
                                                "timesteps": 20000})), Submitted)
        reply = self.request(Heartbeat("w1", []))
        assert isinstance(reply, HeartbeatReply) and reply.tasks, reply
        return reply.tasks[0].task_id, reply.tasks[0].lease_epoch

    def heartbeat_s(self, lease) -> float:
        start = time.perf_counter()
        assert isinstance(self.request(Heartbeat("w1", [lease])), HeartbeatReply)
        return time.perf_counter() - start

    def checkpoints(self) -> int:
        with self.coord.sessions() as session:
            return session.scalar(select(func.count()).select_from(Checkpoint))

    def dealer(self) -> zmq.Socket:
        dealer = zmq.Context.instance().socket(zmq.DEALER)
        dealer.linger = 0
        dealer.connect(self.address)
        return dealer

    def close(self):
        self.client.close()
        self.stop.set()
        self.thread.join(10)
        self.coord.close()


@pytest.fixture
def served(tmp_path):
    served = Served(tmp_path)
    yield served
    served.close()


def gate_blob_work(monkeypatch, results, name):
    """Hold the blob thread in `results.<name>` until the returned event is set."""
    gate = threading.Event()
    original = getattr(results, name)

    def held(*args):
        assert gate.wait(30), "the gate was never opened"
        return original(*args)

    monkeypatch.setattr(results, name, held)
    return gate


def upload(lease, content: bytes, timesteps: int) -> CheckpointUpload:
    return CheckpointUpload(*lease, hashlib.sha256(content).hexdigest(),
                            meta("shared", timesteps, 1), content)


def test_an_upload_is_answered_once_its_blob_is_stored_and_recorded_and_heartbeats_meanwhile(served, monkeypatch):
    lease = served.leased()
    gate = gate_blob_work(monkeypatch, served.coord.results, "store_upload")
    dealer = served.dealer()
    try:
        first, second, third = (upload(lease, f"weights {i}".encode(), 10000 * i) for i in (1, 2, 3))
        for message in (first, second, third):
            dealer.send_multipart(encode(message))
        # The third of one connection is refused at once: two are in the blob thread's hands.
        assert dealer.poll(10_000)
        busy = decode(dealer.recv_multipart())
        assert isinstance(busy, Error) and busy.code == ErrorCode.BUSY, busy
        assert "this connection has 2 checkpoint uploads and reads running or waiting" in busy.message
        # While the blob thread is held, the loop answers heartbeats, and nothing is recorded yet.
        assert max(served.heartbeat_s(lease) for _ in range(5)) < 1.0
        assert not dealer.poll(300) and served.checkpoints() == 0
        assert not served.coord.store.has(first.sha256)
        gate.set()
        replies = []
        while len(replies) < 2 and dealer.poll(10_000):
            replies.append(decode(dealer.recv_multipart()))
        assert replies == [Ack("leased"), Ack("leased")]
        assert served.checkpoints() == 2 and served.coord.store.has(second.sha256)
        assert not served.coord.store.has(third.sha256) and served.coord.blobs.in_flight == 0
        # A TaskDone sent after the Ack finds the checkpoint recorded.
        assert served.request(TaskDone(*lease, trained())) == Ack("succeeded")
    finally:
        gate.set()
        dealer.close()


def test_an_upload_whose_lease_ends_while_its_blob_is_written_records_nothing(served, monkeypatch):
    lease = served.leased()
    gate = gate_blob_work(monkeypatch, served.coord.results, "store_upload")
    dealer = served.dealer()
    try:
        late = upload(lease, b"late weights", 20000)
        dealer.send_multipart(encode(late))
        time.sleep(0.3)  # accepted: the lease was held when it was checked
        assert served.request(TaskFailed(*lease, "gone", False)) == Ack("failed")
        gate.set()
        assert dealer.poll(10_000)
        reply = decode(dealer.recv_multipart())
        assert isinstance(reply, Error) and reply.code == ErrorCode.STALE_LEASE, reply
        assert served.checkpoints() == 0
        # Its blob was written, then the record refused: the blob is deleted with it.
        assert not served.coord.store.has(late.sha256) and not served.coord.results._unrecorded
    finally:
        gate.set()
        dealer.close()


def test_a_refused_upload_never_reaches_the_blob_thread(served, monkeypatch):
    lease = served.leased()
    gate = gate_blob_work(monkeypatch, served.coord.results, "store_upload")  # never opened
    message = upload(lease, b"for another policy", 20000)
    message = dataclasses.replace(message, metadata=dataclasses.replace(message.metadata, policy_id="opponent_7"))
    reply = served.request(message)
    assert isinstance(reply, Error) and reply.code == ErrorCode.BAD_CHECKPOINT and "nothing was stored" in reply.message
    stale = upload((lease[0], lease[1] + 1), b"under another epoch", 20000)
    assert served.request(stale).code == ErrorCode.STALE_LEASE
    assert served.coord.blobs.in_flight == 0 and not gate.is_set()
    assert not any(served.coord.store.root.glob("??/*"))


def test_a_checkpoint_request_is_read_off_the_loop(served, monkeypatch):
    lease = served.leased()
    content = b"stored weights"
    assert served.request(upload(lease, content, 20000)) == Ack("leased")
    gate = gate_blob_work(monkeypatch, served.coord.results, "checkpoint_request")
    dealer = served.dealer()
    try:
        sha = hashlib.sha256(content).hexdigest()
        dealer.send_multipart(encode(CheckpointRequest(sha)))
        assert max(served.heartbeat_s(lease) for _ in range(5)) < 1.0
        assert not dealer.poll(300)
        gate.set()
        assert dealer.poll(10_000)
        assert decode(dealer.recv_multipart()) == CheckpointData(sha, content)
        assert not served.coord.flow.reading
        # A name that is not a hash is refused at once, on the loop.
        assert served.request(CheckpointRequest("not-a-hash")).code == ErrorCode.BAD_HASH
    finally:
        gate.set()
        dealer.close()
