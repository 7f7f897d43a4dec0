"""The turn of each request in the socket loop (`coordinator.fairness`), on its own: frames as the
ROUTER receives them, answered into a list, on a clock the tests move. (test_server.py drains a
real `Coordinator` the same way.)"""

import pytest
import zmq

from contract.protocol import Cancel, Heartbeat, Query, Submit, decode, encode
from coordinator.fairness import IDLE_POLL_MS, HeavyLast, is_heavy

SPEC = {"kind": "selfplay", "env": "laser_tag", "timesteps": 20000}


def frames(identity, message, delimiter=False):
    return [zmq.Frame(identity), *([zmq.Frame(b"")] if delimiter else []),
            *(zmq.Frame(bytes(frame)) for frame in encode(message))]


class Loop:
    """What a turn of the loop receives and answers: `arriving` in order; each answer appended to
    `answered` as (identity, message type), taking `heavy_s` on `clock` for a Submit or Cancel;
    `arrive_after` maps an answer's number (from 1) to messages that arrive once it is given; "settle" is
    logged between the answers."""

    def __init__(self, clock, *messages, heavy_s=0.02, arrive_after=None):
        self.clock, self.heavy_s = clock, heavy_s
        self.arriving = [frames(identity, message) for identity, message in messages]
        self.arrive_after = arrive_after or {}
        self.answered = []
        self.answers = 0

    def receive(self):
        return self.arriving.pop(0) if self.arriving else None

    def answer(self, received):
        if is_heavy(received):
            self.clock.now += self.heavy_s
        self.answered.append((received[0].bytes, type(decode([bytes(f) for f in received[1:]])).__name__))
        self.answers += 1
        for identity, message in self.arrive_after.get(self.answers, ()):
            self.arriving.append(frames(identity, message))

    def settle(self):
        self.answered.append("settle")

    def drain(self, fairness):
        fairness.drain(self.receive, self.answer, self.settle)


def test_cheap_requests_go_first_and_each_peer_keeps_its_order(clock):
    fairness = HeavyLast(clock=clock)
    loop = Loop(clock, (b"a", Submit(SPEC)), (b"b", Query("SELECT 1")), (b"a", Query("SELECT 2")),
                (b"c", Cancel(9)), (b"d", Query("SELECT 3")),
                # arrives while the Submit is answered: goes before the Cancel
                arrive_after={3: [(b"e", Query("SELECT 4"))]})
    loop.drain(fairness)
    # a's Query waits behind its own Submit and goes as soon as it is answered; the Cancel waits its
    # turn, since another request came in meanwhile: 99 times the Submit's 0.02 s.
    assert loop.answered == [(b"b", "Query"), (b"d", "Query"), "settle", (b"a", "Submit"), (b"a", "Query"),
                             (b"e", "Query"), "settle"]
    assert fairness.not_before == pytest.approx(clock.now + 0.02 * 99)
    assert fairness.poll_timeout_ms() == IDLE_POLL_MS
    clock.now = fairness.not_before - 0.05
    assert fairness.poll_timeout_ms() == 50
    clock.now = fairness.not_before
    assert fairness.poll_timeout_ms() == 0
    loop.drain(fairness)
    assert loop.answered[7:] == ["settle", (b"c", "Cancel"), "settle"] and not fairness.aside


def test_heavy_requests_run_back_to_back_when_nothing_else_comes(clock):
    fairness = HeavyLast(clock=clock)
    loop = Loop(clock, *((bytes([i]), Submit(SPEC)) for i in range(3)))
    loop.drain(fairness)
    assert [entry for entry in loop.answered if entry != "settle"] == [(bytes([i]), "Submit") for i in range(3)]


def test_a_heavy_request_waits_at_most_wait_max_s(clock):
    fairness = HeavyLast(wait_max_s=5.0, clock=clock)
    loop = Loop(clock, (b"a", Submit(SPEC)), (b"b", Cancel(1)), heavy_s=1.0,
                arrive_after={1: [(b"w", Heartbeat("w", []))]})
    loop.drain(fairness)
    assert (b"b", "Cancel") not in loop.answered
    assert fairness.not_before == pytest.approx(clock.now + 5.0)  # not 99 s


def test_a_peer_behind_two_heavy_requests_waits_for_both(clock):
    fairness = HeavyLast(clock=clock)
    loop = Loop(clock, (b"a", Submit(SPEC)), (b"a", Cancel(1)), (b"a", Query("SELECT 1")), (b"b", Query("SELECT 2")))
    loop.drain(fairness)
    assert [entry for entry in loop.answered if entry != "settle"] == [
        (b"b", "Query"), (b"a", "Submit"), (b"a", "Cancel"), (b"a", "Query")]


def test_a_turn_answers_at_most_max_drain_messages(clock):
    fairness = HeavyLast(max_drain=3, clock=clock)
    loop = Loop(clock, *((b"a", Query(f"SELECT {i}")) for i in range(5)))
    loop.drain(fairness)
    assert loop.answered.count((b"a", "Query")) == 3 and len(loop.arriving) == 2
    loop.drain(fairness)
    assert loop.answered.count((b"a", "Query")) == 5


@pytest.mark.parametrize("message, heavy", [(Submit(SPEC), True), (Cancel(3), True), (Query("SELECT 'Submit'"), False),
                                            (Heartbeat("Cancel", []), False)])
def test_is_heavy_reads_the_type_from_the_header_with_or_without_a_delimiter(message, heavy):
    assert is_heavy(frames(b"p", message)) is heavy
    assert is_heavy(frames(b"p", message, delimiter=True)) is heavy


def test_a_message_without_a_header_is_not_heavy():
    assert not is_heavy([zmq.Frame(b"p")])
    assert not is_heavy([zmq.Frame(b"p"), zmq.Frame(b"")])
    assert not is_heavy([zmq.Frame(b"p"), zmq.Frame(b"not msgpack at all")])
