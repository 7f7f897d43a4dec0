"""Replies (`coordinator.replies`), on their own: `guarded` and `encoded`, and `LaterReplies` with a
real ROUTER and DEALER on an inproc socket pair and a real `Offload`, the test playing the loop.
(test_offload.py hands a real `Coordinator.serve` loop's work off the same way.)"""

import functools
import threading

import pytest
import zmq
from sqlalchemy.exc import OperationalError

from contract.protocol import Ack, Error, ErrorCode, QueryResult, decode, encode
from coordinator.offload import Offload
from coordinator.replies import LaterReplies, encoded, guarded

PEER = b"peer"


def test_guarded_turns_a_bug_or_a_database_error_into_error_internal(caplog):
    assert guarded("Query", lambda: Ack("x")) == Ack("x")
    with caplog.at_level("ERROR", logger="coordinator.server"):
        bug = guarded("Query", lambda: 1 / 0)
        database = guarded("Query", lambda: (_ for _ in ()).throw(OperationalError("SELECT", {}, Exception("gone"))))
    assert bug == Error(ErrorCode.INTERNAL, "ZeroDivisionError: division by zero")
    assert database == Error(ErrorCode.INTERNAL, "database error: OperationalError; see the coordinator's log")
    assert "failed to handle a Query" in caplog.text and "database error while handling a Query" in caplog.text


def test_a_reply_that_cannot_be_encoded_is_an_error_saying_why(caplog):
    assert decode(encoded(Ack("x"), "TaskDone")) == Ack("x")
    with caplog.at_level("ERROR", logger="coordinator.server"):
        frames = encoded(QueryResult(["x"], [[object()]], False, None), "Query")
    reply = decode(frames)
    assert reply.code == ErrorCode.BAD_VALUE and reply.message.startswith("the reply could not be encoded: ")
    assert "could not encode the reply to a Query" in caplog.text


class Loop:
    """A ROUTER the test answers on as the loop would, a DEALER peer of it, and `LaterReplies` open on them."""

    def __init__(self):
        self.context = zmq.Context()
        self.router = self.context.socket(zmq.ROUTER)
        self.router.bind("inproc://replies-test")
        self.peer = self.context.socket(zmq.DEALER)
        self.peer.routing_id = PEER
        self.peer.connect("inproc://replies-test")
        self.later = LaterReplies()
        self.posted = self.later.open(self.context, self.router)
        self.offload = Offload("test", threads=1, max_in_flight=1, max_per_peer=1, what="tests")
        # The ROUTER learns of the peer from its first message.
        self.peer.send(b"hello")
        assert self.router.recv_multipart() == [PEER, b"hello"]

    def run_posted(self):
        """Wait for the offload's thread to post, then run what it posted, as the loop does."""
        assert self.posted.poll(10_000)
        self.later.run_posted()

    def reply(self):
        assert self.peer.poll(10_000)
        return decode(self.peer.recv_multipart())

    def close(self):
        self.offload.close()
        self.later.close()
        for socket in (self.peer, self.router):
            socket.close(linger=0)
        self.context.term()


@pytest.fixture
def loop():
    loop = Loop()
    yield loop
    loop.close()


def test_only_a_message_the_loop_answers_is_handed_off(loop):
    later = LaterReplies()
    with later.answering([PEER]):
        assert later.reply_to == [PEER] and not later.deferring  # not open: a caller of `handle`
    with loop.later.answering([PEER]):
        assert loop.later.deferring
    assert loop.later.reply_to is None and not loop.later.deferring


def test_work_handed_off_is_answered_by_the_loop_once_done(loop):
    gate = threading.Event()
    with loop.later.answering([PEER]):
        work = functools.partial(loop.offload.submit, lambda: gate.wait(10) and Ack("done"))
        assert loop.later.defer("Query", work) is None
        # One piece of work at a time for this peer: the next is refused at once.
        busy = loop.later.defer("Query", functools.partial(loop.offload.submit, lambda: Ack("never")))
    assert busy.code == ErrorCode.BUSY
    assert not loop.peer.poll(100)  # nothing before the work is done
    gate.set()
    loop.run_posted()
    assert loop.reply() == Ack("done")


def test_finish_runs_on_the_loop_and_its_return_is_the_reply(loop, caplog):
    finished_on = []

    def finish(result):
        finished_on.append(threading.get_ident())
        return Ack(f"recorded {result}")

    with loop.later.answering([PEER]):
        loop.later.defer("CheckpointUpload", functools.partial(loop.offload.submit, lambda: "stored"), finish)
    loop.run_posted()
    assert finished_on == [threading.get_ident()] and loop.reply() == Ack("recorded stored")
    # A finish that raises costs its request an Error internal, not the loop.
    with loop.later.answering([PEER]):
        loop.later.defer("CheckpointUpload", functools.partial(loop.offload.submit, lambda: "stored"),
                         lambda result: 1 / 0)
    with caplog.at_level("ERROR", logger="coordinator.server"):
        loop.run_posted()
    assert loop.reply().code == ErrorCode.INTERNAL and "failed to handle a CheckpointUpload" in caplog.text
    # A finish that sent its reply itself returns None: nothing more is sent.
    def send_itself(result):
        loop.later.send([PEER], encode(result))
        return None

    with loop.later.answering([PEER]):
        loop.later.defer("CheckpointRequest", functools.partial(loop.offload.submit, lambda: Ack("itself")),
                         send_itself)
    loop.run_posted()
    assert loop.reply() == Ack("itself") and not loop.peer.poll(100)


def test_what_is_posted_runs_in_order_and_nothing_once_closed(loop):
    ran = []
    for i in range(3):
        loop.later.post(functools.partial(ran.append, i))
    loop.run_posted()
    assert ran == [0, 1, 2]
    loop.later.close()
    loop.later.post(functools.partial(ran.append, 3))  # the loop has ended: dropped
    assert ran == [0, 1, 2] and not loop.later.deferring
