"""The phase barrier of a spread PBRL job: one PBRL-80 job, 81 simulated learners, one real coordinator.

    .venv/bin/python tests/benchmarks/bench_phases.py [--iterations 10] [--opponents 80] [--learn-s 0.05]
        [--blob-kb KB] [--keep-every 5] [--workers 9] [--clients 3] [--timeout-s 300] [--profile]

A real `coordinator serve --insecure` (its own process, a SQLite file and a store directory in a
temporary directory, a loopback TCP port) gets one `pbrl submit pbrl --placement spread` job on
simple_push_comm50 (paper preset: 5,000 env steps per iteration; `--iterations` of them; the
aggressor protagonist against `--opponents` defenders; `--checkpoint-every` of `--keep-every`
iterations). Simulated workers register (`Ready`) and heartbeat as `worker.agent` does (the interval
the coordinator's `Registered` gives, jittered; their leases listed), and claim the job's learner
tasks from the heartbeat replies: one learner per heartbeat per worker (`coordinator.scheduler`), so
`--workers` 9 of 9 processes each take the 81 learners in about 9 heartbeats.

Each learner task then runs the service's own code for a learner, `worker.training.train` with a
`worker.task.LearnerSink` over a `worker.lease.Lease` on a `contract.client.CoordinatorClient`
(the lines `run_train_task` runs for a spec with a "learner"), its procedure a
`worker.procedures.Learner` whose training step alone is simulated (`SimulatedLearner`): it asks for
the versions that `Learner.needs` names (opponent k at iteration i: the protagonist's version i; the
protagonist: every opponent's version i + 1), each with `Lease.version` (a `VersionRequest` until
`VersionReady`, then a `CheckpointRequest`, the blob's hash verified); then, instead of a rollout and a
PPO update, sleeps `--learn-s`; the sink sends the `MetricsReport` of the iteration (the fields of
`worker.procedures.update`) and the `CheckpointUpload` of the new version with the sink's metadata
(policy_id, role, side, timesteps, iteration, keep, episode_return_mean), version 0 before the first
iteration; finally `TaskDone` with `train`'s result. What is not real: the blobs are not safetensors
(the coordinator never parses them, and the simulated learner never loads the versions it fetches);
they are a header naming the policy and version, then fixed filler, of the size of a real paper-preset
simple_push_comm50 checkpoint (measured first with `Procedure.checkpoint` on the policies of a fresh
run, printed) unless `--blob-kb` says otherwise. A real learner would also spend CPU loading the 80
versions it fetches (and the coordinator would not notice): the figures are the service's overhead.

Why threads in a few processes: 81 task processes, as real workers run them, would import torch 81
times (about 3.5 CPU-seconds and 300 MB each) on a 2-core machine. The learners here are threads,
each with its own connection (one DEALER, one request in flight, as a task process has), in
`--clients` processes (spawned; a simulated worker's learners run in its process). A thread blocks in
zmq's poll or in its sleep, without the GIL, nearly all the time; what they do compute (encoding,
decoding, SHA-256 of the fetched blobs, which releases the GIL) is small, and the clients' CPU is
printed beside the coordinator's and the machine's, so that a run short of CPU shows it.

Measured (every client stamps its requests and replies with `time.monotonic()`, CLOCK_MONOTONIC,
one clock for every process of the machine); iteration 0 holds the claims of the 81 learners, so the
figures are over the steady iterations 1..N-1:

- the barrier's latency per phase: from the Ack of the upload of the last version a phase needs (the
  moment its uploader knows it is recorded) to each waiting learner's receipt of its `VersionReady`;
  phase 1: each opponent waiting for the protagonist's version i; phase 2: the protagonist waiting
  for the last of the opponents' versions i + 1, until it holds all 80 (it asks them one after the
  other, as `Learner` does, so its last `VersionReady` may follow several more round trips). The
  coordinator answers the held requests before the upload's own Ack (`Results.record_upload`), so
  a latency may be negative; the same is printed from the upload's first send (which adds the
  upload's own transfer, hashing, fsyncs and record), and up to the blob in hand (the
  `CheckpointData` after it).
- the wall time per PBRL iteration (between the Acks of the protagonist's successive versions)
  against the ideal for `--learn-s`, 2 x learn_s (the opponents' phase in parallel, then the
  protagonist's): the overhead as a figure and a ratio, and how it splits between the two phases;
- the coordinator's load: its process's CPU seconds per iteration (psutil if installed, else
  /proc/PID/stat, sampled every 50 ms and interpolated at the iteration boundaries), the replies
  per second it sent in those iterations, and their latency by request type (a queue behind a busy
  loop or blob thread shows there); `--profile` runs its loop under cProfile and prints where it went;
- the store at the end: the job's checkpoint rows and the blob files left, against what pruning
  must keep (per policy: the versions of the `--keep-every` cadence and the last).

A bug in the coordinator makes the run fail (an Error reply, a learner that does not finish within
`--timeout-s`) or shows as a store that does not match; it exits 1 then.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import io
import math
import multiprocessing
import os
import pstats
import queue
import random
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from contract.client import REQUEST_TIMEOUT_S, WORKER, CoordinatorClient, CoordinatorUnavailable
from contract.jobs import default_checkpoint_every, policy_slots
from contract.protocol import (
    HEARTBEAT_INTERVAL_S, HEARTBEAT_LIVENESS, CheckpointRequest, CheckpointUpload, Error,
    Heartbeat, HeartbeatReply, Message, Query, QueryResult, Ready, Registered, TaskAssigned,
    VersionReady, VersionRequest, heartbeat_delay,
)
import envs
from policies.settings import preset_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))  # `helpers`, as tests/conftest.py finds it
from helpers import free_address  # noqa: E402

BIN = Path(sys.executable).parent
ENV = "simple_push_comm50"
SIDE = "aggressor"
PRESET = "paper"
SAMPLE_S = 0.05
"""how often the coordinator's CPU time and the machine's are read"""
START_TIMEOUT_S = 60.0
"""how long the coordinator may take to answer its first request"""
AGENT_TIMEOUT_S = HEARTBEAT_INTERVAL_S * HEARTBEAT_LIVENESS
"""how long `worker.agent` waits for a reply to its Ready or Heartbeat"""
POLL_S = 0.05
"""how often a simulated worker looks for ended learners and the stop flag"""
PROFILE_LINES = 25
"""functions printed by --profile, by their own time and by cumulative time"""


# --- what the clients stamp -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Stamp:
    """One request and its reply, as a client saw them (time.monotonic() seconds)."""

    who: str
    """the learner's policy id, or the simulated worker's id"""
    kind: str
    """the request's message type"""
    key: tuple | None
    """VersionRequest: (policy id, version) asked; CheckpointUpload: (policy id, version) sent;
    CheckpointRequest: the (policy id, version) whose VersionReady came before it"""
    sent: float
    replied: float | None
    """None: no reply came (the client gave up and reconnected)"""
    reply: str


class TimedClient(CoordinatorClient):
    """The coordinator client of a task process or worker, stamping every request and its reply."""

    def __init__(self, address: str, who: str, stamps: list[Stamp], context):
        super().__init__(address, None, advice=WORKER, context=context)
        self.who, self.stamps = who, stamps
        self._last_ready: tuple | None = None

    def request(self, message: Message, timeout_s: float = REQUEST_TIMEOUT_S) -> Message:
        if isinstance(message, VersionRequest):
            key = (message.policy_id, message.iteration)
        elif isinstance(message, CheckpointUpload):
            key = (message.metadata.policy_id, message.metadata.iteration)
        elif isinstance(message, CheckpointRequest):
            key = self._last_ready
        else:
            key = None
        sent = time.monotonic()
        try:
            reply = super().request(message, timeout_s)
        except CoordinatorUnavailable:
            self.stamps.append(Stamp(self.who, type(message).__name__, key, sent, None, "no reply"))
            raise
        replied = time.monotonic()
        if isinstance(reply, VersionReady):
            self._last_ready = key
        name = f"Error({reply.code})" if isinstance(reply, Error) else type(reply).__name__
        self.stamps.append(Stamp(self.who, type(message).__name__, key, sent, replied, name))
        return reply


# --- a simulated learner ----------------------------------------------------------------------------


def simulated_learner_class():
    """`SimulatedLearner`, defined on first use: it subclasses `worker.procedures.Learner`, whose module
    imports torch, which the main process needs only to measure a checkpoint."""
    from worker.procedures import Learner

    class SimulatedLearner(Learner):
        """`Learner` with its training step replaced by a sleep and its checkpoints by filler bytes:
        the versions it plays are asked for and fetched exactly as a learner does, never loaded."""

        def __init__(self, run, policy_id, versions, learn_s: float, blob_bytes: int, filler: bytes):
            super().__init__(run, policy_id, versions)
            self.learn_s, self.blob_bytes, self.filler = learn_s, blob_bytes, filler
            self._rng = random.Random(policy_id)

        def _iterate(self) -> list[dict]:
            (own,) = self.policies
            for policy_id, version in self.needs():
                self._versions(policy_id, version)
            start = time.perf_counter()
            time.sleep(self.learn_s)  # the rollout and the PPO update
            batch = self.run.config.batch_size
            self._env_steps += batch
            own.timesteps += batch
            own.iteration += 1
            r = self._rng
            # The fields of `worker.procedures.update`'s record (plausible values: the coordinator stores them).
            return [{"policy_id": own.policy_id, "role": own.role, "side": own.side, "iteration": own.iteration,
                     "timesteps": own.timesteps, "episode_return_mean": r.uniform(-20, 5),
                     "episode_count": self.run.config.num_envs, "episode_length_mean": 25.0,
                     "opponent_return_mean": r.uniform(-20, 5), "pg_loss": r.uniform(-0.1, 0.1),
                     "v_loss": r.uniform(0, 50), "entropy": r.uniform(1, 4), "approx_kl": r.uniform(0, 0.02),
                     "clipfrac": r.uniform(0, 0.2), "explained_variance": r.uniform(-1, 1), "kl_coef": 0.2,
                     "rollout_s": 0.0, "learn_s": time.perf_counter() - start}]

        def checkpoint(self, policy) -> bytes:
            header = f"bench_phases: not a safetensors file; {self.run.job_id}:{policy.policy_id} version " \
                     f"{policy.iteration}\n".encode()
            return header + self.filler[:max(0, self.blob_bytes - len(header))]

    return SimulatedLearner


def run_learner(endpoint: str, context, task: TaskAssigned, stamps: list[Stamp], learn_s: float,
                blob_bytes: dict[str, int], filler: bytes, cache_dir: str) -> None:
    """One learner task to its end, as `worker.task.run_task` runs a spread job's learner: the run made
    from the spec as `run_train_task` makes it, `train` with a `LearnerSink`, then `TaskDone`."""
    from contract.store import BlobCache
    from worker.lease import Lease
    from worker.procedures import make_run
    from worker.task import LearnerSink
    from worker.training import train

    spec = task.spec
    policy_id = spec.learner
    client = TimedClient(endpoint, policy_id, stamps, context)
    try:
        lease = Lease(client, task.task_id, task.lease_epoch)
        overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.overrides.items()}
        run = make_run(spec.procedure, spec.env, spec.timesteps, seed=spec.seed, preset=spec.preset,
                       opponents=spec.opponents, side=spec.side, overrides=overrides, env_options=spec.env_options,
                       job_id=task.job_id)
        size = blob_bytes["protagonist" if policy_id == "protagonist" else "opponent"]
        procedure = simulated_learner_class()(run, policy_id, lease.version, learn_s, size, filler)
        every = spec.checkpoint_every or default_checkpoint_every(run.timesteps, run.config.batch_size)
        sink = LearnerSink(lease, BlobCache(Path(cache_dir)), spec.resume, every)
        lease.done(train(procedure, sink, checkpoint_every=run.config.batch_size))
    finally:
        client.close()


# --- a client process: simulated workers and their learners -----------------------------------------


@dataclasses.dataclass
class _Running:
    task: TaskAssigned
    thread: threading.Thread


def simulate_worker(worker_id: str, procs: int, endpoint: str, context, stamps: list[Stamp], stop: threading.Event,
                    start_learner, rng: random.Random) -> None:
    """A worker agent's side of the protocol (`worker.agent`): Ready, then a heartbeat every interval
    (jittered) listing the leases of its running learners; each task a reply assigns starts a learner."""
    client = TimedClient(endpoint, worker_id, stamps, context)
    running: dict[int, _Running] = {}
    interval_s = HEARTBEAT_INTERVAL_S
    registered = False
    next_contact = 0.0
    try:
        while not stop.is_set():
            for task_id in [t for t, r in running.items() if not r.thread.is_alive()]:
                del running[task_id]
            if time.monotonic() < next_contact:
                stop.wait(min(POLL_S, next_contact - time.monotonic()))
                continue
            if not registered:
                reply = client.request(Ready(worker_id, socket.gethostname(), procs, "cpu", procs), AGENT_TIMEOUT_S)
                if not isinstance(reply, Registered):
                    raise RuntimeError(f"{worker_id}: Ready answered {reply}")
                interval_s, registered = reply.heartbeat_interval_s, True
            leases = [(r.task.task_id, r.task.lease_epoch) for r in running.values()]
            reply = client.request(Heartbeat(worker_id, leases), AGENT_TIMEOUT_S)
            if not isinstance(reply, HeartbeatReply):
                raise RuntimeError(f"{worker_id}: Heartbeat answered {reply}")
            for task_id, _ in reply.stale:
                # A learner that sent its TaskDone may still be closing its connection when this
                # heartbeat listed its lease; one still running after that long really lost it.
                learner = running.get(task_id)
                if learner is not None:
                    learner.thread.join(AGENT_TIMEOUT_S)
                    if learner.thread.is_alive():
                        raise RuntimeError(f"{worker_id}: the coordinator calls the lease of running task "
                                           f"{task_id} stale")
            for task in reply.tasks:
                running[task.task_id] = _Running(task, start_learner(task))
            next_contact = time.monotonic() + heartbeat_delay(interval_s, rng)
    finally:
        client.close()


def client_process(index: int, workers: list[tuple[str, int]], endpoint: str, learn_s: float,
                   blob_bytes: dict[str, int], cache_dir: str, stop, learners_done, results) -> None:
    """A client process: its simulated workers (a thread each) and the learners they start (a thread
    each); puts on `results` its stamps and the failures of its threads once `stop` is set."""
    import torch
    import zmq

    torch.set_num_threads(1)  # the learners build their (unused) models; nothing here computes with torch
    context = zmq.Context()
    stamps: list[Stamp] = []  # appended to by every thread (atomic under the GIL)
    failures: list[str] = []
    local_stop = threading.Event()
    filler = np.random.default_rng(index).bytes(max(blob_bytes.values()))
    learner_threads: list[threading.Thread] = []

    def learner_body(task: TaskAssigned) -> None:
        try:
            run_learner(endpoint, context, task, stamps, learn_s, blob_bytes, filler, cache_dir)
            with learners_done.get_lock():
                learners_done.value += 1
        except BaseException:
            failures.append(f"learner {task.spec.learner} (task {task.task_id}):\n{traceback.format_exc()}")

    def start_learner(task: TaskAssigned) -> threading.Thread:
        thread = threading.Thread(target=learner_body, args=(task,), name=f"learner-{task.task_id}", daemon=True)
        thread.start()
        learner_threads.append(thread)
        return thread

    def worker_body(worker_id: str, procs: int) -> None:
        try:
            simulate_worker(worker_id, procs, endpoint, context, stamps, local_stop, start_learner,
                            random.Random(worker_id))
        except BaseException:
            failures.append(f"worker {worker_id}:\n{traceback.format_exc()}")

    agents = [threading.Thread(target=worker_body, args=(worker_id, procs), name=worker_id, daemon=True)
              for worker_id, procs in workers]
    for agent in agents:
        agent.start()
    while not stop.wait(POLL_S):
        if failures:
            break
    local_stop.set()
    deadline = time.monotonic() + AGENT_TIMEOUT_S + 1
    for thread in agents + learner_threads:
        thread.join(max(0.0, deadline - time.monotonic()))
    results.put({"index": index, "stamps": stamps, "failures": failures})
    context.destroy(linger=0)  # closes the sockets of learners that never finished (after a failure)


# --- the coordinator, and what it holds -------------------------------------------------------------


def start_coordinator(tmp: Path, endpoint: str, profile: Path | None) -> subprocess.Popen:
    """`coordinator serve --insecure` on `endpoint`, its database and store in `tmp`, once it answers;
    with `profile`, under cProfile (in the same process), which writes its statistics there at exit."""
    prefix = [] if profile is None else [sys.executable, "-m", "cProfile", "-o", str(profile)]
    with open(tmp / "coordinator.log", "w") as log:  # the child writes to its own copy
        proc = subprocess.Popen([*prefix, str(BIN / "coordinator"), "serve", "--db", str(tmp / "pbrl.db"),
                                 "--store", str(tmp / "store"), "--bind", endpoint, "--insecure"], stdout=log,
                                stderr=subprocess.STDOUT, cwd=tmp)
    deadline = time.monotonic() + START_TIMEOUT_S
    with CoordinatorClient(endpoint) as client:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the coordinator exited with {proc.returncode}; see {tmp / 'coordinator.log'}")
            try:
                if isinstance(client.request(Query("SELECT 1"), 1.0), QueryResult):
                    return proc
            except CoordinatorUnavailable:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the coordinator did not answer within {START_TIMEOUT_S:g} s") from None


def submit(endpoint: str, opponents: int, timesteps: int, checkpoint_every: int) -> int:
    """The job, submitted as a user does (`pbrl submit`, which adds the game's shape); its id."""
    done = subprocess.run([str(BIN / "pbrl"), "submit", "pbrl", "--env", ENV, "--timesteps", str(timesteps),
                           "--opponents", str(opponents), "--side", SIDE, "--preset", PRESET,
                           "--checkpoint-every", str(checkpoint_every), "--placement", "spread",
                           "--name", "bench-phases", "--host", endpoint, "--insecure"],
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"pbrl submit failed: {done.stderr}")
    return int(done.stdout.strip().splitlines()[-1])


class CpuSampler(threading.Thread):
    """Reads the CPU seconds (all threads) of the coordinator and of the client processes, and the
    machine's busy seconds, every `SAMPLE_S`."""

    def __init__(self, coordinator_pid: int, client_pids: list[int]):
        super().__init__(daemon=True)
        self.pids = [coordinator_pid, *client_pids]
        self.samples: list[tuple[float, float, float, float]] = []
        """(monotonic, coordinator CPU s, client processes' CPU s, machine busy s)"""
        self._last = dict.fromkeys(self.pids, 0.0)  # a process that ended keeps its last reading
        self._halt = threading.Event()
        try:
            import psutil

            self._processes = {pid: psutil.Process(pid) for pid in self.pids}
            self._ended: tuple[type[Exception], ...] = (OSError, psutil.Error)
            self.source = f"psutil {psutil.__version__}"
        except ImportError:
            self._processes = None
            self._ended = (OSError,)
            self.source = f"/proc/{coordinator_pid}/stat"
        self._ticks = os.sysconf("SC_CLK_TCK")

    def process_cpu_s(self, pid: int) -> float:
        try:
            if self._processes is not None:
                times = self._processes[pid].cpu_times()
                self._last[pid] = times.user + times.system
            else:
                # The fields after the command name, which may hold spaces: utime and stime are the 12th and 13th.
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                self._last[pid] = (int(fields[11]) + int(fields[12])) / self._ticks
        except self._ended:  # the process ended
            pass
        return self._last[pid]

    def machine_busy_s(self) -> float:
        """CPU seconds of all cores not idle (nor waiting for I/O) since boot (/proc/stat)."""
        user, nice, system, idle, iowait, *rest = (int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0]
                                                   .split()[1:9])
        return (user + nice + system + sum(rest)) / self._ticks

    def sample(self) -> None:
        coordinator, *clients = (self.process_cpu_s(pid) for pid in self.pids)
        self.samples.append((time.monotonic(), coordinator, sum(clients), self.machine_busy_s()))

    def run(self) -> None:
        while not self._halt.is_set():
            self.sample()
            self._halt.wait(SAMPLE_S)

    def halt(self) -> None:
        self._halt.set()
        self.join()
        self.sample()

    def between(self, start: float, end: float) -> tuple[float, float, float]:
        """(coordinator CPU s, client processes' CPU s, machine busy s) between two moments,
        interpolated between the samples."""
        t, *columns = (np.asarray(column) for column in zip(*self.samples))
        return tuple(float(np.interp(end, t, c) - np.interp(start, t, c)) for c in columns)


def measure_checkpoint_bytes() -> dict[str, int]:
    """The size of a real paper-preset checkpoint of each role of a PBRL job on ENV (its aggressor
    protagonist, a defender opponent): `Procedure.checkpoint` on a fresh run's policies."""
    from worker.procedures import make_procedure, make_run

    procedure = make_procedure(make_run("pbrl", ENV, preset_config(PRESET, ENV, None).batch_size, preset=PRESET,
                                        opponents=1, side=SIDE))
    protagonist, opponent = procedure.policies
    return {"protagonist": len(procedure.checkpoint(protagonist)), "opponent": len(procedure.checkpoint(opponent))}


def store_state(db: Path, store: Path, job_id: int) -> tuple[dict[str, list[int]], set[str], set[str], int]:
    """({role: its checkpoint rows' versions}, the rows' SHA-256s, the blob files' names, their bytes)."""
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
        rows = con.execute("SELECT p.slot, c.iteration, c.sha256 FROM checkpoints c JOIN policies p ON p.id = "
                           "c.policy_id WHERE p.job_id = ? ORDER BY c.iteration", (job_id,)).fetchall()
    versions: dict[str, list[int]] = collections.defaultdict(list)
    for role, iteration, _ in rows:
        versions[role].append(iteration)
    files = [p for p in store.glob("??/*") if p.is_file() and not p.name.startswith(".tmp-")]
    return dict(versions), {sha for _, _, sha in rows}, {p.parent.name + p.name for p in files}, \
        sum(p.stat().st_size for p in files)


def job_outcome(db: Path, job_id: int) -> tuple[str, dict[str, int], int]:
    """(the job's state, its tasks by state, its metrics rows)."""
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
        state = con.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()[0]
        tasks = dict(con.execute("SELECT state, COUNT(*) FROM tasks WHERE job_id = ? GROUP BY state", (job_id,)))
        metrics = con.execute("SELECT COUNT(*) FROM metrics WHERE job_id = ?", (job_id,)).fetchone()[0]
    return state, tasks, metrics


# --- the figures ------------------------------------------------------------------------------------


def ms(values) -> str:
    """p50 / p99 / max of seconds, in milliseconds."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return "-"
    p50, p99 = np.percentile(values, [50, 99])
    return f"{p50 * 1000:8.1f} {p99 * 1000:8.1f} {values.max() * 1000:8.1f}"


def analyse(stamps: list[Stamp], protagonist: str, opponent_ids: list[str], iterations: int) -> dict:
    """The phases' timings from the clients' stamps (module docstring)."""
    uploads: dict[tuple, list[float]] = {}  # (policy, version) -> [first send, Ack]
    ready: dict[tuple, list[float]] = {}  # (learner, policy, version) -> [first request sent, VersionReady]
    fetched: dict[tuple, float] = {}  # (learner, policy, version) -> CheckpointData received
    for s in sorted(stamps, key=lambda s: s.sent):
        if s.kind == "CheckpointUpload":
            entry = uploads.setdefault(s.key, [s.sent, math.nan])
            if s.reply == "Ack":
                entry[1] = s.replied
        elif s.kind == "VersionRequest":
            entry = ready.setdefault((s.who, *s.key), [s.sent, math.nan])
            if s.reply == "VersionReady":
                entry[1] = s.replied
        elif s.kind == "CheckpointRequest" and s.reply == "CheckpointData":
            fetched[(s.who, *s.key)] = s.replied
    out = collections.defaultdict(list)
    for i in range(1, iterations):
        # Phase 1 of iteration i: every opponent waits for the protagonist's version i.
        send, ack = uploads[(protagonist, i)]
        for k in opponent_ids:
            asked, got = ready[(k, protagonist, i)]
            out["p1_from_ack"].append(got - ack)
            out["p1_from_send"].append(got - send)
            out["p1_in_hand"].append(fetched[(k, protagonist, i)] - ack)
            out["p1_waited"].append(asked < send)
        # Phase 2: the protagonist waits for the last of the opponents' versions i + 1.
        last_send = max(uploads[(k, i + 1)][0] for k in opponent_ids)
        last_ack = max(uploads[(k, i + 1)][1] for k in opponent_ids)
        got = max(ready[(protagonist, k, i + 1)][1] for k in opponent_ids)
        out["p2_from_ack"].append(got - last_ack)
        out["p2_from_send"].append(got - last_send)
        out["p2_in_hand"].append(max(fetched[(protagonist, k, i + 1)] for k in opponent_ids) - last_ack)
        # The iteration, and its two phases as the Acks bound them.
        out["iteration"].append(uploads[(protagonist, i + 1)][1] - ack)
        out["phase1"].append(last_ack - ack)
        out["phase2"].append(uploads[(protagonist, i + 1)][1] - last_ack)
    out["uploads"] = uploads
    out["first_iteration"] = uploads[(protagonist, 1)][1] - uploads[(protagonist, 0)][1]
    out["steady"] = (uploads[(protagonist, 1)][1], uploads[(protagonist, iterations)][1])
    return out


def table(title: str, rows: list[tuple[str, list | None]]) -> None:
    """Rows of p50 / p99 / max in milliseconds under a title; a row without values is a heading."""
    print(f"\n{title:58s}{'p50':>8s} {'p99':>8s} {'max':>8s}")
    for label, values in rows:
        print(label if values is None else f"{label:58s}{ms(values)}")


def profile_text(path: Path) -> str:
    """The coordinator's top functions by own time, then by cumulative time, as pstats prints them."""
    text = io.StringIO()
    stats = pstats.Stats(str(path), stream=text).strip_dirs()
    for order in ("tottime", "cumulative"):
        stats.sort_stats(order).print_stats(PROFILE_LINES)
    return text.getvalue()


def expected_versions(iterations: int, keep_every: int) -> list[int]:
    """The versions of each policy that pruning keeps: the cadence's and the last (`LearnerSink`)."""
    return sorted({v for v in range(1, iterations + 1) if v % keep_every == 0} | {iterations})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=10, help="PBRL iterations (default 10)")
    parser.add_argument("--opponents", type=int, default=80, help="the population n (default 80: n + 1 learners)")
    parser.add_argument("--learn-s", type=float, default=0.05, dest="learn_s",
                        help="seconds each learner's step sleeps for its rollout and update (default 0.05)")
    parser.add_argument("--blob-kb", type=float, dest="blob_kb",
                        help="checkpoint blob size in KiB (default: a real paper-preset checkpoint's, measured)")
    parser.add_argument("--keep-every", type=int, default=5, dest="keep_every",
                        help="the job's checkpoint_every, in iterations: the versions pruning keeps (default 5)")
    parser.add_argument("--workers", type=int, default=9, help="simulated workers (default 9), sharing the learners")
    parser.add_argument("--clients", type=int, default=3, help="client processes they run in (default 3)")
    parser.add_argument("--profile", action="store_true",
                        help="run the coordinator under cProfile (its main thread: the loop) and print where its "
                             "time went; it slows the loop, so the other figures are not comparable")
    parser.add_argument("--timeout-s", type=float, default=300.0, dest="timeout_s",
                        help="the longest the learners may take, from the first Ready (default 300)")
    args = parser.parse_args()
    for name in ("iterations", "opponents", "keep_every", "workers", "clients"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.iterations < 2:
        parser.error("--iterations must be at least 2: iteration 0 holds the claims, the figures are the others'")
    if args.learn_s < 0 or (args.blob_kb is not None and args.blob_kb <= 0):
        parser.error("--learn-s must be >= 0 and --blob-kb > 0")
    learners = args.opponents + 1
    procs = math.ceil(learners / args.workers)
    batch = preset_config(PRESET, ENV, None).batch_size

    measured = measure_checkpoint_bytes()
    print(f"a real {PRESET}-preset {ENV} checkpoint (Procedure.checkpoint, fresh policies): protagonist "
          f"({SIDE}) {measured['protagonist']:,} bytes, opponent {measured['opponent']:,} bytes")
    blob_bytes = measured if args.blob_kb is None else dict.fromkeys(measured, int(args.blob_kb * 1024))
    load_average = os.getloadavg()
    mp = multiprocessing.get_context("spawn")

    with tempfile.TemporaryDirectory(prefix="bench-phases-") as tmp_name:
        tmp = Path(tmp_name)
        endpoint = free_address()
        profile = tmp / "coordinator.prof" if args.profile else None
        coordinator = start_coordinator(tmp, endpoint, profile)
        try:
            job_id = submit(endpoint, args.opponents, args.iterations * batch, args.keep_every * batch)
            workers = [(f"sim-{w}", procs) for w in range(args.workers)]
            stop, learners_done, results = mp.Event(), mp.Value("l", 0), mp.Queue()
            clients = [mp.Process(target=client_process,
                                  args=(c, workers[c::args.clients], endpoint, args.learn_s, blob_bytes,
                                        str(tmp / f"cache-{c}"), stop, learners_done, results))
                       for c in range(args.clients)]
            for c in clients:
                c.start()
            sampler = CpuSampler(coordinator.pid, [c.pid for c in clients])
            sampler.start()
            started = time.monotonic()
            while learners_done.value < learners and time.monotonic() - started < args.timeout_s:
                if any(c.exitcode is not None for c in clients):  # a client stops early only when it failed
                    break
                time.sleep(0.1)
            stop.set()
            outcomes = []
            for _ in clients:
                try:
                    outcomes.append(results.get(timeout=AGENT_TIMEOUT_S + 30))
                except queue.Empty:
                    break
            for c in clients:
                c.join(timeout=10)
            sampler.halt()
            db, store = tmp / "pbrl.db", tmp / "store"
            state, tasks, metrics = job_outcome(db, job_id)
            versions, row_shas, blob_names, blob_total = store_state(db, store, job_id)
            log_lines = (tmp / "coordinator.log").read_text().splitlines()
        finally:
            coordinator.terminate()
            coordinator.wait(timeout=30)
        profiled = profile_text(profile) if profile is not None and profile.exists() else None

    failures = [f for o in outcomes for f in o["failures"]]
    if len(outcomes) < len(clients):
        failures.append(f"{len(clients) - len(outcomes)} client process(es) sent no result (exit codes "
                        f"{[c.exitcode for c in clients]})")
    if learners_done.value < learners:
        failures.append(f"{learners_done.value} of {learners} learners finished within the time given")
    # The one warning --insecure always gives aside.
    warnings = [line for line in log_lines if (" WARNING " in line or " ERROR " in line) and "PLAINTEXT" not in line]
    print(f"\njob {job_id}: PBRL-{args.opponents} spread, {ENV}, {args.iterations} iterations of {batch} env steps, "
          f"checkpoint_every {args.keep_every * batch} ({args.keep_every} iterations); "
          f"{learners} learners on {args.workers} simulated workers of {procs} procs in {args.clients} client "
          f"processes; learn_s {args.learn_s:g} s; blobs {blob_bytes['protagonist']:,} / "
          f"{blob_bytes['opponent']:,} bytes")
    print(f"machine: {os.cpu_count()} cores, load average {load_average[0]:.2f} {load_average[1]:.2f} "
          f"{load_average[2]:.2f} before the run")
    print(f"outcome: job {state}, tasks {tasks}, {metrics} metrics rows (expected {learners * args.iterations})")
    if failures:
        print("\nFAILED:\n" + "\n".join(failures))
        print("\ncoordinator warnings and errors:\n" + "\n".join(warnings[-20:]))
        sys.exit(1)

    stamps = [s for o in outcomes for s in o["stamps"]]
    game = envs.spec(ENV)
    roles = [role for role, _ in policy_slots("pbrl", game.agents, game.symmetric, game.resolve_side(SIDE),
                                              args.opponents)]
    out = analyse(stamps, roles[0], roles[1:], args.iterations)
    ideal = 2 * args.learn_s
    iteration = np.asarray(out["iteration"])
    n = iteration.size
    print(f"\nsteady iterations 1..{args.iterations - 1} ({n}); iteration 0, with the claims of the {learners} "
          f"learners (one per heartbeat per worker), took {out['first_iteration']:.2f} s")
    table("barrier latency (ms)", [
        (f"phase 1, {args.opponents} opponents x {n} iterations:", None),
        ("  upload Ack of protagonist@i -> each VersionReady", out["p1_from_ack"]),
        ("  upload sent                 -> each VersionReady", out["p1_from_send"]),
        ("  upload Ack                  -> each blob in hand", out["p1_in_hand"]),
        (f"phase 2, the protagonist x {n} iterations:", None),
        ("  last opponent@i+1 Ack  -> its last VersionReady", out["p2_from_ack"]),
        ("  last opponent@i+1 sent -> its last VersionReady", out["p2_from_send"]),
        (f"  last opponent@i+1 Ack  -> all {args.opponents} blobs in hand", out["p2_in_hand"]),
    ])
    print(f"  (phase 1: {np.mean(out['p1_waited']):.0%} of the opponents had asked before the upload was sent, "
          f"held at the barrier)")
    table("wall time per iteration (ms)", [
        ("  iteration: protagonist@i Ack -> protagonist@i+1 Ack", iteration),
        ("  phase 1: -> the last opponent@i+1 Ack", out["phase1"]),
        ("  phase 2: -> protagonist@i+1 Ack", out["phase2"]),
    ])
    mean = iteration.mean()
    if ideal > 0:
        print(f"  ideal {ideal * 1000:.0f} ms (2 x learn_s); mean {mean * 1000:.0f} ms: overhead "
              f"{(mean - ideal) * 1000:.0f} ms per iteration, {mean / ideal:.2f}x the ideal")
    else:
        print(f"  ideal 0 (learn_s 0): mean {mean * 1000:.0f} ms, all of it overhead")

    start, end = out["steady"]
    coordinator_cpu, clients_cpu, machine_busy = sampler.between(start, end)
    span = end - start
    answered = [s for s in stamps if s.replied is not None and start <= s.replied <= end]
    by_kind = collections.Counter(s.kind for s in answered)
    print(f"\ncoordinator ({sampler.source}): {coordinator_cpu / n:.2f} CPU s per iteration "
          f"({coordinator_cpu / span:.0%} of a core over the {span:.1f} s of steady iterations); "
          f"{len(answered) / span:.0f} replies/s, {len(answered) / n:.0f} per iteration: "
          + ", ".join(f"{kind} {count / n:.0f}" for kind, count in by_kind.most_common()))
    # A VersionRequest held for its version waited at the barrier (above); those asked once their
    # version was recorded say how long the coordinator takes to answer one.
    recorded = out["uploads"]
    at_once = [s.replied - s.sent for s in answered if s.kind == "VersionRequest" and s.sent > recorded[s.key][1]]
    table("reply latency in those iterations, by request (ms)", [
        (f"  {kind} ({count / n:.0f} per iteration)", [s.replied - s.sent for s in answered if s.kind == kind])
        for kind, count in by_kind.most_common() if kind != "VersionRequest"]
        + [(f"  VersionRequest for a version recorded ({len(at_once) / n:.0f} per iteration)", at_once)])
    print(f"machine: {machine_busy / span:.2f} of {os.cpu_count()} cores busy in those iterations, the coordinator "
          f"{coordinator_cpu / span:.2f}, the {args.clients} client processes {clients_cpu / span:.2f}, anything "
          f"else {(machine_busy - coordinator_cpu - clients_cpu) / span:.2f}; the clients used "
          f"{sampler.samples[-1][2]:.1f} CPU s over the whole run (torch's import and the {learners} Learners' "
          f"construction included)")
    errors = collections.Counter(s.reply for s in stamps if s.reply.startswith("Error") or s.reply == "no reply")
    pending = sum(s.reply == "VersionPending" for s in stamps)
    print(f"replies other than answers: {dict(errors) or 'none'}; VersionPending {pending}; coordinator log "
          f"warnings/errors {len(warnings)}")
    for line in warnings[:5]:
        print(f"  {line}")

    keep = expected_versions(args.iterations, args.keep_every)
    wrong = {role: versions.get(role, []) for role in roles if versions.get(role, []) != keep}
    rows = sum(len(v) for v in versions.values())
    orphans, missing = blob_names - row_shas, row_shas - blob_names
    store_ok = not wrong and not orphans and not missing
    print(f"\nstore: {rows} checkpoint rows, {len(blob_names)} blob files ({blob_total / 1024**2:.1f} MiB) left; "
          f"expected {len(keep)} per policy (versions {keep}) = {len(keep) * learners} rows and blobs: "
          f"{'as expected' if store_ok else 'MISMATCH'}")
    if wrong:
        print(f"  policies with other versions ({len(wrong)}): " +
              "; ".join(f"{role} {v}" for role, v in list(wrong.items())[:5]))
    if orphans or missing:
        print(f"  blob files without a row: {len(orphans)}; rows without a blob file: {len(missing)}")
    if profiled is not None:
        print("\ncoordinator under cProfile, the whole run (its loop's thread; the blob and query threads are not "
              "in it):\n" + profiled)
    if not store_ok:
        sys.exit(1)


if __name__ == "__main__":
    main()
