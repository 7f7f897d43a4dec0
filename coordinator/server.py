"""`coordinator serve`: the ROUTER loop that answers workers and `pbrl` clients.

Owns the socket loop (`Coordinator.serve`), the dispatch of decoded messages to their handlers
(`Coordinator.handle`: message in, reply out, no sockets, so tests drive it directly), the
periodic reaper, the writes of the heartbeats kept in memory, and the transport security of the
socket. The handlers live with their concern:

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

Order: each turn of the loop answers what is waiting, Submit and Cancel last (`Coordinator._drain`):
they hold the loop longest (an experiment of `jobs.MAX_EXPERIMENT_JOBS` is written in tens of
milliseconds), so a heartbeat waits behind at most the one in hand; each peer's replies keep the
order of its requests, except the replies that come later (below): a client that sends on before
one came may have its later requests answered first. Every pbrl client waits for each reply before
it sends on (a task process's CheckpointUpload, then its TaskDone: the TaskDone finds the checkpoint
recorded).

Off the loop (`Coordinator._defer`): work that takes long runs on threads of its own, each set a
`coordinator.offload.Offload` below the loop in priority, and the loop sends the reply when the work
is done (the threads post it to the loop through an inproc socket); meanwhile it answers everything
else. Queries run on the query threads (`coordinator.queries`); checkpoint blobs on one blob thread
(`Coordinator.blobs`): an upload is checked on the loop (metadata, lease, policy), its blob hashed,
checked against the store's quota and written (with its fsyncs) on the blob thread, then recorded
on the loop, which answers (`coordinator.results`); a CheckpointRequest's blob is read and re-hashed
on the blob thread, and sent by the loop. The database stays the loop's: every transaction of its
engine is BEGIN IMMEDIATE, so a thread that recorded would take SQLite's one write lock, at a lower
priority, while the loop waited for it. One thread keeps the store's writes in order and its quota's
count of bytes with a single writer. At most `MAX_BLOB_BYTES_IN_FLIGHT` of blobs is in its hands or
waiting for it, and 2 requests of one connection (`MAX_BLOB_WORK_PER_PEER`); past that, Error busy
(the task processes retry). A received upload's blob is a view of its frame, not a copy
(`protocol.decode`, `blob_views_for`). A caller of `handle` (tests, tools) gets every reply from it,
the same steps run in a row.

Batches (`Coordinator._serve_one`): a cluster's bursts (a thousand workers joining at once, or all
finishing equal tasks in the same second) are Readys, claiming Heartbeats and TaskDones, each a few
statements whose cost is mostly the transaction around them. When such a message finds others
waiting behind it, it and the messages of those types (`BATCHED`) that follow are handled in one
transaction (`coordinator.db.TurnSessions`), and the batch commits, and only then are its replies
sent: when a message of another type comes, when nothing more waits, or after `MAX_BATCH_MESSAGES`
or `MAX_BATCH_S`, whichever comes first. The price of a batch is at most that long a wait for its
first reply, which is why a request with none waiting behind it is answered alone, at once. A
batch is optimistic: a request that raises out of its session's block spoils it, and the whole
batch is rolled back and its requests handled again one at a time, each in a transaction of its
own; so is a batch whose commit fails, after the in-memory mirrors of the leases are dropped and
read again (`Scheduler.batch_lost`).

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

Transport security: with `keys_dir` (`--keys DIR`) the ROUTER is a CURVE server, and
`coordinator.keys.Authenticator` admits exactly the client keys in DIR/authorized/, logging each
refusal with the peer's address. Handshakes that fail before a key is even checked (a client with
another coordinator's server key, or one speaking plaintext) are logged from a socket monitor;
libzmq does not tell a monitor the peer's address, so those lines name the local endpoint only.
Plaintext needs `insecure` (`--insecure`) and a loopback `bind`; anything else is refused at
construction, before the database is touched.

Permissions: the authenticator makes each connection's ZMQ User-Id its client key's NAME, and keeps each
name's role as read at its handshake; `_serve_one` reads the User-Id of every message and passes
`access.Peer(name, role)` down to `handle`, which refuses a message the role may not send
(`access.forbidden`: Error forbidden) and a result under another key's lease
(`Scheduler.check_lease`: Error not_your_lease) before any handler runs, logging both at
WARNING. Over --insecure, and for callers of `handle` that give no peer, the peer is
`access.LOCAL`: allowed everything.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import logging
import math
import os
import sys
import threading
import time
from typing import Any, Callable

import msgpack
import zmq
from sqlalchemy.exc import SQLAlchemyError
from zmq.utils.monitor import recv_monitor_message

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
    is_loopback_endpoint,
)
from contract.store import DEFAULT_STORE_QUOTA_BYTES, BlobStore, InvalidHashError
from coordinator import access, keys, leases
from coordinator.db import (DatabaseLock, TurnSessions, check_database_location, init_db, open_engine, remove_new_database,
                            session_factory, start_wal_checkpointer)
from coordinator.offload import Offload
from coordinator.phases import Phases
from coordinator.queries import QUERY_TIMEOUT_S, QueryEngine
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
MAX_CHECKPOINT_BYTES_IN_FLIGHT_PER_PEER = 64 * 1024**2
"""checkpoint bytes being read for one connection, or sent to it and not yet written to it, past which
a CheckpointRequest is answered Error busy (one blob of any size is always sent when none is pending)"""
MAX_CHECKPOINT_BYTES_IN_FLIGHT = 2 * 1024**3
"""the same, for all connections together"""
BLOB_THREADS = 1
"""threads that hash, write and read checkpoint blobs off the loop: one keeps the store's writes in
order and its quota's count of bytes with a single writer"""
MAX_BLOB_BYTES_IN_FLIGHT = 512 * 1024**2
"""bytes of checkpoint blobs in the blob thread's hands or waiting for it (uploads received, blobs
being read), past which an upload or a CheckpointRequest is answered Error busy (one is always taken
when none is in hand): what waits holds its memory"""
MAX_BLOB_WORK_PER_PEER = 2
"""uploads and CheckpointRequests of one connection in the blob thread's hands or waiting for it;
one more is answered Error busy"""
MAX_DRAIN = 1000
"""messages answered in one turn of the loop, before it comes back to the reaper and the stop flag"""
BATCHED = (Ready, Heartbeat, TaskDone)
"""the messages handled in batches, one transaction each (module docstring, "Batches")"""
MAX_BATCH_MESSAGES = 256
"""the most messages in one batch"""
MAX_BATCH_S = 0.005
"""the longest a batch stays open: its first reply waits for its commit, so at most this long plus the
message in hand and the commit"""
HEAVY_SHARE = 0.01
"""the most of the loop's time that Submits and Cancels (`_is_heavy`) take while other requests
keep coming: after a heavy request of t seconds, the next one waits (1 / HEAVY_SHARE - 1) * t
(at most `HEAVY_WAIT_MAX_S`) unless nothing else arrived meanwhile. A heartbeat then meets a heavy
request in hand about one time in a hundred, so that heavy requests of tens of milliseconds stay
out of the heartbeats' p99; with nothing else coming in (a script submitting a batch of jobs
before any worker joined), heavy requests run back to back."""
HEAVY_WAIT_MAX_S = 5.0
"""the longest a heavy request waits for its turn after the one before it: well within a `pbrl`
command's reply timeout (10 s), whatever the size of the request before"""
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
        # Everything is checked before anything is created: a bad --db or --store leaves no file behind.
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
        """every handler's sessions: batched by the loop (module docstring, "Batches")"""
        self._batch: list[_Batched] = []
        """the requests of the open batch and their replies, sent once it commits"""
        self._batch_opened = 0.0
        """monotonic time the open batch began"""
        self._batch_transaction: contextlib.AbstractContextManager | None = None
        self.queries = QueryEngine(self.engine, query_timeout_s)
        self.blobs = Offload("checkpoint", BLOB_THREADS, MAX_BLOB_BYTES_IN_FLIGHT, MAX_BLOB_WORK_PER_PEER,
                             what="checkpoint uploads and reads", unit="bytes")
        """the blob thread (module docstring, "Off the loop")"""
        self.store.set_quota(store_quota_bytes)
        self._replies_lock = threading.Lock()
        self._posted: collections.deque[Callable[[], None]] = collections.deque()
        """what the offloads' threads left for the loop to run (`_post`), oldest first"""
        self._heavy: collections.deque[list[zmq.Frame]] = collections.deque()
        """Submits and Cancels put aside by `_drain` (frames as received), oldest first"""
        self._held: collections.Counter[bytes] = collections.Counter()
        """ROUTER identity -> its requests in `_heavy`"""
        self._heavy_not_before = 0.0
        """monotonic time before which no heavy request is answered while others come in (`HEAVY_SHARE`)"""
        self._cheap_since_heavy = False
        """whether a request other than a heavy one was answered since the last heavy one"""
        self._blobs_in_flight: dict[bytes, list[tuple[zmq.MessageTracker, int]]] = {}
        """ROUTER identity -> (tracker, bytes) of each CheckpointData libzmq may not have sent yet"""
        self._blob_bytes_read: collections.Counter[bytes] = collections.Counter()
        """ROUTER identity -> bytes of the blobs being read for its CheckpointRequests"""
        self.scheduler = Scheduler(self.sessions, leases.Heartbeats(), clock, self.lease_s, heartbeat_interval_s,
                                   heartbeat_timeout_s)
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
        self._permissions: dict[str, access.Permission] = {}
        """client name -> role, the authenticator's (filled at each handshake); empty when plaintext"""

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
        socket = context.socket(zmq.ROUTER)
        # Refused by libzmq before it is buffered: a peer cannot make us hold a huge frame.
        socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
        socket.setsockopt(zmq.LINGER, 0)
        # A peer that does not read its replies: past this many queued for it, the ROUTER drops them.
        socket.setsockopt(zmq.SNDHWM, REPLY_HWM)
        # The offloads' threads wake the loop here when they posted a reply (`_post`); it sends it.
        replies = context.socket(zmq.PULL)
        replies.linger = 0
        replies_address = f"inproc://deferred-replies-{id(self)}"
        replies.bind(replies_address)
        self._replies_push = context.socket(zmq.PUSH)
        self._replies_push.linger = 0
        self._replies_push.connect(replies_address)
        self._socket = socket
        self.phases.send = lambda reply_to, reply: socket.send_multipart(
            [*reply_to, *_encoded(reply, "VersionRequest")], copy=False)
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
            poller.register(replies, zmq.POLLIN)
            sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
            while not stop_event.is_set():
                ready = dict(poller.poll(timeout=self._poll_timeout_ms()))
                if handshakes in ready:
                    _log_failed_handshake(recv_monitor_message(handshakes), curve=authenticator is not None)
                if replies in ready:
                    self._run_posted(replies)
                if socket in ready or self._heavy:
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
            with self._replies_lock:
                self._replies_push.close()
                self._replies_push = None
                self._posted.clear()
            self._socket = None
            replies.close()
            socket.disable_monitor()
            handshakes.close()
            socket.close(linger=0)
            if authenticator is not None:
                authenticator.stop()
            context.term()
            log.info("coordinator stopped")

    def _drain(self, socket: zmq.Socket) -> None:
        """Answer what is waiting on `socket`, at most `MAX_DRAIN` messages, then come back to the
        reaper and the stop flag. Cheap requests first: a Submit or Cancel (`_is_heavy`: tens of
        milliseconds of SQL each) is put aside and answered once no other message waits, one at a
        time, the socket drained again after each, and while other requests keep coming, no more
        often than `HEAVY_SHARE` of the loop's time allows: a heartbeat waits behind at most the
        one heavy request in hand, and rarely meets one. A peer with a request put aside has its
        later ones put aside after it, so that each peer's replies keep the order of its requests."""
        try:
            self._drain_in_order(socket)
        finally:
            self._end_batch(socket)

    def _drain_in_order(self, socket: zmq.Socket) -> None:
        received = 0
        while True:
            while received < MAX_DRAIN:
                try:
                    frames = socket.recv_multipart(zmq.NOBLOCK, copy=False)
                except zmq.Again:
                    break
                received += 1
                identity = frames[0].bytes
                if self._held[identity] or _is_heavy(frames):
                    self._heavy.append(frames)
                    self._held[identity] += 1
                else:
                    self._serve_in_turn(socket, frames)
                    self._cheap_since_heavy = True
            self._end_batch(socket)
            if not self._heavy or (self._cheap_since_heavy and time.monotonic() < self._heavy_not_before):
                return
            frames = self._heavy.popleft()
            self._held[frames[0].bytes] -= 1
            start = time.monotonic()
            self._serve_in_turn(socket, frames)
            end = time.monotonic()
            self._heavy_not_before = end + min(HEAVY_WAIT_MAX_S, (end - start) * (1 / HEAVY_SHARE - 1))
            self._cheap_since_heavy = False
            self._release_held(socket)

    def _release_held(self, socket: zmq.Socket) -> None:
        """Answer the cheap requests put aside only because a heavy one of their peer came first,
        now that it has been answered (those behind another heavy one of their peer stay)."""
        blocked, kept = set(), collections.deque()
        for frames in self._heavy:
            identity = frames[0].bytes
            if identity in blocked or _is_heavy(frames):
                blocked.add(identity)
                kept.append(frames)
            else:
                self._held[identity] -= 1
                self._serve_in_turn(socket, frames)
        self._heavy = kept

    def _poll_timeout_ms(self) -> int:
        """How long the loop may wait for a message: 100 ms, less when a heavy request put aside is due."""
        if not self._heavy:
            return 100
        return max(0, min(100, math.ceil((self._heavy_not_before - time.monotonic()) * 1000)))

    def _serve_in_turn(self, socket: zmq.Socket, frames: list[zmq.Frame]) -> None:
        # Who to answer, for a handler whose reply comes later (`_defer`) or is sent here.
        self._reply_to = [frames[0].bytes, *([b""] if len(frames) > 1 and len(frames[1]) == 0 else [])]
        try:
            self._serve_one(socket, frames)
        finally:
            self._reply_to = None

    # --- replies that come later: work handed off the loop (module docstring, "Off the loop") -----

    _reply_to: list[bytes] | None = None
    """the ROUTER identity (and REQ delimiter) of the message in hand, while `serve` handles it"""
    _replies_push: zmq.Socket | None = None
    _socket: zmq.Socket | None = None

    @property
    def _deferring(self) -> bool:
        """Whether a handler hands its work off the loop: while `serve` handles a message. A caller of
        `handle` (tests, tools) gets the reply here and now."""
        return self._reply_to is not None and self._replies_push is not None

    def _defer(self, what: str, submit: Callable[[Any, Callable[[Any], None]], Error | None],
               finish: Callable[[Any], Message | None] | None = None) -> Error | None:
        """Hand the work of the message in hand (a `what`) off the loop: `submit(peer, done)` gives it to
        an `Offload`, whose Error busy is the reply at once. Once the work is done, its result is the
        reply: encoded on the offload's thread and sent by the loop; or, with `finish`, `finish(result)`
        is run on the loop first, and its return is the reply (None: `finish` sent one itself)."""
        reply_to = self._reply_to

        def done(result: Any) -> None:  # on the offload's thread
            if finish is None:
                frames = _encoded(result, what)
                self._post(lambda: self._socket.send_multipart([*reply_to, *frames], copy=False))
            else:
                self._post(lambda: self._finish(reply_to, what, finish, result))

        return submit(reply_to[0], done)

    def _post(self, action: Callable[[], None]) -> None:
        """On an offload's thread: have the loop run `action` at its next turn (dropped after `serve` ended)."""
        with self._replies_lock:
            if self._replies_push is not None:
                self._posted.append(action)
                self._replies_push.send(b"")

    def _run_posted(self, wakeups: zmq.Socket) -> None:
        """On the loop: run what the offloads' threads posted, in the order they posted it."""
        while True:
            try:
                wakeups.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
        while self._posted:
            self._posted.popleft()()

    def _finish(self, reply_to: list[bytes], what: str, finish: Callable[[Any], Message | None], result: Any) -> None:
        reply = _guarded(what, lambda: finish(result))
        if reply is not None:
            self._socket.send_multipart([*reply_to, *_encoded(reply, what)], copy=False)

    def _query(self, msg: Query, peer: Any = None) -> Message | None:
        """Query: run on a query thread when served by the loop, or here and now for a caller of `handle`."""
        if not self._deferring:
            return self.queries.query(msg)
        return self._defer("Query", functools.partial(self.queries.submit, msg))

    def _version_request(self, msg: VersionRequest, peer: Any = None) -> Message | None:
        """VersionRequest: held by `coordinator.phases` until its version is recorded when served by the
        loop (None: no reply yet); answered here and now for a caller of `handle`."""
        return self.phases.version_request(msg, self._reply_to if self._deferring else None)

    def _checkpoint_upload(self, msg: CheckpointUpload, peer: Any = None) -> Message | None:
        """CheckpointUpload: checked, then recorded, on the loop, its blob verified and written on the
        blob thread between (module docstring, "Off the loop"); all here and now for a caller of `handle`."""
        if not self._deferring:
            return self.results.checkpoint_upload(msg)
        accepted = self.results.accept_upload(msg)
        if isinstance(accepted, Error):
            return accepted
        store = functools.partial(self.results.store_upload, msg)
        return self._defer("CheckpointUpload", functools.partial(self.blobs.submit, store, cost=accepted.size_bytes),
                           lambda refused: refused if refused is not None else self.results.record_upload(accepted))

    def _checkpoint_request(self, msg: CheckpointRequest, peer: Any = None) -> Message | None:
        """CheckpointRequest: the blob read and re-hashed on the blob thread, then sent by the loop (here
        and now for a caller of `handle`). At most `MAX_CHECKPOINT_BYTES_IN_FLIGHT_PER_PEER` of blobs
        being read for one connection or queued for it that libzmq has not sent yet (and
        `MAX_CHECKPOINT_BYTES_IN_FLIGHT` for all): a peer that asks and never reads holds one blob's
        memory, not one per request."""
        if not self._deferring:
            return self.results.checkpoint_request(msg)
        reply_to = self._reply_to
        identity = reply_to[0]
        try:
            blob_bytes = self.store.size(msg.sha256)
        except InvalidHashError:
            return self.results.checkpoint_request(msg)  # bad_hash: nothing to read
        for key in list(self._blobs_in_flight):
            pending = [(tracker, size) for tracker, size in self._blobs_in_flight[key] if not tracker.done]
            if pending:
                self._blobs_in_flight[key] = pending
            else:
                del self._blobs_in_flight[key]
        mine = self._blob_bytes_read[identity] + sum(size for _, size in self._blobs_in_flight.get(identity, ()))
        everyone = (sum(self._blob_bytes_read.values())
                    + sum(size for blobs in self._blobs_in_flight.values() for _, size in blobs))
        if mine >= MAX_CHECKPOINT_BYTES_IN_FLIGHT_PER_PEER or everyone >= MAX_CHECKPOINT_BYTES_IN_FLIGHT:
            whose = "this connection has" if mine >= MAX_CHECKPOINT_BYTES_IN_FLIGHT_PER_PEER else "all peers have"
            return Error(ErrorCode.BUSY, f"{whose} {max(mine, everyone):,} bytes of checkpoints not read yet: read "
                                         f"the replies, then try again")

        def send(reply: Message) -> Message | None:  # on the loop, once the blob was read
            self._blob_bytes_read[identity] -= blob_bytes
            if self._blob_bytes_read[identity] <= 0:
                del self._blob_bytes_read[identity]
            if not isinstance(reply, CheckpointData):
                return reply
            tracker = self._socket.send_multipart([*reply_to, *encode(reply)], copy=False, track=True)
            self._blobs_in_flight.setdefault(identity, []).append((tracker, len(reply.blob)))
            return None

        read = functools.partial(self.results.checkpoint_request, msg)
        refused = self._defer("CheckpointRequest", functools.partial(self.blobs.submit, read, cost=blob_bytes),
                              send)
        if refused is None:
            self._blob_bytes_read[identity] += blob_bytes
        return refused

    def _secure(self, context: zmq.Context, socket: zmq.Socket) -> keys.Authenticator | None:
        """Make `socket` a CURVE server checked by a running authenticator; None when it serves plaintext."""
        if self._server_keypair is None:
            log.warning("serving PLAINTEXT on %s (--insecure): every local user can submit jobs and join as a "
                        "worker; use --keys DIR on shared machines", self.bind)
            return None
        # Started before the socket binds: without a ZAP handler, libzmq admits every CURVE client.
        authenticator = keys.Authenticator(context, self.keys_dir)
        self._permissions = authenticator.permissions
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
        # ROUTER prepends the peer's identity; REQ peers put an empty delimiter before the message,
        # which the reply must carry back (our DEALER clients send none).
        identity = frames[0].bytes
        envelope = [b""] if len(frames) > 1 and len(frames[1]) == 0 else []
        body = frames[1 + len(envelope):]
        if not body:
            log.warning("dropped an empty message from peer %s", identity.hex())
            return
        peer = self._peer_of(body[0])
        message, refused = self._decode(body, peer, identity.hex())
        # Only a backlog is batched: a request that finds no other waiting behind it is answered at
        # once, in a transaction of its own, since a batch's replies wait for its end.
        batched = isinstance(message, BATCHED) and (self._batch_transaction is not None or _more_waiting(socket))
        if batched:
            self._begin_batch()
        else:
            self._end_batch(socket)  # replies keep the order of the requests
        reply = refused or self.handle(message, peer)
        if not batched:
            if reply is not None:
                socket.send_multipart([identity, *envelope, *_encoded(reply, _what(message))], copy=False)
            return
        self._batch.append(_Batched([identity, *envelope], message, peer, reply))
        if len(self._batch) >= MAX_BATCH_MESSAGES or time.monotonic() - self._batch_opened >= MAX_BATCH_S:
            self._end_batch(socket)

    def _begin_batch(self) -> None:
        if self._batch_transaction is None:
            self._batch_transaction = self.sessions.batch()
            self._batch_transaction.__enter__()
            self._batch_opened = time.monotonic()

    def _end_batch(self, socket: zmq.Socket) -> None:
        """Commit the open batch, then send its replies. A spoiled batch (`TurnSessions`), or one whose
        commit failed, is rolled back and its requests handled again, each in a transaction of its own."""
        if self._batch_transaction is None:
            return
        batch, self._batch = self._batch, []
        transaction, self._batch_transaction = self._batch_transaction, None
        committed = False
        try:
            if self.sessions.spoiled:
                transaction.__exit__(_SpoiledBatch, _SpoiledBatch(), None)  # rolls back
            else:
                transaction.__exit__(None, None, None)
                committed = True
        except SQLAlchemyError:
            log.exception("could not commit a batch of %d requests; handling them again one at a time", len(batch))
        if not committed:
            # What the batch's requests changed in memory is not in the database; what each
            # request now changes is, and its reply says so.
            self.scheduler.batch_lost()
            for request in batch:
                request.reply = self.handle(request.message, request.peer)
        for request in batch:
            if request.reply is not None:
                socket.send_multipart([*request.envelope, *_encoded(request.reply, _what(request.message))],
                                      copy=False)

    def _decode(self, frames: list, peer: access.Peer, connection: str) -> tuple[Message | None, Error | None]:
        """(the message of `frames`, None), or (None, the Error that answers it) when it cannot be
        decoded (logged)."""
        try:
            return decode(frames, max_header_bytes=MAX_REQUEST_HEADER_BYTES, blob_views_for=(CheckpointUpload,)), None
        except ProtocolError as error:
            log.warning("rejected a message from peer %s (%s): %s", connection, peer, error)
            return None, Error(error.code, error.message)

    def _peer_of(self, frame: zmq.Frame) -> access.Peer:
        """Who sent the message `frame` is part of: the client key's name, which the authenticator
        made the connection's User-Id, and its role as read at the key's handshake. O(1)."""
        if self._server_keypair is None:
            return access.LOCAL  # plaintext on loopback: no key, everything allowed (--insecure)
        try:
            name = frame.get("User-Id")
        except zmq.ZMQError:
            name = None
        if not name:
            return access.Peer("?", None)
        return access.Peer(name, self._permissions.get(name))

    def handle_frames(self, frames: list, peer: access.Peer = access.LOCAL, connection: str = "-") -> list | None:
        """Decode, handle and encode one message from `peer` (`connection`: the ROUTER's identity of
        its connection, for the log); an Error for anything malformed. Never raises."""
        message, refused = self._decode(frames, peer, connection)
        if refused is not None:
            return encode(refused)
        reply = self.handle(message, peer)
        return None if reply is None else _encoded(reply, type(message).__name__)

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

        return _guarded(type(message).__name__, answer)

    def _disconnect(self, msg: Disconnect, peer: access.Peer) -> None:
        log.info("a peer disconnected (%s): %s", peer, msg.reason)
        return None


@dataclasses.dataclass
class _Batched:
    """A request of the open batch (module docstring, "Batches")."""

    envelope: list[bytes]
    """the ROUTER identity (and REQ delimiter) its reply goes to"""
    message: Message
    peer: access.Peer
    reply: Message | None


class _SpoiledBatch(Exception):
    """Raised into a batch's transaction to roll it back."""


def _more_waiting(socket: zmq.Socket) -> bool:
    """Whether another message has arrived on `socket` and waits to be received (libzmq's POLLIN)."""
    return bool(socket.getsockopt(zmq.EVENTS) & zmq.POLLIN)


def _what(message: Message | None) -> str:
    return "undecodable message" if message is None else type(message).__name__


def _guarded(what: str, answer: Callable[[], Message | None]) -> Message | None:
    """`answer()`, the reply to a `what`; Error internal for a database error or a bug in it (logged):
    a bug must cost one request, not the service."""
    try:
        return answer()
    except SQLAlchemyError as error:
        log.exception("database error while handling a %s", what)
        return Error(ErrorCode.INTERNAL, f"database error: {type(error).__name__}; see the coordinator's log")
    except Exception as error:  # noqa: BLE001
        log.exception("failed to handle a %s", what)
        return Error(ErrorCode.INTERNAL, f"{type(error).__name__}: {error}")


def _encoded(reply: Message, what: str) -> list:
    """The frames of `reply` to a `what`; those of an Error saying why, when it cannot be encoded (logged)."""
    try:
        return encode(reply)
    except ProtocolError as error:
        log.error("could not encode the reply to a %s: %s", what, error)
        return encode(Error(error.code, f"the reply could not be encoded: {error.message}"))


_HEAVY_TYPES = tuple(msgpack.packb("type") + msgpack.packb(name) for name in ("Submit", "Cancel"))
"""how `protocol.encode` writes the type of a request that holds the loop longest, in the header's opening"""


def _is_heavy(frames: list[zmq.Frame]) -> bool:
    """Whether a message received by the ROUTER is a Submit or Cancel, read from its header's first
    bytes without decoding it (`protocol.encode` writes v, then type). A header written otherwise
    is not recognized and is answered in arrival order: only its turn depends on this."""
    header = frames[2] if len(frames) > 2 and len(frames[1]) == 0 else frames[1] if len(frames) > 1 else None
    if header is None:
        return False
    opening = header.buffer[:32].tobytes()
    return any(marker in opening for marker in _HEAVY_TYPES)


def _ignoring_peer(handler: Callable[[Any], Message | None]) -> Callable[[Any, access.Peer], Message | None]:
    """A handler of (message, peer) that is `handler` of the message alone."""
    return lambda message, peer: handler(message)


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
