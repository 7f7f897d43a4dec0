"""PBRL-8 on one worker against two: what spreading a population's learners buys, end to end.

    python tests/benchmarks/bench_spread.py [--iterations 4] [--opponents 8] [--env simple_push_comm50]

Three runs of the same PBRL-n job (paper preset, the same seed), each through a real coordinator
(SQLite file, its own store) and real `worker join` processes, each worker pinned to one core with
`taskset`, so that its task processes get one torch thread each:

1. placement "one" on one worker: the whole procedure in one task process (today's mode);
2. placement "spread" on that one worker: n + 1 learner processes sharing its core;
3. placement "spread" on two workers, a core each: the learners split between them.

The figure is what a user waits for: the wall time of one PBRL iteration, the median gap between the
protagonist's successive metrics rows as the coordinator recorded them (`metrics.recorded_at`), after
one iteration of warm-up. With equal learners, the ideal of (3) against (1) is (n + 1) / (n/2 + 1):
the opponents' phase split over two cores, then the protagonist's alone, 1.8x for n = 8. The
barrier's own cost is (2) against (1): the same core doing the same updates, plus the versions
crossing the coordinator and every learner waiting at the barrier.

Every run starts its own processes, so each pays its torch imports outside the figure (the warm-up).
Run it on a quiet machine: the workers are pinned to cores 0 and 1, the coordinator and the poller
float.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))  # `helpers`, as tests/conftest.py finds it
from helpers import free_port  # noqa: E402

BIN = Path(sys.executable).parent


def protagonist_gaps(db: Path, job_id: int) -> list[float]:
    with sqlite3.connect(db) as con:
        times = [t for (t,) in con.execute(
            "SELECT m.recorded_at FROM metrics m JOIN policies p ON p.id = m.policy_id "
            "WHERE p.job_id = ? AND p.slot = 'protagonist' ORDER BY m.iteration", (job_id,))]
    return [b - a for a, b in zip(times, times[1:])]


def run(placement: str, cores: list[int], args, batch: int) -> dict:
    """One job through a fresh service: the iteration wall times (s) after warm-up, and where the learners ran."""
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-spread-{placement}-"))
    host = f"127.0.0.1:{free_port()}"
    procs = []
    logs = []

    def start(name: str, argv: list[str]) -> None:
        log = open(tmp / f"{name}.log", "w")
        logs.append(log)
        procs.append(subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=tmp))

    try:
        start("coordinator", [str(BIN / "coordinator"), "serve", "--db", str(tmp / "pbrl.db"), "--store",
                              str(tmp / "store"), "--bind", f"tcp://{host}", "--insecure"])
        learners = args.opponents + 1 if placement == "spread" else 1
        for core in cores:
            start(f"worker{core}", ["taskset", "-c", str(core), str(BIN / "worker"), "join", "--host", host, "--insecure",
                                    "--procs", str(learners), "--name", f"w{core}", "--cache", str(tmp / f"cache{core}")])
        timesteps = (args.iterations + 1) * batch
        submit = subprocess.run([str(BIN / "pbrl"), "submit", "pbrl", "--env", args.env, "--timesteps", str(timesteps),
                                 "--opponents", str(args.opponents), "--side", "aggressor", "--seed", "1",
                                 "--placement", placement, "--host", host, "--insecure"],
                                capture_output=True, text=True, timeout=60)
        assert submit.returncode == 0, submit.stderr
        job_id = int(submit.stdout.split()[-1])
        done = subprocess.run([str(BIN / "pbrl"), "wait", str(job_id), "--host", host, "--insecure", "--timeout",
                               str(args.timeout)], capture_output=True, text=True, timeout=args.timeout + 30)
        assert done.returncode == 0, done.stdout + done.stderr + "".join((tmp / f).read_text()[-2000:]
                                                                        for f in os.listdir(tmp) if f.endswith(".log"))
        gaps = protagonist_gaps(tmp / "pbrl.db", job_id)
        with sqlite3.connect(tmp / "pbrl.db") as con:
            spread = dict(con.execute("SELECT lease_owner, COUNT(*) FROM tasks WHERE job_id = ? GROUP BY lease_owner",
                                      (job_id,)).fetchall())
            # The opponents on the busiest worker: phase 1 lasts as long as they take, one after the other.
            busiest = max(dict(con.execute(
                "SELECT lease_owner, COUNT(*) FROM tasks WHERE job_id = ? AND COALESCE(policy_id, '') NOT LIKE '%:protagonist' "
                "GROUP BY lease_owner", (job_id,)).fetchall()).values())
            steps = [r for r in con.execute(
                "SELECT p.slot, m.iteration, m.rollout_s + m.learn_s FROM metrics m JOIN policies p ON "
                "p.id = m.policy_id WHERE p.job_id = ? AND m.iteration > 1", (job_id,))]
        return {"gaps": gaps, "learners_per_worker": spread, "steps": steps, "busiest": busiest}
    finally:
        for proc in procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        for log in logs:
            log.close()
        if args.keep:
            print(f"  kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


IDLE_PROBE = """
import time, torch
torch.set_num_threads(1)
model = torch.nn.Sequential(torch.nn.Linear(100, 256), torch.nn.Tanh(), torch.nn.Linear(256, 256), torch.nn.Tanh(),
                            torch.nn.Linear(256, 60))
optimizer, x = torch.optim.Adam(model.parameters()), torch.randn(5000, 100)
def burst():
    start = time.perf_counter()
    for _ in range(10):
        for i in range(5):
            loss = model(x[i * 1000:(i + 1) * 1000]).square().mean()
            optimizer.zero_grad(); loss.backward(); optimizer.step()
    return time.perf_counter() - start
warm = min(burst() for _ in range(3))
time.sleep(10)
print(warm, burst())
"""
"""An update-like burst of work, warm and after 10 s asleep: what a learner pays for waiting at a barrier
where the kernel pages out idle memory (this machine runs DAMON's pageout scheme), which a process that
never waits, the one task of placement "one", does not."""


def idle_penalty() -> tuple[float, float]:
    done = subprocess.run(["taskset", "-c", "0", sys.executable, "-c", IDLE_PROBE], capture_output=True, text=True,
                          timeout=300, check=True)
    warm, after = map(float, done.stdout.split())
    return warm, after


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=4, help="measured iterations, after one of warm-up")
    parser.add_argument("--opponents", type=int, default=8)
    parser.add_argument("--env", default="simple_push_comm50")
    parser.add_argument("--timeout", type=int, default=1800, help="seconds a run may take")
    parser.add_argument("--only", choices=("one", "spread1", "spread2"), help="run this case alone")
    parser.add_argument("--keep", action="store_true", help="keep each run's directory (database, logs); print it")
    args = parser.parse_args()
    if (os.cpu_count() or 1) < 2 or shutil.which("taskset") is None:
        sys.exit("needs two cores and taskset (util-linux)")
    from policies.settings import preset_config

    batch = preset_config("paper", args.env, None).batch_size
    n = args.opponents
    print(f"PBRL-{n} on {args.env}, paper preset ({batch} steps per policy per iteration), {args.iterations} "
          f"iterations measured after one of warm-up; each worker pinned to one core, one torch thread per task")
    cases = {"one": ("one task, 1 worker", "one", [0]), "spread1": ("spread, 1 worker", "spread", [0]),
             "spread2": ("spread, 2 workers", "spread", [0, 1])}
    results = {}
    for key, (label, placement, cores) in cases.items():
        if args.only and key != args.only:
            continue
        start = time.perf_counter()
        results[label] = run(placement, cores, args, batch)
        gaps = results[label]["gaps"]
        opponent_steps = [seconds for role, _, seconds in results[label]["steps"] if role != "protagonist"]
        protagonist_steps = [seconds for role, _, seconds in results[label]["steps"] if role == "protagonist"]
        results[label]["opponent_step"] = statistics.median(opponent_steps)
        print(f"  {label:<20} one step (rollout + update, median): an opponent's {statistics.median(opponent_steps):.2f} "
              f"s, the protagonist's {statistics.median(protagonist_steps):.2f} s")
        print(f"  {label:<20} iteration {statistics.median(gaps):6.2f} s median (min {min(gaps):.2f}, max "
              f"{max(gaps):.2f}); learners per worker {results[label]['learners_per_worker']}; run "
              f"{time.perf_counter() - start:.0f} s", flush=True)
    if args.only:
        return
    one = statistics.median(results["one task, 1 worker"]["gaps"])
    spread1 = statistics.median(results["spread, 1 worker"]["gaps"])
    spread2 = statistics.median(results["spread, 2 workers"]["gaps"])
    ideal = (n + 1) / (n / 2 + 1)
    busiest = results["spread, 2 workers"]["busiest"]
    placed = (n + 1) / (busiest + 1)
    print(f"two workers against one task on one: {one / spread2:.2f}x (ideal {ideal:.2f}x with the opponents split "
          f"evenly; {placed:.2f}x for the placement this run got, {busiest} opponents on the busier worker)")
    print(f"two workers against spread on one:   {spread1 / spread2:.2f}x")
    sharing = results["spread, 2 workers"]["opponent_step"] / (results["one task, 1 worker"]["opponent_step"] * busiest)
    print(f"opponents sharing a core: each of the {busiest} on the busier worker took {sharing:.2f}x the time it "
          f"takes alone, one after the other (the cost of time-sharing one core among processes)")
    warm, after = idle_penalty()
    print(f"a process that slept 10 s: its next burst of updates took {after / warm:.2f}x its warm time "
          f"({after:.2f} s against {warm:.2f} s; pages of idle processes are reclaimed here, "
          f"/sys/kernel/mm/damon), which every learner waiting at a barrier pays and one task does not")
    print(f"the barrier's own cost (spread on one worker against one task there): {spread1 - one:+.2f} s per "
          f"iteration, {100 * (spread1 - one) / one:+.1f}%")
    # Where the time of the spread-2 run went: the longest opponent step and the protagonist's, per iteration.
    steps = results["spread, 2 workers"]["steps"]
    by_iteration: dict[int, dict[str, float]] = {}
    for role, iteration, seconds in steps:
        by_iteration.setdefault(iteration, {})[role] = seconds
    critical = [max(s for r, s in roles.items() if r != "protagonist") + roles["protagonist"]
                for roles in by_iteration.values() if "protagonist" in roles and len(roles) == n + 1]
    if critical:
        path = statistics.median(critical)
        print(f"spread on two workers: critical path (slowest opponent step + the protagonist's) {path:.2f} s, "
              f"the rest of the iteration ({spread2 - path:+.2f} s) is waiting and the versions' round trips")


if __name__ == "__main__":
    main()
