"""What runs inside one task process of a worker: its connection to the coordinator, and the tasks.

The main process (`worker.agent`) starts one process per task (multiprocessing, spawn) with
`run_task`. The process opens its own connection to the coordinator and runs the task there with
the library code of `pbrl train` (`worker.training.Procedure`) or `worker.evaluation.evaluate`:

- train: optionally fetch the victim (attack) and the checkpoints to resume from, then after
  every iteration send `MetricsReport`, at every checkpoint interval (and at the end) send a
  `CheckpointUpload` per policy, and finally `TaskDone` with the result.
- evaluate: fetch checkpoints A and B, play them, send `TaskDone` with the returns.

A train task whose spec asks for `rollout_helpers` binds its rollout socket on `data_host` with
CURVE (`worker.rollout_service`) and sends a `RolloutOffer` naming it after every iteration; the
coordinator places the helpers on other workers, whose agents run `run_rollout_helper`.

Everything is sent under the task's lease (task_id, lease_epoch). An `Error("stale_lease")`
reply means another worker owns the task now: the process stops at once, sending nothing more.
A failure is reported with `TaskFailed`: not retryable for a bad spec or checkpoint
(`TrainingError`, `ValueError`), retryable otherwise.

`CoordinatorClient` is the socket wrapper, in the shape of the zguide's Majordomo worker API:
one DEALER, one request and one reply at a time, frames never leave it. The main process uses
it too. It speaks CURVE with `protocol.CurveKeys`, and a refused handshake raises
`HandshakeRefused` at once (from a socket monitor: libzmq tells nothing else), which callers retry
with their backoff like an absent coordinator, since the operator may authorize the key meanwhile.
Checkpoints are fetched through a `BlobCache` and verified by their SHA-256.

Imports from `coordinator` only `protocol` and `store` (for `BlobCache`). The training code (and
with it torch) is imported inside the functions that run tasks: the main process imports this
module for `CoordinatorClient` and must stay small, since it never trains.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import signal
import time
import traceback
from pathlib import Path

import zmq

from coordinator import protocol, transport
from coordinator.protocol import (
    CheckpointData, CheckpointRequest, CheckpointUpload, CurveKeys, Error, Message, MetricsReport, ProtocolError,
    RolloutOffer, TaskDone, TaskFailed,
)
from coordinator.store import BlobCache, StoreError, sha256_hex
from worker import failpoints

log = logging.getLogger(__name__)

TASK_REPLY_TIMEOUT_S = 30.0
"""How long a task process waits for the reply to one request before it presumes the coordinator
gone and reconnects. Longer than a heartbeat's: a checkpoint upload is hashed, written and fsynced
by a coordinator that may be busy with many workers."""

STALE_LEASE = "stale_lease"
"""The coordinator's error code for a message sent under a lease it no longer honours."""

ERROR_SUMMARY_CHARS = 4000
"""How much of a traceback a `TaskFailed` carries: enough to see where, short enough for a table."""

LOG_FORMAT = "%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s"
"""One format for the main process and the task processes, which each log to stderr."""


# --- the connection -------------------------------------------------------------------------------


class CoordinatorUnavailable(Exception):
    """No reply from the coordinator within the timeout (it is down, restarting, or unreachable)."""


class HandshakeRefused(CoordinatorUnavailable):
    """The coordinator refused the connection in the security handshake: a key it does not
    authorize, a server key that is not its own, or plaintext on one side and CURVE on the other."""




def join_or_kill(processes, grace_s: float) -> None:
    """Wait for `processes` (multiprocessing) to exit, all within one `grace_s`; kill and reap
    whichever still runs then, so that no stop can hang on a stuck process."""
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.kill()
            process.join()


class Backoff:
    """Exponential reconnect delays: `initial_s`, doubled after each failure up to `max_s` (seconds)."""

    def __init__(self, initial_s: float = protocol.RECONNECT_INITIAL_S, max_s: float = protocol.RECONNECT_MAX_S):
        self.initial_s, self.max_s = initial_s, max_s
        self._next_s = initial_s

    def next(self) -> float:
        """The delay before the next attempt; the one after it is twice as long."""
        delay = self._next_s
        self._next_s = min(self._next_s * 2, self.max_s)
        return delay

    def reset(self) -> None:
        """After a success: the next failure waits `initial_s` again."""
        self._next_s = self.initial_s


class CoordinatorClient:
    """A DEALER connection to the coordinator that sends a request and returns its one reply.

    On a timeout or a refused handshake the socket is closed (linger 0), and the next request
    connects a new one, as in the zguide's Paranoid Pirate: a late reply to the abandoned request
    dies with the old socket instead of answering the next request, and a refused handshake is
    tried again only when the caller's backoff has passed (libzmq would retry it every 100 ms).
    """

    def __init__(self, endpoint: str, keys: CurveKeys | None = None, context: zmq.Context | None = None):
        self.endpoint = endpoint
        self._keys = keys
        self._context = context or zmq.Context.instance()
        self._socket: zmq.Socket | None = None
        self._handshakes: zmq.Socket | None = None  # the socket's monitor, for failed handshakes

    def _connect(self) -> None:
        self._socket, self._handshakes = transport.dealer(self._context, self.endpoint, self._keys)

    def request(self, msg: Message, timeout_s: float) -> Message:
        """Send `msg` and return the reply (`Reply`, `Error`, `CheckpointData`, ...).

        Raises CoordinatorUnavailable after `timeout_s` seconds without one (HandshakeRefused, at
        once, when the coordinator refused the connection), and ProtocolError for a reply that
        cannot be decoded (logged: a coordinator of another version, say).
        """
        if self._socket is None:
            self._connect()
        try:
            self._socket.send_multipart(protocol.encode(msg), flags=zmq.NOBLOCK)
        except zmq.Again:  # the queue to an absent coordinator is full
            self.close()
            raise CoordinatorUnavailable(f"cannot send to {self.endpoint}") from None
        poller = zmq.Poller()
        poller.register(self._socket, zmq.POLLIN)
        poller.register(self._handshakes, zmq.POLLIN)
        ready = dict(poller.poll(timeout_s * 1000))
        if self._socket not in ready:
            if self._handshakes in ready:
                refusal = self._explain(transport.refusal(self._handshakes, self._keys))
                self.close()
                raise HandshakeRefused(refusal)
            self.close()
            raise CoordinatorUnavailable(f"no reply from {self.endpoint} within {timeout_s:g} s")
        try:
            return protocol.decode(self._socket.recv_multipart(copy=False))
        except ProtocolError as error:
            log.error("undecodable reply from %s to %s: %s", self.endpoint, type(msg).__name__, error)
            raise

    def _explain(self, refusal: transport.Refusal) -> str:
        """What a refused handshake means for the operator, and what to do."""
        where = f"the coordinator at {self.endpoint}"
        if refusal is transport.Refusal.PLAINTEXT_REFUSED:
            return f"{where} refused this plaintext (--insecure) worker: join it with --server-key and --client-key"
        if refusal is transport.Refusal.KEY_REFUSED:
            return (f"{where} refused this worker's key ({self._keys.client_public.decode()}): its operator must "
                    "authorize it (`coordinator keys add-client NAME` issues a key for --client-key)")
        if refusal is transport.Refusal.SERVER_IS_PLAINTEXT:
            return f"{where} serves plaintext: join it with --insecure"
        return (f"the server key does not match {where}: --server-key must be its server.key (or, if it serves "
                "plaintext, give --insecure)")

    def send_only(self, msg: Message) -> None:
        """Send a message that is not answered (`Disconnect`); dropped if it cannot go at once."""
        if self._socket is None:
            self._connect()
        try:
            self._socket.send_multipart(protocol.encode(msg), flags=zmq.NOBLOCK)
        except zmq.Again:
            pass

    def close(self, linger_s: float = 0.0) -> None:
        """Close the socket; messages still queued get `linger_s` seconds to leave."""
        if self._socket is not None:
            self._socket.disable_monitor()
            self._handshakes.close()
            self._socket.close(linger=int(linger_s * 1000))
            self._socket = self._handshakes = None


# --- one task's side of the protocol -------------------------------------------------------------


class StaleLease(Exception):
    """The coordinator no longer honours this task's lease: another worker owns the task now."""


class Orphaned(Exception):
    """The worker's main process is gone; its leases will expire, so this task's work is void."""


class TaskError(Exception):
    """The task cannot go on; `retryable` says whether running it again might succeed."""

    def __init__(self, message: str, retryable: bool):
        super().__init__(message)
        self.retryable = retryable


class Lease:
    """A task's messages to the coordinator, all under one (task_id, lease_epoch).

    Requests are retried, with backoff, until the coordinator answers: it may be restarting, and
    the lease may still be valid when it is back. The coordinator takes a re-sent message once.
    """

    def __init__(self, client: CoordinatorClient, task_id: int, lease_epoch: int, parent_pid: int | None = None,
                 reply_timeout_s: float = TASK_REPLY_TIMEOUT_S, backoff: Backoff | None = None):
        self.client = client
        self.task_id, self.lease_epoch = task_id, lease_epoch
        self._parent_pid = parent_pid
        self._reply_timeout_s = reply_timeout_s
        self._backoff = backoff or Backoff()

    def check_parent(self) -> None:
        """Raise Orphaned if the main process that started this one has died (SIGKILL, say)."""
        if self._parent_pid is not None and os.getppid() != self._parent_pid:
            raise Orphaned(f"the worker's main process {self._parent_pid} is gone")

    def request(self, msg: Message) -> Message:
        """The coordinator's answer to `msg`; StaleLease for `Error(stale_lease)`, TaskError for other errors."""
        while True:
            self.check_parent()
            try:
                reply = self.client.request(msg, self._reply_timeout_s)
                break
            except CoordinatorUnavailable as error:
                delay = self._backoff.next()
                log.warning("task %d: %s; retrying %s in %.0f s", self.task_id, error, type(msg).__name__, delay)
                time.sleep(delay)
        self._backoff.reset()
        if isinstance(reply, Error):
            if reply.code == STALE_LEASE:
                raise StaleLease(reply.message)
            raise TaskError(f"the coordinator refused {type(msg).__name__}: {reply.code}: {reply.message}",
                            retryable=True)
        return reply

    def report_metrics(self, records: list[dict]) -> None:
        self.request(MetricsReport(self.task_id, self.lease_epoch, records))

    def upload_checkpoint(self, blob: bytes, metadata: dict) -> str:
        """Upload one checkpoint blob; returns its SHA-256."""
        sha256 = sha256_hex(blob)
        self.request(CheckpointUpload(self.task_id, self.lease_epoch, sha256, metadata, blob))
        return sha256

    def fetch_checkpoint(self, sha256: str) -> bytes:
        """The blob of a checkpoint from the coordinator's store (verified by the caller's cache)."""
        try:
            reply = self.request(CheckpointRequest(sha256))
        except TaskError as error:
            raise TaskError(f"checkpoint {sha256}: {error}", retryable=True) from None
        if not isinstance(reply, CheckpointData) or reply.sha256 != sha256:
            raise TaskError(f"checkpoint {sha256}: the coordinator answered with a {type(reply).__name__}",
                            retryable=True)
        return reply.blob

    def offer_rollouts(self, endpoint: str, credentials, helpers: int) -> None:
        """Ask the coordinator for `helpers` rollout helpers at `endpoint` (a `HelperCredentials`'s keys)."""
        self.request(RolloutOffer(self.task_id, self.lease_epoch, endpoint, credentials.server_public,
                                  credentials.client_public, credentials.client_secret, helpers))

    def done(self, result: dict) -> None:
        self.request(TaskDone(self.task_id, self.lease_epoch, result))

    def failed(self, error: str, retryable: bool) -> None:
        self.request(TaskFailed(self.task_id, self.lease_epoch, error, retryable))


def fetch_blob(lease: Lease, cache: BlobCache, sha256: str) -> bytes:
    """A checkpoint from the cache, or fetched from the coordinator and cached; verified by its hash."""
    try:
        return cache.get_or_fetch(sha256, lease.fetch_checkpoint)
    except StoreError as error:
        # An invalid hash in the spec (InvalidHashError is a ValueError) fails again; bytes damaged
        # on the way here may arrive intact next time.
        raise TaskError(str(error), retryable=not isinstance(error, ValueError)) from None


# --- the tasks -------------------------------------------------------------------------------------


def _require(spec: dict, key: str, task_kind: str):
    if spec.get(key) is None:
        raise TaskError(f"{task_kind} task spec has no {key!r}", retryable=False)
    return spec[key]


def run_train_task(lease: Lease, job_id: int, spec: dict, cache: BlobCache, device: str,
                   rollout_procs: int = 0, data_host: str = "127.0.0.1") -> dict:
    """Run a self-play, PBRL or attack procedure to its end, reporting as it goes; returns the result.

    The spec is {"procedure", "env", "env_options", "timesteps", "seed", "preset", "overrides",
    "opponents", "side", "victim_sha256", "checkpoint_every", "resume"}; `resume` maps each
    policy id of the procedure to the SHA-256 of the checkpoint it continues from.

    This process is the learner of the procedure's policies (updates, optimizer state,
    checkpoints); with `rollout_procs` > 0 its rollouts are played by that many rollout processes
    of its own (`worker.rollout_service`), with 0 here. With the spec's `rollout_helpers` H > 0,
    every rollout is cut into max(1, rollout_procs) + H shares, played by its own processes and by
    whichever helpers on other workers connect to it at `data_host`.
    """
    from worker.training import (
        Procedure, checkpoint_due, default_checkpoint_every, make_run, run_iterations, timesteps_to_exploit,
    )

    kind = _require(spec, "procedure", "train")
    victim_sha256 = spec.get("victim_sha256")
    victim_path = None
    if kind == "attack":
        victim_sha256 = _require(spec, "victim_sha256", "attack")
        fetch_blob(lease, cache, victim_sha256)
        # `Run` reads the victim from a file: the verified blob in the cache is one.
        victim_path = str(cache.path(victim_sha256))
    # JSON has no tuples; PPOConfig's sizes are tuples.
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in (spec.get("overrides") or {}).items()}
    run = make_run(kind, _require(spec, "env", "train"), _require(spec, "timesteps", "train"),
                   seed=spec.get("seed") or 0, preset=spec.get("preset") or "paper", opponents=spec.get("opponents"),
                   side=spec.get("side"), victim=victim_path, device=device, overrides=overrides,
                   env_options=spec.get("env_options"), victim_ref=victim_sha256, label=str(job_id))
    helpers = spec.get("rollout_helpers") or 0
    rollouts = contextlib.nullcontext()
    if rollout_procs or helpers:
        # Imported here, like the training code: it brings torch, which the main process never loads.
        from worker.rollout_service import RolloutService

        rollouts = RolloutService(run.env_name, run.env_options, max(1, rollout_procs), device=device,
                                  name=f"task{lease.task_id}", helpers=helpers,
                                  bind=f"tcp://{data_host}:*" if helpers else None)
    with rollouts as collector:
        procedure = Procedure(run, collector)
        if helpers:
            lease.offer_rollouts(collector.endpoint, collector.helper_credentials, helpers)

        latest: dict[str, str] = {}  # policy id -> SHA-256 of its newest checkpoint
        resumed_at = None
        if spec.get("resume"):
            resume = spec["resume"]
            procedure.restore({pid: fetch_blob(lease, cache, sha256) for pid, sha256 in resume.items()})
            latest.update(resume)
            resumed_at = procedure.reported.timesteps
            log.info("task %d: resumed %s at %d timesteps", lease.task_id, kind, resumed_at)

        every = spec.get("checkpoint_every") or default_checkpoint_every(run.timesteps, run.config.batch_size)
        curve = []  # (timesteps, mean return) of the reported policy, for the attack's timesteps-to-exploit
        for records in run_iterations(procedure):
            lease.report_metrics(records)
            if helpers:  # again, for a coordinator restarted since (it keeps offers in memory only)
                lease.offer_rollouts(collector.endpoint, collector.helper_credentials, helpers)
            head = records[0]
            curve.append((head["timesteps"], head["episode_return_mean"]))
            if checkpoint_due(procedure, every):
                for policy in procedure.policies:
                    metadata = {"policy_id": policy.policy_id, "role": policy.role, "side": policy.side,
                                "timesteps": policy.timesteps, "iteration": policy.iteration}
                    latest[policy.policy_id] = lease.upload_checkpoint(procedure.checkpoint(policy), metadata)
                    failpoints.reached("upload")
            lease.check_parent()

        result = {
            "timesteps": procedure.reported.timesteps,
            "resumed_at": resumed_at,
            "policies": {p.policy_id: {"side": p.side, "timesteps": p.timesteps, "sha256": latest[p.policy_id]}
                         for p in procedure.policies},
        }
        if kind == "attack":
            result["threshold"] = procedure.threshold
            # Only the iterations this task ran: after a resume, an earlier crossing is in the stored
            # metrics up to `resumed_at`, which the coordinator holds and this process does not.
            result["timesteps_to_exploit"] = timesteps_to_exploit(curve, procedure.threshold)
        return result


def run_evaluate_task(lease: Lease, spec: dict, cache: BlobCache) -> dict:
    """Play checkpoint A against checkpoint B; the spec is {"env", "env_options", "a_sha256",
    "b_sha256", "episodes", "seed"}."""
    from worker.evaluation import evaluate

    a_blob = fetch_blob(lease, cache, _require(spec, "a_sha256", "evaluate"))
    b_blob = fetch_blob(lease, cache, _require(spec, "b_sha256", "evaluate"))
    return evaluate(_require(spec, "env", "evaluate"), a_blob, b_blob, _require(spec, "episodes", "evaluate"),
                    spec.get("seed") or 0, spec.get("env_options"))


# --- the task process ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TaskOptions:
    """What a task process needs besides its task: handed over by the main process (picklable)."""

    endpoint: str
    keys: CurveKeys | None
    cache_dir: str
    device: str
    torch_threads: int
    parent_pid: int
    log_level: int = logging.INFO
    rollout_procs: int = 0
    """rollout processes per training task (`WorkerConfig.rollout_procs`)"""
    data_host: str = "127.0.0.1"
    """where this host's learners bind the sockets that rollout helpers connect to (`WorkerConfig.data_host`)"""


def run_task(task: dict, options: TaskOptions) -> None:
    """The body of a task process: run `task` ({"task_id", "lease_epoch", "job_id", "kind", "spec"})
    and report its end to the coordinator. Returns normally whatever the outcome, once reported."""
    # Ctrl-C reaches the whole process group; the main process decides what a signal means and
    # stops this process with SIGTERM when it must.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=options.log_level, format=LOG_FORMAT)
    import torch

    torch.set_num_threads(options.torch_threads)
    client = CoordinatorClient(options.endpoint, options.keys)
    lease = Lease(client, task["task_id"], task["lease_epoch"], parent_pid=options.parent_pid)
    cache = BlobCache(Path(options.cache_dir))
    try:
        try:
            if task["kind"] == "train":
                result = run_train_task(lease, task["job_id"], task["spec"], cache, options.device,
                                        options.rollout_procs, options.data_host)
            elif task["kind"] == "evaluate":
                result = run_evaluate_task(lease, task["spec"], cache)
            else:
                raise TaskError(f"unknown task kind {task['kind']!r}; this worker runs train and evaluate",
                                retryable=False)
        except (StaleLease, Orphaned):
            raise
        except TaskError as error:
            lease.failed(str(error), error.retryable)
            return
        # TrainingError and CheckpointError are ValueErrors: a bad spec or checkpoint would fail again.
        except ValueError as error:
            lease.failed(f"{type(error).__name__}: {error}", retryable=False)
            return
        except Exception:
            lease.failed(traceback.format_exc()[-ERROR_SUMMARY_CHARS:], retryable=True)
            return
        lease.done(result)
    except StaleLease as error:
        log.warning("task %d: lease %d is no longer held (%s); stopping", lease.task_id, lease.lease_epoch, error)
    except Orphaned as error:
        log.warning("task %d: %s; stopping", lease.task_id, error)
    finally:
        client.close()


def run_rollout_helper(assignment: dict, options: TaskOptions, helper_id: str) -> None:
    """The body of a rollout helper process: connect to the learner that `assignment` names
    ({"endpoint", "server_key", "client_public", "client_secret", ...}, from a heartbeat's reply)
    and play the shares it sends until it says Disconnect, or the worker stops this process."""
    from worker.rollout_service import HelperCredentials, RolloutProcessConfig, run_rollout_helper_process

    credentials = HelperCredentials(assignment["server_key"], assignment["client_public"],
                                    assignment["client_secret"])
    run_rollout_helper_process(RolloutProcessConfig(assignment["endpoint"], helper_id, options.device,
                                                    options.torch_threads, options.parent_pid, options.log_level,
                                                    curve=credentials))
