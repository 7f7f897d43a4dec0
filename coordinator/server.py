"""`coordinator serve`: the ROUTER loop that answers workers and `pbrl` clients.

Owns the request handlers (`Coordinator.handle`: message in, reply out, no sockets, so tests drive
it directly), the socket loop (`Coordinator.serve`), the periodic reaper, and the read-only SQL
of `Query`. State transitions and fenced result writes are `coordinator.leases`'s, spec checks
`coordinator.jobs`'s, blobs `coordinator.store`'s, frames `coordinator.protocol`'s: this module
only sequences them. Imports zmq, sqlalchemy and the coordinator's own modules; never torch or
`envs` (it schedules by ids and specs).

Message flow (every request gets exactly one reply; the loop never waits on a peer)
------------------------------------------------------------------------------------
Ready              register_worker -> Reply{heartbeat_interval_s, heartbeat_timeout_s, lease_s}
Heartbeat          Heartbeats.record (renewals and leases held kept in memory), then claim up to
                   (procs - leases held) tasks, in one transaction, then place rollout helpers in
                   the procs still free ->
                   Reply{stale: [[task_id, epoch]...], tasks: [{task_id, lease_epoch, job_id, kind, spec}],
                         rollouts: [{task_id, lease_epoch, endpoint, server_key, client_public,
                                     client_secret}], stale_rollouts: [[task_id, epoch]...]}
                   (Error unknown_worker for a worker that never sent Ready: it must send Ready)
RolloutOffer       the learner's lease checked, the offer kept in memory -> Reply{helpers}
MetricsReport      record_metrics with policy ids "<job_id>:<procedure id>" -> Reply{written}
CheckpointUpload   hash verified, blob stored, record_checkpoint -> Reply{recorded}
CheckpointRequest  -> CheckpointData, or Error not_found / corrupt_checkpoint
TaskDone           complete_task and, for an attack, its exploitability_results row, for an evaluate
                   job its evaluations row, in one transaction -> Reply{job_state}
TaskFailed         fail_task -> Reply{state}
                   (results of a lease not held: Error stale_lease, nothing recorded)
Submit             validate, then job(s), policies, tasks, dependencies in one transaction ->
                   Reply{job_id, children} or Error invalid_spec (nothing written)
Cancel             cancel_job -> Reply{cancelled, state}
Query              one SELECT/WITH on a read-only connection -> Reply{columns, rows, truncated}
Disconnect         logged, not answered

Rollout helpers: a training job with `rollout_helpers` H > 0 has its learner bind a CURVE socket
and send a `RolloutOffer`; the coordinator keeps offers in memory only (like all rollout traffic,
they are transient: a learner re-sends its offer every iteration, so a restarted coordinator
learns it again) and places up to H helpers, one per worker, never on the learner's own worker,
in procs that no task takes: a helper only ever uses room that would otherwise idle. When a task
becomes claimable and a worker's procs are all taken, its helpers give way: the claim counts
their procs as free, and one helper per task claimed is sent back in `stale_rollouts`, as is
every helper whose learner's lease ended. A worker lists the helpers it runs in
`Heartbeat.rollouts`, which is how the coordinator counts them; the helper of a worker silent for
the heartbeat timeout no longer counts, so that a lost worker's place goes to another.

Task kinds on the wire: a learner task is sent as kind "train" (the whole Procedure of a job, one
worker process) and an evaluate task as "evaluate". Claim time fills a train task's "resume"
(the newest timesteps at which every policy of the job has a checkpoint) and an attack's
"victim_sha256", and an evaluate task's "a_sha256"/"b_sha256".

After a start, the reaper waits one heartbeat timeout before its first pass, so that the workers of
a restarted coordinator can reconnect and renew their leases before silence counts against them.

The heartbeat path, the most frequent request, runs no SQL unless it claims: heartbeats are kept
in memory and written together about once a second (`HEARTBEAT_FLUSH_INTERVAL_S`), and by the
reaper before each pass, and each worker's leases are kept in memory beside them
(`coordinator.leases`, "Heartbeats": why a coordinator killed between two writes loses nothing
that matters, and how the copy stays exact: this module tells it of every lease change). A
heartbeat claims only while the worker has a free process and a task may
be claimable: after a claim found none, claims are skipped until something can have made one
claimable (`_claimable_may_exist`). On SQLite the WAL is checkpointed by a thread of its own
(`coordinator.db.WalCheckpointer`), not by the request whose commit fills it.

Transport security: with `keys_dir` (`--keys DIR`) the ROUTER is a CURVE server, and
`coordinator.keys.Authenticator` admits exactly the client keys in DIR/authorized/, logging each
refusal with the peer's address. Handshakes that fail before a key is even checked (a client with
another coordinator's server key, or one speaking plaintext) are logged from a socket monitor;
libzmq does not tell a monitor the peer's address, so those lines name the local endpoint only.
Plaintext needs `insecure` (`--insecure`) and a loopback `bind`; anything else is refused at
construction, before the database is touched.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
import threading
import time
from typing import Any, Callable

import msgpack
import zmq
from sqlalchemy import Engine, bindparam, create_engine, delete, event, func, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session
from zmq.utils.monitor import recv_monitor_message

from coordinator import jobs, keys, leases
from coordinator.db import init_db, make_engine, session_factory, start_wal_checkpointer
from coordinator.models import (
    Checkpoint,
    Evaluation,
    ExploitabilityResult,
    Job,
    JobDependency,
    JobKind,
    Policy,
    Task,
    TaskKind,
    TaskState,
)
from coordinator.protocol import (
    DEFAULT_PORT,
    HEARTBEAT_INTERVAL_S,
    MAX_FRAME_BYTES,
    MAX_HEADER_BYTES,
    Cancel,
    CheckpointData,
    CheckpointRequest,
    CheckpointUpload,
    Disconnect,
    Error,
    Heartbeat,
    Message,
    MetricsReport,
    ProtocolError,
    Query,
    Ready,
    Reply,
    RolloutOffer,
    Submit,
    TaskDone,
    TaskFailed,
    decode,
    encode,
    is_loopback_endpoint,
)
from coordinator.store import BlobNotFoundError, BlobStore, CorruptBlobError, HashMismatchError, InvalidHashError

log = logging.getLogger(__name__)

DEFAULT_BIND = f"tcp://127.0.0.1:{DEFAULT_PORT}"
REAP_INTERVAL_S = 1.0
"""seconds between reaper passes"""
HEARTBEAT_FLUSH_INTERVAL_S = 1.0
"""seconds between writes of the heartbeats received to the database"""
MAX_QUERY_ROWS = 10_000
"""the most rows a Query returns; the reply says `truncated` when there were more"""
MAX_QUERY_REPLY_BYTES = MAX_HEADER_BYTES // 2
"""packed size of the rows at which a Query reply is cut short: the reply travels in the header frame"""
QUERY_TIMEOUT_S = 10.0
"""a query running longer is interrupted: the loop answers everyone, one request at a time"""

_FIRST_KEYWORD = re.compile(r"\s*(?:(?:--[^\n]*(?:\n|$)|/\*.*?\*/)\s*)*([A-Za-z]+)", re.DOTALL)


@dataclasses.dataclass
class _Offer:
    """A learner's `RolloutOffer` and the workers running a helper for it."""

    message: RolloutOffer
    learner: str
    """the worker whose task made the offer: it gets no helper of its own learner"""
    helpers: dict[str, float]
    """worker id -> when it last said it runs a helper for this offer (or was given one)"""

    def live_helpers(self, now: float, timeout_s: float) -> int:
        """How many helpers run, forgetting those of workers silent for `timeout_s` (lost ones)."""
        for worker_id, seen in list(self.helpers.items()):
            if now - seen > timeout_s:
                del self.helpers[worker_id]
        return len(self.helpers)


class Coordinator:
    """The coordinator's request handling over one database and one checkpoint store."""

    def __init__(self, db_url: str, store_dir: str, bind: str = DEFAULT_BIND,
                 heartbeat_timeout_s: float = leases.HEARTBEAT_TIMEOUT_S,
                 heartbeat_interval_s: float = HEARTBEAT_INTERVAL_S, clock: Callable[[], float] = time.time,
                 keys_dir: str | os.PathLike | None = None, insecure: bool = False):
        self.keys_dir = keys_dir
        self._server_keypair = _check_transport(bind, keys_dir, insecure)
        if heartbeat_timeout_s <= heartbeat_interval_s:
            raise ValueError(f"the heartbeat timeout ({heartbeat_timeout_s:g} s) must exceed the heartbeat "
                             f"interval ({heartbeat_interval_s:g} s)")
        self.bind = bind
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.heartbeat_interval_s = heartbeat_interval_s
        # A lease lasts as long as a worker may stay silent: renewed by every heartbeat.
        self.lease_s = heartbeat_timeout_s
        self.clock = clock
        self.engine = make_engine(db_url)
        self._checkpointer = start_wal_checkpointer(self.engine)
        init_db(self.engine)
        self.sessions = session_factory(self.engine)
        self.store = BlobStore(store_dir)
        self._query_engine = _read_only_engine(self.engine)
        self.heartbeats = leases.Heartbeats()
        self._next_heartbeat_flush = clock() + HEARTBEAT_FLUSH_INTERVAL_S
        # False only from a claim that found nothing claimable until a change that can make a task
        # claimable: a submit (new tasks), a completion (a dependency succeeded, a policy's lease
        # ended), a retryable failure or a reap (requeued tasks). This coordinator is the
        # database's only writer, so nothing else changes the queue.
        self._claimable_may_exist = True
        self._offers: dict[tuple[int, int], _Offer] = {}
        """(task_id, lease_epoch) of a learner -> its RolloutOffer and the workers helping it"""
        self._handlers: dict[type, Callable[[Any], Message | None]] = {
            Ready: self._ready, Heartbeat: self._heartbeat, Disconnect: self._disconnect,
            MetricsReport: self._metrics, CheckpointUpload: self._checkpoint_upload,
            CheckpointRequest: self._checkpoint_request, TaskDone: self._task_done, TaskFailed: self._task_failed,
            Submit: self._submit, Cancel: self._cancel, Query: self._query, RolloutOffer: self._rollout_offer,
        }

    def close(self) -> None:
        """Write the heartbeats still in memory, then let go of the database."""
        self.flush_heartbeats()
        if self._checkpointer is not None:
            self._checkpointer.stop()
        self._query_engine.dispose()
        self.engine.dispose()

    # --- the socket loop --------------------------------------------------------------------------

    def serve(self, stop_event: threading.Event | None = None) -> None:
        """Answer requests on `bind` until `stop_event` is set; reap expired leases every second."""
        stop_event = stop_event or threading.Event()
        context = zmq.Context()
        socket = context.socket(zmq.ROUTER)
        # Refused by libzmq before it is buffered: a peer cannot make us hold a huge frame.
        socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
        socket.setsockopt(zmq.LINGER, 0)
        # libzmq reports failed handshakes to a socket monitor only; this loop logs them.
        handshakes = socket.get_monitor_socket(zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
                                               | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)
        handshakes.linger = 0
        authenticator = None
        try:
            authenticator = self._secure(context, socket)
            socket.bind(self.bind)
            log.info("coordinator serving on %s (database %s, store %s, heartbeat timeout %g s)",
                     self.bind, self.engine.url.render_as_string(hide_password=True), self.store.root,
                     self.heartbeat_timeout_s)
            next_reap = self.clock() + self.heartbeat_timeout_s
            poller = zmq.Poller()
            poller.register(socket, zmq.POLLIN)
            poller.register(handshakes, zmq.POLLIN)
            while not stop_event.is_set():
                ready = dict(poller.poll(timeout=100))
                if handshakes in ready:
                    _log_failed_handshake(recv_monitor_message(handshakes), curve=authenticator is not None)
                if socket in ready:
                    # Drain what is waiting, but come back to the reaper and the stop flag.
                    for _ in range(1000):
                        try:
                            frames = socket.recv_multipart(zmq.NOBLOCK, copy=False)
                        except zmq.Again:
                            break
                        self._serve_one(socket, frames)
                self._flush_heartbeats_when_due()
                if self.clock() >= next_reap:
                    self.reap()
                    next_reap = self.clock() + REAP_INTERVAL_S
        finally:
            socket.disable_monitor()
            handshakes.close()
            socket.close(linger=0)
            if authenticator is not None:
                authenticator.stop()
            context.term()
            log.info("coordinator stopped")

    def _secure(self, context: zmq.Context, socket: zmq.Socket) -> keys.Authenticator | None:
        """Make `socket` a CURVE server checked by a running authenticator; None when it serves plaintext."""
        if self._server_keypair is None:
            log.warning("serving PLAINTEXT on %s (--insecure): every local user can submit jobs and join as a "
                        "worker; use --keys DIR on shared machines", self.bind)
            return None
        # Started before the socket binds: without a ZAP handler, libzmq admits every CURVE client.
        authenticator = keys.Authenticator(context, self.keys_dir)
        authenticator.start()
        socket.curve_publickey, socket.curve_secretkey = self._server_keypair
        socket.curve_server = True
        authorized = len(keys.authorized_keys(self.keys_dir))
        log.info("CURVE on: %d client key(s) authorized in %s", authorized,
                 os.path.join(self.keys_dir, keys.AUTHORIZED))
        if not authorized:
            log.warning("no client is authorized yet: `coordinator keys add-client NAME --dir %s` issues a key",
                        self.keys_dir)
        return authenticator

    def _serve_one(self, socket: zmq.Socket, frames: list[zmq.Frame]) -> None:
        # ROUTER prepends the peer's identity; REQ peers (and our DEALER clients) put an empty
        # delimiter before the message, which the reply must carry back.
        identity = frames[0].bytes
        envelope = [b""] if len(frames) > 1 and len(frames[1]) == 0 else []
        body = frames[1 + len(envelope):]
        if not body:
            log.warning("dropped an empty message from peer %s", identity.hex())
            return
        reply = self.handle_frames(body, peer=identity.hex())
        if reply is not None:
            socket.send_multipart([identity, *envelope, *reply], copy=False)

    def handle_frames(self, frames: list, peer: str = "-") -> list | None:
        """Decode, handle and encode one message; an Error for anything malformed. Never raises."""
        try:
            message = decode(frames)
        except ProtocolError as error:
            log.warning("rejected a message from peer %s: %s", peer, error)
            return encode(Error(error.code, error.message))
        reply = self.handle(message)
        if reply is None:
            return None
        try:
            return encode(reply)
        except ProtocolError as error:
            log.error("could not encode the reply to a %s: %s", type(message).__name__, error)
            return encode(Error(error.code, f"the reply could not be encoded: {error.message}"))

    def reap(self) -> list[int]:
        """Requeue (or fail) the tasks of silent workers and expired leases; their ids."""
        with self.sessions() as session:
            reaped = leases.reap_expired(session, self.heartbeats, self.clock(), self.heartbeat_timeout_s)
        if reaped:
            self._claimable_may_exist = True
            self._leases_ended()  # a reaped task out of attempts fails its job, and may end other leases
            log.warning("took back the leases of tasks %s", reaped)
        return reaped

    def flush_heartbeats(self) -> None:
        """Write the heartbeats received since the last write; a database error is logged, and they
        are written with the next."""
        try:
            with self.sessions() as session:
                self.heartbeats.flush(session)
        except SQLAlchemyError:
            log.exception("could not write %d heartbeat rows; trying again at the next write", len(self.heartbeats))

    def _flush_heartbeats_when_due(self) -> None:
        now = self.clock()
        if now >= self._next_heartbeat_flush:
            self.flush_heartbeats()
            self._next_heartbeat_flush = now + HEARTBEAT_FLUSH_INTERVAL_S

    # --- dispatch ---------------------------------------------------------------------------------

    def handle(self, message: Message) -> Message | None:
        """The reply to one decoded message (None for messages that are not answered)."""
        handler = self._handlers.get(type(message))
        if handler is None:
            return Error("unexpected_message", f"the coordinator does not take {type(message).__name__} messages")
        try:
            return handler(message)
        except SQLAlchemyError as error:
            log.exception("database error while handling a %s", type(message).__name__)
            return Error("internal", f"database error: {type(error).__name__}; see the coordinator's log")
        except Exception as error:  # a bug must cost one request, not the service
            log.exception("failed to handle a %s", type(message).__name__)
            return Error("internal", f"{type(error).__name__}: {error}")

    # --- workers ----------------------------------------------------------------------------------

    def _ready(self, msg: Ready) -> Message:
        with self.sessions() as session:
            new = leases.register_worker(session, msg.worker_id, msg.hostname, msg.cores, msg.device, msg.procs,
                                         self.clock())
        self.heartbeats.registered(msg.worker_id, msg.procs, new)
        log.info("worker %s registered (%s, %d procs, %s)", msg.worker_id, msg.hostname, msg.procs, msg.device)
        return Reply(True, {"heartbeat_interval_s": self.heartbeat_interval_s,
                            "heartbeat_timeout_s": self.heartbeat_timeout_s, "lease_s": self.lease_s})

    def _heartbeat(self, msg: Heartbeat) -> Message:
        now = self.clock()
        with self.sessions() as session:
            try:
                outcome = self.heartbeats.record(session, msg.worker_id, msg.leases, now, self.lease_s)
            except leases.UnknownWorker:
                return _unknown_worker(msg.worker_id)
            helping = [tuple(lease) for lease in msg.rollouts]
            # A helper's proc is free for a task: helpers give way (module docstring: rollout helpers).
            claims = outcome.free_procs if self._claimable_may_exist else 0
            assigned = self._claim(session, msg.worker_id, claims, now) if claims else []
            room = outcome.free_procs - len(assigned) - len(helping)
            stale_helpers = self._helpers_to_stop(session, msg.worker_id, helping, max(0, -room), now)
        body: dict[str, Any] = {"stale": [[task_id, epoch] for task_id, epoch in outcome.stale], "tasks": assigned}
        if self._offers or helping:
            body["stale_rollouts"] = [list(lease) for lease in stale_helpers]
            body["rollouts"] = self._place_helpers(msg.worker_id, helping, room, now)
        return Reply(True, body)

    def _helpers_to_stop(self, session: Session, worker_id: str, helping: list[tuple[int, int]],
                         give_way: int, now: float) -> list[tuple[int, int]]:
        """The helpers `worker_id` runs that must stop: their learner's lease ended, or `give_way` of
        them for the tasks just claimed. Also brings each offer's count of helpers up to date."""
        stop = []
        for lease in helping:
            offer = self._offers.get(lease)
            if offer is None:
                # Unknown after a restart until the learner's next offer: stale only if its lease ended.
                if self._held(session, *lease) is None:
                    stop.append(lease)
            elif give_way > 0:
                give_way -= 1
                offer.helpers.pop(worker_id, None)
                stop.append(lease)
            else:
                offer.helpers[worker_id] = now
        for lease, offer in self._offers.items():
            if lease not in helping:
                offer.helpers.pop(worker_id, None)  # its helper ended (or never started)
        return stop

    def _place_helpers(self, worker_id: str, helping: list[tuple[int, int]], room: int,
                       now: float) -> list[dict[str, Any]]:
        """Helpers for the offers still short of them, in `room` free procs of `worker_id`: one per offer."""
        placed = []
        for lease, offer in self._offers.items():
            if room <= 0:
                break
            if (offer.learner == worker_id or lease in helping or worker_id in offer.helpers
                    or offer.live_helpers(now, self.heartbeat_timeout_s) >= offer.message.helpers):
                continue
            offer.helpers[worker_id] = now
            room -= 1
            message = offer.message
            placed.append({"task_id": message.task_id, "lease_epoch": message.lease_epoch,
                           "endpoint": message.endpoint, "server_key": message.server_key,
                           "client_public": message.client_public, "client_secret": message.client_secret})
            log.info("rollout helper for task %d (lease %d) placed on %s (%d of %d)", message.task_id,
                     message.lease_epoch, worker_id, len(offer.helpers), message.helpers)
        return placed

    def _claim(self, session: Session, worker_id: str, count: int, now: float) -> list[dict[str, Any]]:
        """Lease up to `count` tasks to `worker_id`, in one transaction; their TaskAssigned bodies."""
        assigned, unstartable = [], False
        with session.begin():
            for _ in range(count):
                task = leases.claim_task(session, worker_id, now, self.lease_s)
                if task is None:
                    self._claimable_may_exist = False
                    break
                assignment = self._assignment(session, task)
                if assignment is None:
                    unstartable = True
                    continue
                assigned.append(assignment)
                log.info("task %d (job %d) leased to %s under epoch %d", assignment["task_id"],
                         assignment["job_id"], worker_id, assignment["lease_epoch"])
        for assignment in assigned:
            self.heartbeats.claimed(worker_id, (assignment["task_id"], assignment["lease_epoch"]))
        if unstartable:  # failed for good, with its job: other leases may have ended with it
            self._leases_ended()
        return assigned

    def _assignment(self, session: Session, task: leases.ClaimedTask) -> dict[str, Any] | None:
        """The TaskAssigned body of a claimed task, its spec completed; None if it cannot run (then failed).
        Runs in the claim's transaction."""
        task_id, epoch, job_id, kind = task.id, task.lease_epoch, task.job_id, task.kind
        spec = dict(task.spec)
        superseded: dict[str, int] = {}
        problem = None
        refs = task.job_spec.get("refs", {})
        try:
            if kind == TaskKind.EVALUATE:
                spec["a_sha256"] = _checkpoint_of(session, refs["a"])
                spec["b_sha256"] = _checkpoint_of(session, refs["b"])
            else:
                if "victim" in refs:
                    spec["victim_sha256"] = _checkpoint_of(session, refs["victim"])
                spec["resume"], superseded = _resume_point(session, job_id)
        except LookupError as error:
            problem = str(error.args[0])
        if problem is not None:
            # Retrying cannot make a checkpoint appear: the task fails for good, and its job with it.
            leases.fail_task(session, task_id, epoch, problem, retryable=False, now=self.clock())
            log.error("task %d of job %d cannot start: %s", task_id, job_id, problem)
            return None
        if epoch > 1:
            # A successor of a lost learner redoes the iterations after its resume point: their rows
            # are superseded now, so that curves and progress never count them twice.
            for policy_id in superseded or _job_policy_ids(session, job_id):
                leases.delete_metrics_after(session, policy_id, superseded.get(policy_id, 0))
        return {"task_id": task_id, "lease_epoch": epoch, "job_id": job_id, "kind": str(kind), "spec": spec}

    def _lease_ended(self, lease: tuple[int, int]) -> None:
        """`lease` is held no more (its end committed)."""
        self.heartbeats.ended(lease)
        self._offers.pop(lease, None)

    def _leases_ended(self) -> None:
        """Leases may have ended that the caller cannot name (a job failed or was cancelled)."""
        self.heartbeats.forget()
        self._drop_offers_not_held()

    def _drop_offers_not_held(self) -> None:
        if not self._offers:
            return
        with self.sessions() as session, session.begin():
            held = set(map(tuple, session.execute(
                select(Task.id, Task.lease_epoch).where(Task.id.in_([task_id for task_id, _ in self._offers]),
                                                        Task.state == TaskState.LEASED))))
        for lease in set(self._offers) - held:
            del self._offers[lease]

    def _rollout_offer(self, msg: RolloutOffer) -> Message:
        if not 0 <= msg.helpers <= jobs.MAX_ROLLOUT_HELPERS:
            return Error("bad_offer", f"helpers must be 0 to {jobs.MAX_ROLLOUT_HELPERS}, got {msg.helpers}")
        with self.sessions() as session:
            task = self._held(session, msg.task_id, msg.lease_epoch)
            if task is None:
                return _stale(msg.task_id, msg.lease_epoch)
            learner = task.lease_owner
        lease = (msg.task_id, msg.lease_epoch)
        known = self._offers.get(lease)
        if known is None:
            log.info("task %d (lease %d) offers %d rollout helper place(s) at %s", msg.task_id, msg.lease_epoch,
                     msg.helpers, msg.endpoint)
        self._offers[lease] = _Offer(msg, learner, known.helpers if known else {})
        return Reply(True, {"helpers": len(self._offers[lease].helpers)})

    def _disconnect(self, msg: Disconnect) -> None:
        log.info("a peer disconnected: %s", msg.reason)
        return None

    # --- results under a lease --------------------------------------------------------------------

    def _held(self, session: Session, task_id: int, lease_epoch: int) -> Task | None:
        """The task if (task_id, lease_epoch) is its current lease. `leases` checks again when it writes;
        this check is what tells a stale lease apart from a result that changed nothing."""
        with session.begin():
            return session.scalars(select(Task).where(Task.id == task_id, Task.lease_epoch == lease_epoch,
                                                      Task.state == TaskState.LEASED)).one_or_none()

    def _metrics(self, msg: MetricsReport) -> Message:
        with self.sessions() as session:
            task = self._held(session, msg.task_id, msg.lease_epoch)
            if task is None:
                return _stale(msg.task_id, msg.lease_epoch)
            records = []
            for record in msg.records:
                if not isinstance(record.get("policy_id"), str):
                    return Error("bad_record", f"metrics record without a str policy_id: {str(record)[:200]}")
                records.append({**record, "policy_id": jobs.policy_ref(task.job_id, record["policy_id"])})
            try:
                written = leases.record_metrics(session, msg.task_id, msg.lease_epoch, records, self.clock())
            except ValueError as error:
                return Error("bad_record", str(error)[:1000])
        return Reply(True, {"written": written})

    def _checkpoint_upload(self, msg: CheckpointUpload) -> Message:
        meta = msg.metadata
        fields = {"policy_id": str, "timesteps": int, "iteration": int}
        wrong = [name for name, kind in fields.items() if type(meta.get(name)) is not kind]
        if wrong:
            return Error("bad_checkpoint", f"checkpoint metadata needs {', '.join(wrong)} "
                                           f"(policy_id: str, timesteps: int, iteration: int)")
        with self.sessions() as session:
            task = self._held(session, msg.task_id, msg.lease_epoch)
            if task is None:
                return _stale(msg.task_id, msg.lease_epoch)
            policy_id = jobs.policy_ref(task.job_id, meta["policy_id"])
            try:
                self.store.verify_put(msg.sha256, msg.blob)
            except InvalidHashError as error:
                return Error("bad_hash", str(error))
            except HashMismatchError as error:
                log.warning("task %d: %s", msg.task_id, error)
                return Error("hash_mismatch", str(error))
            try:
                recorded = leases.record_checkpoint(
                    session, msg.task_id, msg.lease_epoch, sha256=msg.sha256, policy_id=policy_id,
                    timesteps=meta["timesteps"], iteration=meta["iteration"], size_bytes=len(msg.blob),
                    metadata=meta, now=self.clock())
            except ValueError as error:
                return Error("bad_checkpoint", str(error))
            if not recorded:
                if self._held(session, msg.task_id, msg.lease_epoch) is None:
                    return _stale(msg.task_id, msg.lease_epoch)
                return Error("checkpoint_conflict", f"policy {policy_id} already has another checkpoint at "
                                                    f"{meta['timesteps']} timesteps; this one was not recorded")
        return Reply(True, {"recorded": msg.sha256})

    def _checkpoint_request(self, msg: CheckpointRequest) -> Message:
        try:
            return CheckpointData(msg.sha256, self.store.get(msg.sha256))
        except InvalidHashError as error:
            return Error("bad_hash", str(error))
        except BlobNotFoundError as error:
            return Error("not_found", str(error))
        except CorruptBlobError as error:
            log.error("%s", error)
            return Error("corrupt_checkpoint", str(error))

    def _task_done(self, msg: TaskDone) -> Message:
        now = self.clock()
        with self.sessions() as session:
            try:
                # One transaction: an attack's or evaluation's result row is recorded exactly when
                # its task succeeds (rows are keyed by their job, so a re-run's replaces the first).
                # A stale lease writes nothing; a result that cannot be recorded rolls all back.
                with session.begin():
                    done = leases.complete_task(session, msg.task_id, msg.lease_epoch, msg.result, now)
                    if done is None:
                        return _stale(msg.task_id, msg.lease_epoch)
                    if done.job_kind == JobKind.ATTACK:
                        _write_exploitability(session, session.get(Job, done.job_id), msg.result, now)
                    elif done.job_kind == JobKind.EVALUATE:
                        _write_evaluation(session, session.get(Job, done.job_id), msg.result, now)
            except (LookupError, ValueError) as error:
                return Error("bad_result", str(error.args[0]))
        self._lease_ended((msg.task_id, msg.lease_epoch))
        self._claimable_may_exist = True
        log.info("task %d of job %d done; job %s", msg.task_id, done.job_id, done.job_state)
        return Reply(True, {"job_state": str(done.job_state)})

    def _task_failed(self, msg: TaskFailed) -> Message:
        with self.sessions() as session:
            state = leases.fail_task(session, msg.task_id, msg.lease_epoch, msg.error, msg.retryable, self.clock())
        if state is None:
            return _stale(msg.task_id, msg.lease_epoch)
        if state == TaskState.QUEUED:
            self._lease_ended((msg.task_id, msg.lease_epoch))
            self._claimable_may_exist = True
        else:  # failed for good, with its job: other leases may have ended with it
            self._leases_ended()
        log.warning("task %d failed (%s, now %s): %s", msg.task_id,
                    "retryable" if msg.retryable else "not retryable", state, msg.error[:500])
        return Reply(True, {"state": str(state)})

    # --- clients ----------------------------------------------------------------------------------

    def _submit(self, msg: Submit) -> Message:
        with self.sessions() as session:
            with session.begin():
                spec, errors = jobs.validate_spec(msg.spec, _SessionLookup(session))
                if errors:
                    return Error("invalid_spec", "; ".join(errors))
                job_id, children = self._create_job(session, spec, parent_id=None)
        self._claimable_may_exist = True
        log.info("job %d (%s) submitted%s", job_id, spec["kind"], f" with children {children}" if children else "")
        return Reply(True, {"job_id": job_id, "children": children})

    def _create_job(self, session: Session, spec: dict[str, Any], parent_id: int | None) -> tuple[int, list[int]]:
        """Add a validated job, its policies, task, dependencies and (an experiment) children; (id, child ids)."""
        job = Job(kind=JobKind(spec["kind"]), name=spec.get("name"), spec=spec, parent_id=parent_id,
                  timesteps_total=spec.get("timesteps"), created_at=self.clock())
        session.add(job)
        session.flush()
        session.add_all(Policy(id=jobs.policy_ref(job.id, role), job_id=job.id, role=role, side=side,
                               seed=spec["seed"], env=spec["env"]) for role, side in jobs.job_policies(spec))
        waits = {ref["wait_for"] for ref in spec.get("refs", {}).values() if ref["wait_for"] is not None}
        session.add_all(JobDependency(job_id=job.id, depends_on_job_id=other) for other in sorted(waits))
        session.flush()
        if spec["kind"] in jobs.TRAINING_KINDS:
            session.add(Task(job_id=job.id, kind=TaskKind.TRAIN, spec=jobs.train_task_spec(spec),
                             created_at=self.clock()))
        elif spec["kind"] == "evaluate":
            session.add(Task(job_id=job.id, kind=TaskKind.EVALUATE, spec=jobs.evaluate_task_spec(spec),
                             created_at=self.clock()))
        children: list[int] = []
        if spec["kind"] == "experiment":
            for child in jobs.expand_experiment(spec):
                child_spec = dict(child.spec)
                if child.victim_of is not None:
                    victim_job = children[child.victim_of]
                    child_spec["victim"] = jobs.policy_ref(victim_job, child.victim_role)
                    child_spec["refs"] = {"victim": {"policy_id": child_spec["victim"], "sha256": None,
                                                     "wait_for": victim_job}}
                children.append(self._create_job(session, child_spec, parent_id=job.id)[0])
        return job.id, children

    def _cancel(self, msg: Cancel) -> Message:
        with self.sessions() as session:
            with session.begin():
                exists = session.get(Job, msg.job_id) is not None
            if not exists:
                return Error("not_found", f"job {msg.job_id} does not exist")
            cancelled = leases.cancel_job(session, msg.job_id, self.clock())
            if cancelled:
                self._leases_ended()  # the leases of its tasks, and of its children's
            with session.begin():
                state = session.get(Job, msg.job_id, populate_existing=True).state
        if cancelled:
            log.info("job %d cancelled", msg.job_id)
        return Reply(True, {"cancelled": cancelled, "state": str(state)})

    def _query(self, msg: Query) -> Message:
        keyword = _FIRST_KEYWORD.match(msg.sql)
        if keyword is None or keyword[1].lower() not in ("select", "with"):
            return Error("bad_query", "only a single SELECT (or WITH ... SELECT) statement may be run")
        try:
            with self._query_engine.connect() as conn:
                if conn.dialect.name == "sqlite":
                    deadline = time.monotonic() + QUERY_TIMEOUT_S
                    conn.connection.dbapi_connection.set_progress_handler(
                        lambda: int(time.monotonic() > deadline), 10_000)
                else:
                    conn.exec_driver_sql("SET TRANSACTION READ ONLY")
                    conn.exec_driver_sql(f"SET LOCAL statement_timeout = {int(QUERY_TIMEOUT_S * 1000)}")
                result = conn.exec_driver_sql(msg.sql)
                if not result.returns_rows:
                    return Error("bad_query", "the statement returns no rows")
                columns = list(result.keys())
                rows, size, truncated = [], 0, False
                for row in result:
                    values = [_json_value(v) for v in row]
                    size += len(msgpack.packb(values, use_bin_type=True))
                    if len(rows) == MAX_QUERY_ROWS or size > MAX_QUERY_REPLY_BYTES:
                        truncated = True
                        break
                    rows.append(values)
                conn.rollback()
        except SQLAlchemyError as error:
            detail = getattr(error, "orig", None) or error
            return Error("bad_query", str(detail).strip().splitlines()[0][:1000])
        body: dict[str, Any] = {"columns": columns, "rows": rows, "truncated": truncated}
        if truncated:
            body["note"] = (f"only the first {len(rows)} rows are returned (at most {MAX_QUERY_ROWS} rows and "
                            f"{MAX_QUERY_REPLY_BYTES} bytes); narrow the query or read the database directly")
        return Reply(True, body)


# --- transport security ------------------------------------------------------------------------------


def _check_transport(bind: str, keys_dir: str | os.PathLike | None, insecure: bool) -> tuple[bytes, bytes] | None:
    """The server keypair to serve CURVE with, or None for plaintext where that is allowed; ValueError otherwise."""
    if keys_dir is not None:
        if insecure:
            raise ValueError("give either --keys (CURVE) or --insecure (plaintext), not both")
        return keys.load_server_keypair(keys_dir)
    if not insecure:
        raise ValueError("no CURVE keys: create them with `coordinator keys init` and `coordinator keys add-client "
                         "NAME`, then serve with --keys DIR; or, on a loopback address only, give --insecure to "
                         "serve plaintext")
    if not is_loopback_endpoint(bind):
        raise ValueError(f"plaintext (--insecure) is only served on loopback (127.0.0.0/8, ::1, localhost, ipc://), "
                         f"not on {bind}: serve with --keys DIR (`coordinator keys init` creates them)")
    return None


def _log_failed_handshake(event: dict[str, Any], curve: bool) -> None:
    """Log a handshake that failed before any key was checked (refused keys are the authenticator's to log)."""
    endpoint = event["endpoint"].decode(errors="replace")
    if event["event"] == zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL:
        # A peer that hung up mid-handshake: a port scanner or a TCP health check, nothing refused.
        log.debug("a connection to %s closed during the handshake (%s)", endpoint, os.strerror(event["value"]))
        return
    if event["value"] == zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH:
        why = ("it speaks plaintext; it needs --server-key and --client-key" if curve else
               "it offers CURVE keys, and this coordinator serves plaintext (--insecure)")
    elif event["value"] == zmq.PROTOCOL_ERROR_ZMTP_CRYPTOGRAPHIC:
        why = "its --server-key is not this coordinator's server.key"
    else:
        why = f"libzmq protocol error {event['value']:#x}"
    log.warning("refused a connection to %s in the handshake: %s", endpoint, why)


# --- helpers of the handlers ------------------------------------------------------------------------

# The statements of the claim path, built once (`coordinator.leases`, "Statements").
_job_policies = select(Policy.id).where(Policy.job_id == bindparam("job_id"))
_RESUME_TIMESTEPS = (
    select(Checkpoint.timesteps)
    .where(Checkpoint.policy_id.in_(_job_policies))
    .group_by(Checkpoint.timesteps)
    .having(func.count(func.distinct(Checkpoint.policy_id))
            == select(func.count()).select_from(Policy).where(Policy.job_id == bindparam("job_id")).scalar_subquery())
    .order_by(Checkpoint.timesteps.desc())
    .limit(1)
)
_RESUME_CHECKPOINTS = (
    select(Checkpoint.policy_id, Checkpoint.sha256, Checkpoint.iteration)
    .where(Checkpoint.policy_id.in_(_job_policies), Checkpoint.timesteps == bindparam("timesteps"))
)


class _SessionLookup:
    """`jobs.Lookup` on a session (inside the Submit transaction, so validation and writes agree)."""

    def __init__(self, session: Session):
        self.session = session

    def job(self, job_id: int) -> jobs.JobInfo | None:
        job = self.session.get(Job, job_id)
        if job is None:
            return None
        roles = self.session.scalars(select(Policy.role).where(Policy.job_id == job_id).order_by(Policy.id)).all()
        return jobs.JobInfo(kind=str(job.kind), state=str(job.state), policies=tuple(roles))

    def policy(self, policy_id: str) -> jobs.PolicyInfo | None:
        policy = self.session.get(Policy, policy_id)
        return None if policy is None else jobs.PolicyInfo(job_id=policy.job_id, side=policy.side, env=policy.env)

    def checkpoint_policy(self, sha256: str) -> str | None:
        return self.session.scalar(select(Checkpoint.policy_id).where(Checkpoint.sha256 == sha256))


def _checkpoint_of(session: Session, ref: dict[str, Any]) -> str:
    """The checkpoint a resolved reference stands for now: its fixed hash, or its policy's latest."""
    if ref["sha256"] is not None:
        return ref["sha256"]
    latest = session.scalar(select(Policy.latest_checkpoint).where(Policy.id == ref["policy_id"]))
    if latest is None:
        raise LookupError(f"policy {ref['policy_id']} has no checkpoint to use")
    return latest


def _job_policy_ids(session: Session, job_id: int) -> list[str]:
    return list(session.scalars(select(Policy.id).where(Policy.job_id == job_id)).all())


def _resume_point(session: Session, job_id: int) -> tuple[dict[str, str] | None, dict[str, int]]:
    """({procedure policy id: sha256}, {policy id: iteration}) of the newest timesteps at which every
    policy of the job has a checkpoint; (None, {}) when there is no such set."""
    conn = session.connection()
    timesteps = conn.scalar(_RESUME_TIMESTEPS, {"job_id": job_id})
    if timesteps is None:
        return None, {}
    rows = conn.execute(_RESUME_CHECKPOINTS, {"job_id": job_id, "timesteps": timesteps}).all()
    return ({policy_id.split(":", 1)[1]: sha256 for policy_id, sha256, _ in rows},
            {policy_id: iteration for policy_id, _, iteration in rows})


def _number(result: dict[str, Any], key: str) -> float:
    value = result.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"result.{key} must be a finite number, got {value!r}")
    return float(value)


def _write_exploitability(session: Session, job: Job, result: dict[str, Any], now: float) -> None:
    """The attack's exploitability_results row (replacing one written before for the same job)."""
    threshold = _number(result, "threshold")
    steps = result.get("timesteps_to_exploit")
    if steps is not None and (type(steps) is not int or steps < 0):
        raise ValueError(f"result.timesteps_to_exploit must be null or an integer >= 0, got {steps!r}")
    ref = job.spec["refs"]["victim"]
    victim = session.get(Policy, ref["policy_id"])
    victim_job = session.get(Job, victim.job_id)
    row = session.get(ExploitabilityResult, job.id) or ExploitabilityResult(attack_job_id=job.id)
    row.victim_job_id, row.victim_policy_id = victim_job.id, victim.id
    row.victim_checkpoint = _checkpoint_of(session, ref)
    row.victim_kind = victim_job.kind
    row.population_size = victim_job.spec.get("opponents") if victim_job.kind == JobKind.PBRL else None
    row.side, row.adversary_policy_id = job.spec["side"], jobs.policy_ref(job.id, "adversary")
    row.adversary_seed, row.threshold, row.timesteps_to_exploit = job.spec["seed"], threshold, steps
    row.attack_timesteps, row.created_at = job.spec["timesteps"], now
    session.add(row)


def _write_evaluation(session: Session, job: Job, result: dict[str, Any], now: float) -> None:
    """The evaluate job's evaluations row (replacing one written before for the same job)."""
    episodes = result.get("episodes")
    if type(episodes) is not int or episodes <= 0:
        raise ValueError(f"result.episodes must be an integer > 0, got {episodes!r}")
    a_mean, b_mean = _number(result, "a_return_mean"), _number(result, "b_return_mean")
    session.execute(delete(Evaluation).where(Evaluation.job_id == job.id))
    session.add(Evaluation(job_id=job.id, a_ref=job.spec["a"], b_ref=job.spec["b"], episodes=episodes,
                           a_return_mean=a_mean, b_return_mean=b_mean, created_at=now))


def _json_value(value: Any) -> Any:
    """A database value as JSON-like data for the reply (blobs as hex, decimals and dates as text)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (bytes, memoryview)):
        return bytes(value).hex()
    return str(value)


def _unknown_worker(worker_id: str) -> Error:
    return Error("unknown_worker", f"worker {worker_id!r} is not registered here; send Ready first")


def _stale(task_id: int, lease_epoch: int) -> Error:
    # Late results of a lost lease are expected after a network cut; operators want to see them refused.
    log.warning("task %d: refused a result under lease %d, which is no longer held", task_id, lease_epoch)
    return Error("stale_lease", f"task {task_id} is not leased under epoch {lease_epoch} (expired, re-leased, "
                                "cancelled or finished); nothing was recorded")


# SQLite actions a query may perform: reading and calling functions. Everything else (writes,
# PRAGMA, ATTACH, transactions, DDL) is refused by the connection itself, whatever the text says.
_SQLITE_READ_ACTIONS = frozenset({21, 20, 31, 33})  # SQLITE_SELECT, SQLITE_READ, SQLITE_FUNCTION, SQLITE_RECURSIVE


def _read_only_engine(engine: Engine) -> Engine:
    """A second engine on the same database whose connections cannot write (for `Query`)."""
    url = engine.url
    if url.get_backend_name() != "sqlite":
        # PostgreSQL: every query runs in a transaction opened with SET TRANSACTION READ ONLY.
        return create_engine(url, pool_pre_ping=True)
    readonly = create_engine(url)

    @event.listens_for(readonly, "connect")
    def on_connect(dbapi_connection, connection_record):
        # Autocommit: a query never holds a transaction (or the WAL snapshot) open after it ran.
        dbapi_connection.isolation_level = None
        dbapi_connection.execute("PRAGMA query_only = ON")
        dbapi_connection.execute(f"PRAGMA busy_timeout = {int(QUERY_TIMEOUT_S * 1000)}")
        dbapi_connection.set_authorizer(
            lambda action, *args: 0 if action in _SQLITE_READ_ACTIONS else 1)  # SQLITE_OK / SQLITE_DENY

    return readonly
