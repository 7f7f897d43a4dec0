"""The same PBRL job through the service (one worker) and in-process, side by side.

    .venv/bin/python tests/benchmarks/bench_service.py [--timesteps 50000] [--opponents 2]

1. the library: `train_local("pbrl", ...)` in this process (torch on all cores);
2. the service: a real `coordinator serve` and one `worker join --procs 1` on loopback, the same
   job submitted with `pbrl submit` and timed until `pbrl wait` returns.

Env steps count every agent's: the protagonist's timesteps plus each opponent's. Prints both
rates and the service's share of the library's (goal: at least 90 %), end to end (the service's
includes starting the task process) and over the iterations alone (from the metrics rows).
"""

from __future__ import annotations

import argparse
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
ENV = "simple_push_comm50"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def library(timesteps: int, opponents: int, out: Path) -> float:
    """Seconds for the in-process run."""
    from worker.training import train_local

    start = time.perf_counter()
    train_local("pbrl", ENV, timesteps, seed=0, opponents=opponents, side="aggressor", out_dir=out, progress=False)
    return time.perf_counter() - start


def service(timesteps: int, opponents: int, tmp: Path) -> tuple[float, float]:
    """(seconds from submit to done, seconds of the iterations alone) through the service."""
    host = f"127.0.0.1:{free_port()}"
    logs = [open(tmp / name, "w") for name in ("coordinator.log", "worker.log")]
    procs = [
        subprocess.Popen([str(BIN / "coordinator"), "serve", "--db", str(tmp / "pbrl.db"), "--store", str(tmp / "store"),
                          "--bind", f"tcp://{host}"], stdout=logs[0], stderr=subprocess.STDOUT),
        subprocess.Popen([str(BIN / "worker"), "join", "--host", host, "--procs", "1", "--cache", str(tmp / "cache"),
                          "--insecure"], stdout=logs[1], stderr=subprocess.STDOUT),
    ]
    try:
        time.sleep(3)  # both up and registered: the job's clock starts at submit
        start = time.perf_counter()
        submitted = subprocess.run([str(BIN / "pbrl"), "submit", "pbrl", "--host", host, "--env", ENV, "--timesteps",
                                    str(timesteps), "--opponents", str(opponents), "--side", "aggressor"],
                                   capture_output=True, text=True, check=True)
        job_id = submitted.stdout.strip().splitlines()[-1]
        subprocess.run([str(BIN / "pbrl"), "wait", job_id, "--host", host], check=True, capture_output=True)
        end_to_end = time.perf_counter() - start
    finally:
        for proc in procs:
            proc.terminate()
            proc.wait(timeout=30)
    with sqlite3.connect(tmp / "pbrl.db") as con:
        # Each iteration's time is in its records: rollout_s + learn_s of every policy trained in it.
        (iterations_s,) = con.execute("SELECT SUM(rollout_s + learn_s) FROM metrics").fetchone()
    return end_to_end, iterations_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=50_000, help="the protagonist's timesteps (default 50k)")
    parser.add_argument("--opponents", type=int, default=2)
    args = parser.parse_args()
    env_steps = args.timesteps * (args.opponents + 1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        library_s = library(args.timesteps, args.opponents, tmp / "library")
        end_to_end_s, iterations_s = service(args.timesteps, args.opponents, tmp)
    lib_rate, svc_rate, svc_iter_rate = env_steps / library_s, env_steps / end_to_end_s, env_steps / iterations_s
    print(f"PBRL-{args.opponents} on {ENV}, paper preset, {args.timesteps:,d} protagonist timesteps "
          f"({env_steps:,d} env steps of all agents)")
    print(f"  library, in process              {library_s:8.1f} s  {lib_rate:8,.0f} env steps/s")
    print(f"  service, 1 worker, end to end    {end_to_end_s:8.1f} s  {svc_rate:8,.0f} env steps/s  "
          f"{svc_rate / lib_rate:6.1%} of the library (goal >= 90%)")
    print(f"  service, iterations alone        {iterations_s:8.1f} s  {svc_iter_rate:8,.0f} env steps/s  "
          f"{svc_iter_rate / lib_rate:6.1%} of the library")


if __name__ == "__main__":
    main()
