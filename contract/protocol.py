"""The wire protocol: every message that the `pbrl` CLI, the coordinator and the workers exchange,
and the one encoder (`encode`) and the one decoder (`decode`) for them.

This module owns the message types, the frame format and the limits. It imports only the standard
library, numpy and msgpack: `worker/` imports it (and nothing else from `coordinator/`), so it
must never import zmq, torch, sqlalchemy or any other pbrl module. Sockets are the callers'
business; `encode` and `decode` work on lists of byte buffers, which pyzmq's `send_multipart` and
`recv_multipart` take and give.

Frame format (protocol version 4)
---------------------------------
A message is a list of frames, as ZeroMQ multipart carries it (a ROUTER's identity and empty
delimiter frames are stripped by the socket code before `decode` and prepended after `encode`):

    frame 0       header, one msgpack map: {"v": 4, "type": "<message class name>", "body": {...}}
    frames 1..n   raw buffers: the content of every `bytes` and `np.ndarray` value in the body

In the body, every field of the message appears under its name, with nothing missing and nothing
extra. A value that the message declares as `bytes` is written as the placeholder
`{"__frame__": i}`, one declared as `np.ndarray` as `{"__frame__": i, "dtype": "float32",
"shape": [2, 3]}`, where `i` indexes the frame list (so i >= 1). Arrays travel C-ordered and
little-endian, with a dtype from `ALLOWED_DTYPES` (never `object`), and a frame holds exactly
`prod(shape) * itemsize` bytes. Every raw frame is referenced exactly once. The sender's arrays
are not copied when they are already contiguous little-endian (pyzmq's `send_array` idea), and
decoded arrays are read-only views of the received frames: copy one before changing it. Blobs are
decoded as `bytes` copies, except for the message types a receiver names in `decode`'s
`blob_views_for`, whose blobs are read-only memoryviews of their frames too.

A field declared as a record type (a dataclass of `RECORD_TYPES`, e.g. the `TaskAssigned`s of a
`HeartbeatReply`) is a map of exactly its fields, checked like a body and decoded into the record.
A `float` field takes a finite float only (an int is refused: say 1.0).

Fields declared `JsonValue` (specs, results, metadata, metric records) hold JSON-like data only:
None, bool, int, finite float, str, lists and maps with str keys. They end up in the database's JSON
columns, so bytes and arrays are refused there; tuples arrive as lists.

`decode` trusts nothing: it checks the sizes of all frames (`MAX_FRAME_BYTES`,
`MAX_MESSAGE_BYTES`, `MAX_HEADER_BYTES`, `MAX_RAW_FRAMES`), the version, the type (only the
classes in `MESSAGE_TYPES`), the exact field names, every value against its declared type, nesting
depth (`MAX_DEPTH`), frame references, dtypes and shapes. Anything wrong raises `ProtocolError`,
whose code (an `ErrorCode`) and message say what is wrong; a server answers it with an `Error`
message and goes on serving. Nothing is ever unpickled. `encode` applies the same checks to what
it sends, so that a sender's mistake shows up at the sender.

Bump `PROTOCOL_VERSION` for any change to the messages or the frame format: old peers then get a
clear `bad_version` error instead of a misread message.

Transport security is the sockets' (CURVE, set up by the callers), but what both ends must agree
on lives here, free of zmq: `CurveKeys` and `read_certificate` read the key files that
`coordinator keys` writes, and `is_loopback_endpoint` says where plaintext (`--insecure`) may go.
"""

from __future__ import annotations

import enum
import ipaddress
import math
import os
import random
import types
import typing
from dataclasses import dataclass, field, fields
from typing import Any, Sequence, Union

import msgpack
import numpy as np

PROTOCOL_VERSION = 4
"""2: rollout processes and helpers (`RolloutOffer`, `RolloutReady`, `RolloutRequest`, `Heartbeat.rollouts`;
`Weights` and `TrajectoryBatch` gained fields).
3: every reply is typed: `Reply` is gone, and each request has its own answer (`Registered`,
`HeartbeatReply` with `TaskAssigned` and `RolloutAssigned` records, `Submitted`, `Cancelled`,
`QueryResult`, `OfferTaken`, `Ack`); the codec gained float fields and nested records;
`Ready.data_endpoint` (always empty) and `TaskRevoked` (never sent) are gone; the server's error
codes are `ErrorCode` values; a rollout process's id is `process_id` (was `worker_id`, a word that
names the `worker join` agent).
4: `Error.errors`: a refused job spec's reply lists every error, one "field: reason" each."""

DEFAULT_PORT = 5555
"""The coordinator's TCP port unless `--bind`/`--host` say otherwise."""

HEARTBEAT_INTERVAL_S = 1.0
"""Seconds between a worker's heartbeats; any message from a peer also counts as one."""

HEARTBEAT_JITTER = 0.2
"""A worker waits the interval times a uniform factor in [1 - jitter, 1 + jitter] between
heartbeats. Without it, workers whose replies came together (after any pause of the coordinator)
stay in step for good, and the coordinator gets all their heartbeats as one burst every interval."""


def heartbeat_delay(interval_s: float, rng: random.Random) -> float:
    """Seconds until a worker's next heartbeat, jittered (`HEARTBEAT_JITTER`)."""
    return interval_s * rng.uniform(1 - HEARTBEAT_JITTER, 1 + HEARTBEAT_JITTER)

HEARTBEAT_LIVENESS = 3
"""Heartbeats a peer may miss before it is presumed dead (zguide's Paranoid Pirate)."""

RECONNECT_INITIAL_S = 1.0
"""A worker's first wait before reconnecting to a silent coordinator; doubled after each failure..."""

RECONNECT_MAX_S = 32.0
"""...up to this many seconds."""

VERSION_WAIT_S = 5.0
"""The longest the coordinator holds a `VersionRequest` for a version not recorded yet before it
answers `VersionPending` (and the learner asks again): well within a task's reply timeout, so that a
request lost with a restarted coordinator costs at most that timeout."""

MAX_FRAME_BYTES = 256 * 1024**2
"""The largest frame accepted. Socket code should also set zmq.MAXMSGSIZE to it, so that an
oversized frame is refused before it is buffered."""

MAX_MESSAGE_BYTES = 512 * 1024**2
"""The largest total of all frames of one message."""

MAX_HEADER_BYTES = 8 * 1024**2
"""The largest header frame. The header is parsed into Python objects, which take several times
its size, so it is kept much smaller than a raw frame; bulk data belongs in raw frames, and query
results larger than this must be limited by the server."""

MAX_RAW_FRAMES = 4096
"""The most raw frames (arrays and blobs) one message may carry."""

MAX_DEPTH = 32
"""The deepest nesting of lists and maps accepted in a body."""

MAX_REQUEST_HEADER_BYTES = 1024**2
"""The largest header the coordinator takes in a request (`decode(..., max_header_bytes=)`): every
request's fields fit in a few kB, and unpacking a header full of tiny objects holds the event loop
for a time that grows with its size. Replies (query results) may use all of `MAX_HEADER_BYTES`."""

MAX_CONTAINER_ITEMS = 200_000
"""The most items of any one msgpack array or map in a header, checked by the unpacker itself."""

MAX_ID_CHARS = 256
"""The longest id or name a message carries (worker ids, hostnames, policy ids, seats, hashes)."""

MAX_STR_CHARS = 64 * 1024
"""The longest `str` field unless `FIELD_LIMITS` says otherwise."""

MAX_ERROR_CHARS = 4000
"""the most characters of a task's error (`TaskFailed.error`): enough to see where a traceback ends,
short enough for a table"""
MAX_TEXT_CHARS = 1024**2
"""The longest free text: a failure's traceback, an error message, a string inside a `JsonValue`."""

MAX_LIST_ITEMS = 100_000
"""The most items of a list or map field unless `FIELD_LIMITS` says otherwise."""

MAX_JSON_ITEMS = 100_000
"""The most values (scalars, lists and maps, counted all the way down) in one `JsonValue` field
unless `FIELD_LIMITS` says otherwise."""

MAX_LEASES_PER_WORKER = 128
"""The most leases (and rollout helpers) one worker reports in a `Heartbeat`, and the most procs a
`Ready` may announce: the heartbeat handler looks each up."""

MAX_METRICS_RECORDS = 512
"""The most records in one `MetricsReport`: one per trained policy per iteration, and a PBRL job
trains at most `contract.jobs.MAX_POPULATION` + 1 policies."""

ALLOWED_DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                 "float16", "float32", "float64")
}
"""dtype name on the wire -> the (little-endian) dtype it stands for."""

_INT_MIN, _INT_MAX = -(2**63), 2**63 - 1  # what a signed 64-bit database column (and msgpack) holds
_SHOWN_CHARS = 80  # how much of a peer's string an error message quotes


# --- errors -------------------------------------------------------------------------------------


class ErrorCode(str, enum.Enum):
    """Every code an `Error` carries: those of `ProtocolError` (a message that breaks the protocol)
    and the coordinator's own, which clients match on. A str, so that it compares equal to the
    text on the wire (`reply.code == ErrorCode.STALE_LEASE`)."""

    # --- ProtocolError: the message itself ---
    BAD_FRAMES = "bad_frames"
    """the frame list itself: not a list of buffers, no header, unreferenced or reused frames"""
    TOO_LARGE = "too_large"
    """a frame, the header or the whole message is over its limit, or too many frames"""
    BAD_MSGPACK = "bad_msgpack"
    """the header is not one valid msgpack object"""
    BAD_HEADER = "bad_header"
    """the header is not a map of exactly "v", "type" and "body" """
    BAD_VERSION = "bad_version"
    """the peer speaks another protocol version"""
    UNKNOWN_TYPE = "unknown_type"
    """the type is not one of `MESSAGE_TYPES`"""
    BAD_FIELDS = "bad_fields"
    """the body's field names are not exactly the message's"""
    BAD_VALUE = "bad_value"
    """a value does not have its declared type, or is nested too deep"""
    BAD_ARRAY = "bad_array"
    """an array or blob placeholder is malformed: frame index, dtype or shape"""

    # --- the coordinator's answers to requests it cannot serve ---
    UNEXPECTED_MESSAGE = "unexpected_message"
    """a well-formed message of a type the receiver does not take (a reply sent as a request)"""
    INTERNAL = "internal"
    """a database error or a bug of the coordinator's; its log says more"""
    UNKNOWN_WORKER = "unknown_worker"
    """a heartbeat from a worker that never sent `Ready` (or that a restart forgot): send Ready"""
    STALE_LEASE = "stale_lease"
    """a result under a lease no longer held (expired, re-leased, cancelled, finished): nothing recorded"""
    BAD_RECORD = "bad_record"
    """a metrics record the database cannot take"""
    BAD_CHECKPOINT = "bad_checkpoint"
    """checkpoint metadata without policy_id, timesteps and iteration, or for a policy not the task's"""
    BAD_HASH = "bad_hash"
    """not a hex SHA-256"""
    HASH_MISMATCH = "hash_mismatch"
    """an uploaded blob whose SHA-256 is not the one it was sent with"""
    CHECKPOINT_CONFLICT = "checkpoint_conflict"
    """the policy already has another checkpoint at these timesteps"""
    NOT_FOUND = "not_found"
    """no such checkpoint, or no such job"""
    CORRUPT_CHECKPOINT = "corrupt_checkpoint"
    """the store's copy of a checkpoint no longer matches its hash"""
    BAD_RESULT = "bad_result"
    """a TaskDone result that cannot be recorded (an attack's threshold, an evaluation's returns)"""
    BAD_VERSION_REQUEST = "bad_version_request"
    """a VersionRequest from a task that is no spread job's learner, for a policy not of its job, or for
    a version pruned"""
    BAD_OFFER = "bad_offer"
    """a RolloutOffer asking for more helpers than a job may have"""
    INVALID_SPEC = "invalid_spec"
    """a job spec with bad fields; the message names each, and nothing was written"""
    BAD_QUERY = "bad_query"
    """SQL that is not one read-only SELECT, or that failed"""
    BUSY = "busy"
    """the coordinator runs as many queries (or sends as many checkpoints to this peer) as it allows at
    once: try again in a moment"""
    STORE_FULL = "store_full"
    """the checkpoint store holds its quota (`coordinator serve --store-quota`): nothing was stored"""
    FORBIDDEN = "forbidden"
    """the sender's key has a role that may not send this message (`coordinator.access`), or it
    cancels a job of another key; the message says which role may"""
    NOT_YOUR_LEASE = "not_your_lease"
    """a result under a lease held by a worker of another key: nothing recorded"""
    NOT_YOUR_WORKER = "not_your_worker"
    """Ready or Heartbeat for a worker id that another key registered: its row is not touched"""
    BAD_WORKER = "bad_worker"
    """Ready or Heartbeat with a value out of its bounds (procs, cores, ids, list lengths)"""

    # --- between a learner and its rollout executors (`worker.rollout_service`) ---
    UNKNOWN_WEIGHTS = "unknown_weights"
    """a WeightsRequest for a policy version the current rollout does not play"""
    ROLLOUT_FAILED = "rollout_failed"
    """a rollout process could not play its share (the message holds the traceback)"""

    # --- the clients' own, never sent ---
    UNEXPECTED_REPLY = "unexpected_reply"
    """a reply of another type than the request's answer (a client's stand-in Error)"""

    def __str__(self) -> str:
        return self.value


class ProtocolError(ValueError):
    """A message breaks the protocol; `code` is an `ErrorCode` value, `message` says what is wrong."""

    def __init__(self, code: str, message: str):
        # Both go to args, so that the exception survives pickling between worker processes.
        super().__init__(code, message)
        self.code = code
        self.message = message

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"


def _show(value: object) -> str:
    """A peer's value for an error message, cut short: it may be huge or hostile."""
    text = repr(value)
    return text if len(text) <= _SHOWN_CHARS else text[:_SHOWN_CHARS] + "..."


def _type_name(value: object) -> str:
    cls = type(value)
    return cls.__name__ if cls.__module__ == "builtins" else f"{cls.__module__}.{cls.__qualname__}"


JsonValue = Any
"""A JSON-like value: None, bool, int, float, str, list of JsonValue, dict of str -> JsonValue."""


# --- messages -----------------------------------------------------------------------------------
# Direction and answer of each message are in its docstring. Every request to the coordinator is
# answered by its own reply type, or by `Error`, unless said otherwise. Field types are limited to
# what the codecs below support: str, int, float, bool, bytes, np.ndarray, JsonValue, the records of
# `RECORD_TYPES`, `X | None`, list[X], dict[str, X] and fixed-length tuples.

# Worker lifecycle (worker <-> coordinator).


@dataclass(frozen=True, slots=True)
class Ready:
    """worker -> coordinator, first after (re)connecting: registers the worker and its resources.
    Answered by `Registered`."""

    worker_id: str
    """stable across reconnects of the same `worker join` process, so its leases are recognized"""
    hostname: str
    cores: int
    """CPU cores the worker may use"""
    device: str
    """"cpu" or "cuda" """
    procs: int
    """task processes (learners and rollout helpers) the worker runs at once"""


@dataclass(frozen=True, slots=True)
class Registered:
    """coordinator -> worker, the answer to `Ready`: the timing the coordinator expects."""

    heartbeat_interval_s: float
    """seconds between the worker's heartbeats"""
    heartbeat_timeout_s: float
    """a worker silent this long loses its leases"""
    lease_s: float
    """how long a lease lasts unless renewed (by every heartbeat)"""


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """worker -> coordinator every `HEARTBEAT_INTERVAL_S`: alive, and still working on these leases.
    Renews them. Answered by `HeartbeatReply` (`coordinator.scheduler`, "Message flow"), or by
    `Error(unknown_worker)` for a worker that must send `Ready` first."""

    worker_id: str
    leases: list[tuple[int, int]]
    """(task_id, lease_epoch) of every task the worker holds"""
    rollouts: list[tuple[int, int]] = field(default_factory=list)
    """(task_id, lease_epoch) of the learner each rollout helper the worker runs plays for"""


@dataclass(frozen=True, slots=True)
class Disconnect:
    """Either way: the sender is going away (a worker stopping, a coordinator shutting down).
    Not answered; the receiver forgets the sender's connection, leases expire as usual."""

    reason: str


# Tasks (coordinator <-> worker). Every message about a task carries the lease it was produced
# under; the coordinator discards any whose (task_id, lease_epoch) is no longer the current lease.


@dataclass(frozen=True, slots=True)
class TrainTask:
    """What a train task runs (`TaskAssigned.spec`): a self-play, PBRL or attack procedure, whole or
    one learner of it. Made from its job's spec by `contract.jobs.train_task_spec` and stored with
    the task; claim time fills `victim_sha256` and `resume`."""

    procedure: str
    """"selfplay", "pbrl" or "attack" """
    env: str
    env_options: dict[str, JsonValue]
    timesteps: int
    seed: int
    preset: str
    overrides: dict[str, JsonValue]
    """PPO settings over the preset's"""
    opponents: int | None
    side: str | None
    """the trained seat (PBRL: the protagonist's; attack: the adversary's), an agent name"""
    checkpoint_every: int | None
    rollout_helpers: int = 0
    learner: str | None = None
    """a spread job's learner: the slot of the one policy it trains (None: the whole procedure)"""
    victim_sha256: str | None = None
    """an attack's victim checkpoint"""
    resume: dict[str, str] | None = None
    """slot -> SHA-256 of the checkpoints to resume from; None for a fresh start"""


@dataclass(frozen=True, slots=True)
class EvaluateTask:
    """What an evaluate task plays (`TaskAssigned.spec`): checkpoint A against checkpoint B. Made by
    `contract.jobs.evaluate_task_spec`; claim time fills the two hashes."""

    env: str
    env_options: dict[str, JsonValue]
    episodes: int
    seed: int
    pair: tuple[int, int] | None = None
    """a crossplay job's task: the indexes of its A and B in the job's lists (only the coordinator reads it)"""
    a_sha256: str | None = None
    b_sha256: str | None = None


TASK_SPECS = {"train": TrainTask, "evaluate": EvaluateTask}
"""the spec record of each task kind"""


@dataclass(frozen=True, slots=True)
class TaskAssigned:
    """A record of `HeartbeatReply.tasks`: run this task under this lease. Picklable: the worker
    hands it to the task process as it is."""

    task_id: int
    lease_epoch: int
    """fencing token: increases each time the task is leased"""
    job_id: int
    kind: str
    """what to run: "train" (a selfplay, pbrl or attack job) or "evaluate" """
    spec: TrainTask | EvaluateTask
    """everything the task needs (`TASK_SPECS[kind]`)"""


@dataclass(frozen=True, slots=True)
class RolloutAssigned:
    """A record of `HeartbeatReply.rollouts`: run a rollout helper for the learner of this lease,
    connecting to `endpoint` with the keys of its `RolloutOffer` (z85 text)."""

    task_id: int
    lease_epoch: int
    endpoint: str
    server_key: str
    client_public: str
    client_secret: str


@dataclass(frozen=True, slots=True)
class HeartbeatReply:
    """coordinator -> worker, the answer to `Heartbeat`."""

    stale: list[tuple[int, int]]
    """(task_id, lease_epoch) of the leases reported that are no longer the worker's: stop their tasks"""
    tasks: list[TaskAssigned]
    """tasks newly leased to the worker, at most its free procs"""
    rollouts: list[RolloutAssigned]
    """rollout helpers to start in procs no task takes"""
    stale_rollouts: list[tuple[int, int]]
    """(task_id, lease_epoch) of learners whose helpers on this worker must stop: the learner's lease
    ended, or a task needs the helper's proc (stopped before `tasks` start)"""


@dataclass(frozen=True, slots=True)
class PolicyResult:
    """A record of `TrainResult.policies`: one trained policy at the end of its task."""

    side: str
    timesteps: int
    sha256: str
    """its latest checkpoint"""


@dataclass(frozen=True, slots=True)
class TrainResult:
    """What a train task reports when it ends (`TaskDone.result`), stored with the task."""

    timesteps: int
    """the reported policy's (PBRL: the protagonist's; a learner: its own policy's)"""
    resumed_at: int | None
    """the timesteps it resumed from; None for a fresh start"""
    policies: dict[str, PolicyResult]
    """slot -> the policy"""
    threshold: float | None = None
    """an attack's: the mean return its adversary must exceed (`contract.crossings`)"""


@dataclass(frozen=True, slots=True)
class EvaluationResult:
    """What an evaluate task reports (`TaskDone.result`): each side's mean return over the episodes,
    with its standard deviation and 95% interval (`worker.evaluation`; None for one episode)."""

    episodes: int
    a_side: str
    b_side: str
    a_return_mean: float
    a_return_std: float | None
    a_return_ci_low: float | None
    a_return_ci_high: float | None
    b_return_mean: float
    b_return_std: float | None
    b_return_ci_low: float | None
    b_return_ci_high: float | None


@dataclass(frozen=True, slots=True)
class MetricsRecord:
    """A record of `MetricsReport.records`: one policy's metrics after one PPO update, a row of the
    `metrics` table (`contract.metrics` says which keys of a learner's record it carries and why the
    others stay home). Floats are None where not measured or not finite."""

    policy_id: str
    """the policy's slot"""
    iteration: int
    timesteps: int
    episode_count: int
    episode_return_mean: float | None = None
    episode_length_mean: float | None = None
    opponent_return_mean: float | None = None
    pg_loss: float | None = None
    v_loss: float | None = None
    entropy: float | None = None
    approx_kl: float | None = None
    clipfrac: float | None = None
    explained_variance: float | None = None
    kl_coef: float | None = None
    steps_per_s: float | None = None
    rollout_s: float | None = None
    learn_s: float | None = None


@dataclass(frozen=True, slots=True)
class CheckpointMetadata:
    """What the coordinator records of an uploaded checkpoint (`CheckpointUpload.metadata`), stored
    with it (`checkpoints.metadata`)."""

    policy_id: str
    """the policy's slot"""
    role: str
    """its part in its procedure ("protagonist", "opponent", "adversary", a self-play seat's slot)"""
    side: str
    timesteps: int
    iteration: int
    keep: bool | None = None
    """a spread job's version: whether the job's checkpoint cadence keeps it (None: not a version)"""
    episode_return_mean: float | None = None
    """a spread job's version: the mean return of the iteration that made it"""


@dataclass(frozen=True, slots=True)
class TaskDone:
    """worker -> coordinator: the task finished under this lease. Answered by `Ack`."""

    task_id: int
    lease_epoch: int
    result: TrainResult | EvaluationResult
    """a train task's `TrainResult`, an evaluate task's `EvaluationResult`"""


@dataclass(frozen=True, slots=True)
class TaskFailed:
    """worker -> coordinator: the task failed under this lease. Answered by `Ack`."""

    task_id: int
    lease_epoch: int
    error: str
    """what went wrong, for people: it is stored with the task and shown by `pbrl show`"""
    retryable: bool
    """False when running it again would fail the same way (a bad spec or checkpoint); a NaN loss
    is reported retryable, so that a fault that repeats fails the job after `max_attempts`"""


@dataclass(frozen=True, slots=True)
class MetricsReport:
    """worker (learner) -> coordinator: per-iteration training metrics, recorded in the database.
    Answered by `Ack`."""

    task_id: int
    lease_epoch: int
    records: list[MetricsRecord]


# Checkpoints (worker <-> coordinator's store).


@dataclass(frozen=True, slots=True)
class CheckpointUpload:
    """worker (learner) -> coordinator: store this checkpoint blob and record it. Answered by `Ack`."""

    task_id: int
    lease_epoch: int
    sha256: str
    """hex SHA-256 of `blob`; the store checks it before writing anything"""
    metadata: CheckpointMetadata
    blob: bytes
    """the checkpoint, a safetensors file (see `policies.checkpoint`)"""


@dataclass(frozen=True, slots=True)
class CheckpointRequest:
    """worker -> coordinator: send me this checkpoint. Answered by `CheckpointData` or `Error`."""

    sha256: str


@dataclass(frozen=True, slots=True)
class CheckpointData:
    """coordinator -> worker: the blob asked for; the receiver verifies its hash before use."""

    sha256: str
    blob: bytes


# Versions (a spread job's learners <-> coordinator: the phase protocol, `coordinator.phases`).


@dataclass(frozen=True, slots=True)
class VersionRequest:
    """worker (a spread job's learner) -> coordinator: the checkpoint of another policy of my job at
    this version. Answered by `VersionReady` as soon as that version is recorded, by `VersionPending`
    after `VERSION_WAIT_S` without it (ask again), or by `Error`."""

    task_id: int
    lease_epoch: int
    policy_id: str
    """the policy's id in the procedure (its role: "protagonist", "opponent_3", "agent_0")"""
    iteration: int
    """the version: the updates the policy had when the checkpoint was written (0: its initial weights)"""


@dataclass(frozen=True, slots=True)
class VersionReady:
    """coordinator -> learner: the version asked for is recorded; fetch it with `CheckpointRequest`."""

    policy_id: str
    iteration: int
    sha256: str
    episode_return_mean: float | None
    """the policy's mean return in the iteration that made this version (its upload's metadata)"""


@dataclass(frozen=True, slots=True)
class VersionPending:
    """coordinator -> learner: the version asked for is not recorded yet; ask again."""

    policy_id: str
    iteration: int
    waiting: str
    """what the coordinator knows of the policy awaited, for the learner's log: its learner's state and
    for how long the job has waited for this version"""


# Weights and rollouts (between a learner and the rollout processes serving it: its own over ipc://,
# rollout helpers on other hosts over tcp://). A rollout process says `RolloutReady` once connected; the
# learner sends it a `RolloutRequest` per rollout; the process fetches the weights it lacks with
# `WeightsRequest` and sends back a `TrajectoryBatch` per trained policy of its share.


@dataclass(frozen=True, slots=True)
class WeightsRequest:
    """rollout process -> learner: send me this policy's weights. Answered by `Weights` or `Error`."""

    policy_id: str
    policy_version: int | None
    """the version wanted, None for the newest; rollout processes ask only when told of a newer one"""


@dataclass(frozen=True, slots=True)
class Weights:
    """learner -> rollout process: one version of a policy's weights."""

    policy_id: str
    policy_version: int
    """the learner's update count when these weights were taken"""
    architecture: dict[str, JsonValue]
    """what the model is rebuilt from before the tensors are loaded (`ActorCritic.architecture`)"""
    tensors: dict[str, np.ndarray]
    """parameter name -> array, as in the model's state dict"""


@dataclass(frozen=True, slots=True)
class RolloutOffer:
    """learner (a training task's process) -> coordinator: place up to `helpers` rollout helpers,
    on other workers, that connect to `endpoint` and play shares of this learner's rollouts.

    The keys are the learner's own, made for this socket alone (z85 text): its CURVE server key,
    and the one client keypair it admits. They travel only over the coordinator's connections
    (CURVE unless `--insecure` on loopback) and are kept in the coordinator's memory. Sent again
    every iteration, so that a restarted coordinator learns the offer anew. Answered by `OfferTaken`."""

    task_id: int
    lease_epoch: int
    endpoint: str
    server_key: str
    client_public: str
    client_secret: str
    helpers: int


@dataclass(frozen=True, slots=True)
class OfferTaken:
    """coordinator -> learner, the answer to `RolloutOffer`."""

    helpers: int
    """how many helpers the coordinator counts as playing for the offer now"""


@dataclass(frozen=True, slots=True)
class RolloutReady:
    """rollout process -> learner, first after connecting: ready for `RolloutRequest`s. Not answered."""

    process_id: str
    """unique per rollout process, local or helper (a restarted one gets a new id); also its ZeroMQ
    routing id, so that the learner knows who sent each message"""


@dataclass(frozen=True, slots=True)
class RolloutRequest:
    """learner -> rollout process: play one share of a rollout. Answered by one `TrajectoryBatch` per
    trained (seat, policy) of the rollout, or by an `Error` when it cannot be played."""

    rollout_id: int
    """increases with every rollout of the learner; a batch of an earlier one is stale"""
    share: int
    """which share of the rollout this is; the process derives its seeds from the rollout's and it"""
    env: str
    """the game's registry name, e.g. "simple_push_comm50" """
    env_options: dict[str, JsonValue]
    num_envs: int
    """env copies in this share"""
    num_steps: int
    seats: list[tuple[str, bool, bool, list[tuple[str, int]]]]
    """(seat, trained, per_episode, [(policy_id, policy_version), ...]) for every seat of the game:
    who plays it, as in `worker.rollout.SeatPlan` (each policy of a seat that is not a per-episode
    mixture plays an equal block of the copies)"""
    env_seed: int
    generator_seed: int
    rng_seed: int
    """the rollout's seeds (`worker.rollout.RolloutSeeds`), the same in every share"""


@dataclass(frozen=True, slots=True)
class TrajectoryBatch:
    """rollout process -> learner: experience for one policy. Not answered; the learner drops a batch
    whose (process_id, sequence) it has seen, so a resent batch is never learned from twice."""

    policy_id: str
    """the policy the experience is for"""
    policy_version: int
    """the weights' version that acted, so the learner can tell stale experience"""
    process_id: str
    """the rollout process that played it (`RolloutReady.process_id`)"""
    sequence: int
    """increases by one per batch a process sends"""
    rollout_id: int
    share: int
    """the `RolloutRequest` (rollout and share) this batch answers"""
    seat: str
    """the seat the policy played (a shared self-play policy plays both: a batch for each)"""
    env_steps: int
    """the trained policy's environment steps in this batch"""
    arrays: dict[str, np.ndarray]
    """name -> array: per step, shape (num_steps, num_envs, ...) (obs, actions, logprobs, rewards,
    ...); per finished episode, shape (episodes,) (episode_returns, ...)"""


# Client requests (`pbrl` CLI -> coordinator).


@dataclass(frozen=True, slots=True)
class Submit:
    """Submit a job. Answered by `Submitted`, or `Error(invalid_spec)` naming each bad field."""

    spec: dict[str, JsonValue]
    """the job spec: "kind" plus the kind's fields, as `pbrl submit` resolved them"""


@dataclass(frozen=True, slots=True)
class Submitted:
    """coordinator -> client, the answer to `Submit`."""

    job_id: int
    children: list[int]
    """an experiment's child jobs, in the order of its expansion; empty for other kinds"""


@dataclass(frozen=True, slots=True)
class Cancel:
    """Cancel a job and its unfinished children. Answered by `Cancelled`, or `Error(not_found)`."""

    job_id: int


@dataclass(frozen=True, slots=True)
class Cancelled:
    """coordinator -> client, the answer to `Cancel`."""

    cancelled: bool
    """False when the job had already ended"""
    state: str
    """the job's state now"""


@dataclass(frozen=True, slots=True)
class Query:
    """Run a read-only SQL query. Answered by `QueryResult`, or `Error(bad_query)`."""

    sql: str


@dataclass(frozen=True, slots=True)
class QueryResult:
    """coordinator -> client, the answer to `Query`."""

    columns: list[str]
    rows: list[list[JsonValue]]
    truncated: bool
    """True when the rows were cut short (`coordinator.queries` limits); `note` then says how"""
    note: str | None


# Generic answers.


@dataclass(frozen=True, slots=True)
class Ack:
    """coordinator -> worker, the answer to a result sent under a lease (`MetricsReport`,
    `CheckpointUpload`, `TaskDone`, `TaskFailed`): it was recorded."""

    state: str
    """the task's state after it: "leased" while it runs, "succeeded", "queued" (to be retried),
    "failed" """


@dataclass(frozen=True, slots=True)
class Error:
    """The answer to a request that could not be served, or to a message that could not be decoded."""

    code: str
    """an `ErrorCode` value (a peer of another version may send one this process does not know)"""
    message: str
    """what is wrong, for people"""
    errors: list[str] = field(default_factory=list)
    """every error, one "field: reason" each, where there are several to tell apart (an `invalid_spec`
    reply: every error of the spec); else empty"""


Message = Union[
    Ready, Registered, Heartbeat, HeartbeatReply, Disconnect, TaskDone, TaskFailed, MetricsReport,
    CheckpointUpload, CheckpointRequest, CheckpointData, VersionRequest, VersionReady, VersionPending, WeightsRequest, Weights, RolloutOffer, OfferTaken,
    RolloutReady, RolloutRequest, TrajectoryBatch, Submit, Submitted, Cancel, Cancelled, Query, QueryResult, Ack,
    Error,
]
MESSAGE_TYPES: tuple[type, ...] = typing.get_args(Message)

FIELD_LIMITS: dict[str, int] = {
    # a str field: its most characters; a list or map field: its most items; a JsonValue field
    # (or a list of them): its most values in all. Checked by `decode` (and `encode`) before the
    # items are looked at, so that a huge list is refused before any handler runs: ErrorCode.TOO_LARGE.
    # an int field: its largest value
    "Ready.worker_id": MAX_ID_CHARS, "Ready.hostname": MAX_ID_CHARS, "Ready.device": MAX_ID_CHARS,
    "Ready.procs": MAX_LEASES_PER_WORKER, "Ready.cores": 1 << 20,
    "Heartbeat.worker_id": MAX_ID_CHARS, "Heartbeat.leases": MAX_LEASES_PER_WORKER,
    "Heartbeat.rollouts": MAX_LEASES_PER_WORKER,
    "Disconnect.reason": MAX_STR_CHARS,
    "TaskFailed.error": MAX_ERROR_CHARS,
    "MetricsReport.records": MAX_METRICS_RECORDS,
    "CheckpointUpload.sha256": MAX_ID_CHARS,
    "CheckpointRequest.sha256": MAX_ID_CHARS, "CheckpointData.sha256": MAX_ID_CHARS,
    "VersionRequest.policy_id": MAX_ID_CHARS, "VersionReady.policy_id": MAX_ID_CHARS,
    "VersionReady.sha256": MAX_ID_CHARS, "VersionPending.policy_id": MAX_ID_CHARS,
    "WeightsRequest.policy_id": MAX_ID_CHARS,
    "RolloutOffer.endpoint": MAX_ID_CHARS, "RolloutOffer.server_key": MAX_ID_CHARS,
    "RolloutOffer.client_public": MAX_ID_CHARS, "RolloutOffer.client_secret": MAX_ID_CHARS,
    "RolloutReady.process_id": MAX_ID_CHARS,
    "Submit.spec": 10_000,
    "Query.sql": MAX_STR_CHARS,
    "Error.code": MAX_ID_CHARS, "Error.message": MAX_TEXT_CHARS, "Error.errors": 10_000,
}
"""Per-field maximums, by "Message.field"; a field not named here has the defaults (`MAX_STR_CHARS`,
`MAX_LIST_ITEMS`, `MAX_JSON_ITEMS`; a string inside a JsonValue at most `MAX_TEXT_CHARS`). Integers
are signed 64-bit everywhere (what a database column holds); ranges beyond that are the handlers'."""

RECORD_TYPES: tuple[type, ...] = (TaskAssigned, RolloutAssigned, TrainTask, EvaluateTask, PolicyResult, TrainResult,
                                  EvaluationResult, MetricsRecord, CheckpointMetadata)
"""Records: the dataclasses that travel only inside a message, as the value of a field."""


# --- codecs: one per declared field type ---------------------------------------------------------
# Each codec checks a value against its type on the way out (`to_wire`, building the header body and
# collecting raw frames) and on the way in (`from_wire`, resolving frame placeholders). `path` names
# the value in error messages, e.g. "Weights.tensors['w']".


class _Encoding:
    """The raw frames of a message being encoded."""

    def __init__(self) -> None:
        self.frames: list[memoryview] = []
        self.total_bytes = 0

    def add(self, buffer: memoryview, path: str) -> int:
        if buffer.nbytes > MAX_FRAME_BYTES:
            raise ProtocolError(ErrorCode.TOO_LARGE,
                                f"{path}: {buffer.nbytes} bytes, over MAX_FRAME_BYTES ({MAX_FRAME_BYTES})")
        if len(self.frames) >= MAX_RAW_FRAMES:
            raise ProtocolError(ErrorCode.TOO_LARGE,
                                f"{path}: more than MAX_RAW_FRAMES ({MAX_RAW_FRAMES}) arrays and blobs")
        self.total_bytes += buffer.nbytes
        self.frames.append(buffer)
        return len(self.frames)  # the header is frame 0


class _Decoding:
    """The raw frames of a message being decoded, and which of them the header used."""

    def __init__(self, frames: list[memoryview], blob_views: bool = False) -> None:
        self.frames = frames
        self.blob_views = blob_views
        self.used: set[int] = set()

    def take(self, placeholder: object, keys: frozenset[str], path: str) -> memoryview:
        if not isinstance(placeholder, dict) or placeholder.keys() != keys:
            raise ProtocolError(ErrorCode.BAD_ARRAY,
                                f"{path}: expected a frame placeholder with keys {sorted(keys)}, "
                                f"got {_show(placeholder)}")
        index = placeholder["__frame__"]
        if type(index) is not int or not 1 <= index < len(self.frames):
            raise ProtocolError(ErrorCode.BAD_ARRAY,
                                f"{path}: frame index {_show(index)} is not one of the raw frames "
                                f"1..{len(self.frames) - 1}")
        # A frame may back one value only: otherwise one big frame referenced many times as bytes
        # would be copied many times over.
        if index in self.used:
            raise ProtocolError(ErrorCode.BAD_FRAMES, f"{path}: frame {index} is referenced twice")
        self.used.add(index)
        return self.frames[index]


class _Codec:
    def to_wire(self, value: Any, out: _Encoding, path: str, depth: int) -> Any:
        raise NotImplementedError

    def from_wire(self, value: Any, inp: _Decoding, path: str, depth: int) -> Any:
        raise NotImplementedError


def _mismatch(path: str, expected: str, value: object) -> ProtocolError:
    return ProtocolError(ErrorCode.BAD_VALUE, f"{path}: expected {expected}, got {_type_name(value)} {_show(value)}")


def _check_depth(path: str, depth: int) -> None:
    if depth > MAX_DEPTH:
        raise ProtocolError(ErrorCode.BAD_VALUE, f"{path}: nested deeper than MAX_DEPTH ({MAX_DEPTH})")


def _is_int(value: object) -> bool:
    # bool is a subclass of int, but a flag is not a count.
    return isinstance(value, int) and not isinstance(value, bool)


def _too_long(path: str, size: int, limit: int, what: str) -> ProtocolError:
    return ProtocolError(ErrorCode.TOO_LARGE, f"{path}: {size} {what}, over its limit of {limit} "
                                              f"(contract.protocol.FIELD_LIMITS)")


class _Str(_Codec):
    def __init__(self, max_chars: int = MAX_STR_CHARS):
        self.max_chars = max_chars

    def to_wire(self, value, out, path, depth):
        if not isinstance(value, str):
            raise _mismatch(path, "str", value)
        if len(value) > self.max_chars:
            raise _too_long(path, len(value), self.max_chars, "characters")
        return value

    from_wire = to_wire


class _Bool(_Codec):
    def to_wire(self, value, out, path, depth):
        if not isinstance(value, bool):
            raise _mismatch(path, "bool", value)
        return value

    from_wire = to_wire


class _Int(_Codec):
    def __init__(self, max_value: int = _INT_MAX):
        self.max_value = max_value

    def to_wire(self, value, out, path, depth):
        if not _is_int(value):
            raise _mismatch(path, "int", value)
        if _is_int(value) and self.max_value < value <= _INT_MAX:
            raise ProtocolError(ErrorCode.TOO_LARGE, f"{path}: {value}, over its limit of {self.max_value} "
                                                     f"(contract.protocol.FIELD_LIMITS)")
        if not _INT_MIN <= value <= _INT_MAX:
            raise ProtocolError(ErrorCode.BAD_VALUE, f"{path}: {_show(value)} is outside the signed 64-bit integers "
                                                     f"that the protocol and the database take")
        return value

    from_wire = to_wire


class _Float(_Codec):
    """A finite float; an int is refused like any other mismatch (send 1.0, not 1)."""

    def to_wire(self, value, out, path, depth):
        if not isinstance(value, float):
            raise _mismatch(path, "float", value)
        if not math.isfinite(value):
            raise ProtocolError(ErrorCode.BAD_VALUE, f"{path}: {value} is not a finite float")
        return value

    from_wire = to_wire


class _Record(_Codec):
    """A record (`RECORD_TYPES`): a map of exactly its fields on the wire, each checked by its own
    codec, the record again once decoded."""

    def __init__(self, cls: type):
        self.cls = cls
        self.fields: list[tuple[str, _Codec]] = []  # filled in by `_codec_for`, after the cache holds this
        self.names: frozenset[str] = frozenset()

    def to_wire(self, value, out, path, depth):
        if type(value) is not self.cls:
            raise _mismatch(path, self.cls.__name__, value)
        _check_depth(path, depth)
        return {name: codec.to_wire(getattr(value, name), out, f"{path}.{name}", depth + 1)
                for name, codec in self.fields}

    def from_wire(self, value, inp, path, depth):
        if not isinstance(value, dict):
            raise _mismatch(path, f"a {self.cls.__name__} map", value)
        _check_depth(path, depth)
        if value.keys() != self.names:
            missing, extra = self.names - value.keys(), value.keys() - self.names
            problems = [f"missing {sorted(missing)}"] if missing else []
            if extra:
                problems.append(f"unexpected {_show(sorted(map(str, extra)))}")
            raise ProtocolError(ErrorCode.BAD_FIELDS, f"{path}: {self.cls.__name__} fields {'; '.join(problems)}")
        return self.cls(**{name: codec.from_wire(value[name], inp, f"{path}.{name}", depth + 1)
                           for name, codec in self.fields})


class _OneOf(_Codec):
    """One of several records (a field typed `A | B`): [its type's name, its map] on the wire."""

    def __init__(self, records: dict[str, _Codec]):
        self.records = records

    def to_wire(self, value, out, path, depth):
        codec = self.records.get(type(value).__name__)
        if codec is None or codec.cls is not type(value):
            raise _mismatch(path, " or ".join(self.records), value)
        return [type(value).__name__, codec.to_wire(value, out, path, depth)]

    def from_wire(self, value, inp, path, depth):
        if not (isinstance(value, list) and len(value) == 2 and value[0] in self.records):
            raise _mismatch(path, f"[name, map] of {' or '.join(self.records)}", value)
        return self.records[value[0]].from_wire(value[1], inp, path, depth)


class _Json(_Codec):
    """JsonValue: checked recursively; values pass through unchanged (tuples become lists). At most
    `max_items` values in all, strings (and map keys) of at most `MAX_TEXT_CHARS`."""

    def __init__(self, max_items: int = MAX_JSON_ITEMS):
        self.max_items = max_items

    def to_wire(self, value, out, path, depth):
        budget = [self.max_items]
        problem = _json_problem(value, depth, budget)
        if problem is not None:
            where, what = problem
            code = ErrorCode.TOO_LARGE if budget[0] < 0 or "characters" in what else ErrorCode.BAD_VALUE
            if budget[0] < 0:
                what = f"more than {self.max_items} values, over its limit (contract.protocol.FIELD_LIMITS)"
            raise ProtocolError(code, f"{path}{where}: {what}")
        return value

    def from_wire(self, value, inp, path, depth):
        return self.to_wire(value, None, path, depth)


def _json_problem(value: object, depth: int, budget: list[int]) -> tuple[str, str] | None:
    """None if `value` is JSON-like data, else (where in it, what is wrong) for the first problem.
    `budget[0]` is the number of values still allowed; it goes below 0 when there are too many.

    The path is built only on the way out of a failure: query replies hold many thousand values.
    """
    budget[0] -= 1
    if budget[0] < 0:
        return "", "too many values"
    if isinstance(value, str):
        return None if len(value) <= MAX_TEXT_CHARS else ("", f"{len(value)} characters, over MAX_TEXT_CHARS "
                                                               f"({MAX_TEXT_CHARS})")
    if value is None or isinstance(value, bool):
        return None
    if isinstance(value, float):
        # JSON has no NaN or infinity, and neither has PostgreSQL's jsonb: refused here, by name,
        # rather than by the database as an internal error.
        return None if math.isfinite(value) else ("", f"{value} is not a finite number (JSON has no NaN or infinity)")
    if _is_int(value):
        return None if _INT_MIN <= value <= _INT_MAX else ("", f"{_show(value)} is outside the signed 64-bit "
                                                               f"integers")
    if depth > MAX_DEPTH and isinstance(value, (list, tuple, dict)):
        return "", f"nested deeper than MAX_DEPTH ({MAX_DEPTH})"
    if isinstance(value, (list, tuple)):
        if len(value) > budget[0]:
            budget[0] = -1
            return "", "too many values"
        for i, item in enumerate(value):
            problem = _json_problem(item, depth + 1, budget)
            if problem is not None:
                return f"[{i}]{problem[0]}", problem[1]
        return None
    if isinstance(value, dict):
        if len(value) > budget[0]:
            budget[0] = -1
            return "", "too many values"
        for key, item in value.items():
            if not isinstance(key, str):
                return " key", f"expected str, got {_type_name(key)} {_show(key)}"
            if len(key) > MAX_TEXT_CHARS:
                return " key", f"{len(key)} characters, over MAX_TEXT_CHARS ({MAX_TEXT_CHARS})"
            problem = _json_problem(item, depth + 1, budget)
            if problem is not None:
                return f"[{_show(key)}]{problem[0]}", problem[1]
        return None
    return "", (f"expected JSON-like data (None, bool, int, float, str, list, dict), "
                f"got {_type_name(value)} {_show(value)}")


class _Blob(_Codec):
    """bytes: a raw frame of its own."""

    _KEYS = frozenset({"__frame__"})

    def to_wire(self, value, out, path, depth):
        if not isinstance(value, bytes):
            raise _mismatch(path, "bytes", value)
        return {"__frame__": out.add(memoryview(value), path)}

    def from_wire(self, value, inp, path, depth):
        buffer = inp.take(value, self._KEYS, path)
        return buffer.toreadonly() if inp.blob_views else bytes(buffer)


class _Array(_Codec):
    """np.ndarray: a raw frame of its own, described by dtype and shape."""

    _KEYS = frozenset({"__frame__", "dtype", "shape"})

    def to_wire(self, value, out, path, depth):
        if not isinstance(value, np.ndarray):
            raise _mismatch(path, "numpy.ndarray", value)
        dtype = ALLOWED_DTYPES.get(value.dtype.name)
        if dtype is None:
            raise ProtocolError(ErrorCode.BAD_ARRAY,
                                f"{path}: dtype {value.dtype} cannot travel; use one of {sorted(ALLOWED_DTYPES)}")
        if value.ndim > MAX_DEPTH:
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"{path}: {value.ndim} dimensions, more than {MAX_DEPTH}")
        # Both are no-ops (no copy) for the usual contiguous little-endian array.
        wire = np.ascontiguousarray(value.astype(dtype, copy=False))
        index = out.add(memoryview(wire.reshape(-1).view(np.uint8)), path)
        return {"__frame__": index, "dtype": value.dtype.name, "shape": list(value.shape)}

    def from_wire(self, value, inp, path, depth):
        buffer = inp.take(value, self._KEYS, path)
        name, shape = value["dtype"], value["shape"]
        dtype = ALLOWED_DTYPES.get(name) if isinstance(name, str) else None
        if dtype is None:
            raise ProtocolError(ErrorCode.BAD_ARRAY,
                                f"{path}: dtype {_show(name)} is not one of {sorted(ALLOWED_DTYPES)}")
        if (not isinstance(shape, list) or len(shape) > MAX_DEPTH
                or not all(_is_int(n) and n >= 0 for n in shape)):
            raise ProtocolError(ErrorCode.BAD_ARRAY,
                                f"{path}: shape {_show(shape)} is not a list of at most {MAX_DEPTH} sizes >= 0")
        # An empty array's other sizes are not bounded by its frame; numpy refuses absurd ones.
        if math.prod(n for n in shape if n) > MAX_FRAME_BYTES:
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"{path}: shape {_show(shape)} is too large")
        expected = math.prod(shape) * dtype.itemsize
        if expected != buffer.nbytes:
            raise ProtocolError(ErrorCode.BAD_ARRAY,
                                f"{path}: shape {shape} of {name} needs {expected} bytes, "
                                f"its frame holds {buffer.nbytes}")
        array = np.frombuffer(buffer, dtype=dtype).reshape(shape)
        array.flags.writeable = False
        return array


class _Optional(_Codec):
    def __init__(self, inner: _Codec):
        self.inner = inner

    def to_wire(self, value, out, path, depth):
        return None if value is None else self.inner.to_wire(value, out, path, depth)

    def from_wire(self, value, inp, path, depth):
        return None if value is None else self.inner.from_wire(value, inp, path, depth)


class _List(_Codec):
    def __init__(self, item: _Codec, max_items: int = MAX_LIST_ITEMS):
        self.item = item
        self.max_items = max_items

    def to_wire(self, value, out, path, depth):
        if not isinstance(value, (list, tuple)):
            raise _mismatch(path, "list", value)
        _check_depth(path, depth)
        if len(value) > self.max_items:
            raise _too_long(path, len(value), self.max_items, "items")
        return [self.item.to_wire(v, out, f"{path}[{i}]", depth + 1) for i, v in enumerate(value)]

    def from_wire(self, value, inp, path, depth):
        if not isinstance(value, list):
            raise _mismatch(path, "list", value)
        _check_depth(path, depth)
        if len(value) > self.max_items:
            raise _too_long(path, len(value), self.max_items, "items")
        return [self.item.from_wire(v, inp, f"{path}[{i}]", depth + 1) for i, v in enumerate(value)]


class _Tuple(_Codec):
    """A fixed-length tuple: a msgpack array on the wire, a tuple again once decoded."""

    def __init__(self, items: tuple[_Codec, ...]):
        self.items = items

    def to_wire(self, value, out, path, depth):
        self._check(value, (list, tuple), path, depth)
        return [c.to_wire(v, out, f"{path}[{i}]", depth + 1) for i, (c, v) in enumerate(zip(self.items, value))]

    def from_wire(self, value, inp, path, depth):
        self._check(value, (list,), path, depth)
        return tuple(c.from_wire(v, inp, f"{path}[{i}]", depth + 1) for i, (c, v) in enumerate(zip(self.items, value)))

    def _check(self, value: object, kinds: tuple[type, ...], path: str, depth: int) -> None:
        if not isinstance(value, kinds) or len(value) != len(self.items):
            raise _mismatch(path, f"a tuple of {len(self.items)}", value)
        _check_depth(path, depth)


class _Dict(_Codec):
    """dict[str, X]."""

    def __init__(self, value: _Codec, max_items: int = MAX_LIST_ITEMS):
        self.value = value
        self.max_items = max_items

    def to_wire(self, value, out, path, depth):
        self._check(value, path, depth)
        return {k: self.value.to_wire(v, out, f"{path}[{k[:_SHOWN_CHARS]!r}]", depth + 1) for k, v in value.items()}

    def from_wire(self, value, inp, path, depth):
        self._check(value, path, depth)
        return {k: self.value.from_wire(v, inp, f"{path}[{k[:_SHOWN_CHARS]!r}]", depth + 1) for k, v in value.items()}

    def _check(self, value: object, path: str, depth: int) -> None:
        if not isinstance(value, dict):
            raise _mismatch(path, "dict", value)
        _check_depth(path, depth)
        if len(value) > self.max_items:
            raise _too_long(path, len(value), self.max_items, "items")
        for key in value:
            if not isinstance(key, str):
                raise _mismatch(f"{path} key", "str", key)
            if len(key) > MAX_ID_CHARS:
                raise _too_long(f"{path} key {key[:_SHOWN_CHARS]!r}", len(key), MAX_ID_CHARS, "characters")


_SCALAR_CODECS: dict[object, _Codec] = {
    str: _Str(), bool: _Bool(), int: _Int(), float: _Float(), bytes: _Blob(), np.ndarray: _Array(), Any: _Json(),
}
_RECORD_CODECS: dict[type, _Record] = {}


def _codec_for(annotation: object, limit: int | None = None) -> _Codec:
    """The codec of a declared field type; TypeError for a type the protocol cannot carry. `limit`
    (from `FIELD_LIMITS`) bounds the field itself: a str's characters, a list's or map's items, a
    JsonValue's values."""
    if limit is not None:
        if annotation is str:
            return _Str(limit)
        if annotation is Any:
            return _Json(limit)
        if annotation is int:
            return _Int(limit)
    if annotation in _SCALAR_CODECS:
        return _SCALAR_CODECS[annotation]
    if annotation in RECORD_TYPES:
        if annotation not in _RECORD_CODECS:
            record = _RECORD_CODECS[annotation] = _Record(annotation)
            hints = typing.get_type_hints(annotation)
            record.fields = [(f.name, _codec_for(hints[f.name])) for f in fields(annotation)]
            record.names = frozenset(name for name, _ in record.fields)
        return _RECORD_CODECS[annotation]
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (Union, types.UnionType) and len(args) == 2 and type(None) in args:
        (inner,) = (a for a in args if a is not type(None))
        return _Optional(_codec_for(inner, limit))
    if origin in (Union, types.UnionType) and all(arg in RECORD_TYPES for arg in args):
        return _OneOf({arg.__name__: _codec_for(arg) for arg in args})
    if origin is list and len(args) == 1:
        return _List(_codec_for(args[0]), MAX_LIST_ITEMS if limit is None else limit)
    if origin is dict and len(args) == 2 and args[0] is str:
        return _Dict(_codec_for(args[1]), MAX_LIST_ITEMS if limit is None else limit)
    if origin is tuple and args and Ellipsis not in args:
        return _Tuple(tuple(_codec_for(a) for a in args))
    raise TypeError(f"the protocol cannot carry fields of type {annotation!r}")


# Message name -> (class, [(field name, codec)] in declaration order).
_SCHEMAS: dict[str, tuple[type, list[tuple[str, _Codec]]]] = {}
for _cls in MESSAGE_TYPES:
    _hints = typing.get_type_hints(_cls)
    _SCHEMAS[_cls.__name__] = (_cls, [(f.name, _codec_for(_hints[f.name], FIELD_LIMITS.get(f"{_cls.__name__}.{f.name}")))
                                      for f in fields(_cls)])
del _cls, _hints


# --- encode and decode --------------------------------------------------------------------------


def encode(msg: Message) -> list[bytes | memoryview]:
    """Frames of `msg`: the header, then its raw buffers (views of the message's own arrays and
    blobs, not copies). Raises ProtocolError if a field breaks its declared type or a limit.

    Sent with `copy=False`, zmq reads the buffers later, from another thread: leave the arrays
    unchanged until the send has completed (or send a copy)."""
    name = type(msg).__name__
    schema = _SCHEMAS.get(name)
    if schema is None or schema[0] is not type(msg):
        raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"{_type_name(msg)} is not a protocol message")
    out = _Encoding()
    body = {field: codec.to_wire(getattr(msg, field), out, f"{name}.{field}", 1) for field, codec in schema[1]}
    if out.total_bytes > MAX_MESSAGE_BYTES:
        raise ProtocolError(ErrorCode.TOO_LARGE, f"{name}: {out.total_bytes} bytes of arrays and blobs, "
                                                 f"over MAX_MESSAGE_BYTES ({MAX_MESSAGE_BYTES})")
    try:
        header = msgpack.packb({"v": PROTOCOL_VERSION, "type": name, "body": body}, use_bin_type=True)
    except (ValueError, TypeError, OverflowError) as e:  # e.g. a str that is not valid unicode
        raise ProtocolError(ErrorCode.BAD_VALUE, f"{name}: cannot be packed: {e}") from None
    if len(header) > MAX_HEADER_BYTES:
        raise ProtocolError(ErrorCode.TOO_LARGE, f"{name}: header of {len(header)} bytes, over MAX_HEADER_BYTES "
                                                 f"({MAX_HEADER_BYTES}); send bulk data as bytes or arrays")
    return [header, *out.frames]


def _reject_ext(code: int, data: bytes) -> object:
    raise ProtocolError(ErrorCode.BAD_MSGPACK, f"msgpack extension type {code} is not part of the protocol")


def _as_buffers(frames: object, max_header_bytes: int = MAX_HEADER_BYTES) -> list[memoryview]:
    if not isinstance(frames, (list, tuple)) or not frames:
        raise ProtocolError(ErrorCode.BAD_FRAMES, f"expected a non-empty list of frames, got {_type_name(frames)}")
    if len(frames) > 1 + MAX_RAW_FRAMES:
        raise ProtocolError(ErrorCode.TOO_LARGE, f"{len(frames)} frames, over 1 + MAX_RAW_FRAMES ({MAX_RAW_FRAMES})")
    buffers, total = [], 0
    for i, frame in enumerate(frames):
        if isinstance(frame, str):  # a str has no buffer, but say so plainly
            raise ProtocolError(ErrorCode.BAD_FRAMES, f"frame {i} is a str, not bytes")
        try:
            buffer = memoryview(frame)
            if buffer.ndim != 1 or buffer.format != "B":
                buffer = buffer.cast("B")
        except TypeError:
            raise ProtocolError(ErrorCode.BAD_FRAMES,
                                f"frame {i} is a {_type_name(frame)}, not a contiguous buffer") from None
        if buffer.nbytes > MAX_FRAME_BYTES:
            raise ProtocolError(ErrorCode.TOO_LARGE,
                                f"frame {i}: {buffer.nbytes} bytes, over MAX_FRAME_BYTES ({MAX_FRAME_BYTES})")
        total += buffer.nbytes
        buffers.append(buffer)
    if total > MAX_MESSAGE_BYTES:
        raise ProtocolError(ErrorCode.TOO_LARGE, f"{total} bytes in all, over MAX_MESSAGE_BYTES ({MAX_MESSAGE_BYTES})")
    if buffers[0].nbytes > max_header_bytes:
        limit = "MAX_HEADER_BYTES" if max_header_bytes == MAX_HEADER_BYTES else "MAX_REQUEST_HEADER_BYTES"
        raise ProtocolError(ErrorCode.TOO_LARGE,
                            f"header of {buffers[0].nbytes} bytes, over {limit} ({max_header_bytes})")
    return buffers


def decode(frames: Sequence[bytes | memoryview], max_header_bytes: int = MAX_HEADER_BYTES,
           blob_views_for: tuple[type, ...] = ()) -> Message:
    """The message in `frames` (header first; any buffers: bytes, memoryview, zmq.Frame). The only
    deserializer of the project: raises ProtocolError, and nothing else, for any malformed input.
    `max_header_bytes`: a smaller header limit, for a receiver of requests (`MAX_REQUEST_HEADER_BYTES`).
    `blob_views_for`: message types whose `bytes` fields come as read-only memoryviews of their frames
    instead of copies (the coordinator's CheckpointUpload, so that a blob of up to the frame limit is
    never copied on the event loop)."""
    buffers = _as_buffers(frames, min(max_header_bytes, MAX_HEADER_BYTES))
    try:
        header = msgpack.unpackb(
            buffers[0], raw=False, strict_map_key=True, use_list=True, ext_hook=_reject_ext,
            max_str_len=MAX_HEADER_BYTES, max_bin_len=MAX_HEADER_BYTES, max_array_len=MAX_CONTAINER_ITEMS,
            max_map_len=MAX_CONTAINER_ITEMS, max_ext_len=MAX_HEADER_BYTES,
        )
    except ProtocolError:
        raise
    # The unpacker reports bad bytes as ValueError (its FormatError, StackError, ExtraData, bad
    # UTF-8), TypeError (unhashable map keys) or its own UnpackException (truncated data).
    except (ValueError, TypeError, msgpack.UnpackException) as e:
        raise ProtocolError(ErrorCode.BAD_MSGPACK, f"header is not one msgpack object: {_show(str(e))}") from None

    if not isinstance(header, dict):
        raise ProtocolError(ErrorCode.BAD_HEADER, f"header must be a map of v, type, body; got {_type_name(header)}")
    if "v" not in header:
        raise ProtocolError(ErrorCode.BAD_HEADER, "header has no protocol version 'v'")
    version = header["v"]
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise ProtocolError(ErrorCode.BAD_VERSION,
                            f"protocol version {_show(version)}; this process speaks version {PROTOCOL_VERSION}")
    if header.keys() != {"v", "type", "body"}:
        raise ProtocolError(ErrorCode.BAD_HEADER,
                            f"header keys must be v, type, body; got {_show(sorted(map(repr, header)))}")
    name, body = header["type"], header["body"]
    schema = _SCHEMAS.get(name) if isinstance(name, str) else None
    if schema is None:
        raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"unknown message type {_show(name)}; known: {', '.join(_SCHEMAS)}")
    if not isinstance(body, dict):
        raise ProtocolError(ErrorCode.BAD_HEADER, f"{name}: body must be a map, got {_type_name(body)}")
    cls, codecs = schema
    declared = {field for field, _ in codecs}
    missing, extra = declared - body.keys(), body.keys() - declared
    if missing or extra:
        problems = [f"missing {sorted(missing)}"] if missing else []
        if extra:
            problems.append(f"unexpected {_show(sorted(map(str, extra)))}")
        raise ProtocolError(ErrorCode.BAD_FIELDS, f"{name}: fields {'; '.join(problems)}")

    inp = _Decoding(buffers, blob_views=cls in blob_views_for)
    values = {field: codec.from_wire(body[field], inp, f"{name}.{field}", 1) for field, codec in codecs}
    unused = sorted(set(range(1, len(buffers))) - inp.used)
    if unused:
        raise ProtocolError(ErrorCode.BAD_FRAMES, f"{name}: frames {_show(unused)} are not referenced by the header")
    return cls(**values)


# --- transport security: key files and where plaintext may go ------------------------------------

Z85_KEY_CHARS = 40
"""A CURVE key (32 bytes) as Z85 text, the form `zmq.auth` writes to files and libzmq takes."""

_Z85_ALPHABET = frozenset(b"0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ.-:+=^!/*?&<>()[]{}@%$#")


@dataclass(frozen=True)
class CurveKeys:
    """The CURVE keys of a client socket, as Z85 text: the coordinator's public key and this
    client's keypair."""

    server_public: bytes
    client_public: bytes
    client_secret: bytes

    @classmethod
    def load(cls, server_key_file: str | os.PathLike, client_key_file: str | os.PathLike) -> CurveKeys:
        """The keys in the files of `coordinator keys`: the coordinator's server.key and the
        client's NAME.key_secret. Raises OSError (unreadable) or ValueError (not such a file)."""
        server_public, _ = read_certificate(server_key_file)
        client_public, client_secret = read_certificate(client_key_file)
        if client_secret is None:
            raise ValueError(f"{os.fspath(client_key_file)} holds only a public key; the client key is the "
                             "NAME.key_secret file that `coordinator keys add-client NAME` wrote")
        return cls(server_public, client_public, client_secret)


def read_certificate(path: str | os.PathLike) -> tuple[bytes, bytes | None]:
    """(public key, secret key or None) of a ZeroMQ certificate file, the text `zmq.auth` writes:
    `public-key = "..."` and, in a .key_secret file, `secret-key = "..."`.

    Stricter than `zmq.auth.load_certificate`: each key must be 40 Z85 characters, so that a damaged
    file is named here rather than refused by libzmq as an "invalid argument". Raises OSError for
    an unreadable file, ValueError naming the file and line for anything else.
    """
    keys: dict[bytes, bytes] = {}
    with open(path, "rb") as f:
        for number, line in enumerate(f, 1):
            name, sep, value = line.partition(b"=")
            name = name.strip()
            if not sep or name not in (b"public-key", b"secret-key"):
                continue  # comments, section names, metadata
            key = value.strip().strip(b"\"'")
            if len(key) != Z85_KEY_CHARS or not set(key) <= _Z85_ALPHABET:
                raise ValueError(f"{os.fspath(path)}, line {number}: the {name.decode()} is not a "
                                 f"{Z85_KEY_CHARS}-character Z85 key; the file is damaged")
            keys[name] = key
    if b"public-key" not in keys:
        raise ValueError(f"{os.fspath(path)} holds no public-key: it is not a key file of `coordinator keys`")
    return keys[b"public-key"], keys.get(b"secret-key")


def tcp_address(endpoint: str) -> tuple[str, int]:
    """(host, port) of a `tcp://HOST:PORT` address that a peer can connect to (an IP address or a
    host name, a port from 1 to 65535); ValueError for anything else: another transport (ipc://,
    inproc://), a wildcard, a source address, no port."""
    rest = endpoint.removeprefix("tcp://") if endpoint.startswith("tcp://") else None
    host, sep, port = (rest or "").rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    valid_host = bool(host) and host not in ("*", "0.0.0.0", "::") and not set(host) & set(";/ @")
    if rest is None or not sep or not valid_host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{endpoint!r} is not a tcp://HOST:PORT address to connect to")
    return host, int(port)


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a ZeroMQ endpoint (to bind or to connect to) stays on this machine: ipc:// and
    inproc://, or tcp:// on localhost, 127.0.0.0/8 or ::1. Anything else is not, `*`, 0.0.0.0,
    host and interface names included: plaintext goes only where this says True."""
    scheme, sep, rest = endpoint.strip().partition("://")
    if not sep:
        return False
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False
    host = rest.rpartition(":")[0]
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host or interface name, `*`, or a source address (`tcp://SRC;HOST:PORT`)
        return False
