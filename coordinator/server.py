"""`coordinator serve`: the ROUTER loop that answers workers and `pbrl` clients.

Owns the socket loop (`Coordinator.serve`), the dispatch of decoded messages to their handlers
(`Coordinator.handle`: message in, reply out, no sockets, so tests drive it directly), the
checks of who may send what before any handler runs, the periodic reaper, and the writes of the
heartbeats kept in memory. The loop's parts live with their concern:

- `coordinator.fairness`: the turn of each request, Submit and Cancel after the rest;
- `coordinator.batches`: the requests that wait together, answered in one transaction;
- `coordinator.replies`: replies made safe, and those sent once work handed off the loop is done;
- `coordinator.flow`: the blob thread, and the checkpoint bytes in flight per connection;
- `coordinator.curve`: CURVE or plaintext on the socket, and who sent each message.

And the handlers:

- `coordinator.scheduler`: Ready, Heartbeat and RolloutOffer: claims, resume points, rollout helpers;
- `coordinator.results`: what a task sends under its lease (metrics, checkpoints, TaskDone, TaskFailed)
  and the checkpoints it fetches;
- `coordinator.phases`: VersionRequest, the barrier between the phases of a spread job's learners;
- `coordinator.submissions`: Submit and Cancel;
- `coordinator.queries`: the read-only SQL of Query.

State transitions and fenced result writes are `coordinator.leases`'s, spec checks
`contract.jobs`'s, blobs `contract.store`'s, frames `contract.protocol`'s: these modules
only sequence them. Imports zmq, sqlalchemy and the coordinator's own modules; never torch or
`envs` directly (it schedules by ids and specs).

Message flow (every request gets exactly one reply; the loop never waits on a peer)
------------------------------------------------------------------------------------
Ready, Heartbeat, RolloutOffer                        coordinator.scheduler
MetricsReport, CheckpointUpload, CheckpointRequest,
TaskDone, TaskFailed                                  coordinator.results
VersionRequest     held until the version is recorded  coordinator.phases
Submit, Cancel                                        coordinator.submissions
Query                                                 coordinator.queries
Disconnect         logged, not answered
anything else      Error unexpected_message; a handler's database error or bug: Error internal
                   (logged, and the loop serves on); a message that cannot be decoded: Error with
                   the `ProtocolError`'s code

Order: each turn of the loop answers what is waiting (`Coordinator._drain`), Submit and Cancel
last (`coordinator.fairness`); each peer's replies keep the order of its requests, except the
replies that come later (below): a client that sends on before one came may have its later
requests answered first. Every pbrl client waits for each reply before it sends on (a task
process's CheckpointUpload, then its TaskDone: the TaskDone finds the checkpoint recorded).

Off the loop: a Query runs on the query threads (`coordinator.queries`), a checkpoint's blob is
written or read on the blob thread (`coordinator.flow`), and the loop sends the reply once the work
is done (`coordinator.replies`); a VersionRequest is held until its version is recorded
(`coordinator.phases`). The database stays the loop's: every transaction of its engine is BEGIN
IMMEDIATE, so a thread that recorded would take SQLite's one write lock, at a lower priority, while
the loop waited for it. A caller of `handle` (tests, tools) gets every reply from it, the same
steps run in a row.

Batches: a Ready, Heartbeat or TaskDone that finds others waiting behind it opens a batch, answered
in one transaction whose replies leave once it commits (`coordinator.batches`).

Envelope: a DEALER peer (`contract.client`) sends the protocol's frames alone; a REQ peer puts
an empty delimiter frame first, which the reply carries back.

At construction, `--db` and `--store` are checked before anything is created, then the schema is
checked (and migrated by the rule of `coordinator.db.check_schema`) and the database's
`coordinator_lock` row taken, in one transaction (`coordinator.db`: a second coordinator on the same
database is refused). `close` releases the row; a coordinator whose row was taken over stops its
loop with `coordinator.db.LockLost`.

After a start, the reaper waits one heartbeat timeout before its first pass, so that the workers of
a restarted coordinator can reconnect and renew their leases before silence counts against them.

The heartbeat path, the most frequent request, runs no SQL unless it claims
(`coordinator.scheduler`): heartbeats are kept in memory and written together about once a
second (`HEARTBEAT_FLUSH_INTERVAL_S`), and by the reaper before each pass (`coordinator.leases`,
"Heartbeats": why a coordinator killed between two writes loses nothing that matters). On SQLite
the WAL is checkpointed by a thread of its own (`coordinator.db.WalCheckpointer`), not by the
request whose commit fills it.

Permissions: `handle` is given the `access.Peer` that sent each message (`coordinator.curve`), and
refuses a message its permission may not send (`access.forbidden`: Error forbidden) and a result
under another key's lease (`Scheduler.check_lease`: Error not_your_lease) before any handler runs,
logging both at WARNING. Callers of `handle` that give no peer are `access.LOCAL`: allowed
everything.
"""

from __future__ import annotations

import functools
import logging
import os
import sys
import threading
import time
from typing import Any, Callable

import zmq
from sqlalchemy.exc import SQLAlchemyError

from contract.protocol import (
    DEFAULT_PORT,
    HEARTBEAT_INTERVAL_S,
    MAX_FRAME_BYTES,
    Cancel,
    MAX_REQUEST_HEADER_BYTES,
    CheckpointData,
    CheckpointRequest,
    CheckpointUpload,
    Disconnect,
    Error,
    ErrorCode,
    Heartbeat,
    Message,
    MetricsReport,
    ProtocolError,
    Query,
    Ready,
    RolloutOffer,
    Submit,
    TaskDone,
    TaskFailed,
    VersionRequest,
    decode,
    encode,
)
from contract.store import DEFAULT_STORE_QUOTA_BYTES, BlobStore, InvalidHashError
from coordinator import access, leases
from coordinator.batches import MAX_BATCH_MESSAGES, MAX_BATCH_S, Batches
from coordinator.curve import TransportSecurity
from coordinator.db import (DatabaseLock, TurnSessions, check_database_location, init_db, open_engine,
                            remove_new_database, session_factory, start_wal_checkpointer)
from coordinator.fairness import HeavyLast
from coordinator.flow import CheckpointFlow, blob_offload
from coordinator.phases import Phases
from coordinator.queries import QUERY_TIMEOUT_S, QueryEngine, check_query_timeout
from coordinator.replies import LaterReplies, encoded, guarded
from coordinator.results import Results, fill_held_crossings
from coordinator.scheduler import Scheduler
from coordinator.submissions import Submissions

log = logging.getLogger(__name__)

DEFAULT_BIND = f"tcp://127.0.0.1:{DEFAULT_PORT}"
REAP_INTERVAL_S = 1.0
"""seconds between reaper passes"""
HEARTBEAT_FLUSH_INTERVAL_S = 1.0
"""seconds between writes of the heartbeats received to the database"""
REPLY_HWM = 16
"""replies queued for one connection (ROUTER SNDHWM) past which libzmq drops them: a client that
never reads holds at most this many replies (each at most MAX_HEADER_BYTES, CheckpointData aside)"""
GIL_SWITCH_INTERVAL_S = 0.001
"""how often Python hands the GIL between threads in the coordinator process (`sys.setswitchinterval`;
Python's default is 5 ms): a query thread packing a big result holds it for that long at a time,
and the loop waits for it at each socket call of every request it answers"""


class Coordinator:
    """The coordinator's request handling over one database and one checkpoint store."""

    def __init__(self, db_url: str, store_dir: str, bind: str = DEFAULT_BIND,
                 heartbeat_timeout_s: float = leases.HEARTBEAT_TIMEOUT_S,
                 heartbeat_interval_s: float = HEARTBEAT_INTERVAL_S, clock: Callable[[], float] = time.time,
                 keys_dir: str | os.PathLike | None = None, insecure: bool = False,
                 query_timeout_s: float = QUERY_TIMEOUT_S, store_quota_bytes: int | None = DEFAULT_STORE_QUOTA_BYTES):
        self.keys_dir = keys_dir
        self.security = TransportSecurity(bind, keys_dir, insecure)
        """CURVE or plaintext on the socket, and who sent each message (`coordinator.curve`)"""
        if heartbeat_timeout_s <= heartbeat_interval_s:
            raise ValueError(f"the heartbeat timeout ({heartbeat_timeout_s:g} s) must exceed the heartbeat "
                             f"interval ({heartbeat_interval_s:g} s)")
        self.bind = bind
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.heartbeat_interval_s = heartbeat_interval_s
        # A lease lasts as long as a worker may stay silent: renewed by every heartbeat.
        self.lease_s = heartbeat_timeout_s
        self.clock = clock
        # Everything is checked before anything is created: a bad --db or --store leaves no file behind.
        check_query_timeout(query_timeout_s)
        if store_quota_bytes is not None and not store_quota_bytes > 0:
            raise ValueError(f"the store quota must be > 0 bytes, got {store_quota_bytes}")
        new_database = check_database_location(db_url)
        BlobStore(store_dir, create=False)
        self.engine = open_engine(db_url)
        self._checkpointer = start_wal_checkpointer(self.engine)
        self._db_lock = DatabaseLock(self.engine)
        try:
            # The schema is checked (and migrated) and the lock taken in one transaction.
            init_db(self.engine, self._db_lock)
            self.store = BlobStore(store_dir)
            self._db_lock.start()
        except BaseException:
            self._db_lock.release()
            if self._checkpointer is not None:
                self._checkpointer.stop()
            self.engine.dispose()
            remove_new_database(new_database)
            raise
        self.sessions = TurnSessions(session_factory(self.engine))
        """every handler's sessions: batched by the loop (`coordinator.batches`)"""
        self.queries = QueryEngine(self.engine, query_timeout_s)
        self.blobs = blob_offload()
        """the blob thread (`coordinator.flow`)"""
        self.flow = CheckpointFlow()
        """the checkpoint bytes on their way to each connection (`coordinator.flow`)"""
        self.store.set_quota(store_quota_bytes)
        self.later = LaterReplies()
        """the replies sent once work handed off the loop is done (`coordinator.replies`)"""
        self.fairness = HeavyLast()
        """the turn of each request the loop receives (`coordinator.fairness`)"""
        self.scheduler = Scheduler(self.sessions, leases.Heartbeats(), clock, self.lease_s, heartbeat_interval_s,
                                   heartbeat_timeout_s)
        # MAX_BATCH_MESSAGES and MAX_BATCH_S as this module has them now (a benchmark sets them).
        self.batches = Batches(self.sessions, self.handle, self.scheduler.batch_lost, MAX_BATCH_MESSAGES, MAX_BATCH_S)
        """the open batch of requests answered in one transaction (`coordinator.batches`)"""
        self.phases = Phases(self.sessions, self.store, clock)
        self.results = Results(self.sessions, self.store, self.scheduler, self.phases, clock)
        fill_held_crossings(self.sessions)
        self.submissions = Submissions(self.sessions, self.scheduler, clock)
        self._next_heartbeat_flush = clock() + HEARTBEAT_FLUSH_INTERVAL_S
        # Every handler takes (message, peer); most have no use for the peer.
        self._handlers: dict[type, Callable[[Any, access.Peer], Message | None]] = {
            Ready: self.scheduler.ready, Heartbeat: self.scheduler.heartbeat,
            RolloutOffer: _ignoring_peer(self.scheduler.rollout_offer), Disconnect: self._disconnect,
            MetricsReport: _ignoring_peer(self.results.metrics),
            CheckpointUpload: self._checkpoint_upload,
            CheckpointRequest: self._checkpoint_request,
            TaskDone: _ignoring_peer(self.results.task_done), TaskFailed: _ignoring_peer(self.results.task_failed),
            Submit: self.submissions.submit, Cancel: self.submissions.cancel,
            Query: self._query, VersionRequest: self._version_request,
        }

    @property
    def heartbeats(self) -> leases.Heartbeats:
        """The heartbeats and leases kept in memory (`coordinator.leases.Heartbeats`)."""
        return self.scheduler.heartbeats

    @heartbeats.setter
    def heartbeats(self, heartbeats: leases.Heartbeats) -> None:
        self.scheduler.heartbeats = heartbeats

    def close(self) -> None:
        """Write the heartbeats still in memory, then let go of the database and its lock (a coordinator
        started next on it takes over at once)."""
        self.flush_heartbeats()
        if self._checkpointer is not None:
            self._checkpointer.stop()
        self.blobs.close()
        self.queries.close()
        self._db_lock.release()
        self.engine.dispose()

    # --- the socket loop --------------------------------------------------------------------------

    def serve(self, stop_event: threading.Event | None = None) -> None:
        """Answer requests on `bind` until `stop_event` is set; reap expired leases every second."""
        stop_event = stop_event or threading.Event()
        context = zmq.Context()
        socket = _router(context)
        # The offloads' threads wake the loop here when they posted a reply; it sends it.
        posted = self.later.open(context, socket)
        self.phases.send = lambda reply_to, reply: self.later.send(reply_to, encoded(reply, "VersionRequest"))
        # libzmq reports failed handshakes to a socket monitor only; this loop logs them.
        handshakes = self.security.watch(socket)
        try:
            self.security.secure(context, socket)
            socket.bind(self.bind)
            log.info("coordinator serving on %s (database %s, store %s, heartbeat timeout %g s)",
                     self.bind, self.engine.url.render_as_string(hide_password=True), self.store.root,
                     self.heartbeat_timeout_s)
            next_reap = self.clock() + self.heartbeat_timeout_s
            poller = zmq.Poller()
            for polled in (socket, handshakes, posted):
                poller.register(polled, zmq.POLLIN)
            sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
            while not stop_event.is_set():
                ready = dict(poller.poll(timeout=self.fairness.poll_timeout_ms()))
                if handshakes in ready:
                    self.security.log_handshake(handshakes)
                if posted in ready:
                    self.later.run_posted()
                if socket in ready or self.fairness.aside:
                    self._drain(socket)
                self.phases.expire()
                self._flush_heartbeats_when_due()
                self._db_lock.check()  # LockLost: another coordinator took the database over; stop serving
                if self.clock() >= next_reap:
                    self.reap()
                    next_reap = self.clock() + REAP_INTERVAL_S
        finally:
            self.phases.send = None
            self.phases.forget()
            self.later.close()
            self.security.close(socket)
            context.term()
            log.info("coordinator stopped")

    def _drain(self, socket: zmq.Socket) -> None:
        """Answer what is waiting on `socket`, at most `fairness.MAX_DRAIN` messages, cheap ones first
        (`coordinator.fairness`), then come back to the reaper and the stop flag; the open batch
        ends with each round of cheap ones, and with the drain."""
        try:
            self.fairness.drain(functools.partial(_received, socket), functools.partial(self._serve_one, socket),
                                functools.partial(self._end_batch, socket))
        finally:
            self._end_batch(socket)

    def _serve_one(self, socket: zmq.Socket, frames: list[zmq.Frame]) -> None:
        """Answer one message the ROUTER received: at once, or in the open batch (`coordinator.batches`)."""
        # ROUTER prepends the peer's identity; REQ peers put an empty delimiter before the message,
        # which the reply must carry back (our DEALER clients send none).
        reply_to = [frames[0].bytes, *([b""] if len(frames) > 1 and len(frames[1]) == 0 else [])]
        body = frames[len(reply_to):]
        if not body:
            log.warning("dropped an empty message from peer %s", reply_to[0].hex())
            return
        peer = self.security.peer_of(body[0])
        message, refused = self._decode(body, peer, reply_to[0].hex())
        batched = self.batches.admit(message, functools.partial(_more_waiting, socket))
        if not batched:
            self._end_batch(socket)  # replies keep the order of the requests
        with self.later.answering(reply_to):
            reply = refused or self.handle(message, peer)
        if not batched:
            _send(socket, reply_to, reply, message)
        elif self.batches.add(reply_to, message, peer, reply):
            self._end_batch(socket)

    def _end_batch(self, socket: zmq.Socket) -> None:
        """Commit the open batch, if any, then send its replies on `socket` (`Batches.end`)."""
        self.batches.end(functools.partial(_send, socket))

    def _decode(self, frames: list, peer: access.Peer, connection: str) -> tuple[Message | None, Error | None]:
        """(the message of `frames`, None), or (None, the Error that answers it) when it cannot be
        decoded (logged)."""
        try:
            return decode(frames, max_header_bytes=MAX_REQUEST_HEADER_BYTES, blob_views_for=(CheckpointUpload,)), None
        except ProtocolError as error:
            log.warning("rejected a message from peer %s (%s): %s", connection, peer, error)
            return None, Error(error.code, error.message)

    def handle_frames(self, frames: list, peer: access.Peer = access.LOCAL, connection: str = "-") -> list | None:
        """Decode, handle and encode one message from `peer` (`connection`: the ROUTER's identity of
        its connection, for the log); an Error for anything malformed. Never raises."""
        message, refused = self._decode(frames, peer, connection)
        if refused is not None:
            return encode(refused)
        reply = self.handle(message, peer)
        return None if reply is None else encoded(reply, type(message).__name__)

    def reap(self) -> list[int]:
        """Requeue (or fail) the tasks of silent workers and expired leases; their ids."""
        with self.sessions() as session:
            reaped = leases.reap_expired(session, self.heartbeats, self.clock(), self.heartbeat_timeout_s)
        if reaped:
            self.scheduler.may_be_claimable()
            self.scheduler.leases_ended()  # a reaped task out of attempts fails its job, and may end other leases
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

    def handle(self, message: Message, peer: access.Peer = access.LOCAL) -> Message | None:
        """The reply to one decoded message from `peer` (None for messages that are not answered).
        `peer` defaults to `access.LOCAL`, no key: allowed everything, as over --insecure."""
        handler = self._handlers.get(type(message))
        if handler is None:
            return Error(ErrorCode.UNEXPECTED_MESSAGE,
                         f"the coordinator does not take {type(message).__name__} messages")

        def answer() -> Message | None:
            refused = access.forbidden(message, peer)
            if refused is None and isinstance(message, access.LEASE_BOUND):
                refused = self.scheduler.check_lease(message.task_id, message.lease_epoch, peer)
            if refused is not None:
                if refused.code == ErrorCode.FORBIDDEN:
                    log.warning("refused a %s from %s: %s", type(message).__name__, peer, refused.message)
                return refused
            return handler(message, peer)

        return guarded(type(message).__name__, answer)

    def _disconnect(self, msg: Disconnect, peer: access.Peer) -> None:
        log.info("a peer disconnected (%s): %s", peer, msg.reason)
        return None

    # --- the handlers whose replies may come later (`coordinator.replies`) -------------------------

    def _query(self, msg: Query, peer: Any = None) -> Message | None:
        """Query: run on a query thread when served by the loop, or here and now for a caller of `handle`."""
        if not self.later.deferring:
            return self.queries.query(msg)
        return self.later.defer("Query", functools.partial(self.queries.submit, msg))

    def _version_request(self, msg: VersionRequest, peer: Any = None) -> Message | None:
        """VersionRequest: held by `coordinator.phases` until its version is recorded when served by the
        loop (None: no reply yet); answered here and now for a caller of `handle`."""
        return self.phases.version_request(msg, self.later.reply_to if self.later.deferring else None)

    def _checkpoint_upload(self, msg: CheckpointUpload, peer: Any = None) -> Message | None:
        """CheckpointUpload: checked, then recorded, on the loop, its blob verified and written on the
        blob thread between (`coordinator.flow`); all here and now for a caller of `handle`."""
        if not self.later.deferring:
            return self.results.checkpoint_upload(msg)
        accepted = self.results.accept_upload(msg)
        if isinstance(accepted, Error):
            return accepted
        store = functools.partial(self.results.store_upload, msg)
        busy = self.later.defer("CheckpointUpload",
                                functools.partial(self.blobs.submit, store, cost=accepted.size_bytes),
                                functools.partial(self.results.record_upload, accepted))
        if busy is not None:
            self.results.upload_ended(accepted)
        return busy

    def _checkpoint_request(self, msg: CheckpointRequest, peer: Any = None) -> Message | None:
        """CheckpointRequest: the blob read and re-hashed on the blob thread, then sent by the loop (here
        and now for a caller of `handle`), within the bytes in flight `self.flow` allows its connection."""
        if not self.later.deferring:
            return self.results.checkpoint_request(msg)
        reply_to = self.later.reply_to
        identity = reply_to[0]
        try:
            blob_bytes = self.store.size(msg.sha256)
        except InvalidHashError:
            return self.results.checkpoint_request(msg)  # bad_hash: nothing to read
        busy = self.flow.busy(identity)
        if busy is not None:
            return busy

        def send(reply: Message) -> Message | None:  # on the loop, once the blob was read
            self.flow.read_ends(identity, blob_bytes)
            if not isinstance(reply, CheckpointData):
                return reply
            self.flow.sent(identity, self.later.send(reply_to, encode(reply), track=True), len(reply.blob))
            return None

        read = functools.partial(self.results.checkpoint_request, msg)
        refused = self.later.defer("CheckpointRequest", functools.partial(self.blobs.submit, read, cost=blob_bytes),
                                   send)
        if refused is None:
            self.flow.read_begins(identity, blob_bytes)
        return refused


def _router(context: zmq.Context) -> zmq.Socket:
    """The ROUTER the loop answers on, not bound yet."""
    socket = context.socket(zmq.ROUTER)
    # Refused by libzmq before it is buffered: a peer cannot make us hold a huge frame.
    socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
    socket.setsockopt(zmq.LINGER, 0)
    # A peer that does not read its replies: past this many queued for it, the ROUTER drops them.
    socket.setsockopt(zmq.SNDHWM, REPLY_HWM)
    return socket


def _received(socket: zmq.Socket) -> list[zmq.Frame] | None:
    """The next message waiting on `socket`, as frames; None when none waits."""
    try:
        return socket.recv_multipart(zmq.NOBLOCK, copy=False)
    except zmq.Again:
        return None


def _more_waiting(socket: zmq.Socket) -> bool:
    """Whether another message has arrived on `socket` and waits to be received (libzmq's POLLIN)."""
    return bool(socket.getsockopt(zmq.EVENTS) & zmq.POLLIN)


def _send(socket: zmq.Socket, reply_to: list[bytes], reply: Message | None, message: Message | None) -> None:
    """Send `reply` (None: nothing) to `message` (None: one that could not be decoded) to `reply_to`."""
    if reply is not None:
        what = "undecodable message" if message is None else type(message).__name__
        socket.send_multipart([*reply_to, *encoded(reply, what)], copy=False)


def _ignoring_peer(handler: Callable[[Any], Message | None]) -> Callable[[Any, access.Peer], Message | None]:
    """A handler of (message, peer) that is `handler` of the message alone."""
    return lambda message, peer: handler(message)
