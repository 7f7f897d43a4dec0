"""Coordinator load: many simulated workers heartbeating and completing short tasks.

    .venv/bin/python tests/benchmarks/bench_coordinator_load.py [--workers 1000] [--procs 4] [--seconds 60] [--tasks 5000]
        [--task-seconds 0] [--task-spread 0.5] [--join-seconds 1] [--db URL] [--profile]

A coordinator (`Coordinator.serve`, exactly what `coordinator serve` runs, on a SQLite file in a
temporary directory, or on the empty database `--db` names, e.g. PostgreSQL, and a loopback TCP port)
runs in a process of its own. `--tasks` self-play jobs are made first: up to 200 through the real
path, one `pbrl submit` command line, which builds the spec (with the `game` field that only the CLI
can add), then the same stored spec again with `Submit` messages over `contract.client`; the rest
are copies of the first job's rows, made by SQL while no coordinator runs (ten thousand Submits take
minutes, and how the rows got there does not change what the load measures). Then the coordinator
of the load phase starts on that database, and `--workers` simulated workers, spread over `--procs` client
processes (one asyncio loop each, a coroutine per worker), talk to it as a real worker does: one
DEALER socket each, `Ready` at a uniformly drawn moment of the first `--join-seconds`, then a
`Heartbeat` every heartbeat interval (the interval the coordinator's reply to Ready gives, counted
from the heartbeat's reply as `worker.agent` does, jittered as it is), one request in flight at a
time. Each announces one process, so a heartbeat is handed at most one task; the worker answers it
with `TaskDone` and the result a real train task sends, at once (`--task-seconds 0`, the default:
every worker asks for work as fast as the coordinator hands it out, so the coordinator is saturated
and the latency is mostly its queue) or after running it for about `--task-seconds`, heartbeating
with its lease meanwhile (a cluster of short tasks: the offered load is one heartbeat per worker per
second plus workers / (task seconds + 1) task hand-outs and completions per second). A task's length
is drawn uniformly within `--task-spread` of that (0.5: 2.5 to 7.5 s for 5 s), as real tasks'
lengths differ; with 0 every task is as long, and since every worker took its first task in the same
second, the whole cluster then completes and claims in waves, all at once, again and again. Load
stops when every task is done or after `--seconds`: no new request is sent (a TaskDone not sent yet
leaves its task leased), and the requests still in flight are waited for (up to 30 s), so that the
slowest replies are in the figures too.

Printed: workers simulated, tasks completed, the coordinator's task-completion rate (from the finish
times it recorded), requests sent, and the reply latency measured by the clients (from the moment a
connected socket takes the request to the reply) in percentiles, per message type, overall and per
5-s window, against the goal: p99 under 50 ms, judged once every worker has joined (the join, when
1000 workers register and claim their first task within one second, is printed beside it). The
coordinator's own side is timed as well (a subclass that wraps `handle`, `handle_frames`, `reap` and
`flush_heartbeats`, plus SQLAlchemy's cursor events): time per message type, SQL statements per
message, how busy its loop was and the CPU its process got, which say whether latency is queueing
behind a saturated loop (busy near 100%), slow single requests, or a loop short of CPU. The CPU that
the client processes' loops used is printed too: on a small machine they compete with the
coordinator. `--profile` runs the coordinator's loop under cProfile and prints the functions where
it spent its time."""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import cProfile
import io
import json
import logging
import multiprocessing
import os
import pstats
import queue
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq
import zmq.asyncio
from sqlalchemy import create_engine, event, func, insert, inspect, make_url, select, text

from contract.client import CoordinatorClient
from contract.protocol import (
    HEARTBEAT_INTERVAL_S, HEARTBEAT_LIVENESS, Ack, Error, ErrorCode, Heartbeat, HeartbeatReply, Query, Ready,
    PolicyResult, Registered, Submit, Submitted, TaskAssigned, TaskDone, TrainResult, decode, encode, heartbeat_delay,
)
from coordinator import server as server_module
from coordinator.db import open_engine
from coordinator.models import Job, Policy, Task
from coordinator.server import Coordinator

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))  # `helpers`, as tests/conftest.py finds it
from helpers import free_address  # noqa: E402

GOAL_P99_MS = 50.0
JOIN_SLACK_S = 2.0
"""seconds after the last worker's Ready is sent by which it has joined (Ready, then a first claim)"""
LATENCY_WINDOW_S = 5.0
"""the p99 is also printed per window of this many seconds of send time"""
ENV = "laser_tag"
TIMESTEPS = 20_000  # one paper-preset iteration: the smallest valid self-play job
DRAIN_S = 30.0
SUBMITTED = 200
"""jobs submitted through the real path; the others are copies of their rows (`clone_jobs`)"""
"""how long clients wait, after the load stops, for replies to requests still in flight"""
AGENT_TIMEOUT_S = HEARTBEAT_INTERVAL_S * HEARTBEAT_LIVENESS
"""how long `worker.agent` waits for a reply before it presumes the coordinator gone and reconnects"""
POLL_CAP_S = 0.05
"""how often a client process looks at the stop flag (seconds)"""
PROFILE_LINES = 30
"""functions printed by --profile, by their own time and by cumulative time"""


# --- the coordinator, timed ---------------------------------------------------------------------------


class TimedCoordinator(Coordinator):
    """`Coordinator` with its request handling timed per message type; nothing else changed."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.handle_s: dict[str, list[float]] = collections.defaultdict(list)
        # per bucket: [SQL statements, their seconds, commits, their seconds]
        self.sql: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0, 0, 0.0])
        self.frames_s = 0.0  # the loop answering what waits on its socket: receive, decode, handle, encode, send
        self.batch_sizes: list[int] = []
        self.reap_s = 0.0
        self.flush_s = 0.0
        self._bucket = "startup"
        self._sql_started = 0.0

        @event.listens_for(self.engine, "before_cursor_execute")
        def before(*_):
            self._sql_started = time.perf_counter()

        @event.listens_for(self.engine, "after_cursor_execute")
        def after(*_):
            counts = self.sql[self._bucket]
            counts[0] += 1
            counts[1] += time.perf_counter() - self._sql_started

        # COMMIT is no cursor execution: it is timed at the dialect, where SQLite syncs the WAL.
        dialect = self.engine.dialect
        do_commit = dialect.do_commit

        def timed_commit(dbapi_connection):
            start = time.perf_counter()
            do_commit(dbapi_connection)
            counts = self.sql[self._bucket]
            counts[2] += 1
            counts[3] += time.perf_counter() - start

        dialect.do_commit = timed_commit

    def handle(self, message, *args, **kwargs):
        # Heartbeats that hand out a task do much more (claim, resume point) than empty ones.
        self._bucket = type(message).__name__
        start = time.perf_counter()
        reply = super().handle(message, *args, **kwargs)
        elapsed = time.perf_counter() - start
        name = self._bucket
        if isinstance(message, Heartbeat) and isinstance(reply, HeartbeatReply):
            name += " (task)" if reply.tasks else " (no task)"
            self.sql[name] = [a + b for a, b in zip(self.sql[name], self.sql.pop(self._bucket, [0, 0.0, 0, 0.0]))]
        self.handle_s[name].append(elapsed)
        return reply

    def _drain(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return super()._drain(*args, **kwargs)
        finally:
            self.frames_s += time.perf_counter() - start

    def _end_batch(self, *args, **kwargs):
        # The commit of a batch, and the sending of its replies, once they come (`coordinator.server`,
        # "Batches"): counted as a message type of its own, one per batch.
        if self.batches.transaction is None:
            return super()._end_batch(*args, **kwargs)
        self._bucket = "batch commit + replies"
        self.batch_sizes.append(len(self.batches.requests))
        start = time.perf_counter()
        try:
            return super()._end_batch(*args, **kwargs)
        finally:
            self.handle_s[self._bucket].append(time.perf_counter() - start)

    def reap(self):
        self._bucket = "reap"
        start = time.perf_counter()
        try:
            return super().reap()
        finally:
            self.reap_s += time.perf_counter() - start

    def flush_heartbeats(self):
        self._bucket = "heartbeat flush"
        start = time.perf_counter()
        try:
            return super().flush_heartbeats()
        finally:
            self.flush_s += time.perf_counter() - start


def serve(db_url: str, store: str, bind: str, log_path: str, profile: bool, batch_messages: int | None, started,
          stop, results) -> None:
    """The coordinator process: serve until `stop`, then put its timings (and profile) on `results`.
    `batch_messages`: `coordinator.server.MAX_BATCH_MESSAGES` for this run (1: every request a
    transaction of its own, as before batches existed); None keeps the server's."""
    if batch_messages is not None:
        server_module.MAX_BATCH_MESSAGES = batch_messages
    # What `coordinator serve` logs by default (INFO), to a file: logging is part of its cost.
    logging.basicConfig(filename=log_path, level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    coordinator = TimedCoordinator(db_url, store, bind=bind, insecure=True)
    profiler = cProfile.Profile() if profile else None
    started.set()
    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        if profiler is None:
            coordinator.serve(stop)
        else:
            profiler.runcall(coordinator.serve, stop)
    finally:
        wall_s, cpu_s = time.perf_counter() - start, time.process_time() - cpu_start
        coordinator.close()
        results.put({"wall_s": wall_s, "cpu_s": cpu_s, "frames_s": coordinator.frames_s,
                     "reap_s": coordinator.reap_s, "flush_s": coordinator.flush_s,
                     "handle_s": dict(coordinator.handle_s), "sql": dict(coordinator.sql),
                     "batch_sizes": coordinator.batch_sizes,
                     "profile": None if profiler is None else profile_text(profiler)})


def profile_text(profiler: cProfile.Profile) -> str:
    """The top functions by own time, then by cumulative time, as pstats prints them."""
    out = io.StringIO()
    stats = pstats.Stats(profiler, stream=out).strip_dirs()
    for order in ("tottime", "cumulative"):
        stats.sort_stats(order).print_stats(PROFILE_LINES)
    return out.getvalue()


# --- the simulated workers ------------------------------------------------------------------------------


class ClientStats:
    """What one client process measured, over all its simulated workers."""

    def __init__(self):
        self.latencies: dict[str, list[float]] = collections.defaultdict(list)  # message type -> seconds
        self.sent_at: dict[str, list[float]] = collections.defaultdict(list)  # message type -> time.time()
        self.errors: collections.Counter = collections.Counter()
        self.sent = 0
        self.in_flight = 0  # at the end: the requests never answered

    async def request(self, sock: zmq.asyncio.Socket, message):
        """Send one request and wait for its reply, timed from the moment the socket took it to the reply."""
        kind = type(message).__name__
        self.sent += 1
        self.in_flight += 1
        # The socket is IMMEDIATE: it takes a message once its connection is up, so that a new
        # socket's TCP and ZMTP handshakes (a thousand at the start) are not timed as the reply's.
        await sock.send_multipart(encode(message))
        sent_at = time.perf_counter()
        reply = decode(await sock.recv_multipart())
        self.in_flight -= 1
        self.latencies[kind].append(time.perf_counter() - sent_at)
        self.sent_at[kind].append(time.time() - (time.perf_counter() - sent_at))
        if isinstance(reply, Error):
            self.errors[f"{kind}: {reply.code}"] += 1
        return reply


async def wait_until(deadline: float, stopping: asyncio.Event) -> bool:
    """Sleep until `deadline` (perf_counter); False, at once, when the load stops."""
    delay = deadline - time.perf_counter()
    if delay > 0 and not stopping.is_set():
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stopping.wait(), delay)
    return not stopping.is_set()


async def simulate_worker(worker_id: str, sock: zmq.asyncio.Socket, join_at: float, stopping: asyncio.Event,
                          tasks_done, stats: ClientStats, task_s: float, task_spread: float,
                          rng: random.Random) -> None:
    """One worker's side of the protocol, as `worker.agent` talks it: Ready, then a heartbeat every
    interval counted from the heartbeat's reply, one request in flight at a time. A task assigned
    "runs" for `task_s` seconds (times a uniform draw within `task_spread` of 1), during which the
    worker's heartbeats carry its lease, and is then answered with the TaskDone a real train task
    sends (at once, with the next reply, when 0)."""
    interval_s = HEARTBEAT_INTERVAL_S  # until the reply to Ready says
    registered = False
    next_contact = join_at
    running: tuple[TaskAssigned, float] | None = None  # (task, when it is done)
    while await wait_until(next_contact, stopping):
        if not registered:
            reply = await stats.request(sock, Ready(worker_id, "loadsim", 1, "cpu", 1))
            if isinstance(reply, Registered):
                interval_s, registered = reply.heartbeat_interval_s, True
            next_contact = time.perf_counter()  # a real agent heartbeats right after registering
            continue
        if running is not None and time.perf_counter() >= running[1]:
            task = running[0]
            result = TrainResult(TIMESTEPS, None, {"shared": PolicyResult("player_0", TIMESTEPS, "0" * 64)})
            running = None
            if isinstance(await stats.request(sock, TaskDone(task.task_id, task.lease_epoch, result)), Ack):
                with tasks_done.get_lock():
                    tasks_done.value += 1
            if stopping.is_set():
                break
            if task_s == 0:  # answered right after the heartbeat that brought it: the beat is spent
                next_contact = time.perf_counter() + heartbeat_delay(interval_s, rng)
                continue
        held = [] if running is None else [(running[0].task_id, running[0].lease_epoch)]
        reply = await stats.request(sock, Heartbeat(worker_id, held))
        next_contact = time.perf_counter() + heartbeat_delay(interval_s, rng)
        if isinstance(reply, Error):
            registered = reply.code != ErrorCode.UNKNOWN_WORKER
            continue
        for task in reply.tasks:
            running = (task, time.perf_counter() + task_s * rng.uniform(1 - task_spread, 1 + task_spread))
        if running is not None and task_s == 0:
            next_contact = time.perf_counter()  # answer the task at once, as before the next beat


def client(index: int, count: int, endpoint: str, stop, tasks_done, results, task_s: float,
           task_spread: float, join_s: float) -> None:
    """A client process: `count` simulated workers, one coroutine and one DEALER each; what they
    measured goes to `results`."""
    results.put(asyncio.run(run_client(index, count, endpoint, stop, tasks_done, task_s, task_spread, join_s)))


async def run_client(index: int, count: int, endpoint: str, stop, tasks_done, task_s: float,
                     task_spread: float, join_s: float) -> dict:
    # asyncio waits on the sockets through epoll, at a cost per reply: a zmq poll costs per socket
    # polled, and with hundreds in flight it took the CPU that the coordinator on this machine needs.
    context = zmq.asyncio.Context()
    # libzmq's default cap is 1023 sockets per context; a client process may simulate thousands.
    context.set(zmq.MAX_SOCKETS, count + 64)
    stats, stopping, rng = ClientStats(), asyncio.Event(), random.Random(index)
    sockets = []
    for _ in range(count):
        sock = context.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.IMMEDIATE, 1)
        sock.connect(endpoint)
        sockets.append(sock)
    first_contact = time.perf_counter()
    # Workers join spread over the join window, as a cluster's do, not in one burst.
    workers = [asyncio.create_task(simulate_worker(f"sim-{index}-{i}", sock, first_contact + join_s * rng.random(),
                                                   stopping,
                                                   tasks_done, stats, task_s, task_spread,
                                                   random.Random(rng.random())))
               for i, sock in enumerate(sockets)]
    cpu_start = time.process_time()  # after the imports and the sockets: the loop's own CPU
    while not stop.is_set():
        await asyncio.sleep(POLL_CAP_S)
    stopping.set()
    done, unanswered = await asyncio.wait(workers, timeout=DRAIN_S)
    for worker in unanswered:
        worker.cancel()
    await asyncio.gather(*unanswered, return_exceptions=True)
    for worker in done:
        worker.result()  # a simulated worker that failed fails the benchmark
    cpu_s = time.process_time() - cpu_start
    for sock in sockets:
        sock.close()
    context.term()
    return {"latencies": {k: np.asarray(v) for k, v in stats.latencies.items()},
            "sent_at": {k: np.asarray(v) for k, v in stats.sent_at.items()}, "errors": dict(stats.errors),
            "sent": stats.sent, "unanswered": stats.in_flight, "cpu_s": cpu_s}


# --- setting up and reporting ------------------------------------------------------------------------


def collect(results, clients) -> dict:
    """The next client's outcome; a client process that died instead fails the benchmark at once."""
    while True:
        try:
            return results.get(timeout=1)
        except queue.Empty:
            dead = [c for c in clients if c.exitcode not in (None, 0)]
            if dead:
                raise RuntimeError(f"{len(dead)} client process(es) failed (exit codes "
                                   f"{[c.exitcode for c in dead]}); see their tracebacks above") from None


def start_coordinator(mp, db_url: str, tmp: str, endpoint: str, profile: bool, batch_messages: int | None = None):
    """A coordinator process serving `db_url` on `endpoint`, once it answers: (process, stop, results)."""
    started, stop, results = mp.Event(), mp.Event(), mp.Queue()
    # daemon: should setting up fail, the main process must not wait for the coordinator at exit
    server = mp.Process(daemon=True, target=serve, args=(db_url, f"{tmp}/store", endpoint,
                                                         f"{tmp}/coordinator.log", profile, batch_messages, started,
                                                         stop, results))
    server.start()
    if not started.wait(60):
        raise RuntimeError("the coordinator did not start")
    return server, stop, results


def check_empty(db_url: str) -> None:
    """Refuse a database that holds tables: the benchmark fills it with thousands of jobs."""
    engine = create_engine(db_url)
    try:
        tables = inspect(engine).get_table_names()
    finally:
        engine.dispose()
    if tables:
        sys.exit(f"bench_coordinator_load: {make_url(db_url).render_as_string(hide_password=True)} holds tables "
                 f"({', '.join(tables[:5])}...): give an empty database (e.g. `createdb pbrl_bench`)")


def clone_jobs(db_url: str, count: int) -> float:
    """Copy job 1's rows (its job, policies and task, exactly as Submit wrote them) until there are
    `count` jobs; the seconds it took. Submitting ten thousand jobs one message at a time takes
    minutes, and how they got there does not change what the load phase measures."""
    engine = open_engine(db_url)
    start = time.perf_counter()
    jobs_t, policies_t, tasks_t = Job.__table__, Policy.__table__, Task.__table__
    try:
        with engine.begin() as conn:
            existing = conn.scalar(select(func.count()).select_from(jobs_t))
            if count <= existing:
                return 0.0
            job = dict(conn.execute(select(jobs_t).where(jobs_t.c.id == 1)).mappings().one())
            policies = conn.execute(select(policies_t).where(policies_t.c.job_id == 1)).mappings().all()
            tasks = conn.execute(select(tasks_t).where(tasks_t.c.job_id == 1)).mappings().all()
            del job["id"]
            ids = conn.execute(insert(jobs_t).returning(jobs_t.c.id, sort_by_parameter_order=True),
                               [job] * (count - existing)).scalars().all()

            def renamed(policy_id: str | None, job_id: int) -> str | None:
                return None if policy_id is None else f"{job_id}:{policy_id.split(':', 1)[1]}"

            conn.execute(insert(policies_t), [{**p, "id": renamed(p["id"], i), "job_id": i}
                                              for i in ids for p in policies])
            conn.execute(insert(tasks_t), [{**{k: v for k, v in t.items() if k != "id"}, "job_id": i,
                                            "policy_id": renamed(t["policy_id"], i)} for i in ids for t in tasks])
        if engine.dialect.name == "postgresql":
            # What autovacuum does within a minute of such an insert: without statistics, the
            # planner takes the thousands of rows copied in for a handful and scans them.
            with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
                conn.execute(text("ANALYZE"))
    finally:
        engine.dispose()
    return time.perf_counter() - start


def submit_jobs(endpoint: str, count: int) -> float:
    """Submit `count` self-play jobs (one task each); returns the seconds the Submit messages took."""
    # The CLI path once: it resolves the env and adds the `game` field, as for any user.
    subprocess.run([sys.executable, "-m", "pbrl.cli", "submit", "selfplay", "--env", ENV,
                    "--timesteps", str(TIMESTEPS), "--name", "load", "--host", endpoint, "--insecure"],
                   check=True, stdout=subprocess.DEVNULL)
    with CoordinatorClient(endpoint) as coordinator:
        reply = coordinator.request(Query("SELECT spec FROM jobs WHERE id = 1"))
        spec = json.loads(reply.rows[0][0])
        start = time.perf_counter()
        for _ in range(count - 1):
            reply = coordinator.request(Submit(spec))
            if not isinstance(reply, Submitted):
                raise RuntimeError(f"submit refused: {reply}")
    return time.perf_counter() - start


def completion_rate(endpoint: str) -> tuple[int, float]:
    """(tasks succeeded, tasks/s) by the coordinator's own clock: from the first claim (a job starts
    with its task's claim) to the last completion."""
    with CoordinatorClient(endpoint) as coordinator:
        reply = coordinator.request(Query(
            "SELECT COUNT(*), MIN(j.started_at), MAX(t.finished_at) FROM tasks AS t JOIN jobs AS j ON j.id = t.job_id "
            "WHERE t.state = 'succeeded'"))
    count, first, last = reply.rows[0]
    return count, (count / (last - first) if count and last > first else 0.0)


def percentiles_ms(values: np.ndarray) -> str:
    if values.size == 0:
        return f"{'-':>8s}" * 4
    p50, p90, p99 = np.percentile(values, [50, 90, 99]) * 1000
    return f"{p50:8.1f}{p90:8.1f}{p99:8.1f}{values.max() * 1000:8.1f}"


def report_server(stats: dict) -> None:
    busy_s = stats["frames_s"] + stats["reap_s"] + stats["flush_s"]
    total = sum(map(sum, stats["handle_s"].values()))
    # A loop far from busy whose replies are late is short of CPU: the clients, its own threads
    # (zmq I/O, WAL checkpoints) and whatever else runs on the machine share its cores.
    print(f"\ncoordinator side: CPU {stats['cpu_s']:.1f} s (all its threads) in {stats['wall_s']:.1f} s served; "
          f"loop busy {busy_s:.1f} s "
          f"({busy_s / stats['wall_s']:.0%}); receiving, decoding, encoding, sending {stats['frames_s'] - total:.1f} s, "
          f"reaper {stats['reap_s']:.1f} s, heartbeat writes {stats['flush_s']:.1f} s")
    print(f"{'handle(), by message':24s}{'count':>8s}{'total s':>9s}{'share':>7s}{'mean ms':>9s}{'p99 ms':>8s}"
          f"{'max ms':>8s}{'SQL/msg':>8s}{'SQL ms':>8s}{'commits':>8s}{'commit ms':>10s}")
    for name, times in sorted(stats["handle_s"].items(), key=lambda item: -sum(item[1])):
        times = np.asarray(times)
        statements, sql_s, commits, commit_s = stats["sql"].get(name, [0, 0.0, 0, 0.0])
        print(f"{name:24s}{times.size:8d}{times.sum():9.1f}{times.sum() / total:7.0%}{times.mean() * 1000:9.2f}"
              f"{np.percentile(times, 99) * 1000:8.1f}{times.max() * 1000:8.1f}{statements / times.size:8.1f}"
              f"{sql_s / times.size * 1000:8.2f}{commits / times.size:8.1f}{commit_s / times.size * 1000:10.2f}")
    print("(SQL ms, commits and commit ms are per message; the rest of a message's time is Python: ORM, logging;\n"
          " the batched messages' commits are the batches')")
    sizes = np.asarray(stats["batch_sizes"])
    if sizes.size:
        print(f"batches               {sizes.size}, of {sizes.mean():.1f} messages on average (p99 "
              f"{np.percentile(sizes, 99):.0f}, max {sizes.max()})")
    if stats["profile"] is not None:
        print("\ncoordinator loop under cProfile (it slows the loop, so the figures above are not comparable):")
        print(stats["profile"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=1000, help="simulated workers (default 1000)")
    parser.add_argument("--procs", type=int, default=4, help="client processes they are spread over (default 4)")
    parser.add_argument("--seconds", type=float, default=60.0, help="longest load phase in seconds (default 60)")
    parser.add_argument("--tasks", type=int, default=5000,
                        help="tasks (one-task self-play jobs) to complete (default 5000)")
    parser.add_argument("--task-seconds", type=float, default=0.0, dest="task_s",
                        help="how long each task runs before its TaskDone (default 0: at once, the coordinator "
                             "saturated by design)")
    parser.add_argument("--task-spread", type=float, default=0.5,
                        help="each task's length is --task-seconds times a uniform draw in [1 - this, 1 + this] "
                             "(default 0.5; 0: all as long, so that they end in waves)")
    parser.add_argument("--join-seconds", type=float, default=1.0, dest="join_s",
                        help="the workers send their Ready spread over this many seconds (default 1)")
    parser.add_argument("--profile", action="store_true", help="profile the coordinator's loop with cProfile")
    parser.add_argument("--batch-messages", type=int, metavar="N",
                        help=f"the most requests the coordinator answers in one transaction (default: the "
                             f"server's, {server_module.MAX_BATCH_MESSAGES}; 1: one transaction per request, "
                             f"as before batches)")
    parser.add_argument("--db", metavar="URL", help="an empty database to run on, e.g. postgresql+psycopg://... "
                                                      "(default: a SQLite file in a temporary directory)")
    args = parser.parse_args()
    if not 0 <= args.task_spread < 1:
        parser.error(f"--task-spread must be in [0, 1), not {args.task_spread:g}")
    mp = multiprocessing.get_context("spawn")

    with tempfile.TemporaryDirectory(prefix="bench-coordinator-") as tmp:
        db_url = args.db or f"sqlite:///{tmp}/pbrl.db"
        check_empty(db_url)
        endpoint = free_address()
        # The jobs: SUBMITTED through the real path, the rest copies of their rows (`clone_jobs`),
        # made while no coordinator runs; then the coordinator of the load phase starts on them.
        server, stop, server_results = start_coordinator(mp, db_url, tmp, endpoint, profile=False)
        submitted = min(args.tasks, SUBMITTED)
        submit_s = submit_jobs(endpoint, submitted)
        stop.set()
        server_results.get()
        server.join()
        clone_s = clone_jobs(db_url, args.tasks)
        print(f"{args.tasks} self-play jobs on {make_url(db_url).get_backend_name()}: 1 submitted with `pbrl submit`, "
              f"then {submitted - 1} Submit messages of its spec in {submit_s:.1f} s "
              f"({(submitted - 1) / max(submit_s, 1e-9):.0f} jobs/s), the other {args.tasks - submitted} copied "
              f"row by row from the first in {clone_s:.1f} s", flush=True)
        server, stop, server_results = start_coordinator(mp, db_url, tmp, endpoint, args.profile, args.batch_messages)

        client_stop, tasks_done, client_results = mp.Event(), mp.Value("l", 0), mp.Queue()
        shares = [args.workers // args.procs + (i < args.workers % args.procs) for i in range(args.procs)]
        clients = [mp.Process(target=client, args=(i, n, endpoint, client_stop, tasks_done, client_results,
                                                       args.task_s, args.task_spread, args.join_s))
                   for i, n in enumerate(shares)]
        load_average = os.getloadavg()[0]
        load_started = time.monotonic()
        load_started_wall = time.time()
        for c in clients:
            c.start()
        deadline = load_started + args.seconds
        while time.monotonic() < deadline and tasks_done.value < args.tasks:
            time.sleep(0.1)
        load_s = time.monotonic() - load_started
        client_stop.set()
        outcomes = [collect(client_results, clients) for _ in clients]
        for c in clients:
            c.join()
        succeeded, rate = completion_rate(endpoint)
        stop.set()
        stats = server_results.get()
        server.join()

    latencies, sent_at = collections.defaultdict(list), collections.defaultdict(list)
    errors: collections.Counter = collections.Counter()
    for outcome in outcomes:
        for kind, values in outcome["latencies"].items():
            latencies[kind].append(values)
            sent_at[kind].append(outcome["sent_at"][kind] - load_started_wall)
        errors.update(outcome["errors"])
    latencies = {kind: np.concatenate(parts) for kind, parts in latencies.items()}
    sent_at = {kind: np.concatenate(parts) for kind, parts in sent_at.items()}
    every = np.concatenate(list(latencies.values()))
    every_sent_at = np.concatenate([sent_at[kind] for kind in latencies])
    requests = sum(o["sent"] for o in outcomes)
    unanswered = sum(o["unanswered"] for o in outcomes)

    lengths = (f"each {args.task_s:g} s" if args.task_spread == 0 or args.task_s == 0 else
               f"{args.task_s * (1 - args.task_spread):g}-{args.task_s * (1 + args.task_spread):g} s")
    print(f"workers simulated     {args.workers} ({args.procs} client processes), heartbeat every "
          f"{HEARTBEAT_INTERVAL_S:g} s, one task at a time each, tasks {lengths}, joining over {args.join_s:g} s")
    batch = args.batch_messages or server_module.MAX_BATCH_MESSAGES
    print(f"coordinator           batches of at most {batch} request(s) per transaction"
          f"{' (none: one transaction per request)' if batch == 1 else ''}, on {make_url(db_url).get_backend_name()}")
    print(f"load phase            {load_s:.1f} s (stops at {args.tasks} tasks done or {args.seconds:g} s)")
    print(f"tasks completed       {succeeded} of {args.tasks} (recorded as succeeded by the coordinator)")
    print(f"task-completion rate  {rate:.0f} tasks/s "
          f"(the workers could take {args.workers / HEARTBEAT_INTERVAL_S:.0f}/s)")
    print(f"requests              {requests} sent, {every.size} answered, {unanswered} unanswered after "
          f"{DRAIN_S:g} s of drain; {requests / load_s:.0f} requests/s")
    late = int((every > AGENT_TIMEOUT_S).sum())
    print(f"replies after {AGENT_TIMEOUT_S:g} s     {late} "
          f"(a real worker gives up waiting then, reconnects and sends Ready)")
    if errors:
        print(f"error replies         {dict(errors)}")
    print(f"\n{'reply latency (ms)':24s}{'count':>8s}{'p50':>8s}{'p90':>8s}{'p99':>8s}{'max':>8s}")
    for kind, values in sorted(latencies.items()):
        print(f"{kind:24s}{values.size:8d}{percentiles_ms(values)}")
    print(f"{'all':24s}{every.size:8d}{percentiles_ms(every)}")
    # The join: every worker sends Ready within the join window, then its first heartbeat claims;
    # a cluster does that once. Steady state is what the coordinator then sustains.
    joined_s = args.join_s + JOIN_SLACK_S
    steady = every[every_sent_at >= joined_s]
    joining = every[every_sent_at < joined_s]
    print(f"{f'the join (first {joined_s:g} s)':24s}{joining.size:8d}{percentiles_ms(joining)}")
    print(f"{f'all after {joined_s:g} s (joined)':24s}{steady.size:8d}{percentiles_ms(steady)}")
    windows = np.floor(every_sent_at / LATENCY_WINDOW_S).astype(int)
    print("p99 by send time:     " + ", ".join(
        f"{w * LATENCY_WINDOW_S:g}-{(w + 1) * LATENCY_WINDOW_S:g} s {np.percentile(every[windows == w], 99) * 1000:.0f} ms"
        for w in np.unique(windows)))
    p99 = np.percentile(steady, 99) * 1000 if steady.size else float("inf")
    join_p99 = np.percentile(joining, 99) * 1000 if joining.size else float("nan")
    print(f"\ngoal: p99 < {GOAL_P99_MS:g} ms once joined: p99 = {p99:.1f} ms: "
          f"{'PASS' if p99 < GOAL_P99_MS else 'MISS'}; the join's: {join_p99:.1f} ms: "
          f"{'PASS' if join_p99 < GOAL_P99_MS else 'MISS'}")
    print(f"client CPU            {sum(o['cpu_s'] for o in outcomes):.1f} s in their loops ({args.procs} processes); "
          f"{os.cpu_count()} cores here, load average {load_average:.1f} when the load started")
    report_server(stats)


if __name__ == "__main__":
    main()
