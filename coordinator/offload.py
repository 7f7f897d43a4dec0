"""Work the coordinator's loop hands off to threads of its own: `Offload`.

The socket loop (`coordinator.server`) answers every request in turn, so a request whose work takes
long would hold up every other one. Such work is submitted here instead: `Offload.submit(work,
peer, done)` runs `work()` on one of the offload's threads and calls `done(result)` there when it
ends (with `Error internal` if it raised); the server posts that back to its loop, which sends the
reply (`coordinator.replies.LaterReplies`). Two offloads exist: the queries' (`coordinator.queries`, four
threads) and the checkpoint blobs' (`Coordinator.blobs`, one thread: hashing, verifying and
writing uploads, reading the blobs asked for).

Bounded: each piece of work has a cost (1 by default; a blob's: its bytes). At most `max_in_flight`
of cost runs or waits at once (one piece is always taken when nothing else is in hand, whatever its
cost), and at most `max_per_peer` pieces of one connection: past either, `submit` answers at once
with Error busy ("try again in a moment"), which the `pbrl` commands and the task processes retry.
What waits holds its request's memory, so this bounds memory too.

Below the loop: the threads lower their own scheduling priority (`THREAD_NICENESS`), so that they
use the cores the loop leaves idle, and the loop, when it has a request to answer, runs first.

Imports the standard library and `contract.protocol` only.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Hashable

from contract.protocol import Error, ErrorCode

log = logging.getLogger(__name__)

THREAD_NICENESS = 10
"""how much lower the operating system puts an offload's threads than the coordinator's loop (nice
increment, per thread): their work may use every core the loop leaves idle, but when the loop has a
request to answer, the scheduler runs it first"""


def _yield_to_the_loop() -> None:
    # Linux schedules threads as tasks of their own: a thread's niceness is set by its id.
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), THREAD_NICENESS)
    except (AttributeError, OSError):  # another system, or not permitted: the loop just shares
        pass


class Offload:
    """Runs callables on `threads` threads of its own, at most `max_in_flight` of cost and
    `max_per_peer` pieces per peer at once; `what` names the pieces in the busy error (plural:
    "queries"), `unit` the cost where it is not a count of them ("bytes")."""

    def __init__(self, name: str, threads: int, max_in_flight: int, max_per_peer: int, what: str,
                 unit: str | None = None):
        self.name = name
        self.max_in_flight = max_in_flight
        self.max_per_peer = max_per_peer
        self.what, self.unit = what, unit
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix=name, initializer=_yield_to_the_loop)
        self._lock = threading.Lock()
        self._pieces: collections.Counter = collections.Counter()  # peer -> pieces running or waiting
        self._cost = 0

    def close(self) -> None:
        """Wait for the work running now; what waits is dropped (its `done` is never called)."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    @property
    def in_flight(self) -> int:
        """Cost of the work running or waiting for a thread."""
        with self._lock:
            return self._cost

    def submit(self, work: Callable[[], Any], peer: Hashable, done: Callable[[Any], None],
               cost: int = 1) -> Error | None:
        """Run `work()` on a thread and call `done(result)` there when it ends (`Error internal` if it
        raised; never raises into the pool): None. Or, when `peer` or everyone has as much in hand as
        allowed, Error busy at once, and nothing runs."""
        with self._lock:
            mine = self._pieces[peer]
            if mine >= self.max_per_peer or (self._cost and self._cost + cost > self.max_in_flight):
                unit = f" {self.unit}" if self.unit else ""
                why = (f"this connection has {mine} {self.what} running or waiting" if mine >= self.max_per_peer
                       else f"{self._cost:,}{unit} of {self.what} are running or waiting" if self.unit
                       else f"{self._cost} {self.what} are running or waiting")
                return Error(ErrorCode.BUSY, f"the coordinator is busy ({why}; at most {self.max_per_peer} per "
                                             f"connection and {self.max_in_flight:,}{unit} in all): try again in a "
                                             f"moment")
            self._pieces[peer] += 1
            self._cost += cost

        def run() -> None:
            try:
                try:
                    result = work()
                except Exception as error:  # noqa: BLE001 -- a bug must cost one request, not its thread
                    log.exception("%s failed", self.name)
                    result = Error(ErrorCode.INTERNAL, f"{type(error).__name__}: {error}")
            finally:
                with self._lock:
                    self._cost -= cost
                    self._pieces[peer] -= 1
                    if not self._pieces[peer]:
                        del self._pieces[peer]
            try:
                done(result)
            except Exception:  # noqa: BLE001
                log.exception("could not deliver the reply of a %s", self.name)

        self._pool.submit(run)
        return None
