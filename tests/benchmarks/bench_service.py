"""The same PBRL job through the service (one worker) and in-process, side by side.

    .venv/bin/python tests/benchmarks/bench_service.py [--timesteps 300000] [--opponents 2] [--rollout-procs 0,1,2]
                                                       [--repeat 1]

1. the library: `train_local("pbrl", ...)` in this process (torch on all cores);
2. the service, once per `--rollout-procs K`: a real `coordinator serve` and one
   `worker join --procs 1 --rollout-procs K` on loopback, the same job submitted with
   `pbrl submit` and timed until `pbrl wait` returns. K = 0 plays the rollouts in the task
   process; K > 0 in K rollout processes that get the weights and send the trajectories back
   over ipc:// (`worker.rollout_service`). The default runs K = 0, 1, and 2 where there are 2 cores;
3. what K costs per iteration, with little noise: one `Procedure` per K in this process, their
   iterations interleaved, and each K's fastest rollout and learning seconds per iteration.

Env steps count every agent's: the protagonist's timesteps plus each opponent's. Prints every
rate and its share of the library's (goal: at least 90 %), end to end (the service's includes
starting the task and rollout processes) and over the iterations alone (from the metrics rows).
The default job is 300k timesteps, about 2.5 min here: the service's start costs a fixed ~7 s (the
`pbrl submit` process, the claim at the worker's next heartbeat, the task process importing
torch), 5 % of such a job, 10 % of a 150k one and more of anything shorter, where the ratio then
measures start-up rather than throughput; a real job runs for hours.
On a shared machine, `--repeat N` runs every case N times, round-robin so that a busy spell slows
all cases alike, and keeps each case's fastest run.
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from contract.client import INSECURE_ENV

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))  # `helpers`, as tests/conftest.py finds it
from helpers import free_port  # noqa: E402

BIN = Path(sys.executable).parent
ENV = "simple_push_comm50"


def library(timesteps: int, opponents: int, out: Path) -> float:
    """Seconds for the in-process run."""
    from worker.training import train_local

    start = time.perf_counter()
    train_local("pbrl", ENV, timesteps, seed=0, opponents=opponents, side="aggressor", out_dir=out, progress=False)
    return time.perf_counter() - start


def service(timesteps: int, opponents: int, rollout_procs: int, tmp: Path) -> tuple[float, float]:
    """(seconds from submit to done, seconds of the iterations alone) through the service."""
    tmp.mkdir()
    host = f"127.0.0.1:{free_port()}"
    logs = [open(tmp / name, "w") for name in ("coordinator.log", "worker.log")]
    # Plaintext on loopback, as `--insecure` allows; the client commands take it from the environment.
    env = {**os.environ, INSECURE_ENV: "1"}
    procs = [
        subprocess.Popen([str(BIN / "coordinator"), "serve", "--db", str(tmp / "pbrl.db"), "--store", str(tmp / "store"),
                          "--bind", f"tcp://{host}", "--insecure"], stdout=logs[0], stderr=subprocess.STDOUT),
        subprocess.Popen([str(BIN / "worker"), "join", "--host", host, "--procs", "1", "--cache", str(tmp / "cache"),
                          "--rollout-procs", str(rollout_procs), "--insecure"], stdout=logs[1], stderr=subprocess.STDOUT),
    ]
    try:
        time.sleep(3)  # both up and registered: the job's clock starts at submit
        start = time.perf_counter()
        submitted = subprocess.run([str(BIN / "pbrl"), "submit", "pbrl", "--host", host, "--env", ENV, "--timesteps",
                                    str(timesteps), "--opponents", str(opponents), "--side", "aggressor"],
                                   capture_output=True, text=True, check=True, env=env)
        job_id = submitted.stdout.strip().splitlines()[-1]
        subprocess.run([str(BIN / "pbrl"), "wait", job_id, "--host", host], check=True, capture_output=True, env=env)
        end_to_end = time.perf_counter() - start
    finally:
        for proc in procs:
            proc.terminate()
            proc.wait(timeout=30)
    with sqlite3.connect(tmp / "pbrl.db") as con:
        # Each iteration's time is in its records: rollout_s + learn_s of every policy trained in it.
        (iterations_s,) = con.execute("SELECT SUM(rollout_s + learn_s) FROM metrics").fetchone()
    return end_to_end, iterations_s


def rollout_cost(ks: list[int], opponents: int, iterations: int = 4) -> dict[int, tuple[float, float]]:
    """K -> (rollout s, learn s) of the fastest PBRL iteration, the first (warm-up) left out."""
    from worker.rollout_service import RolloutService
    from worker.procedures import make_procedure, make_run

    run = make_run("pbrl", ENV, 10**9, seed=0, opponents=opponents, side="aggressor")
    services = {k: RolloutService(run.env_name, run.env_options, procs=k) for k in ks if k}
    try:
        procedures = {k: make_procedure(run, services.get(k)) for k in ks}
        seconds = {k: [] for k in ks}
        for iteration in range(iterations):
            for k, procedure in procedures.items():
                records = procedure.iterate()
                if iteration:
                    seconds[k].append((sum(r["rollout_s"] for r in records), sum(r["learn_s"] for r in records)))
        return {k: (min(r for r, _ in times), min(l for _, l in times)) for k, times in seconds.items()}
    finally:
        for rollouts in services.values():
            rollouts.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=300_000, help="the protagonist's timesteps (default 300k)")
    parser.add_argument("--opponents", type=int, default=2)
    cores = len(os.sched_getaffinity(0))
    parser.add_argument("--rollout-procs", default="0,1" + (",2" if cores >= 2 else ""),
                        help="comma-separated K of the service runs (default: 0,1 and 2 if there are 2 cores)")
    parser.add_argument("--repeat", type=int, default=1, help="runs of every case; the fastest is kept (default 1)")
    args = parser.parse_args()
    env_steps = args.timesteps * (args.opponents + 1)
    ks = [int(k) for k in args.rollout_procs.split(",")]
    library_runs, service_runs = [], {k: [] for k in ks}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for repeat in range(args.repeat):
            library_runs.append(library(args.timesteps, args.opponents, tmp / f"library-{repeat}"))
            for k in ks:
                service_runs[k].append(service(args.timesteps, args.opponents, k, tmp / f"service-{k}-{repeat}"))
    library_s = min(library_runs)
    services = {k: min(runs) for k, runs in service_runs.items()}
    lib_rate = env_steps / library_s
    print(f"PBRL-{args.opponents} on {ENV}, paper preset, {args.timesteps:,d} protagonist timesteps "
          f"({env_steps:,d} env steps of all agents), {cores} cores, fastest of {args.repeat} run(s) each")
    print(f"  library, in process                          {library_s:8.1f} s  {lib_rate:8,.0f} env steps/s")
    for k, (end_to_end_s, iterations_s) in services.items():
        where = "rollouts in the task" if k == 0 else f"{k} rollout process{'es' if k > 1 else ''}"
        for label, seconds in (("end to end", end_to_end_s), ("iterations alone", iterations_s)):
            rate = env_steps / seconds
            goal = "  (goal >= 90%)" if label == "end to end" else ""
            print(f"  service, --rollout-procs {k}, {label:16s} {seconds:8.1f} s  {rate:8,.0f} env steps/s  "
                  f"{rate / lib_rate:6.1%} of the library{goal}   [{where}]")
    costs = rollout_cost(ks, args.opponents)
    print(f"Per PBRL-{args.opponents} iteration (every agent's PPO iteration), interleaved in one process, fastest of 3:")
    base_rollout_s, base_learn_s = costs[ks[0]]
    for k, (rollout_s, learn_s) in costs.items():
        print(f"  --rollout-procs {k}: rollout {rollout_s:6.3f} s  learn {learn_s:6.3f} s  "
              f"iteration {(rollout_s + learn_s) / (base_rollout_s + base_learn_s):6.1%} of --rollout-procs {ks[0]}'s time")


if __name__ == "__main__":
    main()
