"""The turn of each request in the socket loop: cheap ones first, heavy ones rationed (`HeavyLast`).

Each turn of the loop (`coordinator.server`) answers what is waiting, Submit and Cancel last: they
hold the loop longest (an experiment of `jobs.MAX_EXPERIMENT_JOBS` is written in one transaction
of many rows), so a heartbeat waits behind at most the one in hand. A heavy request (`is_heavy`,
read from the first bytes of its header, not decoded) is put aside and answered once no other
message waits, one at a time, the socket drained again after each; and while other requests keep
coming, no more often than `HEAVY_SHARE` of the loop's time allows. A peer with a request put aside
has its later ones put aside after it, and answered as soon as the one before them is, so that each
peer's replies keep the order of its requests.

Knows frames, not sockets or messages: the loop gives `HeavyLast.drain` a way to receive, a way to
answer, and a way to settle what was answered (the open batch's commit). Imports the standard
library, zmq's frames and msgpack only.
"""

from __future__ import annotations

import collections
import math
import time
from typing import Callable

import msgpack
import zmq

MAX_DRAIN = 1000
"""messages answered in one turn of the loop, before it comes back to the reaper and the stop flag"""
HEAVY_SHARE = 0.01
"""the most of the loop's time that Submits and Cancels (`is_heavy`) take while other requests
keep coming: after a heavy request of t seconds, the next one waits (1 / HEAVY_SHARE - 1) * t
(at most `HEAVY_WAIT_MAX_S`) unless nothing else arrived meanwhile. A heartbeat then meets a heavy
request in hand about one time in a hundred, so that heavy requests stay out of the heartbeats'
p99 (docs/benchmarks.md has the figures); with nothing else coming in (a script submitting a batch of jobs
before any worker joined), heavy requests run back to back."""
HEAVY_WAIT_MAX_S = 5.0
"""the longest a heavy request waits for its turn after the one before it: well within a `pbrl`
command's reply timeout (10 s), whatever the size of the request before"""
IDLE_POLL_MS = 100
"""how long the loop waits for a message when no heavy request put aside is due sooner"""

Frames = list[zmq.Frame]
"""a message as the ROUTER received it: the peer's identity, then its frames"""

_HEAVY_TYPES = tuple(msgpack.packb("type") + msgpack.packb(name) for name in ("Submit", "Cancel"))
"""how `protocol.encode` writes the type of a request that holds the loop longest, in the header's opening"""


def is_heavy(frames: Frames) -> bool:
    """Whether a message received by the ROUTER is a Submit or Cancel, read from its header's first
    bytes without decoding it (`protocol.encode` writes v, then type). A header written otherwise
    is not recognized and is answered in arrival order: only its turn depends on this."""
    header = frames[2] if len(frames) > 2 and len(frames[1]) == 0 else frames[1] if len(frames) > 1 else None
    if header is None:
        return False
    opening = header.buffer[:32].tobytes()
    return any(marker in opening for marker in _HEAVY_TYPES)


class HeavyLast:
    """The order in which one turn of the loop answers what it receives (module docstring); `clock`
    is monotonic seconds."""

    def __init__(self, share: float = HEAVY_SHARE, wait_max_s: float = HEAVY_WAIT_MAX_S,
                 max_drain: int = MAX_DRAIN, clock: Callable[[], float] = time.monotonic):
        self.share, self.wait_max_s, self.max_drain, self.clock = share, wait_max_s, max_drain, clock
        self.aside: collections.deque[Frames] = collections.deque()
        """Submits and Cancels put aside (frames as received), and the requests of their peers behind them, oldest first"""
        self._held: collections.Counter[bytes] = collections.Counter()
        """ROUTER identity -> its requests in `aside`"""
        self.not_before = 0.0
        """clock time before which no heavy request is answered while others come in (`HEAVY_SHARE`)"""
        self._cheap_since_heavy = False
        """whether a request other than a heavy one was answered since the last heavy one"""

    def drain(self, receive: Callable[[], Frames | None], answer: Callable[[Frames], None],
              settle: Callable[[], None]) -> None:
        """Answer what `receive()` gives (None: nothing waits), at most `max_drain` messages, cheap
        ones first; `settle()` after each round of them, before a heavy one is answered."""
        received = 0
        while True:
            while received < self.max_drain:
                frames = receive()
                if frames is None:
                    break
                received += 1
                identity = frames[0].bytes
                if self._held[identity] or is_heavy(frames):
                    self.aside.append(frames)
                    self._held[identity] += 1
                else:
                    answer(frames)
                    self._cheap_since_heavy = True
            settle()
            if not self.aside or (self._cheap_since_heavy and self.clock() < self.not_before):
                return
            frames = self.aside.popleft()
            self._held[frames[0].bytes] -= 1
            start = self.clock()
            answer(frames)
            end = self.clock()
            self.not_before = end + min(self.wait_max_s, (end - start) * (1 / self.share - 1))
            self._cheap_since_heavy = False
            self._release_held(answer)

    def _release_held(self, answer: Callable[[Frames], None]) -> None:
        """Answer the cheap requests put aside only because a heavy one of their peer came first,
        now that it has been answered (those behind another heavy one of their peer stay)."""
        blocked, kept = set(), collections.deque()
        for frames in self.aside:
            identity = frames[0].bytes
            if identity in blocked or is_heavy(frames):
                blocked.add(identity)
                kept.append(frames)
            else:
                self._held[identity] -= 1
                answer(frames)
        self.aside = kept

    def poll_timeout_ms(self) -> int:
        """How long the loop may wait for a message: `IDLE_POLL_MS`, less when a heavy request put aside is due."""
        if not self.aside:
            return IDLE_POLL_MS
        return max(0, min(IDLE_POLL_MS, math.ceil((self.not_before - self.clock()) * 1000)))
