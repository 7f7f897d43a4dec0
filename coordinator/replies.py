"""Replies: each one made so that a bug costs one request (`guarded`, `encoded`), and those that come
after the loop has moved on (`LaterReplies`).

Off the loop: work that takes long runs on threads of its own, each set a `coordinator.offload.Offload`
below the loop in priority, and the loop sends the reply when the work is done; meanwhile it answers
everything else. A handler of the socket loop (`coordinator.server`) hands its work off with
`LaterReplies.defer`, which gives it to an offload with a callback; the offload's thread posts the
reply (or a step to run on the loop first, `finish`) back to the loop through an inproc socket the
loop polls (`LaterReplies.open`), and the loop runs what was posted, in the order it was posted
(`run_posted`), and sends the reply to the peer the request came from. The database stays the loop's:
a `finish` that records runs on the loop, never on an offload's thread.

Only while the loop answers a message (`answering`) is work handed off (`deferring`): a caller of
`Coordinator.handle` (tests, tools) gets every reply from it, the same steps run in a row.

Imports zmq, sqlalchemy's errors and `contract.protocol` only.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
from typing import Any, Callable, Iterator

import zmq
from sqlalchemy.exc import SQLAlchemyError

from contract.protocol import Error, ErrorCode, Message, ProtocolError, encode

log = logging.getLogger("coordinator.server")  # a part of the server: it logs as the server always has


def guarded(what: str, answer: Callable[[], Message | None]) -> Message | None:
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


def encoded(reply: Message, what: str) -> list:
    """The frames of `reply` to a `what`; those of an Error saying why, when it cannot be encoded (logged)."""
    try:
        return encode(reply)
    except ProtocolError as error:
        log.error("could not encode the reply to a %s: %s", what, error)
        return encode(Error(error.code, f"the reply could not be encoded: {error.message}"))


class LaterReplies:
    """The replies the loop sends once work handed off it is done (module docstring)."""

    def __init__(self):
        self.reply_to: list[bytes] | None = None
        """the ROUTER identity (and REQ delimiter) of the message in hand, while the loop answers it"""
        self._router: zmq.Socket | None = None
        self._wakeups: zmq.Socket | None = None
        """the loop's end of the inproc socket: one empty frame for each thing posted"""
        self._push: zmq.Socket | None = None
        """the offloads' threads' end, under `_lock`; None when no loop takes posts"""
        self._lock = threading.Lock()
        self._posted: collections.deque[Callable[[], None]] = collections.deque()
        """what the offloads' threads left for the loop to run (`post`), oldest first"""

    def open(self, context: zmq.Context, router: zmq.Socket) -> zmq.Socket:
        """Take posts for the loop that answers on `router`; the socket it polls to learn of them."""
        self._wakeups = context.socket(zmq.PULL)
        self._wakeups.linger = 0
        address = f"inproc://deferred-replies-{id(self)}"
        self._wakeups.bind(address)
        self._push = context.socket(zmq.PUSH)
        self._push.linger = 0
        self._push.connect(address)
        self._router = router
        return self._wakeups

    def close(self) -> None:
        """Stop taking posts (what is posted from now on is dropped) and close the sockets `open` made."""
        with self._lock:
            if self._push is not None:
                self._push.close()
            self._push = None
            self._posted.clear()
        self._router = None
        if self._wakeups is not None:
            self._wakeups.close()
            self._wakeups = None

    @contextlib.contextmanager
    def answering(self, reply_to: list[bytes]) -> Iterator[None]:
        """While the loop answers the message whose reply goes to `reply_to`."""
        self.reply_to = reply_to
        try:
            yield
        finally:
            self.reply_to = None

    @property
    def deferring(self) -> bool:
        """Whether a handler hands its work off the loop: while the loop answers a message. A caller of
        `Coordinator.handle` (tests, tools) gets the reply here and now."""
        return self.reply_to is not None and self._push is not None

    def send(self, reply_to: list[bytes], frames: list, track: bool = False) -> zmq.MessageTracker | None:
        """On the loop: send `frames` to `reply_to` (tracked: the tracker of its frames)."""
        return self._router.send_multipart([*reply_to, *frames], copy=False, track=track)

    def defer(self, what: str, submit: Callable[[Any, Callable[[Any], None]], Error | None],
              finish: Callable[[Any], Message | None] | None = None) -> Error | None:
        """Hand the work of the message in hand (a `what`) off the loop: `submit(peer, done)` gives it to
        an `Offload`, whose Error busy is the reply at once. Once the work is done, its result is the
        reply: encoded on the offload's thread and sent by the loop; or, with `finish`, `finish(result)`
        is run on the loop first, and its return is the reply (None: `finish` sent one itself)."""
        reply_to = self.reply_to

        def done(result: Any) -> None:  # on the offload's thread
            if finish is None:
                frames = encoded(result, what)
                self.post(lambda: self.send(reply_to, frames))
            else:
                self.post(lambda: self._finish(reply_to, what, finish, result))

        return submit(reply_to[0], done)

    def post(self, action: Callable[[], None]) -> None:
        """On an offload's thread: have the loop run `action` at its next turn (dropped once `close`d)."""
        with self._lock:
            if self._push is not None:
                self._posted.append(action)
                self._push.send(b"")

    def run_posted(self) -> None:
        """On the loop: run what the offloads' threads posted, in the order they posted it."""
        while True:
            try:
                self._wakeups.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
        while self._posted:
            self._posted.popleft()()

    def _finish(self, reply_to: list[bytes], what: str, finish: Callable[[Any], Message | None], result: Any) -> None:
        reply = guarded(what, lambda: finish(result))
        if reply is not None:
            self.send(reply_to, encoded(reply, what))
