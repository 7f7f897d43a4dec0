"""deploy/slurm on a real Slurm cluster: the recipes submitted with the real `sbatch`.

The cluster is one node of this machine (`slurm_cluster`, started once for these tests and stopped
after them, every job and daemon). The coordinators listen on loopback only (`PBRL_BIND`), and
reach the node by its name, `localhost`. What sbatch's jobs printed is copied to
$PBRL_TEST_ARTIFACTS/slurm/ (CI prints it), and into the failure message of a test that fails.

- pbrl-cluster.sbatch, serving: a small experiment submitted from outside the allocation runs to
  completion, its results read back with `pbrl query`; `scancel` stops the workers, then the
  coordinator, and leaves nothing running.
- pbrl-workers.sbatch, an array of two workers of one CPU each, joins a coordinator outside Slurm;
  the jobs complete, and each worker sized itself by the CPU Slurm gave it.
- `scancel` of the array while a job runs: its lease expires, the job is placed again, and a
  resubmitted array finishes it from its last checkpoint, with exact timesteps.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
from deploy_helpers import BIN, DEPLOY, JOB_S, REPO, START_S, clean_env, pbrl, submit
from helpers import free_port, query

CLUSTER = DEPLOY / "slurm" / "pbrl-cluster.sbatch"
WORKERS = DEPLOY / "slurm" / "pbrl-workers.sbatch"
HEARTBEAT_TIMEOUT_S = 5
"""the outside coordinator's: a cancelled worker's lease is taken back this long after its last beat"""
ARTIFACTS = Path(os.environ.get("PBRL_TEST_ARTIFACTS", "/tmp/pbrl-test-artifacts")) / "slurm"

SMOKE = REPO / "experiments" / "smoke.toml"
"""the smallest whole experiment, which the README's Slurm commands run too"""


def sbatch(slurm, env: dict[str, str], *args: str) -> str:
    """Submit with the real sbatch; the job id."""
    done = slurm.run("sbatch", "--parsable", *args, env=env)
    assert done.returncode == 0, f"sbatch {' '.join(args)} failed: {done.stderr}"
    return done.stdout.strip().split(";")[0]


def wait_for(what: str, condition, timeout_s: float, slurm, outputs: list[Path]):
    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s:g} s\n{printed(outputs)}\n{slurm.logs()}")
        time.sleep(0.5)
    return value


def printed(outputs: list[Path]) -> str:
    """What the sbatch jobs wrote, kept as artifacts too."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    parts = []
    for path in outputs:
        for found in sorted(path.parent.glob(path.name)):
            text = found.read_text(errors="replace")
            (ARTIFACTS / found.name).write_text(text)
            parts.append(f"--- {found.name}\n{text}")
    return "\n".join(parts)


def leftovers(slurm, tmp_path: Path) -> list[str]:
    """The processes still running that the test's recipes started (their command lines name its files)."""
    return [line for line in slurm.processes() if str(tmp_path) in line]


def test_cluster_sbatch_serves_an_experiment_and_scancel_stops_it(slurm, tmp_path):
    state = tmp_path / "state"
    port = free_port()
    env = clean_env(slurm.env(), PBRL_DIR=str(state), PBRL_PORT=str(port), PBRL_BIND="127.0.0.1",
                    PBRL_DB=f"sqlite:///{tmp_path / 'db' / 'pbrl.db'}", PBRL_STORE=str(tmp_path / "store"),
                    PBRL_CACHE=str(tmp_path / "cache"))
    (tmp_path / "db").mkdir()
    outputs = [tmp_path / "pbrl-*.out"]
    job = sbatch(slurm, env, "--nodes=1", f"--chdir={tmp_path}", str(CLUSTER))
    # The allocation made the keys in PBRL_DIR: its `slurm` key (role user) submits from outside.
    client = clean_env(PBRL_HOST=f"localhost:{port}", PBRL_SERVER_KEY=str(state / "keys" / "server.key"),
                       PBRL_CLIENT_KEY=str(state / "keys" / "clients" / "slurm.key_secret"))
    wait_for("the coordinator answers", lambda: pbrl("jobs", env=client, timeout_s=30).returncode == 0,
             START_S, slurm, outputs)
    submitted = pbrl("submit", "experiment", "--file", str(SMOKE), env=client)
    assert submitted.returncode == 0, submitted.stderr
    experiment = submitted.stdout.strip().splitlines()[-1]
    waited = pbrl("wait", experiment, "--timeout", str(JOB_S), env=client)
    assert waited.returncode == 0, f"{waited.stdout}{waited.stderr}\n{printed(outputs)}"
    rows = pbrl("query", "SELECT victim_kind, attack_timesteps, threshold IS NOT NULL FROM exploitability",
                "--format", "csv", env=client)
    assert rows.returncode == 0, rows.stderr
    assert rows.stdout.strip().splitlines() == ["victim_kind,attack_timesteps,threshold IS NOT NULL", "selfplay,800,1"]
    assert (tmp_path / "db" / "pbrl.db").exists() and any((tmp_path / "store").rglob("*"))  # the knobs took

    assert slurm.run("scancel", job).returncode == 0
    assert slurm.wait_for_empty_queue(60), slurm.logs()
    output = printed(outputs)
    assert "stopping on a signal" in output, output
    assert not leftovers(slurm, tmp_path), output
    log = (state / "logs" / f"coordinator-{job}.log").read_text()
    assert "coordinator stopped" in log, log[-2000:]
    print(output)


@pytest.fixture
def outside_coordinator(tmp_path):
    """A coordinator running outside Slurm, on loopback with CURVE keys: (its host, the user's env,
    the workers' env, the database); killed at the end if still running."""
    keys = tmp_path / "keys"
    coordinator = str(BIN / "coordinator")
    for argv in (["keys", "init", "--dir", str(keys)],
                 ["keys", "add-client", "me", "--permission", "user", "--dir", str(keys)],
                 ["keys", "add-client", "slurm-worker", "--permission", "worker", "--dir", str(keys)]):
        subprocess.run([coordinator, *argv], check=True, capture_output=True)
    host = f"127.0.0.1:{free_port()}"
    db = tmp_path / "pbrl.db"
    log = open(tmp_path / "coordinator.log", "w")
    process = subprocess.Popen([coordinator, "serve", "--db", str(db), "--store", str(tmp_path / "store"),
                                "--bind", f"tcp://{host}", "--keys", str(keys),
                                "--heartbeat-timeout", str(HEARTBEAT_TIMEOUT_S)],
                               stdout=log, stderr=subprocess.STDOUT)
    user = clean_env(PBRL_HOST=host, PBRL_SERVER_KEY=str(keys / "server.key"),
                     PBRL_CLIENT_KEY=str(keys / "clients" / "me.key_secret"))
    workers = clean_env(PBRL_HOST=host, PBRL_SERVER_KEY=str(keys / "server.key"),
                        PBRL_CLIENT_KEY=str(keys / "clients" / "slurm-worker.key_secret"),
                        PBRL_CACHE=str(tmp_path / "cache"))
    deadline = time.monotonic() + START_S
    while pbrl("jobs", env=user, timeout_s=30).returncode != 0:
        assert process.poll() is None and time.monotonic() < deadline, (tmp_path / "coordinator.log").read_text()
        time.sleep(0.5)
    yield host, user, workers, db
    process.terminate()
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    log.close()


def test_worker_array_joins_a_coordinator_outside_slurm(slurm, tmp_path, outside_coordinator):
    host, user, workers, db = outside_coordinator
    jobs = [submit(host, user) for _ in range(2)]
    outputs = [tmp_path / "pbrl-worker-*.out"]
    # Two elements of one CPU each, beside each other on the node (--oversubscribe: the recipe asks
    # for whole nodes, which one node cannot give two elements at once).
    array = sbatch(slurm, slurm.env(**workers), "--array=1-2", "--cpus-per-task=1", "--oversubscribe",
                   f"--chdir={tmp_path}", str(WORKERS))
    for job in jobs:
        waited = pbrl("wait", str(job), "--timeout", str(JOB_S), env=user)
        assert waited.returncode == 0, f"{waited.stdout}{waited.stderr}\n{printed(outputs)}"
    # Each worker sized itself by the CPU Slurm bound it to.
    registered = wait_for("both workers registered", lambda: query(db, "SELECT cores, procs FROM workers") or None,
                          30, slurm, outputs)
    assert registered and all(row == (1, 1) for row in registered), registered
    assert slurm.run("scancel", array).returncode == 0
    assert slurm.wait_for_empty_queue(60), slurm.logs()
    output = printed(outputs)
    assert not leftovers(slurm, tmp_path), output
    print(output)


def test_scancel_of_the_workers_requeues_the_job_and_a_new_array_finishes_it(slurm, tmp_path, outside_coordinator):
    host, user, workers, db = outside_coordinator
    # 20 iterations of 200 steps, a checkpoint at each: long enough to be cut in the middle.
    job = submit(host, user, "--timesteps", "4000")
    outputs = [tmp_path / "pbrl-worker-*.out"]
    first = sbatch(slurm, slurm.env(**workers), "--array=1", f"--chdir={tmp_path}", str(WORKERS))
    wait_for("a checkpoint of the job", lambda: query(db, f"SELECT COUNT(*) FROM checkpoints AS c JOIN policies AS p "
                                                          f"ON p.id = c.policy_id WHERE p.job_id = {job}")[0][0],
             JOB_S, slurm, outputs)
    assert slurm.run("scancel", first).returncode == 0
    assert slurm.wait_for_empty_queue(60), slurm.logs()
    # Slurm stopped the worker (TERM, then KILL after KillWait): its lease expires and the task is queued again.
    wait_for("the lease taken back", lambda: query(db, f"SELECT state FROM tasks WHERE job_id = {job}")[0][0] == "queued",
             HEARTBEAT_TIMEOUT_S + 30, slurm, outputs)
    second = sbatch(slurm, slurm.env(**workers), "--array=1", f"--chdir={tmp_path}", str(WORKERS))
    waited = pbrl("wait", str(job), "--timeout", str(JOB_S), env=user)
    assert waited.returncode == 0, f"{waited.stdout}{waited.stderr}\n{printed(outputs)}"
    # Exact: each policy's every iteration once, the last at the job's timesteps; the task's second
    # lease resumed from a checkpoint of the first.
    curves = query(db, f"SELECT policy_id, group_concat(iteration), max(timesteps) FROM "
                       f"(SELECT * FROM metrics WHERE job_id = {job} ORDER BY iteration) GROUP BY policy_id")
    every = ",".join(map(str, range(1, 21)))
    assert len(curves) == 2 and all(c[1:] == (every, 4000) for c in curves), curves
    (epoch, resumed_at), = query(db, f"SELECT lease_epoch, json_extract(result, '$.resumed_at') FROM tasks "
                                     f"WHERE job_id = {job}")
    assert epoch == 2 and 0 < resumed_at < 4000, (epoch, resumed_at)
    assert query(db, f"SELECT state FROM jobs WHERE id = {job}") == [("succeeded",)]
    assert slurm.run("scancel", second).returncode == 0
    assert slurm.wait_for_empty_queue(60), slurm.logs()
    output = printed(outputs)
    assert not leftovers(slurm, tmp_path), output
    print(output)
