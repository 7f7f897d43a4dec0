"""The wire protocol: every message round-trips, and decode refuses every malformed input with a
ProtocolError (and never with anything else)."""

import dataclasses
import pickle
import subprocess
import sys

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from contract import protocol
from contract.protocol import (
    ALLOWED_DTYPES, MESSAGE_TYPES, PROTOCOL_VERSION, Ack, Cancel, Cancelled, CheckpointData, CheckpointMetadata,
    CheckpointRequest, CheckpointUpload, Disconnect, Error, ErrorCode, EvaluateTask, EvaluationResult, Heartbeat,
    HeartbeatReply, MetricsRecord, MetricsReport, OfferTaken, PolicyResult, ProtocolError, Query, QueryResult, Ready,
    Registered, RolloutAssigned, RolloutOffer, RolloutReady, RolloutRequest, Submit, Submitted, TaskAssigned, TaskDone,
    TaskFailed, TrainResult, TrainTask, TrajectoryBatch, VersionPending, VersionReady, VersionRequest, Weights,
    WeightsRequest, decode, encode,
)

V = PROTOCOL_VERSION  # the header's "v" in the frames crafted below

SHA = "ab" * 32

TRAIN_TASK = TrainTask(procedure="pbrl", env="laser_tag", env_options={"horizon": 100},
                       timesteps=2_000_000, seed=3, preset="paper", overrides={"learning_rate": 3e-4,
                                                                                "hidden_sizes": [64, 64]},
                       opponents=2, side="player_0", checkpoint_every=None, rollout_helpers=1,
                       learner="opponent_1", victim_sha256=None, resume={"opponent_1": SHA})
META = CheckpointMetadata("protagonist", "protagonist", "adversary_0", 4096, 1, None, -0.5)
SAMPLES = [
    Ready(worker_id="w-1", hostname="host-a", cores=16, device="cuda", procs=8),
    Registered(heartbeat_interval_s=1.0, heartbeat_timeout_s=30.0, lease_s=30.0),
    Heartbeat(worker_id="w-1", leases=[(3, 1), (7, 2)]),
    Heartbeat(worker_id="w-2", leases=[]),
    Heartbeat(worker_id="w-3", leases=[(3, 1)], rollouts=[(9, 1), (12, 3)]),
    HeartbeatReply(stale=[(2, 1)], tasks=[
        TaskAssigned(task_id=3, lease_epoch=1, job_id=12, kind="train", spec=TRAIN_TASK),
        TaskAssigned(task_id=4, lease_epoch=9, job_id=12, kind="evaluate",
                     spec=EvaluateTask("laser_tag", {}, episodes=5, seed=1, pair=(0, 2), a_sha256=SHA, b_sha256=SHA))],
        rollouts=[RolloutAssigned(task_id=5, lease_epoch=2, endpoint="tcp://10.0.0.5:41234", server_key="s" * 40,
                                  client_public="p" * 40, client_secret="x" * 40)],
        stale_rollouts=[(6, 1)]),
    HeartbeatReply(stale=[], tasks=[], rollouts=[], stale_rollouts=[]),
    Disconnect(reason="worker stopping"),
    TaskDone(task_id=3, lease_epoch=1, result=TrainResult(2_000_000, 0, {"adversary": PolicyResult("agent_0", 2_000_000,
                                                                                                   SHA)}, -0.25)),
    TaskDone(task_id=4, lease_epoch=1, result=EvaluationResult(5, "player_0", "player_1", 1.0, 0.5, 0.4, 1.6, -1.0,
                                                               None, None, None)),
    TaskFailed(task_id=3, lease_epoch=2, error="loss is NaN at iteration 41", retryable=False),
    MetricsReport(task_id=3, lease_epoch=1,
                  records=[MetricsRecord("shared", 1, 5000, 4, pg_loss=0.1), MetricsRecord("shared", 2, 10000, 0)]),
    MetricsReport(task_id=3, lease_epoch=1, records=[]),
    CheckpointUpload(task_id=3, lease_epoch=1, sha256=SHA, metadata=META, blob=b"\x00\x01safetensors\xff" * 10),
    CheckpointUpload(task_id=3, lease_epoch=1, sha256=SHA, metadata=CheckpointMetadata("opponent_1", "opponent",
                                                                                          "agent_0", 0, 0, True, None),
                     blob=b""),
    CheckpointRequest(sha256=SHA),
    CheckpointData(sha256=SHA, blob=bytes(range(256))),
    VersionRequest(task_id=7, lease_epoch=2, policy_id="opponent_3", iteration=12),
    VersionReady(policy_id="opponent_3", iteration=12, sha256=SHA, episode_return_mean=-0.5),
    VersionReady(policy_id="protagonist", iteration=0, sha256=SHA, episode_return_mean=None),
    VersionPending(policy_id="opponent_3", iteration=12, waiting="its learner, task 9, is queued"),
    WeightsRequest(policy_id="opponent_3", policy_version=5),
    WeightsRequest(policy_id="opponent_3", policy_version=None),
    Weights(policy_id="protagonist", policy_version=5,
            architecture={"obs_dim": 4, "action_nvec": [3, 2], "hidden_sizes": [3], "activation": "tanh"},
            tensors={"actor.0.weight": np.arange(12, dtype=np.float32).reshape(3, 4),
                     "actor.0.bias": np.zeros(3, np.float16), "step": np.array(7, np.int64)}),
    Weights(policy_id="protagonist", policy_version=0, architecture={}, tensors={}),
    RolloutOffer(task_id=3, lease_epoch=2, endpoint="tcp://10.0.0.5:41234", server_key="s" * 40,
                 client_public="p" * 40, client_secret="x" * 40, helpers=2),
    OfferTaken(helpers=1),
    RolloutReady(process_id="task7-rollout0.1"),
    RolloutRequest(rollout_id=12, share=1, env="simple_push_comm50", env_options={"zero_sum": False}, num_envs=100,
                   num_steps=25, seats=[("adversary_0", True, False, [("opponent_0", 3), ("opponent_1", 3)]),
                                        ("agent_0", False, False, [("protagonist", 2)])],
                   env_seed=2**63 - 1, generator_seed=0, rng_seed=12345),
    RolloutRequest(rollout_id=13, share=0, env="laser_tag", env_options={}, num_envs=20, num_steps=1000,
                   seats=[("player_0", True, False, [("protagonist", 3)]),
                          ("player_1", False, True, [(f"opponent_{i}", 3) for i in range(80)])],
                   env_seed=1, generator_seed=2, rng_seed=3),
    TrajectoryBatch(policy_id="adversary", policy_version=2, process_id="w-2", sequence=17, rollout_id=4, share=1,
                    seat="agent_0", env_steps=256,
                    arrays={"obs": np.random.default_rng(0).random((32, 8, 5)), "actions": np.ones((32, 8), np.int8),
                            "dones": np.zeros((32, 8), bool), "seeds": np.arange(8, dtype=np.uint64),
                            "empty": np.zeros((0, 8), np.uint32)}),
    Submit(spec={"kind": "pbrl", "env": "simple_push_v0", "opponents": 2, "timesteps": 100_000}),
    Submitted(job_id=12, children=[13, 14]),
    Cancel(job_id=12),
    Cancelled(cancelled=True, state="cancelled"),
    Query(sql="SELECT * FROM learning_curves WHERE job_id = 12"),
    QueryResult(columns=["job_id", "state"], rows=[[12, "queued"], [13, None]], truncated=False, note=None),
    QueryResult(columns=[], rows=[], truncated=True, note="only the first 0 rows"),
    Ack(state="leased"),
    # A code decodes as the plain str it travels as (it equals its ErrorCode member).
    Error(code=ErrorCode.UNKNOWN_TYPE.value, message="unknown message type 'Hello'"),
    Error(code=ErrorCode.STALE_LEASE.value, message="task 3 is not leased under epoch 1"),
]


def assert_same(a, b):
    """Equal values of equal types, arrays included (dataclass == cannot compare arrays)."""
    assert type(a) is type(b), (a, b)
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for key in a:
            assert_same(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif hasattr(a, "__dataclass_fields__"):
        for name in a.__dataclass_fields__:
            assert_same(getattr(a, name), getattr(b, name))
    else:
        assert a == b


def over_the_wire(frames):
    """What the receiving socket hands over: plain bytes, no aliasing of the sender's memory."""
    return [bytes(f) for f in frames]


def craft(header, *raw):
    return [msgpack.packb(header), *raw]


def body_of(msg):
    """The header body of a sample message, to be altered by a test."""
    return msgpack.unpackb(encode(msg)[0])["body"]


def weights(tensors):
    """A `Weights` message around `tensors`, for the array tests."""
    return Weights(policy_id="p", policy_version=1, architecture={}, tensors=tensors)


def expect(code, frames, *words):
    with pytest.raises(ProtocolError) as info:
        decode(frames)
    assert info.value.code == code, info.value
    for word in words:
        assert word in info.value.message, info.value
    return info.value


# --- round trips --------------------------------------------------------------------------------


def test_samples_cover_every_message_type():
    assert {type(m) for m in SAMPLES} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips(msg):
    frames = encode(msg)
    header = msgpack.unpackb(frames[0])
    assert header["v"] == PROTOCOL_VERSION and header["type"] == type(msg).__name__
    assert_same(decode(over_the_wire(frames)), msg)
    assert_same(decode(frames), msg)  # as a local (inproc) peer would hand them over


def test_frames_travel_through_real_zmq_sockets():
    context = zmq.Context.instance()
    sender, receiver = context.socket(zmq.PAIR), context.socket(zmq.PAIR)
    try:
        receiver.bind("inproc://protocol-test")
        sender.connect("inproc://protocol-test")
        for msg in SAMPLES:
            sender.send_multipart(encode(msg), copy=False)
            assert_same(decode(receiver.recv_multipart(copy=False)), msg)  # zmq.Frame buffers
    finally:
        sender.close(linger=0)
        receiver.close(linger=0)


@pytest.mark.parametrize("dtype", sorted(ALLOWED_DTYPES))
@pytest.mark.parametrize("shape", [(), (0,), (5,), (2, 3, 4), (0, 7), (1, 1, 1, 1)])
def test_arrays_of_every_dtype_and_shape_round_trip(dtype, shape):
    array = (np.arange(int(np.prod(shape))) % 2).astype(dtype).reshape(shape)
    got = decode(over_the_wire(encode(weights(tensors={"x": array}))))
    assert_same(got.tensors["x"], array)
    assert not got.tensors["x"].flags.writeable


def test_contiguous_arrays_are_sent_without_copying():
    array = np.arange(1000, dtype=np.float32)
    frames = encode(weights(tensors={"x": array}))
    assert np.shares_memory(np.frombuffer(frames[1], dtype=np.float32), array)


def test_non_contiguous_and_big_endian_arrays_arrive_as_values():
    strided = np.arange(24, dtype=np.int32).reshape(4, 6)[:, ::2]
    big_endian = np.arange(5, dtype=">f8")
    got = decode(over_the_wire(encode(weights(tensors={"strided": strided, "big": big_endian}))))
    np.testing.assert_array_equal(got.tensors["strided"], strided)
    np.testing.assert_array_equal(got.tensors["big"], big_endian)
    assert got.tensors["big"].dtype == np.dtype("<f8")


def test_header_describes_raw_frames_with_placeholders():
    frames = encode(CheckpointData(sha256=SHA, blob=b"abc"))
    assert msgpack.unpackb(frames[0])["body"]["blob"] == {"__frame__": 1}
    frames = encode(weights(tensors={"w": np.zeros((2, 3), np.float32)}))
    assert msgpack.unpackb(frames[0])["body"]["tensors"]["w"] == {"__frame__": 1, "dtype": "float32", "shape": [2, 3]}


def test_tuples_in_json_arrive_as_lists():
    got = decode(encode(Submit(spec={"pair": (1, 2)})))
    assert got.spec == {"pair": [1, 2]}


def test_a_field_of_several_records_carries_the_one_it_holds():
    train = TaskAssigned(3, 1, 12, "train", TRAIN_TASK)
    assert body_of(HeartbeatReply([], [train], [], []))["tasks"][0]["spec"][0] == "TrainTask"
    body = heartbeat_reply_body(body_of(HeartbeatReply([], [train], [], []))["tasks"][0])
    for bad in (["MetricsRecord", {}], ["TrainTask"], {"procedure": "selfplay"}, ["RolloutAssigned", {}]):
        body["tasks"][0]["spec"] = bad
        expect(ErrorCode.BAD_VALUE, craft({"v": V, "type": "HeartbeatReply", "body": body}),
               "HeartbeatReply.tasks[0].spec", "TrainTask or EvaluateTask")
    with pytest.raises(ProtocolError, match="expected TrainTask or EvaluateTask"):
        encode(HeartbeatReply([], [TaskAssigned(3, 1, 12, "train", {"procedure": "selfplay"})], [], []))


def test_protocol_error_survives_pickling_between_processes():
    error = pickle.loads(pickle.dumps(ProtocolError(ErrorCode.BAD_VALUE, "Ready.cores: expected int")))
    assert (error.code, error.message) == (ErrorCode.BAD_VALUE, "Ready.cores: expected int")


def test_protocol_imports_neither_sockets_nor_torch_nor_the_database():
    # worker/ imports this module: it must stay light (run in a fresh interpreter to see its imports).
    probe = ("import sys, contract.protocol; print(sorted(m for m in "
             "('zmq', 'torch', 'sqlalchemy', 'envs', 'policies', 'worker') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# --- header and fields --------------------------------------------------------------------------


def test_wrong_or_missing_version_is_rejected():
    body = body_of(Cancel(job_id=1))
    # A peer of the version before: an older build of the worker, say.
    expect(ErrorCode.BAD_VERSION, craft({"v": 1, "type": "Cancel", "body": body}), "version 1", f"version {V}")
    expect(ErrorCode.BAD_VERSION, craft({"v": V + 1, "type": "Cancel", "body": body}))
    expect(ErrorCode.BAD_VERSION, craft({"v": True, "type": "Cancel", "body": body}))
    expect(ErrorCode.BAD_VERSION, craft({"v": float(V), "type": "Cancel", "body": body}))
    expect(ErrorCode.BAD_HEADER, craft({"type": "Cancel", "body": body}), "'v'")


def test_malformed_headers_are_rejected():
    expect(ErrorCode.BAD_HEADER, craft([1, "Cancel", {}]), "list")
    expect(ErrorCode.BAD_HEADER, craft({"v": V, "type": "Cancel", "body": {"job_id": 1}, "x": 0}), "'x'")
    expect(ErrorCode.BAD_HEADER, craft({"v": V, "type": "Cancel", "body": [1]}), "body")


def test_unknown_type_is_rejected():
    expect(ErrorCode.UNKNOWN_TYPE, craft({"v": V, "type": "Hello", "body": {}}), "'Hello'", "Ready")
    expect(ErrorCode.UNKNOWN_TYPE, craft({"v": V, "type": 7, "body": {}}))
    expect(ErrorCode.UNKNOWN_TYPE, craft({"v": V, "type": "__class__", "body": {}}))


def test_missing_and_extra_fields_are_named():
    body = body_of(SAMPLES[0])
    del body["cores"]
    expect(ErrorCode.BAD_FIELDS, craft({"v": V, "type": "Ready", "body": body}), "missing", "cores")
    body = body_of(SAMPLES[0]) | {"admin": True}
    expect(ErrorCode.BAD_FIELDS, craft({"v": V, "type": "Ready", "body": body}), "unexpected", "admin")


@pytest.mark.parametrize("field, value, words", [
    ("cores", "16", ["Ready.cores", "expected int", "str"]),
    ("cores", True, ["Ready.cores", "expected int", "bool"]),
    ("cores", 1.5, ["Ready.cores", "float"]),
    ("hostname", None, ["Ready.hostname", "expected str"]),
    ("hostname", b"host", ["Ready.hostname", "bytes"]),
])
def test_wrongly_typed_fields_are_rejected(field, value, words):
    body = body_of(SAMPLES[0]) | {field: value}
    expect(ErrorCode.BAD_VALUE, craft({"v": V, "type": "Ready", "body": body}), *words)


@pytest.mark.parametrize("leases", [[[1]], [[1, "2"]], [[1, 2, 3]], [1, 2], {"1": 2}, [[1, None]]])
def test_wrongly_shaped_leases_are_rejected(leases):
    body = {"worker_id": "w", "leases": leases, "rollouts": []}
    expect(ErrorCode.BAD_VALUE, craft({"v": V, "type": "Heartbeat", "body": body}), "Heartbeat.leases")


@pytest.mark.parametrize("seats", [
    [["agent_0", True, False]],                          # no players
    [["agent_0", 1, False, []]],                         # trained is a flag, not a count
    [["agent_0", True, False, [["protagonist", "3"]]]],  # a version is an int
    [["agent_0", True, False, [["protagonist"]]]],
    {"agent_0": [True, False, []]},
])
def test_wrongly_shaped_rollout_seats_are_rejected(seats):
    request = next(m for m in SAMPLES if isinstance(m, RolloutRequest))
    body = body_of(request) | {"seats": seats}
    expect(ErrorCode.BAD_VALUE, craft({"v": V, "type": "RolloutRequest", "body": body}), "RolloutRequest.seats")


@pytest.mark.parametrize("spec, words", [
    ({"blob": b"\x00"}, ["spec['blob']", "bytes"]),
    ({b"kind": "pbrl"}, ["key", "bytes"]),
    ({"when": msgpack.Timestamp(0, 0)}, ["spec['when']", "Timestamp"]),
    ([1, 2], ["expected dict", "list"]),
    # JSON has no NaN or infinity (nor has PostgreSQL's jsonb, which would fail the write instead)
    ({"threshold": float("nan")}, ["spec['threshold']", "nan", "not a finite number"]),
    ({"curve": [1.0, float("-inf")]}, ["spec['curve'][1]", "-inf", "not a finite number"]),
])
def test_json_fields_hold_only_json(spec, words):
    expect(ErrorCode.BAD_VALUE, craft({"v": V, "type": "Submit", "body": {"spec": spec}}), *words)


@pytest.mark.parametrize("value, words", [
    (1, ["Registered.lease_s", "expected float", "int"]),
    (True, ["Registered.lease_s", "expected float", "bool"]),
    ("30", ["Registered.lease_s", "expected float", "str"]),
    (float("nan"), ["Registered.lease_s", "not a finite float"]),
    (float("inf"), ["Registered.lease_s", "not a finite float"]),
])
def test_float_fields_take_finite_floats_only(value, words):
    body = body_of(Registered(1.0, 30.0, 30.0)) | {"lease_s": value}
    expect(ErrorCode.BAD_VALUE, craft({"v": V, "type": "Registered", "body": body}), *words)
    with pytest.raises(ProtocolError, match="Registered.lease_s"):
        encode(Registered(1.0, 30.0, value))


def heartbeat_reply_body(task):
    """A HeartbeatReply body with one task record, `task` (a map), to be altered by a test."""
    return {"stale": [], "tasks": [task], "rollouts": [], "stale_rollouts": []}


def test_records_are_checked_field_by_field():
    task = body_of(HeartbeatReply([], [TaskAssigned(3, 1, 12, "train", TRAIN_TASK)], [], []))["tasks"][0]
    assert {k: v for k, v in task.items() if k != "spec"} == {"task_id": 3, "lease_epoch": 1, "job_id": 12,
                                                             "kind": "train"}
    reply = decode(craft({"v": V, "type": "HeartbeatReply", "body": heartbeat_reply_body(task)}))
    assert reply.tasks == [TaskAssigned(3, 1, 12, "train", TRAIN_TASK)] and type(reply.tasks[0]) is TaskAssigned
    for bad, code, words in [
        ({k: v for k, v in task.items() if k != "spec"}, ErrorCode.BAD_FIELDS, ["HeartbeatReply.tasks[0]", "missing"]),
        (task | {"admin": True}, ErrorCode.BAD_FIELDS, ["HeartbeatReply.tasks[0]", "unexpected", "admin"]),
        (task | {"lease_epoch": "1"}, ErrorCode.BAD_VALUE, ["HeartbeatReply.tasks[0].lease_epoch", "expected int"]),
        ([3, 1, 12, "train", task["spec"]], ErrorCode.BAD_VALUE, ["HeartbeatReply.tasks[0]", "TaskAssigned map", "list"]),
        (None, ErrorCode.BAD_VALUE, ["HeartbeatReply.tasks[0]"]),
    ]:
        expect(code, craft({"v": V, "type": "HeartbeatReply", "body": heartbeat_reply_body(bad)}), *words)
    # A record is not a message of its own, and a field takes its own record type only.
    expect(ErrorCode.UNKNOWN_TYPE, craft({"v": V, "type": "TaskAssigned", "body": task}))
    with pytest.raises(ProtocolError, match=r"HeartbeatReply.tasks\[0\]: expected TaskAssigned"):
        encode(HeartbeatReply([], [RolloutAssigned(1, 1, "e", "s", "p", "x")], [], []))
    with pytest.raises(ProtocolError, match="unknown_type|not a protocol message"):
        encode(TaskAssigned(3, 1, 12, "train", TRAIN_TASK))


def test_records_are_picklable_for_the_task_processes():
    task = TaskAssigned(3, 1, 12, "train", dataclasses.replace(TRAIN_TASK, resume={"shared": SHA}))
    assert pickle.loads(pickle.dumps(task)) == task


def test_nesting_deeper_than_the_limit_is_rejected():
    deep = "leaf"
    for _ in range(protocol.MAX_DEPTH + 1):
        deep = [deep]
    body = body_of(Submit(spec={})) | {"spec": {"x": deep}}
    expect(ErrorCode.BAD_VALUE, craft({"v": V, "type": "Submit", "body": body}), "MAX_DEPTH")
    with pytest.raises(ProtocolError, match="MAX_DEPTH"):
        encode(Submit(spec={"x": deep}))


@pytest.mark.parametrize("msg, words", [
    (Ready(worker_id="w", hostname="h", cores="16", device="cpu", procs=1), ["Ready.cores"]),
    (Submit(spec={"seed": np.int64(3)}), ["Submit.spec['seed']", "numpy.int64"]),
    (Heartbeat(worker_id="w", leases=[(1, 2, 3)]), ["Heartbeat.leases[0]"]),
    (Cancel(job_id=2**64), ["Cancel.job_id", "outside"]),
    (CheckpointData(sha256=SHA, blob=bytearray(b"x")), ["CheckpointData.blob", "expected bytes"]),
])
def test_encode_refuses_what_decode_would(msg, words):
    with pytest.raises(ProtocolError) as info:
        encode(msg)
    assert info.value.code == ErrorCode.BAD_VALUE
    assert all(word in info.value.message for word in words), info.value


def test_encode_refuses_non_messages():
    with pytest.raises(ProtocolError) as info:
        encode({"type": "Ready"})
    assert info.value.code == ErrorCode.UNKNOWN_TYPE


# --- frames, arrays and blobs -------------------------------------------------------------------


def weights_header(placeholder):
    return {"v": V, "type": "Weights", "body": {"policy_id": "p", "policy_version": 1, "architecture": {},
                                                "tensors": {"w": placeholder}}}


@pytest.mark.parametrize("index", [0, 2, -1, "1", None, True])
def test_frame_index_out_of_range_is_rejected(index):
    frames = craft(weights_header({"__frame__": index, "dtype": "uint8", "shape": [3]}), b"abc")
    expect(ErrorCode.BAD_ARRAY, frames, "Weights.tensors['w']", "frame index")


def test_frames_must_be_referenced_exactly_once():
    twice = {"v": V, "type": "Weights", "body": {"policy_id": "p", "policy_version": 1, "architecture": {}, "tensors": {
        "a": {"__frame__": 1, "dtype": "uint8", "shape": [3]}, "b": {"__frame__": 1, "dtype": "uint8", "shape": [3]}}}}
    expect(ErrorCode.BAD_FRAMES, craft(twice, b"abc"), "referenced twice")
    unused = craft(weights_header({"__frame__": 1, "dtype": "uint8", "shape": [3]}), b"abc", b"surplus")
    expect(ErrorCode.BAD_FRAMES, unused, "[2]", "not referenced")


@pytest.mark.parametrize("dtype", ["object", "O", "<f4", "float128", "complex64", "datetime64[ns]", "V8", 5, None])
def test_dtypes_outside_the_allow_list_are_rejected(dtype):
    frames = craft(weights_header({"__frame__": 1, "dtype": dtype, "shape": [1]}), b"\x00" * 8)
    expect(ErrorCode.BAD_ARRAY, frames, "dtype")


@pytest.mark.parametrize("array", [np.array([object()]), np.zeros(2, np.complex64), np.zeros(2, "datetime64[s]"),
                                   np.zeros(2, dtype=[("a", "f4")])])
def test_encode_refuses_arrays_of_other_dtypes(array):
    with pytest.raises(ProtocolError) as info:
        encode(weights(tensors={"w": array}))
    assert info.value.code == ErrorCode.BAD_ARRAY


@pytest.mark.parametrize("shape, raw, words", [
    ([2, 3], b"\x00" * 23, ["needs 24 bytes", "holds 23"]),
    ([4], b"\x00" * 32, ["needs 16 bytes", "holds 32"]),
    ([-1], b"\x00" * 4, ["shape"]),
    ([2.0], b"\x00" * 8, ["shape"]),
    ("2", b"\x00" * 8, ["shape"]),
    ([0, 2**63], b"", ["too large"]),
    ([1] * 40, b"\x00" * 4, ["shape"]),
])
def test_shape_inconsistent_with_frame_length_is_rejected(shape, raw, words):
    frames = craft(weights_header({"__frame__": 1, "dtype": "float32", "shape": shape}), raw)
    expect(ErrorCode.BAD_ARRAY, frames, *words)


@pytest.mark.parametrize("placeholder", [{"__frame__": 1}, {"__frame__": 1, "dtype": "uint8", "shape": [1], "x": 0},
                                         "frame 1", None])
def test_malformed_placeholders_are_rejected(placeholder):
    expect(ErrorCode.BAD_ARRAY, craft(weights_header(placeholder), b"\x00"), "placeholder")


def test_blob_where_array_declared_and_vice_versa_are_rejected():
    expect(ErrorCode.BAD_ARRAY, craft({"v": V, "type": "CheckpointData", "body": {
        "sha256": SHA, "blob": {"__frame__": 1, "dtype": "uint8", "shape": [1]}}}, b"x"), "CheckpointData.blob")
    expect(ErrorCode.BAD_ARRAY, craft({"v": V, "type": "CheckpointData", "body": {"sha256": SHA, "blob": "x"}}))


def test_oversized_frames_and_messages_are_rejected(monkeypatch):
    monkeypatch.setattr(protocol, "MAX_FRAME_BYTES", 1024)
    big = craft({"v": V, "type": "CheckpointData", "body": {"sha256": SHA, "blob": {"__frame__": 1}}}, b"\x00" * 1025)
    expect(ErrorCode.TOO_LARGE, big, "frame 1", "MAX_FRAME_BYTES")
    with pytest.raises(ProtocolError, match="MAX_FRAME_BYTES"):
        encode(CheckpointData(sha256=SHA, blob=b"\x00" * 1025))

    monkeypatch.setattr(protocol, "MAX_MESSAGE_BYTES", 1500)
    tensors = {"a": np.zeros(1000, np.uint8), "b": np.zeros(1000, np.uint8)}
    monkeypatch.setattr(protocol, "MAX_FRAME_BYTES", 1000)
    expect(ErrorCode.TOO_LARGE, [encode(Disconnect(reason=""))[0], b"\x00" * 1000, b"\x00" * 1000], "MAX_MESSAGE_BYTES")
    with pytest.raises(ProtocolError, match="MAX_MESSAGE_BYTES"):
        encode(weights(tensors=tensors))


def test_oversized_header_and_too_many_frames_are_rejected(monkeypatch):
    monkeypatch.setattr(protocol, "MAX_HEADER_BYTES", 100)
    expect(ErrorCode.TOO_LARGE, craft({"v": V, "type": "Query", "body": {"sql": "x" * 200}}), "MAX_HEADER_BYTES")
    with pytest.raises(ProtocolError, match="MAX_HEADER_BYTES"):
        encode(Query(sql="x" * 200))
    monkeypatch.setattr(protocol, "MAX_RAW_FRAMES", 3)
    expect(ErrorCode.TOO_LARGE, [b"\x80"] + [b""] * 4, "MAX_RAW_FRAMES")
    with pytest.raises(ProtocolError, match="MAX_RAW_FRAMES"):
        encode(weights(tensors={str(i): np.zeros(1) for i in range(4)}))


@pytest.mark.parametrize("frames", [[], b"\x80", "header", None, [b"\x80", "not bytes"], [object()],
                                    [np.zeros((4, 4))[:, ::2]]])
def test_frame_lists_that_are_not_buffers_are_rejected(frames):
    expect(ErrorCode.BAD_FRAMES, frames)


def test_truncated_and_garbage_msgpack_is_rejected():
    header = encode(SAMPLES[4])[0]
    expect(ErrorCode.BAD_MSGPACK, [header[:-3]])
    expect(ErrorCode.BAD_MSGPACK, [header + b"\x00"], "msgpack")  # trailing data after the one object
    expect(ErrorCode.BAD_MSGPACK, [b"\xc1"])  # a byte msgpack never uses
    expect(ErrorCode.BAD_MSGPACK, [b""])
    expect(ErrorCode.BAD_MSGPACK, [b"\xd4\x05\x00"])  # an extension type
    expect(ErrorCode.BAD_MSGPACK, [b"\x81\x01\x02"])  # an int map key
    expect(ErrorCode.BAD_MSGPACK, [b"\xa2\xff\xfe"])  # a str that is not UTF-8


# --- fuzzing ------------------------------------------------------------------------------------

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=10)
    | st.binary(max_size=10),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20,
)


def decodes_or_refuses(frames):
    """decode either returns a valid message (which encodes again) or raises ProtocolError."""
    try:
        msg = decode(frames)
    except ProtocolError as e:
        assert e.code in set(ErrorCode) and e.message
        return
    assert isinstance(msg, MESSAGE_TYPES)
    decode(over_the_wire(encode(msg)))


@FUZZ
@given(st.lists(st.binary(max_size=64), max_size=4))
def test_fuzz_random_bytes(frames):
    decodes_or_refuses(frames)


@FUZZ
@given(msgpack_values, st.lists(st.binary(max_size=16), max_size=3))
def test_fuzz_random_msgpack_headers(header, raw):
    decodes_or_refuses([msgpack.packb(header), *raw])


@st.composite
def plausible_messages(draw):
    """A valid message's frames with some field values replaced at random: these reach the field
    checks one by one, and some still decode."""
    msg = draw(st.sampled_from(SAMPLES))
    frames = over_the_wire(encode(msg))
    header = msgpack.unpackb(frames[0])
    placeholder = st.fixed_dictionaries({"__frame__": st.integers(-1, 3),
                                         "dtype": st.sampled_from(["uint8", "float32", "int64", "object", "bool"]),
                                         "shape": st.lists(st.integers(-1, 4), max_size=3)})
    value = msgpack_values | placeholder | st.fixed_dictionaries({"__frame__": st.integers(0, 3)}) \
        | st.lists(st.tuples(st.integers(-1, 2**63), st.integers(-1, 2**63)).map(list), max_size=2) \
        | st.dictionaries(st.text(max_size=4), placeholder, max_size=2)
    for name in draw(st.lists(st.sampled_from(sorted(header["body"])), max_size=2, unique=True)):
        header["body"][name] = draw(value)
    return [msgpack.packb(header), *frames[1:], *draw(st.lists(st.binary(max_size=32), max_size=1))]


@FUZZ
@given(plausible_messages())
def test_fuzz_plausible_messages(frames):
    decodes_or_refuses(frames)


@FUZZ
@given(st.sampled_from(SAMPLES), st.data())
def test_fuzz_truncated_and_mutated_valid_frames(msg, data):
    frames = over_the_wire(encode(msg))
    i = data.draw(st.integers(0, len(frames) - 1))
    frame = frames[i]
    how = data.draw(st.sampled_from(["truncate", "flip", "drop", "duplicate"]))
    if how == "truncate":
        frames[i] = frame[:data.draw(st.integers(0, max(len(frame) - 1, 0)))]
    elif how == "flip" and frame:
        at = data.draw(st.integers(0, len(frame) - 1))
        frames[i] = frame[:at] + bytes([frame[at] ^ data.draw(st.integers(1, 255))]) + frame[at + 1:]
    elif how == "drop":
        del frames[i]
    else:
        frames.insert(i, frame)
    decodes_or_refuses(frames)



def test_every_field_limit_names_a_field_of_a_message():
    from dataclasses import fields

    from contract.protocol import FIELD_LIMITS, MESSAGE_TYPES

    known = {f"{cls.__name__}.{f.name}" for cls in MESSAGE_TYPES for f in fields(cls)}
    assert set(FIELD_LIMITS) <= known, sorted(set(FIELD_LIMITS) - known)


def test_blobs_of_the_named_types_are_decoded_as_read_only_views_of_their_frames():
    upload = CheckpointUpload(task_id=3, lease_epoch=1, sha256=SHA, metadata=META, blob=b"weights")
    frames = [bytearray(frame) for frame in encode(upload)]
    viewed = decode(frames, blob_views_for=(CheckpointUpload,))
    assert isinstance(viewed.blob, memoryview) and viewed.blob.readonly and bytes(viewed.blob) == b"weights"
    frames[1][0:1] = b"W"  # a view, not a copy
    assert bytes(viewed.blob) == b"Weights"
    assert type(decode(frames).blob) is bytes
    data = encode(CheckpointData(sha256=SHA, blob=b"weights"))
    assert type(decode(data, blob_views_for=(CheckpointUpload,)).blob) is bytes
