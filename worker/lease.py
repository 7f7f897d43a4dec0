"""A task process's connection to the coordinator: every message it sends goes under its lease.

`Lease` wraps the one coordinator client (`contract.client.CoordinatorClient`, as a `WORKER`)
with the task's (task_id, lease_epoch), retries a request with `Backoff` until the coordinator
answers (it may be restarting, and the lease may still be valid when it is back; it takes a re-sent
message once) and while it answers `Error(busy)` (its blob thread has as many checkpoints in hand
as it takes: try again in a moment), and turns the other answers into exceptions:

- `Error(stale_lease)`: `StaleLease`, another worker owns the task now; the process stops at once,
  sending nothing more;
- any other `Error`: `TaskError`, retryable;
- the worker's main process gone (`check_parent`): `Orphaned`, its leases expire, the work is void.

Checkpoints are fetched through a `BlobCache` and verified by their SHA-256 (`fetch_blob`).

Imports from `coordinator` only `client`, `protocol` and `store`; no torch.
"""

from __future__ import annotations

import logging
import os
import time

from contract import protocol
from contract.client import CoordinatorClient, CoordinatorUnavailable
from contract.protocol import (
    MAX_ERROR_CHARS, VERSION_WAIT_S, CheckpointData, CheckpointMetadata, CheckpointRequest, CheckpointUpload, Error,
    ErrorCode, EvaluationResult, Message, MetricsRecord, MetricsReport, RolloutOffer, TaskDone, TaskFailed,
    TrainResult, VersionPending, VersionReady, VersionRequest,
)
from contract.store import BlobCache, StoreError, sha256_hex

log = logging.getLogger(__name__)

TASK_REPLY_TIMEOUT_S = 30.0
"""How long a task process waits for the reply to one request before it presumes the coordinator
gone and reconnects. Longer than a heartbeat's: a checkpoint upload is hashed, written and fsynced
by a coordinator that may be busy with many workers."""
VERSION_REPLY_TIMEOUT_S = VERSION_WAIT_S + 5.0
"""The same for a `VersionRequest`, which the coordinator holds up to `VERSION_WAIT_S`: a request
lost with a restarted coordinator is asked again after this long, not after `TASK_REPLY_TIMEOUT_S`."""
WAITING_LOG_S = 30.0
"""How often a learner waiting for a version logs what holds it up."""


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
    A request answered `Error(busy)` is sent again after the same backoff.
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

    def request(self, msg: Message, reply_timeout_s: float | None = None) -> Message:
        """The coordinator's answer to `msg`; StaleLease for `Error(stale_lease)`, TaskError for other errors."""
        while True:
            self.check_parent()
            try:
                reply = self.client.request(msg, reply_timeout_s or self._reply_timeout_s)
            except CoordinatorUnavailable as error:
                delay = self._backoff.next()
                log.warning("task %d: %s; retrying %s in %.0f s", self.task_id, error, type(msg).__name__, delay)
                time.sleep(delay)
                continue
            if not (isinstance(reply, Error) and reply.code == ErrorCode.BUSY):
                break
            delay = self._backoff.next()
            log.info("task %d: %s; retrying %s in %.0f s", self.task_id, reply.message, type(msg).__name__, delay)
            time.sleep(delay)
        self._backoff.reset()
        if isinstance(reply, Error):
            if reply.code == ErrorCode.STALE_LEASE:
                raise StaleLease(reply.message)
            raise TaskError(f"the coordinator refused {type(msg).__name__}: {reply.code}: {reply.message}",
                            retryable=True)
        return reply

    def report_metrics(self, records: list[MetricsRecord]) -> None:
        self.request(MetricsReport(self.task_id, self.lease_epoch, records))

    def upload_checkpoint(self, blob: bytes, metadata: CheckpointMetadata) -> str:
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

    def version(self, policy_id: str, iteration: int) -> tuple[bytes, float | None]:
        """Another policy of this spread job at a version (`coordinator.phases`): (its checkpoint blob,
        verified by its hash, and the mean return of the iteration that made it). Waits until that
        version is published, logging what holds it up every `WAITING_LOG_S`. Not cached on disk:
        each version is played once, and a population's would fill the cache."""
        start = last_log = time.monotonic()
        while True:
            reply = self.request(VersionRequest(self.task_id, self.lease_epoch, policy_id, iteration),
                                 VERSION_REPLY_TIMEOUT_S)
            if isinstance(reply, VersionReady):
                break
            if not isinstance(reply, VersionPending):
                raise TaskError(f"{policy_id} version {iteration}: the coordinator answered with a "
                                f"{type(reply).__name__}", retryable=True)
            if time.monotonic() - last_log >= WAITING_LOG_S:
                last_log = time.monotonic()
                log.info("task %d: waiting %.0f s at the barrier for %s", self.task_id, last_log - start,
                         reply.waiting)
        blob = self.fetch_checkpoint(reply.sha256)
        if sha256_hex(blob) != reply.sha256:
            raise TaskError(f"{policy_id} version {iteration}: checkpoint {reply.sha256} arrived damaged",
                            retryable=True)
        return blob, reply.episode_return_mean

    def offer_rollouts(self, endpoint: str, credentials, helpers: int) -> None:
        """Ask the coordinator for `helpers` rollout helpers at `endpoint` (a `HelperCredentials`'s keys)."""
        self.request(RolloutOffer(self.task_id, self.lease_epoch, endpoint, credentials.server_public,
                                  credentials.client_public, credentials.client_secret, helpers))

    def done(self, result: TrainResult | EvaluationResult) -> None:
        self.request(TaskDone(self.task_id, self.lease_epoch, result))

    def failed(self, error: str, retryable: bool) -> None:
        """Report the task failed; an error over `MAX_ERROR_CHARS` is cut to its beginning."""
        if len(error) > MAX_ERROR_CHARS:
            error = error[:MAX_ERROR_CHARS - 9] + " ... (cut)"
        self.request(TaskFailed(self.task_id, self.lease_epoch, error, retryable))


def fetch_blob(lease: Lease, cache: BlobCache, sha256: str) -> bytes:
    """A checkpoint from the cache, or fetched from the coordinator and cached; verified by its hash."""
    try:
        return cache.get_or_fetch(sha256, lease.fetch_checkpoint)
    except StoreError as error:
        # An invalid hash in the spec (InvalidHashError is a ValueError) fails again; bytes damaged
        # on the way here may arrive intact next time.
        raise TaskError(str(error), retryable=not isinstance(error, ValueError)) from None
