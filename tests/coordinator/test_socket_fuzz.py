"""Property-based fuzzing of a live `coordinator serve` through its real socket.

Random, truncated, oversized and wrongly typed msgpack frames and wrong protocol versions, sent by
a plain DEALER as any peer on the network could: each gets an `Error` reply or is dropped, the
coordinator keeps serving (a good `Query` right after every bad one is answered), its process stays
up, and the database file is intact and unchanged (no job, task or worker row was ever written).
`test_server.py` fuzzes the handler in-process; this goes through libzmq, the socket loop and the
process, which is what an attacker reaches.
"""

from __future__ import annotations

import sqlite3

import msgpack
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from contract.protocol import (
    MAX_FRAME_BYTES, MAX_HEADER_BYTES, MESSAGE_TYPES, PROTOCOL_VERSION, Error, Query, QueryResult, Submit, decode, encode,
)

REPLY_TIMEOUT_MS = 20_000  # generous: a loaded CI machine, not a slow coordinator
TYPE_NAMES = [cls.__name__ for cls in MESSAGE_TYPES]


class Peer:
    """A raw DEALER: sends whatever frames it is given, reads what comes back."""

    def __init__(self, address: str):
        self.address = address
        self.context = zmq.Context()
        self.connect()

    def connect(self) -> None:
        self.socket = self.context.socket(zmq.DEALER)
        self.socket.linger = 0
        self.socket.connect(self.address)

    def reconnect(self) -> None:
        self.socket.close(linger=0)
        self.connect()

    def send_then_probe(self, frames: list[bytes]) -> list:
        """Send `frames`, then a good Query; the replies up to the Query's (which must come)."""
        self.socket.send_multipart(frames)
        self.socket.send_multipart(encode(Query("SELECT 1 AS alive")))
        replies = []
        while True:
            if not self.socket.poll(REPLY_TIMEOUT_MS):
                raise AssertionError(f"the coordinator stopped answering after {frames!r:.200}")
            frames_back = self.socket.recv_multipart()
            # A leading empty frame was taken for a REQ peer's envelope delimiter, and is kept in the
            # reply as REQ expects.
            reply = decode(frames_back[1:] if frames_back[0] == b"" and len(frames_back) > 1 else frames_back)
            if isinstance(reply, QueryResult) and reply.columns == ["alive"]:
                return replies
            replies.append(reply)

    def close(self) -> None:
        self.socket.close(linger=0)
        self.context.term()


@pytest.fixture(scope="module")
def live(served):
    peer = Peer(served.address)
    yield peer, served.process, served.db
    peer.close()
    with sqlite3.connect(served.db) as con:
        assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        for table in ("jobs", "tasks", "workers", "policies", "checkpoints", "metrics"):
            assert con.execute(f"SELECT COUNT(*) FROM {table}").fetchone() == (0,), table


def assert_rejected(live, frames: list[bytes]) -> None:
    peer, process, _ = live
    for reply in peer.send_then_probe(frames):
        assert isinstance(reply, Error), reply
    assert process.poll() is None


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
fuzz = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@fuzz
@given(frames=st.lists(st.binary(max_size=256), min_size=1, max_size=4))
def test_random_bytes(live, frames):
    assert_rejected(live, frames)


@fuzz
@given(type_name=st.sampled_from(TYPE_NAMES), body=msgpack_values, extra=st.lists(st.binary(max_size=32), max_size=2))
def test_known_types_with_wrongly_typed_bodies(live, type_name, body, extra):
    header = msgpack.packb({"v": PROTOCOL_VERSION, "type": type_name, "body": body}, use_bin_type=True)
    assert_rejected(live, [header, *extra])


@fuzz
@given(version=st.integers(-2**31, 2**31).filter(lambda v: v != PROTOCOL_VERSION) | st.text(max_size=4) | st.none())
def test_wrong_protocol_versions(live, version):
    header = msgpack.packb({"v": version, "type": "Query", "body": {"sql": "SELECT 1"}}, use_bin_type=True)
    assert_rejected(live, [header])


@fuzz
@given(data=st.data())
def test_truncated_messages(live, data):
    spec = {"kind": "selfplay", "env": "simple_push", "timesteps": 1000, "game": {"agents": ["a", "b"],
                                                                                    "symmetric": False}}
    frames = [bytes(f) for f in encode(Submit(spec))]
    cut = data.draw(st.integers(0, len(frames[0]) - 1))
    assert_rejected(live, [frames[0][:cut], *frames[1:]])


def test_an_oversized_header_gets_an_error(live):
    header = msgpack.packb({"v": PROTOCOL_VERSION, "type": "Query", "body": {"sql": "x" * (MAX_HEADER_BYTES + 1)}},
                           use_bin_type=True)
    assert_rejected(live, [header])


def test_a_frame_over_the_limit_is_dropped_by_libzmq_and_the_coordinator_serves_on(live):
    peer, process, _ = live
    # libzmq reads the frame's length first and closes the connection without buffering it.
    peer.socket.send_multipart([b"\0" * (MAX_FRAME_BYTES + 1)])
    peer.reconnect()
    # One request in flight, as clients keep it: replies to pipelined queries come as their threads finish.
    peer.socket.send_multipart(encode(Query("SELECT 2")))
    assert peer.socket.poll(REPLY_TIMEOUT_MS), "the coordinator stopped answering after an oversized frame"
    assert decode(peer.socket.recv_multipart()) == QueryResult(["2"], [[2]], False, None)
    assert process.poll() is None
