"""What the integration tests share: a service of real processes (coordinator, workers, `pbrl`
CLI calls), and the checks that the database holds exactly what the finished jobs promise.

Every process gets its own session (process group), so that a test can kill a worker *with* its
task processes, as a dead machine would, or freeze it (SIGSTOP), as a cut network would.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent
# A tiny Simple Push comm10 run: 8 copies x 25 steps = 200 env steps per iteration.
TINY = ["--set", "batch_size=200", "--set", "minibatch_size=100", "--set", "num_envs=8", "--set", "num_epochs=2",
        "--set", "hidden_sizes=[32,32]"]
WAIT_S = 240
HELPER_PLAYED = re.compile(r"helpers played [1-9]\d* of \d+ shares")
"""a learner's log line after a rollout in which rollout helpers played shares"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s: float, what: str, poll_s: float = 0.2):
    """Poll `predicate` until it returns something truthy; fail the test after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


class Service:
    """The coordinator and workers of one test, as subprocesses, stopped at the end."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}
        self.client_flags = ["--insecure"]
        """how the `pbrl` calls connect: plaintext (the coordinators here serve loopback with
        --insecure unless a test says otherwise), or --server-key and --client-key"""

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "a")
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=self.tmp,
                                env={**os.environ, **(env or {})}, start_new_session=True)
        self.procs[name] = proc
        return proc

    def coordinator(self, bind: str, name: str = "coordinator", extra: list[str] = (),
                    db: Path | str | None = None) -> subprocess.Popen:
        """`coordinator serve` on `bind`, plaintext; `db` a file or URL (default: pbrl.db here)."""
        return self.start(name, [str(BIN / "coordinator"), "serve", "--db", str(db or self.tmp / "pbrl.db"), "--store",
                                 str(self.tmp / "store"), "--bind", bind, "--insecure", *extra])

    def worker(self, name: str, host: str, env: dict[str, str] | None = None, extra: list[str] = ()) -> subprocess.Popen:
        return self.start(name, [str(BIN / "worker"), "join", "--host", host, "--procs", "1", "--cache",
                                 str(self.tmp / f"cache-{name}"), "--insecure", *extra], env=env)

    def signal(self, name: str, sig: signal.Signals) -> None:
        """`sig` to the process and every process it started (its task processes)."""
        os.killpg(self.procs[name].pid, sig)

    def kill(self, name: str) -> None:
        self.signal(name, signal.SIGKILL)
        self.procs[name].wait(timeout=10)

    def pbrl(self, *args: str, prefix: list[str] = (), timeout_s: float = WAIT_S + 30) -> subprocess.CompletedProcess:
        return subprocess.run([*prefix, str(BIN / "pbrl"), *args, *self.client_flags], capture_output=True, text=True,
                              timeout=timeout_s, cwd=self.tmp)

    def submit(self, host: str, *args: str, prefix: list[str] = ()) -> int:
        done = self.pbrl("submit", *args, "--host", host, *TINY, prefix=prefix)
        assert done.returncode == 0, done.stderr
        return int(done.stdout.strip().splitlines()[-1])

    def wait(self, host: str, job_id: int, prefix: list[str] = (), expect_success: bool = True) -> None:
        done = self.pbrl("wait", str(job_id), "--host", host, "--timeout", str(WAIT_S), prefix=prefix)
        if expect_success:
            assert done.returncode == 0, f"job {job_id}: {done.stdout}{done.stderr}\n{self.logs()}"
        else:
            assert done.returncode != 0, f"job {job_id} was expected to fail: {done.stdout}"

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()

    def logs(self) -> str:
        return "\n".join(f"--- {name}\n" + self.log(name)[-3000:] for name in self.procs)

    def stop(self) -> None:
        for proc in reversed(list(self.procs.values())):
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGCONT)  # a frozen process cannot act on SIGTERM
                proc.terminate()
        for proc in reversed(list(self.procs.values())):
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


def make_keys(tmp: Path, clients: dict[str, str]) -> Path:
    """A key directory with these clients authorized, {name: role}, made with `coordinator keys` as an
    operator would (worker hosts get `--permission worker`, people `--permission user`)."""
    keys = tmp / "keys"
    for args in (["init"], *(["add-client", name, "--permission", role] for name, role in clients.items())):
        subprocess.run([str(BIN / "coordinator"), "keys", *args, "--dir", str(keys)], check=True, capture_output=True)
    return keys


def curve_flags(keys: Path, client: str) -> list[str]:
    return ["--server-key", str(keys / "server.key"), "--client-key", str(keys / "clients" / f"{client}.key_secret")]


@contextlib.contextmanager
def service(tmp: Path):
    svc = Service(tmp)
    try:
        yield svc
    finally:
        svc.stop()


@contextlib.contextmanager
def connect(db: Path | str):
    """A DB-API connection to a test's database (no pbrl code: what any user or pandas can do),
    with sqlite3's `?` placeholders on both: `db` is a SQLite file, or a PostgreSQL SQLAlchemy URL."""
    if isinstance(db, Path):
        with contextlib.closing(sqlite3.connect(db)) as con:
            yield con
        return
    import psycopg

    with psycopg.connect(db.replace("postgresql+psycopg://", "postgresql://")) as con:
        yield _QmarkConnection(con)


class _QmarkConnection:
    def __init__(self, con):
        self._con = con

    def execute(self, sql: str, params=()):
        return self._con.execute(sql.replace("?", "%s"), params)


def audit_policy(con, policy_id: str, target: int, checkpoint_every: int) -> dict[str, list]:
    """What is wrong with one finished policy's rows, by kind of wrong (all lists empty: nothing):

    - lost: iterations missing from 1..last, or a last one short of the target timesteps;
    - duplicated: iterations or timesteps recorded more than once, or a jump of more or less than
      one iteration's steps (a counted-twice or skipped iteration);
    - checkpoints: the checkpoint timesteps that are missing or extra against one per interval.
    """
    curve = con.execute("SELECT iteration, timesteps FROM learning_curves WHERE policy_id = ? ORDER BY iteration",
                        (policy_id,)).fetchall()
    iterations = [it for it, _ in curve]
    last = curve[-1] if curve else (0, 0)
    lost = sorted(set(range(1, last[0] + 1)) - set(iterations)) + ([("short", last[1])] if last[1] != target else [])
    jumps = [b - a for (_, a), (_, b) in zip([(0, 0)] + curve, curve)]
    duplicated = ([it for it in set(iterations) if iterations.count(it) > 1]
                  + [("jump", it, j) for (it, _), j in zip(curve, jumps) if j != jumps[0]])
    steps = [t for (t,) in con.execute("SELECT timesteps FROM checkpoints WHERE policy_id = ? ORDER BY timesteps",
                                       (policy_id,))]
    expected = sorted(set(range(checkpoint_every, target + 1, checkpoint_every)) | {target})
    checkpoints = [("missing", t) for t in expected if t not in steps] + [("extra", t) for t in steps
                                                                           if t not in expected or steps.count(t) > 1]
    return {"lost": lost, "duplicated": duplicated, "checkpoints": checkpoints}


def check_results(db: Path | str, jobs: dict[str, int], targets: dict[str, int], checkpoint_every: int) -> None:
    """What the views and tables must hold after the jobs ended: every policy's timesteps reached
    exactly, one checkpoint per interval, iterations without gaps or duplicates, and the per-iteration
    env steps adding up to the target (no iteration counted twice or lost)."""
    with connect(db) as con:
        for name, job_id in jobs.items():
            policies = [r[0] for r in con.execute("SELECT id FROM policies WHERE job_id = ?", (job_id,))]
            assert policies, name
            for policy_id in policies:
                problems = audit_policy(con, policy_id, targets[name], checkpoint_every)
                assert not any(problems.values()), (policy_id, problems)
        state = dict(con.execute("SELECT job_id, state FROM job_progress"))
        assert all(state[j] == "succeeded" for j in jobs.values()), state


def query(db: Path | str, sql: str, *params) -> list[tuple]:
    with connect(db) as con:
        return [tuple(row) for row in con.execute(sql, params).fetchall()]
