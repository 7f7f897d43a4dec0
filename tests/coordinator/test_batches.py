"""Optimistic transaction batches (`coordinator.batches`), on their own: real `TurnSessions` over a
real SQLite file, a handler that writes one row per request, and the replies sent into a list.
(test_server.py drives batches through a real `Coordinator`.)"""

import contextlib
import sqlite3

import pytest
from sqlalchemy import event, text
from sqlalchemy.exc import IntegrityError, OperationalError

from contract.protocol import Ack, Error, ErrorCode, Heartbeat, Query, Ready, Submit, TaskDone
from coordinator import access, leases
from coordinator.batches import Batches
from coordinator.db import TurnSessions, make_engine, session_factory
from handling import trained


@pytest.fixture
def engine(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'batches.db'}")
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE notes (worker TEXT NOT NULL UNIQUE)"))
    yield engine
    engine.dispose()


def noted(engine):
    """The rows committed, as another connection sees them (a reader's: the engine's own begin with
    BEGIN IMMEDIATE, and would wait for the batch's write lock)."""
    with contextlib.closing(sqlite3.connect(engine.url.database)) as conn:
        return sorted(worker for worker, in conn.execute("SELECT worker FROM notes"))


class Service:
    """A handler that notes each worker once (Error for a second time), the replies `send` got, and
    how often the batch was lost; `sent_seeing` is what was committed when the first reply left."""

    def __init__(self, engine):
        self.engine = engine
        self.sessions = TurnSessions(session_factory(engine))
        self.handled, self.sent, self.lost, self.sent_seeing = [], [], 0, None

    def handle(self, message, peer):
        self.handled.append(message.worker_id)
        try:
            with self.sessions() as session, leases.transaction(session):
                session.execute(text("INSERT INTO notes VALUES (:worker)"), {"worker": message.worker_id})
        except IntegrityError:
            return Error(ErrorCode.BAD_RESULT, f"{message.worker_id} is noted already")
        return Ack("noted")

    def batch_lost(self):
        self.lost += 1

    def send(self, reply_to, reply, message):
        if self.sent_seeing is None:
            self.sent_seeing = noted(self.engine)
        self.sent.append((reply_to, reply, type(message).__name__))

    def batches(self, **limits):
        return Batches(self.sessions, self.handle, self.batch_lost, **limits)

    def answer(self, batches, *workers):
        """Admit a heartbeat of each worker (others waiting behind each), and add its reply."""
        for worker in workers:
            message = Heartbeat(worker, [])
            assert batches.admit(message, lambda: True)
            batches.add([worker.encode()], message, access.LOCAL, self.handle(message, access.LOCAL))


@pytest.fixture
def service(engine):
    return Service(engine)


def test_only_a_backlog_of_batched_messages_opens_a_batch(service):
    batches = service.batches()
    asked = []

    def waiting(answer):
        return lambda: asked.append(answer) or answer

    assert not batches.admit(Heartbeat("w", []), waiting(False)) and batches.transaction is None
    assert not batches.admit(Query("SELECT 1"), waiting(True)) and not batches.admit(None, waiting(True))
    assert asked == [False]  # a message that is not batched does not ask
    assert batches.admit(Ready("w", "host", 2, "cpu", 1), waiting(True)) and batches.transaction is not None
    assert service.sessions.batching
    # Once a batch is open, the messages of its types join it whether or not more wait.
    assert batches.admit(TaskDone(1, 1, trained()), waiting(False)) and asked == [False, True]
    assert not batches.admit(Submit({}), waiting(True))
    batches.end(service.send)
    assert batches.transaction is None and not service.sessions.batching


def test_a_batch_commits_once_then_sends_its_replies_in_order(service, engine):
    batches = service.batches()
    commits = []
    event.listen(engine, "commit", commits.append)
    service.answer(batches, "w1", "w2", "w3")
    assert noted(engine) == [] and service.sent == []  # nothing visible, nothing sent, before the end
    batches.end(service.send)
    assert len(commits) == 1 and service.sent_seeing == ["w1", "w2", "w3"]
    assert service.sent == [([w.encode()], Ack("noted"), "Heartbeat") for w in ("w1", "w2", "w3")]
    assert batches.requests == [] and service.lost == 0
    batches.end(service.send)  # no batch open: nothing happens
    assert len(service.sent) == 3 and len(commits) == 1


def test_a_batch_ends_once_full_or_old(clock):
    # `add` says when; it needs no database for that.
    batches = Batches(TurnSessions(None), lambda message, peer: None, lambda: None, max_messages=3, max_s=0.5,
                      clock=clock)
    message = Heartbeat("w", [])
    assert batches.admit(message, lambda: True)
    assert [batches.add([b"w"], message, access.LOCAL, None) for _ in range(3)] == [False, False, True]
    batches.requests.clear()
    clock.now += 0.25
    assert not batches.add([b"w"], message, access.LOCAL, None)
    clock.now += 0.25
    assert batches.add([b"w"], message, access.LOCAL, None)


def test_a_spoiled_batch_is_rolled_back_and_answered_again_one_at_a_time(service, engine):
    batches = service.batches()
    service.answer(batches, "w1", "w2", "w1")  # the second w1 raises out of its session's block
    assert service.sessions.spoiled
    batches.end(service.send)
    assert service.lost == 1 and service.handled == ["w1", "w2", "w1"] * 2
    assert [reply for _, reply, _ in service.sent] == [
        Ack("noted"), Ack("noted"), Error(ErrorCode.BAD_RESULT, "w1 is noted already")]
    assert noted(engine) == ["w1", "w2"] and service.sent_seeing == ["w1", "w2"]


def test_a_batch_whose_commit_fails_is_answered_again_one_at_a_time(service, engine, caplog):
    batches = service.batches()
    commits = []

    def on_commit(conn):
        commits.append(conn)
        if len(commits) == 1:
            raise OperationalError("COMMIT", {}, Exception("disk I/O error"))

    event.listen(engine, "commit", on_commit)
    service.answer(batches, "w1", "w2")
    with caplog.at_level("ERROR", logger="coordinator.server"):
        batches.end(service.send)
    assert "could not commit a batch of 2 requests; handling them again one at a time" in caplog.text
    assert service.lost == 1 and len(commits) == 1 + 2
    assert [reply for _, reply, _ in service.sent] == [Ack("noted"), Ack("noted")]
    assert noted(engine) == ["w1", "w2"]
