"""Optimistic transaction batches: requests that wait together, answered in one transaction (`Batches`).

A cluster's bursts (a thousand workers joining at once, or all finishing equal tasks in the same
second) are Readys, claiming Heartbeats and TaskDones, each a few statements whose cost is mostly
the transaction around them. When such a message finds others waiting behind it, it and the
messages of those types (`BATCHED`) that follow are handled in one transaction
(`coordinator.db.TurnSessions`), and the batch commits, and only then are its replies sent: when a
message of another type comes, when nothing more waits, or after `MAX_BATCH_MESSAGES` or
`MAX_BATCH_S`, whichever comes first. The price of a batch is at most that long a wait for its
first reply, which is why a request with none waiting behind it is answered alone, at once.

A batch is optimistic: a request that raises out of its session's block spoils it, and the whole
batch is rolled back and its requests handled again one at a time, each in a transaction of its
own; so is a batch whose commit fails, after the in-memory mirrors of the leases are dropped and
read again (the `lost` callback: `Scheduler.batch_lost`).

Knows decoded messages and who to answer, not sockets: the loop (`coordinator.server`) asks
`admit` whether a message joins the open batch, `add`s its reply, and `end`s the batch with a way
to send its replies. Imports sqlalchemy's errors, `contract.protocol` and `coordinator.db`'s
sessions only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from typing import Callable

from sqlalchemy.exc import SQLAlchemyError

from contract.protocol import Heartbeat, Message, Ready, TaskDone
from coordinator import access
from coordinator.db import TurnSessions

log = logging.getLogger("coordinator.server")  # a part of the server: it logs as the server always has

BATCHED = (Ready, Heartbeat, TaskDone)
"""the messages handled in batches, one transaction each (module docstring)"""
MAX_BATCH_MESSAGES = 256
"""the most messages in one batch"""
MAX_BATCH_S = 0.005
"""the longest a batch stays open: its first reply waits for its commit, so at most this long plus the
message in hand and the commit"""


@dataclasses.dataclass
class Batched:
    """A request of the open batch."""

    reply_to: list[bytes]
    """the ROUTER identity (and REQ delimiter) its reply goes to"""
    message: Message
    peer: access.Peer
    reply: Message | None


Send = Callable[[list[bytes], Message | None, Message], None]
"""send(reply_to, reply, message): send the reply (None: none) to `message`"""


class _SpoiledBatch(Exception):
    """Raised into a batch's transaction to roll it back."""


class Batches:
    """The open batch of `sessions`' requests, and its end. `handle(message, peer)` answers a
    request again, alone, when its batch was lost; `lost()` first drops what the lost batch changed
    in memory. `clock`: monotonic seconds."""

    def __init__(self, sessions: TurnSessions, handle: Callable[[Message, access.Peer], Message | None],
                 lost: Callable[[], None], max_messages: int = MAX_BATCH_MESSAGES, max_s: float = MAX_BATCH_S,
                 clock: Callable[[], float] = time.monotonic):
        self.sessions, self.handle, self.lost = sessions, handle, lost
        self.max_messages, self.max_s, self.clock = max_messages, max_s, clock
        self.requests: list[Batched] = []
        """the requests of the open batch and their replies, sent once it commits"""
        self.transaction: contextlib.AbstractContextManager | None = None
        """the open batch's (`TurnSessions.batch`); None when none is open"""
        self._opened = 0.0
        """clock time the open batch began"""

    def admit(self, message: Message | None, more_waiting: Callable[[], bool]) -> bool:
        """Whether `message` is handled in the open batch, opened here if need be: a `BATCHED`
        message, while a batch is open or `more_waiting()`. Only a backlog is batched: a request
        that finds no other waiting behind it is answered at once, in a transaction of its own,
        since a batch's replies wait for its end."""
        if not isinstance(message, BATCHED) or (self.transaction is None and not more_waiting()):
            return False
        if self.transaction is None:
            self.transaction = self.sessions.batch()
            self.transaction.__enter__()
            self._opened = self.clock()
        return True

    def add(self, reply_to: list[bytes], message: Message, peer: access.Peer, reply: Message | None) -> bool:
        """Keep the reply to a request admitted, until the batch's end; whether the batch is full or
        has been open long enough, and is to end now."""
        self.requests.append(Batched(reply_to, message, peer, reply))
        return len(self.requests) >= self.max_messages or self.clock() - self._opened >= self.max_s

    def end(self, send: Send) -> None:
        """Commit the open batch, then send its replies. A spoiled batch (`TurnSessions`), or one whose
        commit failed, is rolled back and its requests handled again, each in a transaction of its own."""
        if self.transaction is None:
            return
        batch, self.requests = self.requests, []
        transaction, self.transaction = self.transaction, None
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
            self.lost()
            for request in batch:
                request.reply = self.handle(request.message, request.peer)
        for request in batch:
            send(request.reply_to, request.reply, request.message)
