"""Flow control of checkpoint blobs: how much of them may be in the coordinator's hands at once, in
all and for one connection (`blob_offload`, `CheckpointFlow`).

Checkpoint blobs go through one blob thread (`blob_offload`, an `coordinator.offload.Offload`):
an upload is checked on the loop (metadata, lease, policy), its blob hashed, checked against the
store's quota and written (with its fsyncs) on the blob thread, then recorded on the loop, which
answers (`coordinator.results`); a CheckpointRequest's blob is read and re-hashed on the blob thread,
and sent by the loop. One thread keeps the store's writes in order and its quota's count of bytes
with a single writer. At most `MAX_BLOB_BYTES_IN_FLIGHT` of blobs is in its hands or waiting for it,
and 2 requests of one connection (`MAX_BLOB_WORK_PER_PEER`); past that, Error busy (the task
processes retry). A received upload's blob is a view of its frame, not a copy (`protocol.decode`,
`blob_views_for`).

A blob read is then queued to its connection by libzmq, which may hold it long after the loop sent
it: a peer that asks and never reads would hold one blob's memory per request. `CheckpointFlow`
counts the bytes being read for each connection and those queued to it that libzmq has not written
yet (by the tracker of each `CheckpointData` sent), and refuses a CheckpointRequest past
`MAX_CHECKPOINT_BYTES_IN_FLIGHT_PER_PEER` for its connection or `MAX_CHECKPOINT_BYTES_IN_FLIGHT` in
all with Error busy: such a peer holds one blob's memory, not one per request.

Imports zmq, `contract.protocol` and `coordinator.offload` only.
"""

from __future__ import annotations

import collections
import zmq

from contract.protocol import Error, ErrorCode
from coordinator.offload import Offload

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
MAX_CHECKPOINT_BYTES_IN_FLIGHT_PER_PEER = 64 * 1024**2
"""checkpoint bytes being read for one connection, or sent to it and not yet written to it, past which
a CheckpointRequest is answered Error busy (one blob of any size is always sent when none is pending)"""
MAX_CHECKPOINT_BYTES_IN_FLIGHT = 2 * 1024**3
"""the same, for all connections together"""


def blob_offload() -> Offload:
    """The blob thread (module docstring)."""
    return Offload("checkpoint", BLOB_THREADS, MAX_BLOB_BYTES_IN_FLIGHT, MAX_BLOB_WORK_PER_PEER,
                   what="checkpoint uploads and reads", unit="bytes")


class CheckpointFlow:
    """The checkpoint bytes on their way to each connection (ROUTER identity), on the loop only:
    being read for it (`reading`), or sent to it and not yet written by libzmq (`queued`)."""

    def __init__(self, per_peer: int = MAX_CHECKPOINT_BYTES_IN_FLIGHT_PER_PEER,
                 total: int = MAX_CHECKPOINT_BYTES_IN_FLIGHT):
        self.per_peer, self.total = per_peer, total
        self.reading: collections.Counter[bytes] = collections.Counter()
        """ROUTER identity -> bytes of the blobs being read for its CheckpointRequests"""
        self.queued: dict[bytes, list[tuple[zmq.MessageTracker, int]]] = {}
        """ROUTER identity -> (tracker, bytes) of each CheckpointData libzmq may not have sent yet"""

    def busy(self, identity: bytes) -> Error | None:
        """Error busy when `identity`'s connection, or all together, have as many bytes on their way
        as allowed; None when one more blob may be read for it."""
        for key in list(self.queued):
            pending = [(tracker, size) for tracker, size in self.queued[key] if not tracker.done]
            if pending:
                self.queued[key] = pending
            else:
                del self.queued[key]
        mine = self.reading[identity] + sum(size for _, size in self.queued.get(identity, ()))
        everyone = sum(self.reading.values()) + sum(size for blobs in self.queued.values() for _, size in blobs)
        if mine < self.per_peer and everyone < self.total:
            return None
        whose = "this connection has" if mine >= self.per_peer else "all peers have"
        return Error(ErrorCode.BUSY, f"{whose} {max(mine, everyone):,} bytes of checkpoints not read yet: read "
                                     f"the replies, then try again")

    def read_begins(self, identity: bytes, size: int) -> None:
        """A blob of `size` bytes is being read for `identity`."""
        self.reading[identity] += size

    def read_ends(self, identity: bytes, size: int) -> None:
        """The blob `read_begins` counted was read (or could not be)."""
        self.reading[identity] -= size
        if self.reading[identity] <= 0:
            del self.reading[identity]

    def sent(self, identity: bytes, tracker: zmq.MessageTracker, size: int) -> None:
        """A blob of `size` bytes was sent to `identity`, queued by libzmq until `tracker.done`."""
        self.queued.setdefault(identity, []).append((tracker, size))
