"""What the integration tests share: a service of real processes (coordinator, workers, `pbrl`
CLI calls), and the checks that the database holds exactly what the finished jobs promise (read
with `helpers.connect`; free ports, waiting and plain queries are `helpers`' too).

Every process gets its own session (process group), so that a test can kill a worker *with* its
task processes, as a dead machine would, or freeze it (SIGSTOP), as a cut network would.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

from helpers import connect, free_port

BIN = Path(sys.executable).parent
# A tiny Simple Push comm10 run: 8 copies x 25 steps = 200 env steps per iteration.
TINY = ["--set", "batch_size=200", "--set", "minibatch_size=100", "--set", "num_envs=8", "--set", "num_epochs=2",
        "--set", "hidden_sizes=[32,32]"]
WAIT_S = 240
HELPER_PLAYED = re.compile(r"helpers played [1-9]\d* of \d+ shares")
"""a learner's log line after a rollout in which rollout helpers played shares"""
HEARTBEAT_TIMEOUT_S = "3"
"""`--heartbeat-timeout` of the fault tests' coordinators (`short_heartbeat_coordinator`): a worker
killed or cut off is lost in seconds"""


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


def short_heartbeat_coordinator(svc: Service, host: str | None = None, name: str = "coordinator") -> str:
    """`coordinator serve` with HEARTBEAT_TIMEOUT_S, on `host` (default: a free loopback port; the
    same host again: a restart), plaintext; its host."""
    host = host or f"127.0.0.1:{free_port()}"
    svc.coordinator(f"tcp://{host}", name=name, extra=["--heartbeat-timeout", HEARTBEAT_TIMEOUT_S])
    return host


@contextlib.contextmanager
def service(tmp: Path):
    svc = Service(tmp)
    try:
        yield svc
    finally:
        svc.stop()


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
