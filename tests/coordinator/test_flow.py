"""Flow control of checkpoint blobs (`coordinator.flow`), on its own: `CheckpointFlow`'s bounds, with
real libzmq trackers of frames sent over an inproc pair, and the blob thread's. (test_offload.py
runs them in a real `Coordinator.serve` loop.)"""

import threading

import pytest
import zmq

from contract.protocol import ErrorCode
from coordinator.flow import MAX_BLOB_BYTES_IN_FLIGHT, MAX_BLOB_WORK_PER_PEER, CheckpointFlow, blob_offload
from helpers import wait_for


def test_one_blob_is_read_for_a_connection_at_a_time_past_its_bound():
    flow = CheckpointFlow(per_peer=100, total=250)
    assert flow.busy(b"a") is None
    flow.read_begins(b"a", 1000)  # one blob is always read when none is pending, whatever its size
    refused = flow.busy(b"a")
    assert refused.code == ErrorCode.BUSY
    assert refused.message == ("this connection has 1,000 bytes of checkpoints not read yet: read the replies, "
                               "then try again")
    flow.read_ends(b"a", 1000)
    assert flow.busy(b"a") is None and not flow.reading


def test_all_connections_together_have_a_bound_too():
    flow = CheckpointFlow(per_peer=100, total=250)
    for peer in (b"a", b"b", b"c"):
        assert flow.busy(peer) is None
        flow.read_begins(peer, 90)
    refused = flow.busy(b"d")
    assert refused.code == ErrorCode.BUSY and refused.message.startswith("all peers have 270 bytes of checkpoints")
    flow.read_ends(b"b", 90)
    assert flow.busy(b"d") is None and set(flow.reading) == {b"a", b"c"}


@pytest.fixture
def pair():
    """(sender, receiver): an inproc pair whose sends are tracked until the receiver takes them."""
    context = zmq.Context()
    sender, receiver = context.socket(zmq.PAIR), context.socket(zmq.PAIR)
    sender.bind("inproc://flow-test")
    receiver.connect("inproc://flow-test")
    yield sender, receiver
    for socket in (sender, receiver):
        socket.close(linger=0)
    context.term()


def test_a_blob_sent_counts_until_libzmq_has_written_it(pair):
    sender, receiver = pair
    flow = CheckpointFlow(per_peer=100, total=10**6)
    blob = b"w" * (2 * zmq.COPY_THRESHOLD)  # pyzmq copies smaller frames, done with them at once
    flow.sent(b"a", sender.send_multipart([b"header", blob], copy=False, track=True), len(blob))
    assert flow.busy(b"a").code == ErrorCode.BUSY  # queued, not read by its peer yet
    assert flow.busy(b"b") is None  # another connection's bound is its own
    assert receiver.recv_multipart() == [b"header", blob]
    wait_for(lambda: flow.busy(b"a") is None, 10, "libzmq to be done with the blob", poll_s=0.01)
    assert not flow.queued  # written: forgotten


def test_the_blob_thread_takes_two_pieces_of_one_connection_at_a_time():
    blobs = blob_offload()
    gate = threading.Event()
    done = threading.Semaphore(0)
    try:
        assert blobs.max_in_flight == MAX_BLOB_BYTES_IN_FLIGHT and MAX_BLOB_WORK_PER_PEER == 2
        for _ in range(2):
            assert blobs.submit(lambda: gate.wait(10), b"a", lambda result: done.release(), cost=10) is None
        refused = blobs.submit(lambda: None, b"a", lambda result: None, cost=10)
        assert refused.code == ErrorCode.BUSY and "2 checkpoint uploads and reads" in refused.message
        gate.set()
        assert done.acquire(timeout=10) and done.acquire(timeout=10)
    finally:
        gate.set()
        blobs.close()
