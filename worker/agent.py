"""The main process of `worker join`: registration, heartbeats, the task processes, reconnects.

`Agent.run` is one loop (rq's `Worker.work`): check for a stop, reap finished task processes,
talk to the coordinator once per heartbeat interval, wait. Talking is

    Ready(worker_id, hostname, cores, device, procs)   -> Registered(heartbeat_interval_s, heartbeat_timeout_s, lease_s)
    Heartbeat(worker_id, leases held by the children, rollout helpers run)
                                                        -> HeartbeatReply(stale, tasks, rollouts, stale_rollouts)

and the coordinator assigns up to (procs - held) tasks in a heartbeat's reply. Each task runs in
a process of its own (`worker.task.run_task`, spawn context, handed its `TaskAssigned`) that has
its own connection; this process only starts, watches and stops them:

- a lease the coordinator calls stale: its process is terminated (its results would be discarded);
- a task process that dies without having reported (killed, out of memory): `TaskFailed`,
  retryable, so the task is re-placed now rather than when its lease expires;
- `Error(unknown_worker)` (the coordinator lost or never had our row): `Ready` again.

A proc that no task takes may run a **rollout helper** instead (`worker.task.run_rollout_helper`):
a process that connects to a learner on another worker, named in the reply's `rollouts`, and
plays shares of its rollouts until the learner says Disconnect. Helpers hold no lease and give
way: one the coordinator lists in `stale_rollouts` (its learner's lease ended, or a task needs
its proc) is terminated before the reply's tasks start, and a stopping worker stops its helpers
at once.

A coordinator that does not answer within `HEARTBEAT_LIVENESS` heartbeat intervals is presumed
gone (the zguide's Paranoid Pirate): the socket is closed and reconnected, and `Ready` re-sent
after an exponential backoff of `RECONNECT_INITIAL_S` up to `RECONNECT_MAX_S`. The task processes
keep running meanwhile: their leases may still be valid when the coordinator is back, and they
retry their own requests until it is.

The `procs` announced in `Ready` is how many tasks this worker will hold at once *now*: it shrinks
to what is running when a warm stop is asked for or `max_tasks` is nearly reached, so that the
coordinator assigns nothing that would not be run. Stopping follows rq: the first
`request_stop` is a warm stop (finish running tasks, take no new ones), the second, or
`request_force_stop`, a cold one (terminate the task processes, give their tasks back).

Imports from `coordinator` only `client` (the one coordinator client, as a `WORKER`) and
`protocol`, and no torch: this process never trains.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import multiprocessing.connection
import os
import random
import socket
import time
from pathlib import Path

import zmq

from contract import protocol
from contract.client import WORKER, CoordinatorClient, CoordinatorUnavailable
from contract.protocol import (
    CurveKeys, Disconnect, Error, ErrorCode, Heartbeat, HeartbeatReply, Message, Ready, Registered, RolloutAssigned,
    TaskAssigned, TaskFailed,
)
from worker.lease import Backoff
from worker.processes import join_or_kill
from worker.task import TaskOptions, run_rollout_helper, run_task

log = logging.getLogger(__name__)

POLL_S = 0.2
"""The longest the loop sleeps between looks at stop requests and task processes (seconds)."""

TERMINATE_GRACE_S = 5.0
"""How long a terminated task process gets to exit before it is killed (seconds)."""

STALE_GRACE_S = 3.0
"""How long a task process whose lease ended may take to exit by itself before it is terminated (seconds)."""

GIVE_BACK_TIMEOUT_S = 2.0
"""How long a stopping worker waits for each reply when it gives its tasks back (seconds)."""

DISCONNECT_LINGER_S = 0.5
"""How long the last message, `Disconnect`, may take to leave before the socket is dropped (seconds)."""

DEFAULT_ROLLOUT_PROCS = 0
"""Rollout processes per training task unless `--rollout-procs` says otherwise: none, rollouts are
played in the task process. Chosen by measurement (`tests/benchmarks/bench_service.py`, figures in
docs/benchmarks.md): the learner waits while its rollouts are played, so one rollout process only
adds the transfer of weights and trajectories, and on few cores it is slower than none. K > 0 is
for hosts with many cores, where K processes step K shares of the env copies at once while a
single process would keep the learner waiting."""


@dataclasses.dataclass(frozen=True)
class WorkerConfig:
    """One worker's settings, resolved by `worker.cli`."""

    endpoint: str
    """the coordinator's ZeroMQ address, e.g. "tcp://10.0.0.1:5555" """
    worker_id: str
    """stable for this process's life, so that its leases are recognized after a reconnect"""
    procs: int
    """task processes run at once"""
    cores: int
    """CPU cores this worker may use; each task process gets cores // procs torch threads"""
    device: str = "cpu"
    cache_dir: Path = Path("checkpoint-cache")
    max_tasks: int | None = None
    """exit once this many tasks ended (rq's max_jobs; for tests), None: run until stopped"""
    keys: CurveKeys | None = None
    """CURVE keys; None for plaintext (loopback only, `--insecure`)"""
    rollout_procs: int = DEFAULT_ROLLOUT_PROCS
    """rollout processes each training task starts (0: it plays its rollouts itself); they share
    the task's torch threads, since the task waits while they play"""
    data_host: str = "127.0.0.1"
    """the address of this host that other workers' rollout helpers reach its learners at"""
    reconnect_initial_s: float = protocol.RECONNECT_INITIAL_S
    reconnect_max_s: float = protocol.RECONNECT_MAX_S

    @property
    def torch_threads(self) -> int:
        return max(1, self.cores // self.procs)


def default_worker_id() -> str:
    """hostname-pid: unique among the workers of a cluster, and the same across reconnects."""
    return f"{socket.gethostname()}-{os.getpid()}"


@dataclasses.dataclass
class _HelperProcess:
    lease: tuple[int, int]
    """(task_id, lease_epoch) of the learner it plays for"""
    process: multiprocessing.process.BaseProcess
    started_at: float


@dataclasses.dataclass
class _TaskProcess:
    task_id: int
    lease_epoch: int
    job_id: int
    kind: str
    process: multiprocessing.process.BaseProcess
    started_at: float
    stopped_by_us: bool = False
    """terminated on purpose (stale lease, cold stop): its end is not reported as a crash"""
    stale_since: float | None = None
    """when the coordinator first said its lease is over (monotonic seconds)"""


class Agent:
    """A worker's main process: see the module docstring."""

    def __init__(self, config: WorkerConfig, context: zmq.Context | None = None):
        self.config = config
        self._client = CoordinatorClient(config.endpoint, config.keys, advice=WORKER, context=context)
        self._mp = multiprocessing.get_context("spawn")
        self._tasks: dict[int, _TaskProcess] = {}
        self._helpers: dict[tuple[int, int], _HelperProcess] = {}
        self._helpers_started = 0  # for unique helper ids
        self._started = 0  # tasks started, for max_tasks
        self._ended = 0
        self._warm_stop = False
        self._cold_stop = False
        # Until the coordinator says otherwise in its reply to Ready.
        self._heartbeat_interval_s = protocol.HEARTBEAT_INTERVAL_S
        self._registered_procs: int | None = None  # the procs announced by the last Ready, None: not registered
        self._backoff = Backoff(config.reconnect_initial_s, config.reconnect_max_s)
        self._rng = random.Random()  # heartbeat jitter: unseeded, so that workers drift apart
        self._next_contact = 0.0  # time.monotonic() of the next request
        self._pending_failures: list[TaskFailed] = []  # crashed tasks, reported at the next contact

    # --- stopping (called from signal handlers: they only set flags) ------------------------------

    def request_stop(self) -> None:
        """First call: a warm stop. Second call: a cold stop."""
        if self._warm_stop:
            self.request_force_stop()
            return
        self._warm_stop = True
        log.info("warm stop: finishing %d running task(s), taking no new ones (again for a cold stop)",
                 len(self._tasks))

    def request_force_stop(self) -> None:
        self._warm_stop = self._cold_stop = True
        log.info("cold stop: terminating %d running task(s)", len(self._tasks))

    @property
    def tasks_ended(self) -> int:
        return self._ended

    # --- the loop -------------------------------------------------------------------------------

    def run(self) -> None:
        """Work until stopped (or `max_tasks` ended); always hands running tasks back when leaving."""
        log.info("worker %s joining %s with %d process(es) on %s, %d torch thread(s) each",
                 self.config.worker_id, self.config.endpoint, self.config.procs, self.config.device,
                 self.config.torch_threads)
        try:
            while True:
                self._reap()
                if self._finished_taking():
                    self._stop_helpers(list(self._helpers))
                if self._cold_stop or (self._finished_taking() and not self._tasks):
                    break
                if time.monotonic() >= self._next_contact:
                    self._contact()
                self._wait(min(POLL_S, max(0.0, self._next_contact - time.monotonic())))
        finally:
            self._teardown()

    def _finished_taking(self) -> bool:
        """Whether this worker takes no more tasks: stopping, or `max_tasks` started."""
        return self._warm_stop or (self.config.max_tasks is not None and self._started >= self.config.max_tasks)

    def _capacity(self) -> int:
        """How many tasks this worker will hold at once from now on (the `procs` it announces)."""
        if self._finished_taking():
            return len(self._tasks)
        if self.config.max_tasks is None:
            return self.config.procs
        return min(self.config.procs, len(self._tasks) + self.config.max_tasks - self._started)

    def _wait(self, timeout_s: float) -> None:
        """Sleep up to `timeout_s`, waking early when a task process ends."""
        sentinels = [t.process.sentinel for t in [*self._tasks.values(), *self._helpers.values()]]
        if sentinels:
            multiprocessing.connection.wait(sentinels, timeout_s)
        else:
            time.sleep(timeout_s)

    # --- talking to the coordinator ---------------------------------------------------------------

    def _reply_timeout_s(self) -> float:
        return self._heartbeat_interval_s * protocol.HEARTBEAT_LIVENESS

    def _contact(self) -> None:
        """One round with the coordinator: (re-)register if needed, report crashes, heartbeat."""
        try:
            if self._registered_procs != self._capacity():
                self._register()
            while self._pending_failures:
                self._request(self._pending_failures[0])
                self._pending_failures.pop(0)
            self._heartbeat()
        except CoordinatorUnavailable as error:
            self._registered_procs = None
            delay = self._backoff.next()
            log.warning("coordinator unavailable (%s); reconnecting in %.1f s, %d task(s) keep running",
                        error, delay, len(self._tasks))
            self._next_contact = time.monotonic() + delay
            return
        self._backoff.reset()
        self._next_contact = time.monotonic() + protocol.heartbeat_delay(self._heartbeat_interval_s, self._rng)

    def _request(self, msg: Message, answer: type | None = None) -> Message:
        """The coordinator's reply to `msg`: an `answer` (any type when None) or an `Error`, logged
        (a reply of another type stands as `Error(unexpected_reply)`)."""
        reply = self._client.request(msg, self._reply_timeout_s())
        if not isinstance(reply, Error) and answer is not None and not isinstance(reply, answer):
            log.error("the coordinator answered %s with a %s; ignored", type(msg).__name__, type(reply).__name__)
            return Error(ErrorCode.UNEXPECTED_REPLY, type(reply).__name__)
        if isinstance(reply, Error) and reply.code != ErrorCode.UNKNOWN_WORKER:
            log.error("the coordinator refused %s: %s: %s", type(msg).__name__, reply.code, reply.message)
        return reply

    def _register(self) -> None:
        procs = self._capacity()
        cfg = self.config
        reply = self._request(Ready(cfg.worker_id, socket.gethostname(), cfg.cores, cfg.device, procs), Registered)
        if isinstance(reply, Registered):
            if reply.heartbeat_interval_s > 0:
                self._heartbeat_interval_s = reply.heartbeat_interval_s
            if self._registered_procs is None:
                log.info("registered with %s as %s (heartbeat every %g s)", cfg.endpoint, cfg.worker_id,
                         self._heartbeat_interval_s)
            self._registered_procs = procs

    def _heartbeat(self) -> None:
        if self._registered_procs is None:
            return  # Ready was refused; it is tried again at the next contact
        leases = [(t.task_id, t.lease_epoch) for t in self._tasks.values()]
        reply = self._request(Heartbeat(self.config.worker_id, leases, list(self._helpers)), HeartbeatReply)
        if isinstance(reply, Error):
            if reply.code == ErrorCode.UNKNOWN_WORKER:
                log.warning("the coordinator does not know this worker; registering again")
                self._registered_procs = None
                self._next_contact = 0.0
            return
        for task_id, lease_epoch in reply.stale:
            self._stop_stale(task_id, lease_epoch)
        # Before the tasks: a task may take a helper's proc.
        self._stop_helpers(reply.stale_rollouts)
        for task in reply.tasks:
            self._start(task)
        for assignment in reply.rollouts:
            self._start_helper(assignment)

    # --- task processes ---------------------------------------------------------------------------

    def _options(self) -> TaskOptions:
        cfg = self.config
        return TaskOptions(endpoint=cfg.endpoint, keys=cfg.keys, cache_dir=str(cfg.cache_dir), device=cfg.device,
                           torch_threads=cfg.torch_threads, parent_pid=os.getpid(),
                           log_level=logging.getLogger().getEffectiveLevel(), rollout_procs=cfg.rollout_procs,
                           data_host=cfg.data_host)

    def _start(self, task: TaskAssigned) -> None:
        if len(self._tasks) + len(self._helpers) >= self._capacity():
            # Only a coordinator that ignored the procs announced can get here; give it back at once.
            log.warning("no room for task %d (stopping or full); giving it back", task.task_id)
            self._request(TaskFailed(task.task_id, task.lease_epoch,
                                     f"worker {self.config.worker_id} had no room for it", retryable=True))
            return
        options = self._options()
        # Not a daemon: daemonic processes may not start processes, and a task starts its rollout
        # processes. It still does not outlive this one: `_teardown` (always run) stops it, and it
        # checks its parent itself.
        process = self._mp.Process(target=run_task, args=(task, options), name=f"task-{task.task_id}")
        process.start()
        self._tasks[task.task_id] = _TaskProcess(task.task_id, task.lease_epoch, task.job_id, task.kind, process,
                                                 time.monotonic())
        self._started += 1
        log.info("task %d (job %d, %s, lease %d) started in process %d", task.task_id, task.job_id, task.kind,
                 task.lease_epoch, process.pid)

    def _start_helper(self, assignment: RolloutAssigned) -> None:
        lease = (assignment.task_id, assignment.lease_epoch)
        if lease in self._helpers or self._finished_taking() or \
                len(self._tasks) + len(self._helpers) >= self._capacity():
            return  # not listed in the next heartbeat: the coordinator places it elsewhere
        self._helpers_started += 1
        helper_id = f"{self.config.worker_id}-helper{self._helpers_started}"
        # daemon: a helper starts no process, and must not outlive this one.
        process = self._mp.Process(target=run_rollout_helper, args=(assignment, self._options(), helper_id),
                                   name=helper_id, daemon=True)
        process.start()
        self._helpers[lease] = _HelperProcess(lease, process, time.monotonic())
        log.info("rollout helper %s (pid %d) playing for task %d (lease %d) at %s", helper_id, process.pid,
                 lease[0], lease[1], assignment.endpoint)

    def _stop_helpers(self, leases: list[tuple[int, int]]) -> None:
        """Terminate the helpers of these learners (a terminated helper first tells its learner)."""
        stopping = [self._helpers.pop(lease) for lease in leases if lease in self._helpers]
        for helper in stopping:
            helper.process.terminate()
        join_or_kill([helper.process for helper in stopping], TERMINATE_GRACE_S)
        for helper in stopping:
            log.info("rollout helper for task %d (lease %d) stopped after %.1f s", helper.lease[0], helper.lease[1],
                     time.monotonic() - helper.started_at)

    def _stop_stale(self, task_id: int, lease_epoch: int) -> None:
        task = self._tasks.get(task_id)
        if task is None or task.lease_epoch != lease_epoch or task.stopped_by_us:
            return
        # A task that just sent TaskDone is reported stale while its process is still exiting:
        # give it a grace period before treating it as a task another worker now owns.
        now = time.monotonic()
        if task.stale_since is None:
            task.stale_since = now
        if now - task.stale_since < STALE_GRACE_S:
            return
        log.warning("task %d: the coordinator no longer honours lease %d; terminating its process",
                    task_id, lease_epoch)
        task.stopped_by_us = True
        task.process.terminate()

    def _reap(self) -> None:
        """Forget the task and helper processes that ended; queue a TaskFailed for each task that died unreported."""
        for lease, helper in list(self._helpers.items()):
            if not helper.process.is_alive():
                helper.process.join()
                del self._helpers[lease]
                log.info("rollout helper for task %d (lease %d) ended after %.1f s (exit code %s)", lease[0], lease[1],
                         time.monotonic() - helper.started_at, helper.process.exitcode)
        for task_id, task in list(self._tasks.items()):
            if task.process.is_alive():
                continue
            task.process.join()
            del self._tasks[task_id]
            self._ended += 1
            code = task.process.exitcode
            elapsed_s = time.monotonic() - task.started_at
            if code == 0 or task.stopped_by_us:
                log.info("task %d ended after %.1f s (exit code %s)", task_id, elapsed_s, code)
            else:
                # A task process reports its own end, then exits with 0; this one died first.
                log.error("task %d: its process died after %.1f s with exit code %s", task_id, elapsed_s, code)
                self._pending_failures.append(TaskFailed(
                    task_id, task.lease_epoch, f"the task process on worker {self.config.worker_id} died "
                    f"with exit code {code}", retryable=True))

    def _teardown(self) -> None:
        """Terminate what still runs, give its tasks back, say goodbye."""
        self._stop_helpers(list(self._helpers))
        running = [t for t in self._tasks.values() if t.process.is_alive()]
        for task in running:
            task.stopped_by_us = True
            task.process.terminate()
        join_or_kill([task.process for task in running], TERMINATE_GRACE_S)
        # Given back now, the tasks resume elsewhere from their last checkpoint without waiting for
        # their leases to expire. Best effort: a silent coordinator lets them expire.
        failures = self._pending_failures + [
            TaskFailed(t.task_id, t.lease_epoch, f"worker {self.config.worker_id} stopped while running it",
                       retryable=True) for t in running]
        try:
            for failure in failures:
                self._client.request(failure, GIVE_BACK_TIMEOUT_S)
        except CoordinatorUnavailable:
            log.warning("could not give %d task(s) back; their leases will expire", len(failures))
        self._client.send_only(Disconnect(f"worker {self.config.worker_id} stopping"))
        self._client.close(linger_s=DISCONNECT_LINGER_S)
        log.info("worker %s stopped after %d task(s)", self.config.worker_id, self._ended)
