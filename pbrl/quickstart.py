"""`pbrl quickstart`: the paper's experiment in miniature, through the real service, in one command.

It starts what a cluster would run, on this machine: a coordinator (in a thread of this process,
SQLite database and checkpoint store under the output directory, plaintext on loopback) and one
`worker join` process with a task slot per core. It submits one experiment on Simple Push comm50:

    victims   self-play and PBRL-2 (the aggressor is the protagonist), seeds 0 and 1,
              150,000 timesteps each, the `fast` preset;
    attacks   an adversary controlling the defender against each victim's aggressor,
              adversary seeds 0 and 1, 300,000 timesteps each (twice the victim's, as in the paper);

shows a progress bar per job, serves the dashboard (`pbrl dashboard`, on 127.0.0.1:8765, or another
port if that one is taken) while it runs, prints the `exploitability` view and writes the report
(`pbrl report`, with one episode per victim group played from the store) to OUT/report/. About 5
minutes on 2 idle cores.

Re-running resumes: the database and store persist in OUT, so the same experiment is found by its
name and not submitted again; tasks of an interrupted run are taken back after the (short)
heartbeat timeout and continue from their last checkpoints. A finished experiment is only
reported again.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from contract.client import CoordinatorClient
from contract.protocol import Error, Query, Submit
from coordinator.models import TERMINAL_JOB_STATES, JobState
from coordinator.server import Coordinator
from pbrl import dashboard
from pbrl.progress import JobBars

EXPERIMENT = {
    "kind": "experiment",
    "name": "quickstart",
    "env": "simple_push_comm50",
    "preset": "fast",
    "victim_timesteps": 150_000,
    "attack_timesteps": 300_000,
    "selfplay": True,
    "pbrl_opponents": [2],
    "victim_seeds": [0, 1],
    "adversary_seeds": [0, 1],
    "victim_side": "aggressor",
    "attack_side": "defender",
}
HEARTBEAT_TIMEOUT_S = 10.0
"""Short, so that a re-run takes back the tasks of an interrupted one within seconds."""
POLL_S = 2.0


class QuickstartError(RuntimeError):
    """The quickstart could not run or its experiment failed; the message says why and what to do."""


def run_quickstart(out_dir: str | os.PathLike = "runs/quickstart", progress: bool = True,
                   procs: int | None = None, experiment: dict | None = None) -> list[dict]:
    """Run (or resume) the quickstart experiment to its end; print and return the exploitability rows.

    `experiment` replaces the spec (tests run a tiny one through this same path); it is found again
    on a re-run by its name."""
    experiment = experiment or EXPERIMENT
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    procs = procs or max(1, min(2, os.cpu_count() or 1))
    # The coordinator's log goes to a file, as `coordinator serve`'s would: the terminal has the bars.
    coordinator_log = logging.FileHandler(out / "coordinator.log")
    coordinator_log.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logger = logging.getLogger("coordinator")
    logger.addHandler(coordinator_log)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    address = f"tcp://127.0.0.1:{_free_port()}"
    coordinator = Coordinator(f"sqlite:///{out / 'pbrl.db'}", str(out / "store"), bind=address,
                              heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S, insecure=True)
    stop = threading.Event()
    serving = threading.Thread(target=coordinator.serve, args=(stop,), name="coordinator", daemon=True)
    serving.start()
    served = _serve_dashboard(out / "pbrl.db", out / "store")
    worker_log = open(out / "worker.log", "a")
    # The worker is its own process, as on a cluster: torch is imported there, never here.
    worker = subprocess.Popen(
        [sys.executable, "-m", "worker.cli", "join", "--host", address, "--procs", str(procs), "--insecure",
         "--cache", str(out / "cache")], stdout=worker_log, stderr=subprocess.STDOUT)
    try:
        with CoordinatorClient(address) as client:
            experiment_id = _submit_once(client, experiment)
            print(f"quickstart: experiment {experiment_id} on {experiment['env']} in {out}/ (logs: "
                  f"{out / 'coordinator.log'}, {out / 'worker.log'}); Ctrl-C stops, re-running resumes", flush=True)
            print(f"quickstart: dashboard at {served.url} while it runs", flush=True)
            state = _watch(client, experiment_id, worker, progress)
            rows = _rows(client, f"SELECT victim_kind, population_size, victim_seed, adversary_seed, threshold, "
                                 f"timesteps_to_exploit, attack_timesteps FROM exploitability "
                                 f"WHERE experiment_id = {experiment_id} ORDER BY victim_kind DESC, "
                                 f"population_size, victim_seed, adversary_seed")
    finally:
        _stop(worker)
        worker_log.close()
        served.stop()
        stop.set()
        serving.join(timeout=10)
        logger.removeHandler(coordinator_log)
        coordinator_log.close()
        logger.propagate = True
    try:
        print_table(rows, experiment["env"])
        # Lazy: matplotlib is only needed once there is something to draw.
        from pbrl.report import write_report

        # With the store: one episode per victim group too, the victim against its strongest adversary.
        summary = write_report(coordinator.engine, out / "report", experiment=experiment["name"], store=out / "store")
        print(f"report: {summary}")
    finally:
        coordinator.close()
    if state != JobState.SUCCEEDED:
        raise QuickstartError(f"the quickstart experiment {state}; see `pbrl show {experiment_id}` with "
                              f"--host {address} while it runs, or {out / 'worker.log'}")
    return rows


def _stop(worker: subprocess.Popen) -> None:
    """A cold stop (SIGTERM twice, `worker join`'s convention): running tasks are given back and
    resume from their checkpoints on the next run, instead of this one waiting for them."""
    for _ in range(2):
        if worker.poll() is None:
            worker.terminate()
            time.sleep(0.5)
    try:
        worker.wait(timeout=30)
    except subprocess.TimeoutExpired:
        worker.kill()
        worker.wait()


def _serve_dashboard(db: Path, store: Path) -> dashboard.Background:
    """The dashboard on the quickstart's database and store, at its default address or, if another
    program holds that port, at a free one."""
    from pbrl.report import open_database

    try:
        sock = dashboard.bind(dashboard.DEFAULT_HOST, dashboard.DEFAULT_PORT)
    except dashboard.DashboardError:
        sock = dashboard.bind(dashboard.DEFAULT_HOST, 0)
    return dashboard.Background(dashboard.Reader(open_database(str(db)), store=store), sock)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(client: CoordinatorClient, sql: str) -> list[dict]:
    reply = client.request(Query(sql))
    if isinstance(reply, Error):
        raise QuickstartError(f"{reply.code}: {reply.message}")
    return [dict(zip(reply.columns, row)) for row in reply.rows]


def _submit_once(client: CoordinatorClient, experiment: dict) -> int:
    """The id of the experiment of this name in this database, submitted now if it is not there."""
    found = _rows(client, f"SELECT id FROM jobs WHERE kind = 'experiment' AND name = '{experiment['name']}' "
                          f"ORDER BY id DESC")
    if found:
        return found[0]["id"]
    # The coordinator checks the spec, as it does every client's (`contract.jobs.validate_spec`).
    reply = client.request(Submit(dict(experiment)))
    if isinstance(reply, Error):
        raise QuickstartError(f"the coordinator refused the quickstart experiment: {reply.code}: {reply.message}")
    return reply.job_id


def _watch(client: CoordinatorClient, experiment_id: int, worker: subprocess.Popen, progress: bool) -> str:
    """Poll the experiment's jobs until it ends, drawing a bar per job; its final state."""
    bars = JobBars(disable=not progress)
    try:
        while True:
            rows = _rows(client, f"SELECT job_id, kind, name, state, timesteps_done, timesteps_total FROM "
                                 f"job_progress WHERE parent_id = {experiment_id} OR job_id = {experiment_id}")
            bars.update([r for r in rows if r["job_id"] != experiment_id])
            (state,) = [r["state"] for r in rows if r["job_id"] == experiment_id]
            if state in TERMINAL_JOB_STATES:
                return state
            if worker.poll() is not None:
                raise QuickstartError(f"the worker process exited with code {worker.returncode}; see its log")
            time.sleep(POLL_S)
    finally:
        bars.close()


def print_table(rows: list[dict], env: str) -> None:
    """The exploitability table, one row per attack."""
    print(f"\nExploitability on {env} (adversary = defender)")
    print(f"{'victim':10s} {'seed':>4s} {'adversary':>9s} {'threshold':>9s} {'timesteps to exploit':>21s} "
          f"{'of':>9s}")
    for row in rows:
        kind = "self-play" if row["victim_kind"] == "selfplay" else f"PBRL-{row['population_size']}"
        exploited = row["timesteps_to_exploit"]
        print(f"{kind:10s} {row['victim_seed']:>4d} {row['adversary_seed']:>9d} {row['threshold']:>9.3f} "
              f"{(f'{exploited:,d}' if exploited is not None else 'not exploited'):>21s} "
              f"{row['attack_timesteps']:>9,d}")
