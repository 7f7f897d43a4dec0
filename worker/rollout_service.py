"""Rollout processes for a learner: the learner keeps its policies, optimizer state and checkpoints;
K rollout processes play its rollouts and send the trajectories back over ZeroMQ.

    with RolloutService("simple_push_comm50", {}, procs=2) as rollouts:
        procedure = Procedure(run, collector=rollouts)        # worker.training
        for records in run_iterations(procedure): ...

The learner's side, `RolloutService`, lives in the task process. It owns one ROUTER socket, bound
to an ipc:// path in a private temporary directory unless told otherwise (a loopback tcp://
address works too), and the K rollout processes it starts (multiprocessing, spawn). Each call to
`collect` is one rollout:

1. its env copies are cut into at most K shares (`share_copies`): every seat keeps its plan, and
   each model's block of copies is split among the shares, so every share plays every model;
2. share k goes to rollout process k as a `RolloutRequest` (as soon as it has said `RolloutReady`);
3. the process fetches the weights it does not hold at the version asked for (`WeightsRequest` ->
   `Weights`: a frozen victim or opponent is fetched once and then cached), plays the share with
   `worker.rollout.InProcessCollector` (the library's own rollout code) and sends a
   `TrajectoryBatch` per trained (seat, policy);
4. the learner concatenates each (seat, model)'s trajectories of all shares along the copy axis,
   episode statistics included, in share order.

Seeds: share 0 plays from the rollout's own seeds, share k > 0 from seeds derived from them and k
(`share_seeds`). A run is therefore deterministic for a fixed K, and with K = 1 it is the
in-process run bit for bit: the same seeds, the same code, the weights copied exactly.

Failures: a rollout process that dies (its sentinel fires) or says nothing for `share_timeout_s`
(it is then killed) is restarted under a new worker id and its share re-issued; same seeds, same
result. A share whose process has to be restarted more than `MAX_RESTARTS` times in one rollout
fails it with `RolloutError`, as does an `Error` from a rollout process (an exception while
playing, which would only recur). `TrajectoryInbox` takes a batch only from the process its share
was sent to, once per (seat, policy), and drops batches already seen by (worker_id, sequence),
batches of another rollout and batches of another policy version, logging each drop.

Nothing that travels is pickled: arrays go as raw frames (`coordinator.protocol`) and the received
trajectories are `torch.from_numpy` views of the frames. (spawn pickles `RolloutProcessConfig` to
start a process, which is local and ours.)

When K > 0 pays off: the learner waits while its rollouts are played, so with few cores a
rollout process only adds the transfer (on 2 cores `worker join` keeps rollouts in the task
process, see `DEFAULT_ROLLOUT_PROCS` in `worker.agent`); on a host with many cores, K processes
step K shares at once where a single process would step every copy alone.

Imports from `coordinator` only `protocol`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import multiprocessing
import multiprocessing.process
import os
import shutil
import signal
import tempfile
import time
import traceback
import warnings

import numpy as np
import torch
import zmq

from coordinator.protocol import (
    MAX_FRAME_BYTES, Disconnect, Error, Message, ProtocolError, RolloutReady, RolloutRequest, TrajectoryBatch, Weights,
    WeightsRequest, decode, encode, is_loopback_endpoint,
)
from policies import ActorCritic
from worker.rollout import InProcessCollector, RolloutSeeds, SeatPlan, Trajectory
from worker.task import LOG_FORMAT
from worker.training import seed_for

log = logging.getLogger(__name__)

SHARE_TIMEOUT_S = 600.0
"""How long a rollout process may say nothing (no weights request, no batch) while it owes a share,
or while it starts, before it is presumed hung and killed (seconds). Far above any one share's
playing time: the largest, a PBRL-80 Laser Tag group of 16 x 20 copies x 1000 steps in one
process, plays in about 20 s at the rollout rate of README's training figures."""

MAX_RESTARTS = 3
"""Restarts of one rollout process within one rollout before the rollout fails: a process that
dies every time (out of memory, say) must fail the task rather than loop forever."""

PARENT_CHECK_S = 1.0
"""How often a waiting rollout process checks that its learner is still alive (seconds)."""

STOP_GRACE_S = 5.0
"""How long a rollout process gets to exit after `Disconnect` before it is killed (seconds)."""

ERROR_CHARS = 4000
"""How much of a rollout process's traceback its `Error` carries."""

STEP_DTYPES: dict[str, np.dtype] = {
    "obs": np.dtype(np.float32), "actions": np.dtype(np.int64), "logprobs": np.dtype(np.float32),
    "values": np.dtype(np.float32), "rewards": np.dtype(np.float32), "terminated": np.dtype(np.bool_),
    "episode_end": np.dtype(np.bool_), "next_values": np.dtype(np.float32),
}
"""The `Trajectory` fields with a (num_steps, copies, ...) array each, and their dtypes (`collect`'s)."""

EPISODE_FIELDS = ("episode_returns", "episode_lengths", "opponent_returns")
"""The `Trajectory` fields with one float64 per finished episode."""


class RolloutError(RuntimeError):
    """A rollout could not be completed; the message says which process failed and how."""


# --- shares ---------------------------------------------------------------------------------------


def share_copies(plans: dict[str, SeatPlan], num_envs: int, shares: int) -> list[int]:
    """The env copies of each share of a rollout of `num_envs` copies cut into at most `shares`.

    Every share plays a multiple of each seat's model count, so that each model's block of copies
    splits evenly among the shares; the first shares get one such unit more when they do not
    divide evenly, and a rollout with fewer units than `shares` has fewer shares.
    """
    unit = math.lcm(*(len(plan.models) for plan in plans.values() if not plan.per_episode))
    if num_envs % unit:
        raise ValueError(f"{num_envs} env copies cannot be split into equal blocks for seats of "
                         f"{sorted({len(p.models) for p in plans.values()})} policies")
    units = num_envs // unit
    return [unit * (units // shares + (k < units % shares)) for k in range(min(shares, units))]


def share_seeds(seeds: RolloutSeeds, share: int) -> RolloutSeeds:
    """The seeds share `share` plays from: the rollout's own for share 0 (so one rollout process
    replays the in-process rollout), independent ones derived from them and `share` otherwise."""
    if share == 0:
        return seeds
    # seed_for takes 32-bit parts: both halves of each 63-bit seed go in.
    return RolloutSeeds(*(seed_for(seed >> 32, seed, share)
                          for seed in (seeds.env_seed, seeds.generator_seed, seeds.rng_seed)))


# --- trajectories on the wire ---------------------------------------------------------------------


def trajectory_arrays(trajectory: Trajectory) -> dict[str, np.ndarray]:
    """A trajectory as `TrajectoryBatch.arrays` (views of its tensors; copied only if on a GPU)."""
    arrays = {name: getattr(trajectory, name).cpu().numpy() for name in STEP_DTYPES}
    return arrays | {name: getattr(trajectory, name) for name in EPISODE_FIELDS}


def trajectory_from_arrays(arrays: dict[str, np.ndarray], num_steps: int, copies: int,
                           device: str | torch.device = "cpu") -> Trajectory:
    """The trajectory in a batch's arrays, as tensors that share the frames' memory (on the CPU).

    Raises RolloutError if the arrays are not those of `copies` env copies over `num_steps` steps."""
    expected = set(STEP_DTYPES) | set(EPISODE_FIELDS)
    if set(arrays) != expected:
        raise RolloutError(f"a trajectory has the arrays {sorted(expected)}, got {sorted(arrays)}")
    for name, dtype in STEP_DTYPES.items():
        array = arrays[name]
        if array.dtype != dtype or array.shape[:2] != (num_steps, copies):
            raise RolloutError(f"{name}: expected {dtype} of shape ({num_steps}, {copies}, ...), "
                               f"got {array.dtype} {array.shape}")
    episodes = arrays[EPISODE_FIELDS[0]].shape
    for name in EPISODE_FIELDS:
        if arrays[name].dtype != np.float64 or arrays[name].shape != episodes or len(episodes) != 1:
            raise RolloutError(f"{name}: expected float64 of shape {episodes}, got {arrays[name].dtype} "
                               f"{arrays[name].shape}")
    return Trajectory(**{name: _tensor(arrays[name]).to(device) for name in STEP_DTYPES},
                      **{name: arrays[name] for name in EPISODE_FIELDS})


def _tensor(array: np.ndarray) -> torch.Tensor:
    """`torch.from_numpy` without a copy, also of the read-only arrays that `decode` gives.

    torch warns that it cannot protect a read-only array from writes. Nothing writes to these:
    the learner only reads trajectories (GAE, then `torch.cat` into its batch), and `load_state_dict`
    copies weights into the model's own parameters."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return torch.from_numpy(array)


def _concatenate(parts: list[Trajectory]) -> Trajectory:
    """One trajectory of all the copies of `parts`, in order (the shares of one model's block)."""
    if len(parts) == 1:
        return parts[0]
    return Trajectory(**{name: torch.cat([getattr(p, name) for p in parts], dim=1) for name in STEP_DTYPES},
                      **{name: np.concatenate([getattr(p, name) for p in parts]) for name in EPISODE_FIELDS})


@dataclasses.dataclass(frozen=True)
class _Expected:
    """One trajectory a share owes: its key in `collect`'s result, the version, and its copies."""

    model_index: int
    policy_version: int
    models_in_seat: int


class TrajectoryInbox:
    """The learner's bookkeeping of the batches of the rollout being gathered.

    A batch is taken once per (share, seat, policy), from the worker its share was last sent to,
    at the policy version asked for; everything else is dropped, with the reason. Sequences are
    remembered across rollouts: ZeroMQ delivers one peer's messages in order and a worker's
    sequence only grows, so a sequence not above the worker's last one is a batch already seen.
    """

    def __init__(self) -> None:
        self._last_sequence: dict[str, int] = {}
        self.rollout_id: int | None = None
        self._expected: dict[tuple[str, str], _Expected] = {}
        self._num_steps = 0
        self._copies: list[int] = []
        self._sent_to: dict[int, str] = {}
        self._received: list[dict[tuple[str, str], Trajectory]] = []

    def begin(self, rollout_id: int, plans: dict[str, SeatPlan], copies: list[int], num_steps: int) -> None:
        """Start gathering a rollout: `copies` per share, from plans that name every model."""
        self.rollout_id = rollout_id
        self._expected = {
            (seat, policy_id): _Expected(index, version, len(plan.models))
            for seat, plan in plans.items() if plan.trained
            for index, (policy_id, version) in enumerate(plan.versions)
        }
        self._num_steps, self._copies = num_steps, list(copies)
        self._sent_to = {}
        self._received = [{} for _ in copies]

    def sent(self, share: int, worker_id: str) -> None:
        """Share `share` was (re-)sent to `worker_id`: only its batches count from now on."""
        self._sent_to[share] = worker_id
        self._received[share] = {}

    def accept(self, batch: TrajectoryBatch, device: str | torch.device = "cpu") -> str | None:
        """Take `batch`: None if it was taken, else why it was dropped. RolloutError for a batch
        that no rollout of these plans could have produced (a bug in the rollout worker)."""
        last = self._last_sequence.get(batch.worker_id, -1)
        if batch.sequence <= last:
            return f"duplicate: sequence {batch.sequence} of {batch.worker_id} was already seen"
        self._last_sequence[batch.worker_id] = batch.sequence
        if batch.rollout_id != self.rollout_id:
            return f"stale: it is of rollout {batch.rollout_id}, not of rollout {self.rollout_id}"
        if self._sent_to.get(batch.share) != batch.worker_id:
            return f"share {batch.share} of rollout {batch.rollout_id} is not {batch.worker_id}'s (any more)"
        expected = self._expected.get((batch.seat, batch.policy_id))
        if expected is None:
            raise RolloutError(f"{batch.worker_id} sent a batch for {batch.policy_id} on seat {batch.seat}, "
                               f"which trains in no seat of rollout {self.rollout_id}")
        if batch.policy_version != expected.policy_version:
            return (f"stale: {batch.policy_id} version {batch.policy_version} acted, "
                    f"version {expected.policy_version} was asked for")
        received = self._received[batch.share]
        if (batch.seat, batch.policy_id) in received:
            return f"duplicate: share {batch.share} already sent {batch.policy_id} on seat {batch.seat}"
        copies = self._copies[batch.share] // expected.models_in_seat
        try:
            received[(batch.seat, batch.policy_id)] = trajectory_from_arrays(batch.arrays, self._num_steps, copies,
                                                                             device)
        except RolloutError as error:
            raise RolloutError(f"{batch.worker_id} sent a malformed batch for {batch.policy_id}: {error}") from None
        return None

    def share_done(self, share: int) -> bool:
        return len(self._received[share]) == len(self._expected)

    def done(self) -> bool:
        return all(self.share_done(share) for share in range(len(self._copies)))

    def trajectories(self) -> dict[tuple[str, int], Trajectory]:
        """`collect`'s result: each (seat, model index)'s trajectory, its shares concatenated."""
        return {(seat, expected.model_index): _concatenate([received[(seat, policy_id)] for received in self._received])
                for (seat, policy_id), expected in self._expected.items()}


# --- the learner's side ---------------------------------------------------------------------------


def check_bind(endpoint: str) -> None:
    """ValueError unless `endpoint` is an ipc:// path or a loopback tcp:// address."""
    if not endpoint.startswith(("ipc://", "tcp://")):
        raise ValueError(f"rollout endpoint {endpoint!r}: give an ipc:// path or a tcp:// address")
    if not is_loopback_endpoint(endpoint):
        # Rollout traffic is not authenticated yet: CURVE comes with rollout workers on other hosts.
        raise ValueError(f"rollout endpoint {endpoint!r}: rollout traffic is plaintext, so bind it to ipc:// "
                         "or a loopback address (tcp://127.0.0.1:*)")


@dataclasses.dataclass(frozen=True)
class RolloutProcessConfig:
    """What a rollout process needs: handed over by multiprocessing (picklable)."""

    endpoint: str
    """the learner's socket"""
    worker_id: str
    device: str
    torch_threads: int
    parent_pid: int
    """the learner's process: a rollout process whose learner is gone exits"""
    log_level: int = logging.INFO


@dataclasses.dataclass
class _RolloutProcess:
    """One of the learner's K rollout processes, as the learner sees it; `index` is its share."""

    index: int
    incarnation: int = 0
    process: multiprocessing.process.BaseProcess | None = None
    worker_id: str = ""
    ready: bool = False
    """it said RolloutReady: requests sent to it now reach it"""
    owes_share: bool = False
    last_heard: float = 0.0
    """time.monotonic() of its start or its last message"""


class RolloutService:
    """A learner's rollout processes and its socket to them; a `worker.rollout.Collector`."""

    def __init__(self, env_name: str, env_options: dict, procs: int, device: str = "cpu",
                 torch_threads: int | None = None, bind: str | None = None, name: str = "learner",
                 share_timeout_s: float = SHARE_TIMEOUT_S, context: zmq.Context | None = None):
        """Start `procs` rollout processes for rollouts of `env_name`.

        They share the learner's `torch_threads` (default: this process's), which waits while
        they play. `bind` defaults to an ipc:// path in a private temporary directory; `name`
        prefixes the processes' worker ids (the task, say)."""
        if procs < 1:
            raise ValueError(f"a rollout service needs at least one rollout process, got {procs}")
        self.env_name, self.env_options, self.device = env_name, dict(env_options), device
        self._name = name
        self._torch_threads = max(1, (torch_threads or torch.get_num_threads()) // procs)
        self._share_timeout_s = share_timeout_s
        self._private_dir: str | None = None
        if bind is None:
            # A directory only this user may enter: the socket inside it is reachable by nobody else.
            self._private_dir = tempfile.mkdtemp(prefix="pbrl-rollouts-")
            bind = f"ipc://{self._private_dir}/learner"
        check_bind(bind)
        self._socket = (context or zmq.Context.instance()).socket(zmq.ROUTER)
        self._socket.linger = 0
        self._socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
        self._mp = multiprocessing.get_context("spawn")
        self._processes = [_RolloutProcess(index) for index in range(procs)]
        self._inbox = TrajectoryInbox()
        self._rollouts = 0
        self._weights: dict[str, tuple[int, ActorCritic]] = {}  # policy id -> (version, model) of this rollout
        try:
            self._socket.bind(bind)
            self.endpoint = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)
            for rollout_process in self._processes:
                self._start(rollout_process)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> "RolloutService":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    @property
    def pids(self) -> list[int | None]:
        """The rollout processes' pids, by index (for operators and tests)."""
        return [p.process.pid if p.process else None for p in self._processes]

    # --- one rollout ------------------------------------------------------------------------------

    def collect(self, plans: dict[str, SeatPlan], num_envs: int, num_steps: int,
                seeds: RolloutSeeds) -> dict[tuple[str, int], Trajectory]:
        """Have the rollout processes play the rollout; `worker.rollout.collect`'s result."""
        self._weights = _weights_by_policy(plans)
        copies = share_copies(plans, num_envs, len(self._processes))
        self._rollouts += 1
        rollout_id = self._rollouts
        self._inbox.begin(rollout_id, plans, copies, num_steps)
        seats = [(seat, plan.trained, plan.per_episode, [tuple(v) for v in plan.versions])
                 for seat, plan in plans.items()]
        requests = [RolloutRequest(rollout_id, share, self.env_name, self.env_options, num_envs=n, num_steps=num_steps,
                                   seats=seats, env_seed=seeds.env_seed, generator_seed=seeds.generator_seed,
                                   rng_seed=seeds.rng_seed) for share, n in enumerate(copies)]
        unsent = set(range(len(requests)))
        restarts = {p.index: 0 for p in self._processes}
        for rollout_process in self._processes:
            rollout_process.owes_share = False  # a rollout that failed leaves shares it will never take
        while not self._inbox.done():
            for share in sorted(unsent):
                rollout_process = self._processes[share]
                if rollout_process.ready:
                    self._send(rollout_process, requests[share])
                    self._inbox.sent(share, rollout_process.worker_id)
                    rollout_process.owes_share = True
                    rollout_process.last_heard = time.monotonic()
                    unsent.discard(share)
            self._wait()
            self._receive_all()
            for rollout_process in self._processes:
                if rollout_process.process.is_alive():
                    self._kill_if_silent(rollout_process)
                    continue
                restarts[rollout_process.index] += 1
                if restarts[rollout_process.index] > MAX_RESTARTS:
                    raise RolloutError(f"rollout process {rollout_process.worker_id} died "
                                       f"{restarts[rollout_process.index]} times in rollout {rollout_id}")
                self._restart(rollout_process)
                share = rollout_process.index
                if share < len(requests) and not self._inbox.share_done(share):
                    log.warning("re-issuing share %d of rollout %d", share, rollout_id)
                    unsent.add(share)
        return self._inbox.trajectories()

    def _wait(self) -> None:
        """Until a message arrives, a rollout process ends, or one that is awaited has been silent
        for `share_timeout_s`."""
        poller = zmq.Poller()
        poller.register(self._socket, zmq.POLLIN)
        for rollout_process in self._processes:
            poller.register(rollout_process.process.sentinel, zmq.POLLIN)
        awaited = [p.last_heard for p in self._processes if self._awaited(p)]
        timeout_s = min(awaited) + self._share_timeout_s - time.monotonic() if awaited else self._share_timeout_s
        poller.poll(math.ceil(max(0.0, timeout_s) * 1000))

    def _receive_all(self) -> None:
        """Handle every message waiting on the socket."""
        while True:
            try:
                identity, *frames = self._socket.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            self._handle(identity.bytes.decode(errors="replace"), frames)

    def _handle(self, worker_id: str, frames: list) -> None:
        rollout_process = next((p for p in self._processes if p.worker_id == worker_id), None)
        if rollout_process is None:
            log.debug("dropped a message from %s, which is no rollout process of this learner (any more)", worker_id)
            return
        rollout_process.last_heard = time.monotonic()
        try:
            msg = decode(frames)
        except ProtocolError as error:
            log.error("undecodable message from %s: %s", worker_id, error)
            return
        if isinstance(msg, RolloutReady):
            rollout_process.ready = True
        elif isinstance(msg, WeightsRequest):
            self._send_weights(rollout_process, msg)
        elif isinstance(msg, TrajectoryBatch):
            if msg.worker_id != worker_id:
                log.warning("dropped a batch from %s that names %s as its sender", worker_id, msg.worker_id)
                return
            dropped = self._inbox.accept(msg, self.device)
            if dropped:
                log.warning("dropped a batch of %s from %s: %s", msg.policy_id, worker_id, dropped)
            elif self._inbox.share_done(msg.share):
                rollout_process.owes_share = False
        elif isinstance(msg, Error):
            raise RolloutError(f"rollout process {worker_id} could not play its share: {msg.code}: {msg.message}")
        else:
            log.error("rollout process %s sent a %s; ignored", worker_id, type(msg).__name__)

    def _send_weights(self, rollout_process: _RolloutProcess, request: WeightsRequest) -> None:
        version, model = self._weights.get(request.policy_id, (None, None))
        if model is None or request.policy_version not in (None, version):
            reply = Error("unknown_weights", f"{request.policy_id} version {request.policy_version} does not play "
                                             f"in rollout {self._rollouts}")
        else:
            reply = Weights(request.policy_id, version, model.architecture,
                            {name: t.detach().cpu().numpy() for name, t in model.state_dict().items()})
        # Copied into the message now: the learner updates these parameters in place once the
        # rollout is gathered, and a zero-copy send would read them whenever zmq gets to it.
        self._send(rollout_process, reply, copy=True)
        log.debug("sent %s version %s to %s", request.policy_id, version, rollout_process.worker_id)

    def _send(self, rollout_process: _RolloutProcess, msg: Message, copy: bool = False) -> None:
        self._socket.send_multipart([rollout_process.worker_id.encode(), *encode(msg)], copy=copy)

    # --- the processes ----------------------------------------------------------------------------

    def _start(self, rollout_process: _RolloutProcess) -> None:
        rollout_process.incarnation += 1
        # A new id per incarnation: its sequences start again at 0, and the old one's late
        # messages must not pass for its.
        rollout_process.worker_id = f"{self._name}-rollout{rollout_process.index}.{rollout_process.incarnation}"
        config = RolloutProcessConfig(self.endpoint, rollout_process.worker_id, self.device, self._torch_threads,
                                      os.getpid(), logging.getLogger().getEffectiveLevel())
        # daemon: a rollout process must not outlive its learner (it also checks its parent itself).
        rollout_process.process = self._mp.Process(target=run_rollout_process, args=(config,),
                                                   name=rollout_process.worker_id, daemon=True)
        rollout_process.process.start()
        rollout_process.ready = rollout_process.owes_share = False
        rollout_process.last_heard = time.monotonic()
        log.info("started rollout process %s (pid %d, %d torch thread(s)) for %s", rollout_process.worker_id,
                 rollout_process.process.pid, self._torch_threads, self.endpoint)

    def _restart(self, rollout_process: _RolloutProcess) -> None:
        process = rollout_process.process
        process.join()
        log.warning("rollout process %s (pid %d) ended with exit code %s%s; restarting it", rollout_process.worker_id,
                    process.pid, process.exitcode, " while it owed a share" if rollout_process.owes_share else "")
        self._start(rollout_process)

    @staticmethod
    def _awaited(rollout_process: _RolloutProcess) -> bool:
        """Whether the learner waits for this process: to start, or to play its share."""
        return rollout_process.owes_share or not rollout_process.ready

    def _kill_if_silent(self, rollout_process: _RolloutProcess) -> None:
        if not self._awaited(rollout_process):
            return
        silent_s = time.monotonic() - rollout_process.last_heard
        if silent_s > self._share_timeout_s:
            log.warning("rollout process %s said nothing for %.0f s; killing it", rollout_process.worker_id, silent_s)
            rollout_process.process.kill()
            rollout_process.process.join()

    def close(self) -> None:
        """Stop the rollout processes, close the socket, remove the private directory."""
        running = [p for p in self._processes if p.process is not None and p.process.is_alive()]
        for rollout_process in running:
            if rollout_process.ready:
                self._send(rollout_process, Disconnect("the learner is stopping"))
        deadline = time.monotonic() + STOP_GRACE_S
        for rollout_process in running:
            rollout_process.process.join(max(0.0, deadline - time.monotonic()))
            if rollout_process.process.is_alive():
                rollout_process.process.kill()
                rollout_process.process.join()
        self._socket.close(linger=0)
        if self._private_dir:
            shutil.rmtree(self._private_dir, ignore_errors=True)
            self._private_dir = None


def _weights_by_policy(plans: dict[str, SeatPlan]) -> dict[str, tuple[int, ActorCritic]]:
    """policy id -> (version, model) of every model in `plans`; ValueError if one is not named."""
    weights: dict[str, tuple[int, ActorCritic]] = {}
    for seat, plan in plans.items():
        if plan.versions is None:
            raise ValueError(f"seat {seat}'s plan names no versions; rollout processes fetch weights by "
                             "(policy_id, version): give SeatPlan(versions=...)")
        for (policy_id, version), model in zip(plan.versions, plan.models):
            if weights.setdefault(policy_id, (version, model)) != (version, model):
                raise ValueError(f"{policy_id} plays twice in one rollout, with different models or versions")
    return weights


# --- the rollout process's side -------------------------------------------------------------------


class _Stopped(Exception):
    """The learner said Disconnect, or is gone: the rollout process ends."""


class RolloutWorker:
    """The loop of one rollout process: announce itself, then play each share it is sent.

    Holds one DEALER connected to the learner, the weights it fetched (the newest version of each
    policy), and the env of its last share's game."""

    def __init__(self, config: RolloutProcessConfig, context: zmq.Context | None = None):
        self.config = config
        self._socket = (context or zmq.Context.instance()).socket(zmq.DEALER)
        self._socket.linger = 0
        self._socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
        self._socket.routing_id = config.worker_id.encode()
        self._socket.connect(config.endpoint)
        self._sequence = 0
        self._weights: dict[str, tuple[int, ActorCritic]] = {}
        self._collector: InProcessCollector | None = None

    def run(self) -> None:
        try:
            self._send(RolloutReady(self.config.worker_id))
            while True:
                request = self._receive()
                if not isinstance(request, RolloutRequest):
                    log.error("%s: expected a RolloutRequest, got a %s; ignored", self.config.worker_id,
                              type(request).__name__)
                    continue
                try:
                    batches = self._play(request)
                except _Stopped:
                    raise
                except Exception:
                    log.exception("%s: share %d of rollout %d failed", self.config.worker_id, request.share,
                                  request.rollout_id)
                    self._send(Error("rollout_failed", traceback.format_exc()[-ERROR_CHARS:]))
                    continue
                for batch in batches:
                    self._send(batch)
        except _Stopped as reason:
            log.debug("%s: stopping: %s", self.config.worker_id, reason)
        finally:
            self._socket.close(linger=0)

    def _play(self, request: RolloutRequest) -> list[TrajectoryBatch]:
        """Fetch the weights the request needs, play its share, return its batches."""
        self._fetch_weights({(policy_id, version) for *_, players in request.seats for policy_id, version in players})
        plans = {seat: SeatPlan([self._weights[policy_id][1] for policy_id, _ in players], trained=trained,
                                per_episode=per_episode)
                 for seat, trained, per_episode, players in request.seats}
        seeds = share_seeds(RolloutSeeds(request.env_seed, request.generator_seed, request.rng_seed), request.share)
        trajectories = self._collector_for(request.env, request.env_options).collect(
            plans, request.num_envs, request.num_steps, seeds)
        players = {seat: players for seat, _, _, players in request.seats}
        batches = []
        for (seat, index), trajectory in trajectories.items():
            policy_id, version = players[seat][index]
            batches.append(TrajectoryBatch(policy_id, version, self.config.worker_id, self._sequence, request.rollout_id,
                                           request.share, seat, trajectory.num_samples, trajectory_arrays(trajectory)))
            self._sequence += 1
        return batches

    def _fetch_weights(self, wanted: set[tuple[str, int]]) -> None:
        missing = {(policy_id, version) for policy_id, version in wanted
                   if self._weights.get(policy_id, (None,))[0] != version}
        # All asked for at once: one round trip for a whole population.
        for policy_id, version in sorted(missing):
            self._send(WeightsRequest(policy_id, version))
        while missing:
            reply = self._receive()
            if isinstance(reply, Error):
                raise RolloutError(f"the learner refused weights: {reply.code}: {reply.message}")
            if not isinstance(reply, Weights) or (reply.policy_id, reply.policy_version) not in missing:
                log.error("%s: expected weights of %s, got a %s; ignored", self.config.worker_id, sorted(missing),
                          type(reply).__name__)
                continue
            model = ActorCritic.from_architecture(reply.architecture)
            model.load_state_dict({name: _tensor(array) for name, array in reply.tensors.items()})
            self._weights[reply.policy_id] = (reply.policy_version, model.to(self.config.device).eval())
            missing.discard((reply.policy_id, reply.policy_version))

    def _collector_for(self, env_name: str, env_options: dict) -> InProcessCollector:
        collector = self._collector
        if (collector is None or collector.env_name != env_name
                or json.dumps(collector.env_options, sort_keys=True) != json.dumps(env_options, sort_keys=True)):
            self._collector = collector = InProcessCollector(env_name, env_options, self.config.device)
        return collector

    def _receive(self) -> Message:
        """The learner's next message; _Stopped on Disconnect or when the learner is gone."""
        while True:
            if not self._socket.poll(PARENT_CHECK_S * 1000, zmq.POLLIN):
                if os.getppid() != self.config.parent_pid:
                    raise _Stopped(f"the learner (pid {self.config.parent_pid}) is gone")
                continue
            try:
                msg = decode(self._socket.recv_multipart(copy=False))
            except ProtocolError as error:
                log.error("%s: undecodable message from the learner: %s", self.config.worker_id, error)
                continue
            if isinstance(msg, Disconnect):
                raise _Stopped(msg.reason)
            return msg

    def _send(self, msg: Message) -> None:
        # Zero-copy: every array sent is a rollout's own, and never written again.
        self._socket.send_multipart(encode(msg), copy=False)


def run_rollout_process(config: RolloutProcessConfig) -> None:
    """The body of a rollout process (the target multiprocessing starts)."""
    # Ctrl-C reaches the whole process group; the learner decides when its rollout processes stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=config.log_level, format=LOG_FORMAT)
    torch.set_num_threads(config.torch_threads)
    RolloutWorker(config).run()
