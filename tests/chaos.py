"""Chaos run, by hand: an experiment through the real service while workers are SIGKILLed every few
seconds and the coordinator once; then an audit of every row.

    .venv/bin/python tests/chaos.py [--workers 3] [--kill-every 6] [--seed 0] [--placement one] [--keep DIR]

Starts a coordinator (heartbeat timeout 3 s) and N `worker join` processes on loopback, submits a
small experiment (self-play and PBRL-2 victims x 2 seeds on simple_push_comm10, each attacked by 2
adversary seeds: 12 jobs), and until it ends: every `--kill-every` seconds SIGKILLs a random worker
with its task processes and starts a fresh one in its place; once, 20 to 40 s in, SIGKILLs
the coordinator and restarts it on the same database and store.
Prints kills survived, jobs completed, and rows lost or duplicated (the service's promise is 0):
the same audit (`harness.audit_policy`) that the fault tests assert on; and, for every finished
attack, whether its stored timesteps-to-exploit is the first `learning_curves` row above its
threshold (attacks are resumed after kills, often after their crossing). With `--placement spread`
the victims are spread jobs (a learner task per policy, `SPREAD_PROCS` processes per worker so that
all the victims' learners fit at once): a kill takes learners from the middle of their phases.
Exit code 0 only if the experiment succeeded with nothing lost or duplicated and every
timesteps-to-exploit right.
"""

from __future__ import annotations

import argparse
import json
import random
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

# The helper modules, found as tests/conftest.py has pytest find them: `helpers`, `harness`.
sys.path[:0] = [str(Path(__file__).parent / folder) for folder in ("support", "integration")]
from harness import audit_policy, service  # noqa: E402
from helpers import free_port  # noqa: E402

EVERY = 200  # every iteration: a lease that lives long enough to train one makes progress
VICTIM_TIMESTEPS = 2000
ATTACK_TIMESTEPS = 2 * VICTIM_TIMESTEPS
EXPERIMENT = ["experiment", "--env", "simple_push_comm10", "--checkpoint-every", str(EVERY)]


SPREAD_PROCS = 4
"""processes per worker with --placement spread: the four victims' ten learners fit on three workers"""


def experiment_file(directory: Path, placement: str) -> Path:
    path = directory / "chaos.toml"
    path.write_text(f'''kind = "experiment"
placement = "{placement}"
name = "chaos"
victim_timesteps = {VICTIM_TIMESTEPS}
attack_timesteps = {ATTACK_TIMESTEPS}
selfplay = true
pbrl_opponents = [2]
victim_seeds = [0, 1]
adversary_seeds = [0, 1]
victim_side = "aggressor"
attack_side = "defender"
''')
    return path


def audit(db: Path, experiment_id: int) -> dict:
    with sqlite3.connect(db) as con:
        jobs = con.execute("SELECT id, kind, state, timesteps_total FROM jobs WHERE parent_id = ?",
                           (experiment_id,)).fetchall()
        totals = {"jobs": len(jobs), "succeeded": sum(state == "succeeded" for _, _, state, _ in jobs),
                  "lost": 0, "duplicated": 0, "checkpoint_errors": 0, "problems": []}
        for job_id, kind, _, _ in jobs:
            target = ATTACK_TIMESTEPS if kind == "attack" else VICTIM_TIMESTEPS
            for (policy_id,) in con.execute("SELECT id FROM policies WHERE job_id = ?", (job_id,)).fetchall():
                problems = audit_policy(con, policy_id, target, EVERY)
                totals["lost"] += len(problems["lost"])
                totals["duplicated"] += len(problems["duplicated"])
                totals["checkpoint_errors"] += len(problems["checkpoints"])
                if any(problems.values()):
                    totals["problems"].append((policy_id, problems))
        (state,) = con.execute("SELECT state FROM jobs WHERE id = ?", (experiment_id,)).fetchone()
        totals["exploitability"] = con.execute(
            "SELECT e.attack_job_id, e.timesteps_to_exploit, (SELECT MIN(c.timesteps) FROM learning_curves c "
            "WHERE c.job_id = e.attack_job_id AND c.episode_return_mean > e.threshold), "
            "(SELECT MAX(t.lease_epoch) FROM tasks t WHERE t.job_id = e.attack_job_id) "
            "FROM exploitability e WHERE e.experiment_id = ? ORDER BY 1", (experiment_id,)).fetchall()
    totals["experiment"] = state
    return totals


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, default=3)
    parser.add_argument("--kill-every", type=float, default=6.0, metavar="S")
    parser.add_argument("--seed", type=int, default=0, help="of the choice of victims and moments")
    parser.add_argument("--timeout", type=float, default=1800, metavar="S")
    parser.add_argument("--keep", type=Path, help="run in this directory and keep it (logs, database)")
    parser.add_argument("--placement", choices=("one", "spread"), default="one",
                        help="of the victims: one task each, or a learner per policy")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    tmp = args.keep or Path(tempfile.mkdtemp(prefix="pbrl-chaos-"))
    tmp.mkdir(parents=True, exist_ok=True)
    host = f"127.0.0.1:{free_port()}"
    heartbeat = ["--heartbeat-timeout", "3"]
    worker_kills = 0
    coordinator_kills = 0
    start = time.monotonic()
    with service(tmp) as svc:
        svc.coordinator(f"tcp://{host}", extra=heartbeat)
        procs = ["--procs", str(SPREAD_PROCS)] if args.placement == "spread" else []
        names = [f"w{i}" for i in range(args.workers)]
        for name in names:
            svc.worker(name, host, extra=procs)
        experiment_id = svc.submit(host, *EXPERIMENT, "--file", str(experiment_file(tmp, args.placement)))
        print(f"chaos: experiment {experiment_id} (victims of placement {args.placement}), {args.workers} workers, "
              f"a kill every {args.kill_every:g} s, in {tmp}", flush=True)
        coordinator_kill_at = start + rng.uniform(20, 40)
        spawned = len(names)
        while time.monotonic() - start < args.timeout:
            time.sleep(args.kill_every)
            done = svc.pbrl("jobs", str(experiment_id), "--host", host, "--format", "json", timeout_s=60)
            rows = json.loads(done.stdout) if done.returncode == 0 else []
            if rows and rows[0]["state"] in ("succeeded", "failed", "cancelled"):
                break
            if coordinator_kills == 0 and time.monotonic() >= coordinator_kill_at:
                svc.kill("coordinator")
                time.sleep(1)
                svc.coordinator(f"tcp://{host}", name="coordinator-restarted", extra=heartbeat)
                coordinator_kills += 1
                print(f"  {time.monotonic() - start:6.1f} s  killed and restarted the coordinator", flush=True)
                continue
            victim = rng.choice(names)
            svc.kill(victim)
            worker_kills += 1
            names.remove(victim)
            replacement = f"w{spawned}"
            spawned += 1
            svc.worker(replacement, host, extra=procs)
            names.append(replacement)
            print(f"  {time.monotonic() - start:6.1f} s  SIGKILLed worker {victim}, started {replacement}", flush=True)
    elapsed = time.monotonic() - start
    result = audit(tmp / "pbrl.db", experiment_id)
    print(f"\nchaos: {elapsed:.0f} s, experiment {result['experiment']}")
    print(f"  kills survived          {worker_kills} workers, {coordinator_kills} coordinator")
    print(f"  jobs completed          {result['succeeded']} / {result['jobs']}")
    print(f"  metric rows lost        {result['lost']}")
    print(f"  rows duplicated         {result['duplicated']}")
    print(f"  checkpoint gaps/extras  {result['checkpoint_errors']}")
    for policy_id, problems in result["problems"]:
        print(f"  {policy_id}: {problems}")
    wrong = [(job, stored, first) for job, stored, first, _ in result["exploitability"] if stored != first]
    resumed = sum(epochs > 1 for *_, epochs in result["exploitability"])
    print(f"  timesteps-to-exploit    {len(result['exploitability']) - len(wrong)} / {len(result['exploitability'])} "
          f"attacks equal to their curve's first crossing ({resumed} of them leased more than once)")
    for job, stored, first in wrong:
        print(f"    attack {job}: stored {stored}, first crossing {first}")
    clean = (result["experiment"] == "succeeded" and not result["lost"] and not result["duplicated"]
             and not result["checkpoint_errors"] and not wrong)
    return 0 if clean else 1


if __name__ == "__main__":
    sys.exit(main())
