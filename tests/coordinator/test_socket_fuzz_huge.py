"""Property-based fuzzing of a live `coordinator serve` with valid-but-huge messages: long lists,
big numbers, deep nesting, long strings and big maps in every field a client sends. Each gets an
`Error` (or a bounded answer), the coordinator answers a good Query right after, and the worst
loop stall seen (the reply latency of a heartbeat-like probe sent right behind each message) and the
coordinator's peak RSS (VmHWM) are printed.
"""

from __future__ import annotations

from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from contract.protocol import PROTOCOL_VERSION, Error, Query, QueryResult, decode, encode

from .test_socket_fuzz import Peer

STALLS: list[float] = []
WORST: list = []


@pytest.fixture(scope="module")
def live(served):
    peer = Peer(served.address)
    yield peer, served.process
    peer.close()
    hwm = next(int(line.split()[1]) for line in Path(f"/proc/{served.process.pid}/status").read_text().splitlines()
               if line.startswith("VmHWM:"))
    print(f"\nworst reply latency of the probe behind a huge message: {max(STALLS) * 1000:.0f} ms "
          f"(goal: under 100 ms); coordinator peak RSS (VmHWM): {hwm / 1024:.0f} MiB; slowest: {sorted(WORST)[-3:]}")


def huge(kind: str, size: int, value=1):
    if kind == "list":
        return [value] * size
    if kind == "map":
        return {f"k{i}": value for i in range(size)}
    if kind == "string":
        return "x" * size
    if kind == "deep":
        nested = value
        for _ in range(min(size, 5000)):
            nested = [nested]
        return nested
    if kind == "bigint":
        return 2**63 + size
    raise ValueError(kind)


FIELDS = {
    "Ready": {"worker_id": "w", "hostname": "h", "cores": 1, "device": "cpu", "procs": 1},
    "Heartbeat": {"worker_id": "w", "leases": [], "rollouts": []},
    "MetricsReport": {"task_id": 1, "lease_epoch": 1, "records": []},
    "TaskDone": {"task_id": 1, "lease_epoch": 1, "result": {}},
    "TaskFailed": {"task_id": 1, "lease_epoch": 1, "error": "e", "retryable": True},
    "CheckpointRequest": {"sha256": "0" * 64},
    "Submit": {"spec": {}},
    "Query": {"sql": "SELECT 1"},
    "Cancel": {"job_id": 1},
    "Disconnect": {"reason": "r"},
}
CASES = [(t, f) for t, body in FIELDS.items() for f in body]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=st.sampled_from(CASES), kind=st.sampled_from(["list", "map", "string", "deep", "bigint"]),
       size=st.sampled_from([300, 20_000, 150_000, 600_000]))
def test_valid_but_huge_messages_are_refused_and_the_loop_never_stalls(live, case, kind, size):
    peer, process = live
    type_name, field = case
    body = dict(FIELDS[type_name])
    body[field] = huge(kind, size)
    try:
        header = msgpack.packb({"v": PROTOCOL_VERSION, "type": type_name, "body": body}, use_bin_type=True)
    except (ValueError, OverflowError):
        return  # msgpack cannot even carry it (nesting past its stack, ints past 64 bits)
    import time

    peer.socket.send_multipart([header])
    sent = time.perf_counter()
    peer.socket.send_multipart(encode(Query("SELECT 1 AS alive")))
    replies = []
    while True:
        assert peer.socket.poll(20_000), "the coordinator stopped answering"
        reply = decode(peer.socket.recv_multipart())
        if isinstance(reply, QueryResult) and reply.columns == ["alive"]:
            STALLS.append(time.perf_counter() - sent)
            WORST.append((STALLS[-1], type_name, field, kind, size, len(header)))
            break
        replies.append(reply)
    # A disconnect is not answered; everything else huge is refused (an Error), never served.
    assert all(isinstance(r, Error) and r.code != "internal" for r in replies), replies
    assert process.poll() is None
