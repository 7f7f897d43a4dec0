"""The service end to end: a real `coordinator serve`, real `worker join` processes, real ZeroMQ
sockets over TCP and a real SQLite file; results read back with the stdlib `sqlite3` module.

- on loopback: a self-play job, a PBRL job with n=2 and an attack on the PBRL protagonist;
- across hosts: the coordinator and two workers each in its own network namespace (veth links),
  each worker with its own checkpoint cache, completing a PBRL job and an attack on it. Where
  namespaces cannot be made, the test says so and falls back to a distinct 127.0.0.x address.
"""

from __future__ import annotations

import contextlib
import json
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path


sys.path.insert(0, str(Path(__file__).parent))
import netns  # noqa: E402

BIN = Path(sys.executable).parent
# A tiny Simple Push comm10 run: 8 copies x 25 steps = 200 env steps per iteration.
TINY = ["--set", "batch_size=200", "--set", "minibatch_size=100", "--set", "num_envs=8", "--set", "num_epochs=2",
        "--set", "hidden_sizes=[32,32]"]
WAIT_S = 240


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """The coordinator and workers of one test, as subprocesses, stopped at the end."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "w")
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=self.tmp)
        self.procs.append((name, proc))
        return proc

    def pbrl(self, *args: str, prefix: list[str] = ()) -> subprocess.CompletedProcess:
        return subprocess.run([*prefix, str(BIN / "pbrl"), *args], capture_output=True, text=True, timeout=WAIT_S + 30,
                              cwd=self.tmp)

    def submit(self, host: str, *args: str, prefix: list[str] = ()) -> int:
        done = self.pbrl("submit", *args, "--host", host, *TINY, prefix=prefix)
        assert done.returncode == 0, done.stderr
        return int(done.stdout.strip().splitlines()[-1])

    def wait(self, host: str, job_id: int, prefix: list[str] = ()) -> None:
        done = self.pbrl("wait", str(job_id), "--host", host, "--timeout", str(WAIT_S), prefix=prefix)
        assert done.returncode == 0, f"job {job_id}: {done.stdout}{done.stderr}\n{self.logs()}"

    def logs(self) -> str:
        return "\n".join(f"--- {name}\n" + (self.tmp / f"{name}.log").read_text()[-3000:] for name, _ in self.procs)

    def stop(self) -> None:
        for _, proc in reversed(self.procs):
            proc.terminate()
        for _, proc in reversed(self.procs):
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


@contextlib.contextmanager
def service(tmp: Path):
    svc = Service(tmp)
    try:
        yield svc
    finally:
        svc.stop()


def check_results(db: Path, jobs: dict[str, int], targets: dict[str, int], checkpoint_every: int) -> None:
    """What the views and tables must hold after the jobs ended: every policy's timesteps reached
    exactly, one checkpoint per interval, iterations without gaps or duplicates."""
    with sqlite3.connect(db) as con:  # no pbrl code: what any user or pandas can do
        for name, job_id in jobs.items():
            policies = [r[0] for r in con.execute("SELECT id FROM policies WHERE job_id = ?", (job_id,))]
            assert policies, name
            for policy_id in policies:
                curve = con.execute("SELECT iteration, timesteps FROM learning_curves WHERE policy_id = ? "
                                    "ORDER BY iteration", (policy_id,)).fetchall()
                iterations = [it for it, _ in curve]
                assert iterations == list(range(1, len(curve) + 1)), (policy_id, iterations)
                assert curve[-1][1] == targets[name], (policy_id, curve[-1])
                steps = [t for (t,) in con.execute("SELECT timesteps FROM checkpoints WHERE policy_id = ? "
                                                   "ORDER BY timesteps", (policy_id,))]
                expected = sorted(set(range(checkpoint_every, targets[name] + 1, checkpoint_every)) | {targets[name]})
                assert steps == expected, (policy_id, steps)
        state = dict(con.execute("SELECT job_id, state FROM job_progress"))
        assert all(state[j] == "succeeded" for j in jobs.values()), state


def test_selfplay_pbrl_and_attack_on_loopback(tmp_path):
    port = free_port()
    host = f"127.0.0.1:{port}"
    with service(tmp_path) as svc:
        svc.start("coordinator", [str(BIN / "coordinator"), "serve", "--db", str(tmp_path / "pbrl.db"),
                                  "--store", str(tmp_path / "store"), "--bind", f"tcp://{host}"])
        for i in (1, 2):
            svc.start(f"worker{i}", [str(BIN / "worker"), "join", "--host", host, "--procs", "1",
                                     "--cache", str(tmp_path / f"cache{i}"), "--insecure"])
        every = 400
        jobs = {
            "selfplay": svc.submit(host, "selfplay", "--env", "simple_push_comm10", "--timesteps", "1000",
                                   "--checkpoint-every", str(every)),
            "pbrl": svc.submit(host, "pbrl", "--env", "simple_push_comm10", "--timesteps", "800", "--opponents", "2",
                               "--side", "aggressor", "--checkpoint-every", str(every)),
        }
        jobs["attack"] = svc.submit(host, "attack", "--env", "simple_push_comm10", "--timesteps", "800",
                                    "--side", "defender", "--victim", f"{jobs['pbrl']}:protagonist",
                                    "--checkpoint-every", str(every))
        for job_id in jobs.values():
            svc.wait(host, job_id)
        listing = json.loads(svc.pbrl("jobs", "--host", host, "--format", "json").stdout)
        assert {row["id"] if "id" in row else row["job_id"] for row in listing} >= set(jobs.values())

    check_results(tmp_path / "pbrl.db", jobs, {"selfplay": 1000, "pbrl": 800, "attack": 800}, every)
    with sqlite3.connect(tmp_path / "pbrl.db") as con:
        rows = con.execute("SELECT attack_job_id, victim_job_id, victim_kind, population_size, threshold "
                           "FROM exploitability").fetchall()
    assert len(rows) == 1
    attack_job, victim_job, victim_kind, population, threshold = rows[0]
    assert (attack_job, victim_job, victim_kind, population) == (jobs["attack"], jobs["pbrl"], "pbrl", 2)
    assert threshold is not None


def test_multi_host_pbrl(tmp_path, capsys):
    usable, reason = netns.available()
    port = free_port()
    with service(tmp_path) as svc, contextlib.ExitStack() as stack:
        if usable:
            coordinator, workers = stack.enter_context(netns.hosts(2))
            bind = f"tcp://0.0.0.0:{port}"
            worker_hosts = [(w.command, f"{w.coordinator_address}:{port}") for w in workers]
            cli = (coordinator.command([]), f"127.0.0.1:{port}")
            with capsys.disabled():
                print(f"\n[multi-host] coordinator in netns {coordinator.namespace}, workers in "
                      f"{', '.join(w.namespace + ' (' + w.address + ')' for w in workers)}")
        else:
            address = "127.0.0.3"
            bind = f"tcp://{address}:{port}"
            worker_hosts = [(lambda argv: argv, f"{address}:{port}")] * 2
            cli = ([], f"{address}:{port}")
            with capsys.disabled():
                print(f"\n[multi-host] network namespaces unavailable ({reason}); "
                      f"falling back to the coordinator on {address}")
        svc.start("coordinator", (coordinator.command if usable else (lambda a: a))(
            [str(BIN / "coordinator"), "serve", "--db", str(tmp_path / "pbrl.db"), "--store",
             str(tmp_path / "store"), "--bind", bind]))
        for i, (wrap, host) in enumerate(worker_hosts, start=1):
            svc.start(f"worker{i}", wrap([str(BIN / "worker"), "join", "--host", host, "--procs", "1",
                                          "--cache", str(tmp_path / f"cache{i}"), "--insecure"]))
        prefix, host = cli
        every = 400
        jobs = {"pbrl": svc.submit(host, "pbrl", "--env", "simple_push_comm10", "--timesteps", "800",
                                   "--opponents", "2", "--side", "aggressor", "--checkpoint-every", str(every),
                                   prefix=prefix)}
        jobs["attack"] = svc.submit(host, "attack", "--env", "simple_push_comm10", "--timesteps", "800",
                                    "--side", "defender", "--victim", f"{jobs['pbrl']}:protagonist",
                                    "--checkpoint-every", str(every), prefix=prefix)
        for job_id in jobs.values():
            svc.wait(host, job_id, prefix=prefix)

    check_results(tmp_path / "pbrl.db", jobs, {"pbrl": 800, "attack": 800}, every)
    with sqlite3.connect(tmp_path / "pbrl.db") as con:
        workers_seen = con.execute("SELECT COUNT(*) FROM workers").fetchone()[0]
        owners = {r[0] for r in con.execute("SELECT lease_owner FROM tasks")}
    assert workers_seen == 2
    # The attack's victim came from the store through the coordinator into a worker's own cache.
    caches = [p for i in (1, 2) for p in (tmp_path / f"cache{i}").rglob("*") if p.is_file()]
    assert caches and owners
