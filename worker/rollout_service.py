"""Rollout processes for a learner: the learner keeps its policies, optimizer state and checkpoints;
rollout processes on this host, and rollout helpers on others, play its rollouts and send the
trajectories back over ZeroMQ.

    with RolloutService("simple_push_comm50", {}, procs=2) as rollouts:
        procedure = make_procedure(run, collector=rollouts)   # worker.procedures
        while not procedure.done(): procedure.iterate()

The learner's side, `RolloutService`, lives in the task process. It owns one ROUTER socket, bound
to an ipc:// path in a private temporary directory unless told otherwise (a loopback tcp://
address works too, and helpers need a tcp:// one), and the `procs` rollout processes it starts
(multiprocessing, spawn). Helpers are rollout processes that another worker agent starts on its
host (`run_rollout_process` with `RolloutProcessConfig.curve`); each announces itself with
`RolloutReady` and is an executor like a local process from then on. Each call to `collect` is
one rollout:

1. its env copies are cut into at most `shares = procs + helpers` shares (`share_copies`): every
   seat keeps its plan, and each model's block of copies is split among the shares, so every
   share plays every model. The count is the constructor's, never the number of helpers
   connected, so that a run does not depend on which executors happen to be there;
2. each ready, idle executor is sent the next unplayed share as a `RolloutRequest`, so an executor
   plays several shares one after another when shares outnumber executors. Share k < procs waits
   for local process k (so without helpers, share k is process k's) unless that process
   fails; the others go to whoever is idle, helpers first;
3. the executor fetches the weights it does not hold at the version asked for (`WeightsRequest` ->
   `Weights`: a frozen victim or opponent is fetched once and then cached), plays the share with
   `worker.rollout.InProcessCollector` (the library's own rollout code) and sends a
   `TrajectoryBatch` per trained (seat, policy);
4. the learner concatenates each (seat, model)'s trajectories of all shares along the copy axis,
   episode statistics included, in share order; `last_played_by` says who played each share.

Seeds: share 0 plays from the rollout's own seeds, share k > 0 from seeds derived from them and k
(`share_seeds`). A share's result depends only on its seeds and copies, not on who plays it, so a
run is deterministic for a fixed number of shares, and with one share it is the in-process run
bit for bit: the same seeds, the same code, the weights copied exactly.

Failures: every failure below re-issues the share to another executor (or the same one, restarted):
same seeds, same result. A local rollout process that dies (its sentinel fires) or says nothing for
`share_timeout_s` (it is then killed) is restarted under a new process id. A share whose process
has to be restarted more than `MAX_RESTARTS` times in one rollout fails it with `RolloutError`, as
does an `Error` from a local process (an exception while playing, which would only recur: a bad
share fails on a local process too, after any helper it went to). A helper is not our child and
has no sentinel: one that owes a share and says nothing for `helper_timeout_s`, or that sends an
`Error`, is dropped (and told `Disconnect`, in case it still listens); a helper that vanishes while
idle is noticed at its next share. As `procs >= 1`, some executor is always left, so a rollout
completes without any helper. `TrajectoryInbox` takes a batch only from the executor its share was
last sent to, once per (seat, policy), and drops batches already seen by (process_id, sequence),
batches of another rollout and batches of another policy version, logging each drop; a dropped
helper's id is never admitted again, since a new process under it would restart its sequences.

Security: the traffic carries the learner's weights and what it learns from, so only its own
executors may reach the socket. Without helpers the socket is reachable only from this host (`check_bind`: ipc://
in a directory only this user may enter, or loopback tcp://). With helpers it is a tcp:// CURVE
server with a fresh keypair, and a ZAP handler admits exactly one client key, also fresh, which the
local processes use as well; `helper_credentials` holds both, for whoever starts helpers to pass
on over an authenticated channel. Nothing else can connect, so any peer that says `RolloutReady`
is one of ours.

Nothing that travels is pickled: arrays go as raw frames (`contract.protocol`) and the received
trajectories are `torch.from_numpy` views of the frames. (spawn pickles `RolloutProcessConfig` to
start a process, which is local and ours.)

When more executors pay off: the learner waits while its rollouts are played, so with few cores a
rollout process only adds the transfer (so by default `worker join` keeps rollouts in the task
process, see `DEFAULT_ROLLOUT_PROCS` in `worker.agent`); on a host with many cores, K processes
step K shares at once where a single process would step every copy alone, and helpers add the
cores of other hosts.

Imports from `coordinator` only `protocol`.
"""

from __future__ import annotations

import dataclasses
import hmac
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
import zmq.auth.thread

from contract.protocol import (
    MAX_FRAME_BYTES, Disconnect, Error, ErrorCode, Message, ProtocolError, RolloutReady, RolloutRequest,
    TrajectoryBatch, Weights, WeightsRequest, decode, encode, is_loopback_endpoint,
)
from policies import ActorCritic
from worker.procedures import seed_for
from worker.processes import LOG_FORMAT, join_or_kill
from worker.rollout import InProcessCollector, RolloutSeeds, SeatPlan, Trajectory

log = logging.getLogger(__name__)

SHARE_TIMEOUT_S = 600.0
"""How long a rollout process may say nothing (no weights request, no batch) while it owes a share,
or while it starts, before it is presumed hung and killed (seconds). Far above any one share's
playing time, the largest being a PBRL-80 Laser Tag group of 16 x 20 copies x 1000 steps in one
process (docs/benchmarks.md has its time at the measured rollout rate)."""

MAX_RESTARTS = 3
"""Restarts of one rollout process within one rollout before the rollout fails: a process that
dies every time (out of memory, say) must fail the task rather than loop forever."""

PARENT_CHECK_S = 1.0
"""How often a waiting rollout process checks that its learner is still alive (seconds)."""

STOP_GRACE_S = 5.0
"""How long a rollout process gets to exit after `Disconnect` before it is killed (seconds)."""

HELPER_TIMEOUT_S = 60.0
"""How long a rollout helper may say nothing while it owes a share before it is dropped and its
share played by another executor (seconds). A helper is not our child: a lost host or network
shows only as this silence, which the rollout waits out, so it is far below `SHARE_TIMEOUT_S`.
Still well above the largest share's playing time (see `SHARE_TIMEOUT_S`, for a whole group in
one process), for a slower host; a helper dropped wrongly costs only the replay of its
share elsewhere, with the same result."""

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

    A batch is taken once per (share, seat, policy), from the rollout process its share was last sent to,
    at the policy version asked for; everything else is dropped, with the reason. Sequences are
    remembered across rollouts: ZeroMQ delivers one peer's messages in order and a process's
    sequence only grows, so a sequence not above the process's last one is a batch already seen.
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

    def sent(self, share: int, process_id: str) -> None:
        """Share `share` was (re-)sent to `process_id`: only its batches count from now on."""
        self._sent_to[share] = process_id
        self._received[share] = {}

    def accept(self, batch: TrajectoryBatch, device: str | torch.device = "cpu") -> str | None:
        """Take `batch`: None if it was taken, else why it was dropped. RolloutError for a batch
        that no rollout of these plans could have produced (a bug in the rollout process)."""
        last = self._last_sequence.get(batch.process_id, -1)
        if batch.sequence <= last:
            return f"duplicate: sequence {batch.sequence} of {batch.process_id} was already seen"
        self._last_sequence[batch.process_id] = batch.sequence
        if batch.rollout_id != self.rollout_id:
            return f"stale: it is of rollout {batch.rollout_id}, not of rollout {self.rollout_id}"
        if self._sent_to.get(batch.share) != batch.process_id:
            return f"share {batch.share} of rollout {batch.rollout_id} is not {batch.process_id}'s (any more)"
        expected = self._expected.get((batch.seat, batch.policy_id))
        if expected is None:
            raise RolloutError(f"{batch.process_id} sent a batch for {batch.policy_id} on seat {batch.seat}, "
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
            raise RolloutError(f"{batch.process_id} sent a malformed batch for {batch.policy_id}: {error}") from None
        return None

    def share_done(self, share: int) -> bool:
        return len(self._received[share]) == len(self._expected)

    def done(self) -> bool:
        return all(self.share_done(share) for share in range(len(self._copies)))

    def played_by(self) -> dict[int, str]:
        """share -> the rollout process its batches are taken from (each share's, once `done`)."""
        return dict(self._sent_to)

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
        # Without helpers the socket is plaintext: CURVE comes with them (`check_helper_bind`).
        raise ValueError(f"rollout endpoint {endpoint!r}: rollout traffic is plaintext, so bind it to ipc:// "
                         "or a loopback address (tcp://127.0.0.1:*), or serve helpers (CURVE)")


def check_helper_bind(endpoint: str | None) -> None:
    """ValueError unless `endpoint` is a tcp://HOST:PORT address, which helpers on other hosts can reach."""
    host, sep, port = (endpoint or "").removeprefix("tcp://").rpartition(":")
    if not (endpoint or "").startswith("tcp://") or not sep or not host or not port:
        raise ValueError(f"rollout endpoint {endpoint!r}: rollout helpers connect from other hosts over tcp:// "
                         "with CURVE, so give bind='tcp://HOST:PORT' (an interface of this host or *; the port "
                         "may be *)")


def _local_endpoint(endpoint: str) -> str:
    """Where a local process connects to a socket bound at `endpoint` (a wildcard is no address to connect to)."""
    for wildcard, loopback in (("tcp://0.0.0.0:", "tcp://127.0.0.1:"), ("tcp://[::]:", "tcp://[::1]:")):
        if endpoint.startswith(wildcard):
            return loopback + endpoint.removeprefix(wildcard)
    return endpoint


@dataclasses.dataclass(frozen=True)
class HelperCredentials:
    """The CURVE keys a rollout helper connects with, as Z85 text: the learner's public key and the
    one client keypair its socket admits. Fresh for every `RolloutService`."""

    server_public: str
    client_public: str
    client_secret: str = dataclasses.field(repr=False)
    """kept out of repr: configs and credentials get logged"""


@dataclasses.dataclass(frozen=True)
class RolloutProcessConfig:
    """What a rollout process needs: handed over by multiprocessing (picklable)."""

    endpoint: str
    """the learner's socket"""
    process_id: str
    """also its ZeroMQ routing id: unique among the learner's executors, and never reused"""
    device: str
    torch_threads: int
    parent_pid: int
    """the learner's process, or a helper's agent: a rollout process whose parent is gone exits"""
    log_level: int = logging.INFO
    curve: HelperCredentials | None = None
    """the keys to connect with, when the learner serves helpers (CURVE); None for plaintext"""


class _OneClientKey:
    """The ZAP check of a service's socket (`zmq.auth` credentials provider): admits its one client key."""

    MAX_LOGGED = 64
    """Refused keys remembered, at most: a client retrying at every reconnect interval (100 ms) is
    logged once, and a flood of keys cannot grow the set."""

    def __init__(self, client_public: str):
        self._key = client_public.encode("ascii")
        self._refused: set[bytes] = set()

    def callback(self, domain: str, key: bytes) -> bool:
        if hmac.compare_digest(key, self._key):
            return True
        if key not in self._refused and len(self._refused) < self.MAX_LOGGED:
            self._refused.add(key)
            log.warning("refused a rollout helper with the unknown CURVE key %s", key.decode(errors="replace"))
        return False


@dataclasses.dataclass
class _Executor:
    """Something that plays shares, as the learner sees it: a local rollout process or a helper."""

    process_id: str = ""
    ready: bool = False
    """it said RolloutReady: requests sent to it now reach it"""
    share: int | None = None
    """the share of this rollout it was sent and has not sent back in full"""
    last_heard: float = 0.0
    """time.monotonic() of its start, of its last message, or of the last share sent to it"""


@dataclasses.dataclass
class _RolloutProcess(_Executor):
    """One of the learner's local rollout processes; `index` is its own share."""

    index: int = 0
    incarnation: int = 0
    process: multiprocessing.process.BaseProcess | None = None


@dataclasses.dataclass
class _Helper(_Executor):
    """A rollout helper: a rollout process on another host, known only by what it says."""

    ready: bool = True


class RolloutService:
    """A learner's rollout processes and helpers and its socket to them; a `worker.rollout.Collector`."""

    def __init__(self, env_name: str, env_options: dict, procs: int, device: str = "cpu",
                 torch_threads: int | None = None, bind: str | None = None, name: str = "learner",
                 share_timeout_s: float = SHARE_TIMEOUT_S, context: zmq.Context | None = None,
                 helpers: int = 0, helper_timeout_s: float = HELPER_TIMEOUT_S):
        """Start `procs` rollout processes for rollouts of `env_name`, and admit helpers if `helpers`.

        They share the learner's `torch_threads` (default: this process's), which waits while
        they play. `bind` defaults to an ipc:// path in a private temporary directory, and must be
        a tcp:// address with helpers; `name` prefixes the processes' ids (the task, say).
        Every rollout is cut into `procs + helpers` shares, however many helpers connect."""
        if procs < 1:
            raise ValueError(f"a rollout service needs at least one rollout process, got {procs}")
        if helpers < 0:
            raise ValueError(f"helpers must be at least 0, got {helpers}")
        self.env_name, self.env_options, self.device = env_name, dict(env_options), device
        self.shares = procs + helpers
        self._helpers = helpers
        self._name = name
        self._torch_threads = max(1, (torch_threads or torch.get_num_threads()) // procs)
        self._share_timeout_s, self._helper_timeout_s = share_timeout_s, helper_timeout_s
        self._private_dir: str | None = None
        if helpers:
            check_helper_bind(bind)
        else:
            if bind is None:
                # A directory only this user may enter: the socket inside it is reachable by nobody else.
                self._private_dir = tempfile.mkdtemp(prefix="pbrl-rollouts-")
                bind = f"ipc://{self._private_dir}/learner"
            check_bind(bind)
        # A context answers ZAP requests with one handler for all its sockets: ours gets a context of its own.
        self._own_context = zmq.Context() if helpers and context is None else None
        context = self._own_context or context or zmq.Context.instance()
        self._socket = context.socket(zmq.ROUTER)
        self._socket.linger = 0
        self._socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
        self._authenticator: zmq.auth.thread.ThreadAuthenticator | None = None
        self.helper_credentials: HelperCredentials | None = None
        self._mp = multiprocessing.get_context("spawn")
        self._processes = [_RolloutProcess(index=index) for index in range(procs)]
        self._connected: list[_Helper] = []
        self._admitted: set[str] = set()  # every helper id ever admitted, connected or dropped
        self._inbox = TrajectoryInbox()
        self._rollouts = 0
        self._weights: dict[str, tuple[int, ActorCritic]] = {}  # policy id -> (version, model) of this rollout
        self._unsent: set[int] = set()
        self._open: set[int] = set()  # shares of this rollout that any executor may take
        self.last_played_by: dict[int, str] = {}
        """share -> process id of the executor whose batches the last `collect` took"""
        try:
            if helpers:
                self._serve_curve(context)
            self._socket.bind(bind)
            self.endpoint = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)
            for rollout_process in self._processes:
                self._start(rollout_process)
        except BaseException:
            self.close()
            raise

    def _serve_curve(self, context: zmq.Context) -> None:
        """Make the socket a CURVE server that admits one fresh client key."""
        server_public, server_secret = zmq.curve_keypair()
        client_public, client_secret = zmq.curve_keypair()
        self.helper_credentials = HelperCredentials(server_public.decode("ascii"), client_public.decode("ascii"),
                                                    client_secret.decode("ascii"))
        # Started before the socket binds: without a ZAP handler, libzmq admits every CURVE client.
        self._authenticator = zmq.auth.thread.ThreadAuthenticator(context)
        self._authenticator.start()
        self._authenticator.configure_curve_callback("*", _OneClientKey(self.helper_credentials.client_public))
        self._socket.curve_secretkey, self._socket.curve_publickey = server_secret, server_public
        self._socket.curve_server = True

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
        """Have the executors play the rollout; `worker.rollout.collect`'s result."""
        self._weights = _weights_by_policy(plans)
        copies = share_copies(plans, num_envs, self.shares)
        self._rollouts += 1
        rollout_id = self._rollouts
        self._inbox.begin(rollout_id, plans, copies, num_steps)
        seats = [(seat, plan.trained, plan.per_episode, [tuple(v) for v in plan.versions])
                 for seat, plan in plans.items()]
        requests = [RolloutRequest(rollout_id, share, self.env_name, self.env_options, num_envs=n, num_steps=num_steps,
                                   seats=seats, env_seed=seeds.env_seed, generator_seed=seeds.generator_seed,
                                   rng_seed=seeds.rng_seed) for share, n in enumerate(copies)]
        self._unsent = set(range(len(requests)))
        self._open = set(range(len(self._processes), len(requests)))
        restarts = {p.index: 0 for p in self._processes}
        for executor in self._executors():
            executor.share = None  # a rollout that failed leaves shares it will never take
        while not self._inbox.done():
            self._assign(requests)
            self._wait()
            self._receive_all()
            for helper in list(self._connected):
                self._drop_if_silent(helper)
            for rollout_process in self._processes:
                if rollout_process.process.is_alive():
                    self._kill_if_silent(rollout_process)
                    continue
                restarts[rollout_process.index] += 1
                if restarts[rollout_process.index] > MAX_RESTARTS:
                    raise RolloutError(f"rollout process {rollout_process.process_id} died "
                                       f"{restarts[rollout_process.index]} times in rollout {rollout_id}")
                share = rollout_process.share
                self._restart(rollout_process)
                # Its own share would wait for a fresh process to import torch: anyone idle may take it.
                self._open.add(rollout_process.index)
                if share is not None:
                    log.warning("re-issuing share %d of rollout %d", share, rollout_id)
                    self._unsent.add(share)
        self.last_played_by = self._inbox.played_by()
        if self._helpers:
            log.info("rollout %d: helpers played %d of %d shares (%d connected)", rollout_id,
                     sum(process_id in self._admitted for process_id in self.last_played_by.values()), len(requests),
                     len(self._connected))
        return self._inbox.trajectories()

    def _executors(self) -> list[_Executor]:
        return [*self._processes, *self._connected]

    def _assign(self, requests: list[RolloutRequest]) -> None:
        """Send each idle executor a share it may take, if any is left."""
        idle = [e for e in self._executors() if e.ready and e.share is None]
        for executor in idle:
            if isinstance(executor, _RolloutProcess) and executor.index in self._unsent:
                self._issue(executor, requests[executor.index])
        # Helpers first: the open shares are what they are there for, while a local process that
        # is idle now has just played its own.
        for executor in sorted((e for e in idle if e.share is None), key=lambda e: isinstance(e, _RolloutProcess)):
            share = min(self._unsent & self._open, default=None)
            if share is None:
                return
            self._issue(executor, requests[share])

    def _issue(self, executor: _Executor, request: RolloutRequest) -> None:
        self._send(executor, request)
        self._inbox.sent(request.share, executor.process_id)
        executor.share = request.share
        executor.last_heard = time.monotonic()
        self._unsent.discard(request.share)
        log.debug("issued share %d of rollout %d to %s", request.share, request.rollout_id, executor.process_id)

    def _wait(self) -> None:
        """Until a message arrives, a rollout process ends, or an executor that is awaited has been
        silent for its timeout."""
        poller = zmq.Poller()
        poller.register(self._socket, zmq.POLLIN)
        for rollout_process in self._processes:
            poller.register(rollout_process.process.sentinel, zmq.POLLIN)
        deadlines = [p.last_heard + self._share_timeout_s for p in self._processes if self._awaited(p)]
        deadlines += [h.last_heard + self._helper_timeout_s for h in self._connected if h.share is not None]
        timeout_s = min(deadlines) - time.monotonic() if deadlines else self._share_timeout_s
        poller.poll(math.ceil(max(0.0, timeout_s) * 1000))

    def _receive_all(self) -> None:
        """Handle every message waiting on the socket."""
        while True:
            try:
                identity, *frames = self._socket.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            self._handle(identity.bytes.decode(errors="replace"), frames)

    def _handle(self, process_id: str, frames: list) -> None:
        executor = next((e for e in self._executors() if e.process_id == process_id), None)
        if executor is None and not self._helpers:
            log.debug("dropped a message from %s, which is no rollout process of this learner (any more)", process_id)
            return
        try:
            msg = decode(frames)
        except ProtocolError as error:
            log.error("undecodable message from %s: %s", process_id, error)
            return
        if executor is None:
            # Only holders of our client key get this far (CURVE): a stranger saying RolloutReady is a helper.
            if isinstance(msg, RolloutReady):
                self._admit(process_id, msg)
            else:
                log.debug("dropped a %s from %s, which is no executor of this learner (any more)",
                          type(msg).__name__, process_id)
            return
        executor.last_heard = time.monotonic()
        if isinstance(msg, RolloutReady):
            executor.ready = True
        elif isinstance(msg, WeightsRequest):
            self._send_weights(executor, msg)
        elif isinstance(msg, TrajectoryBatch):
            if msg.process_id != process_id:
                log.warning("dropped a batch from %s that names %s as its sender", process_id, msg.process_id)
                return
            dropped = self._inbox.accept(msg, self.device)
            if dropped:
                log.warning("dropped a batch of %s from %s: %s", msg.policy_id, process_id, dropped)
            elif self._inbox.share_done(msg.share):
                executor.share = None
        elif isinstance(msg, Error):
            if isinstance(executor, _RolloutProcess):
                raise RolloutError(f"rollout process {process_id} could not play its share: {msg.code}: {msg.message}")
            # A helper's failure may be its host's (memory, a broken install): a local process tries again.
            self._drop(executor, f"it failed: {msg.code}: {msg.message}")
        elif isinstance(msg, Disconnect):
            if isinstance(executor, _RolloutProcess):
                log.debug("rollout process %s is stopping: %s", process_id, msg.reason)  # its sentinel tells the rest
            else:
                self._drop(executor, f"it stopped: {msg.reason}")
        else:
            log.error("rollout process %s sent a %s; ignored", process_id, type(msg).__name__)

    def _send_weights(self, executor: _Executor, request: WeightsRequest) -> None:
        version, model = self._weights.get(request.policy_id, (None, None))
        if model is None or request.policy_version not in (None, version):
            reply = Error(ErrorCode.UNKNOWN_WEIGHTS, f"{request.policy_id} version {request.policy_version} "
                                                     f"does not play in rollout {self._rollouts}")
        else:
            reply = Weights(request.policy_id, version, model.architecture,
                            {name: t.detach().cpu().numpy() for name, t in model.state_dict().items()})
        # Copied into the message now: the learner updates these parameters in place once the
        # rollout is gathered, and a zero-copy send would read them whenever zmq gets to it.
        self._send(executor, reply, copy=True)
        log.debug("sent %s version %s to %s", request.policy_id, version, executor.process_id)

    def _send(self, executor: _Executor, msg: Message, copy: bool = False) -> None:
        self._socket.send_multipart([executor.process_id.encode(), *encode(msg)], copy=copy)

    # --- the helpers ------------------------------------------------------------------------------

    def _admit(self, process_id: str, ready: RolloutReady) -> None:
        if ready.process_id != process_id:
            log.warning("ignored a RolloutReady from %s that names %s as its sender", process_id, ready.process_id)
        elif process_id in self._admitted:
            # Its sequences would start again at 0, and pass for batches already seen.
            log.warning("ignored a RolloutReady from %s, a helper already dropped: helper ids serve once", process_id)
            self._send(_Helper(process_id), Disconnect("this helper id was dropped by the learner"))
        else:
            self._admitted.add(process_id)
            self._connected.append(_Helper(process_id, last_heard=time.monotonic()))
            log.info("rollout helper %s joined (%d connected)", process_id, len(self._connected))

    def _drop_if_silent(self, helper: _Helper) -> None:
        silent_s = time.monotonic() - helper.last_heard
        if helper.share is not None and silent_s > self._helper_timeout_s:
            self._drop(helper, f"it said nothing for {silent_s:.0f} s while it owed share {helper.share}")

    def _drop(self, helper: _Helper, why: str) -> None:
        self._connected.remove(helper)
        # In case it still listens: a helper playing on for nobody would hold its host's cores.
        self._send(helper, Disconnect("the learner dropped this helper"))
        if helper.share is None:
            log.warning("dropped rollout helper %s: %s", helper.process_id, why)
        else:
            log.warning("dropped rollout helper %s: %s; re-issuing share %d of rollout %d", helper.process_id, why,
                        helper.share, self._rollouts)
            self._unsent.add(helper.share)

    # --- the processes ----------------------------------------------------------------------------

    def _start(self, rollout_process: _RolloutProcess) -> None:
        rollout_process.incarnation += 1
        # A new id per incarnation: its sequences start again at 0, and the old one's late
        # messages must not pass for its.
        rollout_process.process_id = f"{self._name}-rollout{rollout_process.index}.{rollout_process.incarnation}"
        config = RolloutProcessConfig(_local_endpoint(self.endpoint), rollout_process.process_id, self.device,
                                      self._torch_threads, os.getpid(), logging.getLogger().getEffectiveLevel(),
                                      self.helper_credentials)
        # daemon: a rollout process must not outlive its learner (it also checks its parent itself).
        rollout_process.process = self._mp.Process(target=run_rollout_process, args=(config,),
                                                   name=rollout_process.process_id, daemon=True)
        rollout_process.process.start()
        rollout_process.ready, rollout_process.share = False, None
        rollout_process.last_heard = time.monotonic()
        log.info("started rollout process %s (pid %d, %d torch thread(s)) for %s", rollout_process.process_id,
                 rollout_process.process.pid, self._torch_threads, config.endpoint)

    def _restart(self, rollout_process: _RolloutProcess) -> None:
        process = rollout_process.process
        process.join()
        log.warning("rollout process %s (pid %d) ended with exit code %s%s; restarting it", rollout_process.process_id,
                    process.pid, process.exitcode, "" if rollout_process.share is None else " while it owed a share")
        self._start(rollout_process)

    @staticmethod
    def _awaited(rollout_process: _RolloutProcess) -> bool:
        """Whether the learner waits for this process: to start, or to play its share."""
        return rollout_process.share is not None or not rollout_process.ready

    def _kill_if_silent(self, rollout_process: _RolloutProcess) -> None:
        if not self._awaited(rollout_process):
            return
        silent_s = time.monotonic() - rollout_process.last_heard
        if silent_s > self._share_timeout_s:
            log.warning("rollout process %s said nothing for %.0f s; killing it", rollout_process.process_id, silent_s)
            rollout_process.process.kill()
            rollout_process.process.join()

    def close(self) -> None:
        """Stop the rollout processes, tell the helpers to stop, close the socket, remove the private directory."""
        running = [p for p in self._processes if p.process is not None and p.process.is_alive()]
        for executor in [*running, *self._connected]:
            if executor.ready:
                self._send(executor, Disconnect("the learner is stopping"))
        self._connected.clear()
        join_or_kill([rollout_process.process for rollout_process in running], STOP_GRACE_S)
        # The helpers' Disconnects may still be queued (no process to join tells us they left).
        self._socket.close(linger=int(STOP_GRACE_S * 1000) if self._helpers else 0)
        if self._authenticator is not None:
            self._authenticator.stop()
            self._authenticator = None
        if self._own_context is not None:
            self._own_context.term()
            self._own_context = None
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


class _Terminated(_Stopped):
    """SIGTERM to a helper: its agent stops it (it gives way to a task, or the worker stops)."""


def _raise_terminated(signum, frame) -> None:
    raise _Terminated("stopped by SIGTERM")


class RolloutWorker:
    """The loop of one rollout process, local or a helper: announce itself, then play each share it is sent.

    Holds one DEALER connected to the learner, the weights it fetched (the newest version of each
    policy), and the env of its last share's game."""

    def __init__(self, config: RolloutProcessConfig, context: zmq.Context | None = None):
        self.config = config
        self._socket = (context or zmq.Context.instance()).socket(zmq.DEALER)
        self._socket.linger = 0
        self._socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
        self._socket.routing_id = config.process_id.encode()
        if config.curve is not None:
            self._socket.curve_serverkey = config.curve.server_public.encode("ascii")
            self._socket.curve_publickey = config.curve.client_public.encode("ascii")
            self._socket.curve_secretkey = config.curve.client_secret.encode("ascii")
        self._socket.connect(config.endpoint)
        self._sequence = 0
        self._weights: dict[str, tuple[int, ActorCritic]] = {}
        self._collector: InProcessCollector | None = None

    def run(self) -> None:
        try:
            self._send(RolloutReady(self.config.process_id))
            while True:
                request = self._receive()
                if not isinstance(request, RolloutRequest):
                    log.error("%s: expected a RolloutRequest, got a %s; ignored", self.config.process_id,
                              type(request).__name__)
                    continue
                try:
                    batches = self._play(request)
                except _Stopped:
                    raise
                except Exception:
                    log.exception("%s: share %d of rollout %d failed", self.config.process_id, request.share,
                                  request.rollout_id)
                    self._send(Error(ErrorCode.ROLLOUT_FAILED, traceback.format_exc()[-ERROR_CHARS:]))
                    continue
                for batch in batches:
                    self._send(batch)
        except _Stopped as reason:
            log.debug("%s: stopping: %s", self.config.process_id, reason)
            if isinstance(reason, _Terminated):
                # Said at once, so that the learner re-issues a share this process owes now rather
                # than after its silence timeout.
                self._send(Disconnect(f"{self.config.process_id} {reason}"))
                self._socket.close(linger=int(STOP_GRACE_S * 1000))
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
            batches.append(TrajectoryBatch(policy_id, version, self.config.process_id, self._sequence, request.rollout_id,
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
                log.error("%s: expected weights of %s, got a %s; ignored", self.config.process_id, sorted(missing),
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
                    raise _Stopped(f"its parent (pid {self.config.parent_pid}) is gone")
                continue
            try:
                msg = decode(self._socket.recv_multipart(copy=False))
            except ProtocolError as error:
                log.error("%s: undecodable message from the learner: %s", self.config.process_id, error)
                continue
            if isinstance(msg, Disconnect):
                raise _Stopped(msg.reason)
            return msg

    def _send(self, msg: Message) -> None:
        # Zero-copy: every array sent is a rollout's own, and never written again.
        self._socket.send_multipart(encode(msg), copy=False)


def run_rollout_process(config: RolloutProcessConfig) -> None:
    """The body of a rollout process (the target multiprocessing starts), local or a helper."""
    # Ctrl-C reaches the whole process group; the learner decides when its rollout processes stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=config.log_level, format=LOG_FORMAT)
    torch.set_num_threads(config.torch_threads)
    RolloutWorker(config).run()


def run_rollout_helper_process(config: RolloutProcessConfig) -> None:
    """The body of a rollout helper, which a worker's agent starts for a learner on another worker:
    a rollout process that, stopped by its agent (SIGTERM), first tells the learner (Disconnect)."""
    signal.signal(signal.SIGTERM, _raise_terminated)
    run_rollout_process(config)
