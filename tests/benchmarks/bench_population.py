"""Large populations: PBRL-n's protagonist phase on Laser Tag (paper preset), n = 80 against n = 2.

    .venv/bin/python tests/benchmarks/bench_population.py [--opponents 80] [--iterations 2] [--threads 2]

The reference's pain point was a worker holding every opponent. Here one process (what a
worker's task process is) holds the protagonist and all n opponents, so this measures, for n =
`--opponents` and for n = 2, each in a fresh process:

- resident memory (VmRSS of /proc/self/status) after the imports, after building the
  `Procedure`, after one protagonist phase, and its peak (VmHWM);
- the protagonist phase's env steps/s: phase 2 of a PBRL iteration alone, that is the
  protagonist's rollout against the frozen population (every env copy samples its opponent at
  each episode start; a population of 5 or more plays through `StackedActors`) and then its PPO update. One untimed
  warm-up phase, then `--iterations` timed ones. Goal: the n-opponent rate is at least 70% of the
  n = 2 rate.

Full iterations are not run: the opponents' phase of PBRL-80 trains 80 policies, minutes per
iteration. Its memory, the risk of large n, is estimated instead and printed: the rollout
buffers of one opponent's rollout (each opponent plays a rollout of its own, one after the other):
num_envs env copies x num_steps steps (the layout `worker.rollout.collect` allocates), the Adam
state and gradients each opponent gains at its first update, and the num_envs copies of the env
itself (built and reset here, its allocations traced).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import tracemalloc

import torch

from worker.procedures import make_procedure, make_run

GOAL_RATIO = 0.70
ENV = "laser_tag"
SIDE = "player_0"  # the protagonist's seat; Laser Tag is symmetric, so either would do


def memory_mb() -> dict[str, float]:
    """This process's resident memory now (VmRSS) and at its peak (VmHWM), in MiB."""
    values = {}
    with open("/proc/self/status") as status:
        for line in status:
            key, _, rest = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                values[key] = int(rest.split()[0]) / 1024  # reported in kB
    return values


def rollout_bytes_per_sample(env, side: str) -> int:
    """Bytes one env step of one copy takes in a trained seat's rollout buffers (`collect`'s layout:
    float32 obs, int64 actions, four float32 scalars, two bools)."""
    obs = env.observation_space(side).shape[0] * 4
    actions = math.prod(env.action_space(side).shape) * 8
    return obs + actions + 4 * 4 + 2


def measure(opponents: int, iterations: int, threads: int, results) -> None:
    """One case, in its own process so that its memory is its own; puts its figures on `results`."""
    torch.set_num_threads(threads)
    imported = memory_mb()["VmRSS"]
    # Timesteps are never reached here; 10**9 is a multiple of the preset's batch, as a run's must be.
    run = make_run("pbrl", ENV, timesteps=10**9, preset="paper", opponents=opponents, side=SIDE)
    procedure = make_procedure(run)
    built = memory_mb()["VmRSS"]
    procedure.protagonist_phase()  # warm-up: first-touch allocations, torch's lazy setup
    after_phase = memory_mb()["VmRSS"]
    records = [procedure.protagonist_phase() for _ in range(iterations)]
    steps = iterations * run.config.batch_size  # the protagonist's env steps
    rollout_s = sum(r["rollout_s"] for r in records)
    learn_s = sum(r["learn_s"] for r in records)
    peak = memory_mb()["VmHWM"]

    # What the opponents' phase would add: each opponent's rollout, one at a time, spans num_envs copies
    # (`OPPONENTS_PER_ROLLOUT` at most) x num_envs copies for all steps.
    cfg = run.config
    group = 1
    opponent = procedure.policies[1]
    params = sum(p.numel() for p in opponent.model.parameters())
    bytes_per_sample = rollout_bytes_per_sample(procedure.env(1), opponent.side)
    # Traced, not read off RSS: after the phases, freed heap is reused and RSS would not grow.
    tracemalloc.start()
    observations = procedure.env(group * cfg.num_envs).reset(seed=0)
    env_mb = tracemalloc.get_traced_memory()[0] / 2**20
    tracemalloc.stop()
    del observations
    results.put({
        "opponents": opponents, "imported": imported, "built": built, "after_phase": after_phase, "peak": peak,
        "steps_per_s": steps / (rollout_s + learn_s), "rollout_steps_per_s": steps / rollout_s,
        "rollout_s": rollout_s / iterations, "learn_s": learn_s / iterations,
        "params": params, "num_envs": cfg.num_envs, "num_steps": run.num_steps,
        # Adam's two moments and the gradients: three more float32 copies of the parameters.
        "optimizer_mb": opponents * 3 * params * 4 / 2**20,
        "buffers_mb": group * cfg.num_envs * run.num_steps * bytes_per_sample / 2**20, "env_mb": env_mb,
        "bytes_per_sample": bytes_per_sample, "group": group,
    })


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--opponents", type=int, default=80, help="population size measured against n = 2 (default 80)")
    parser.add_argument("--iterations", type=int, default=2, help="timed protagonist phases per case (default 2)")
    parser.add_argument("--threads", type=int, default=2,
                        help="torch threads (default 2); use 1 where other work keeps a core busy: torch's "
                             "threads then wait on each other and small-batch rollouts slow down many times over")
    args = parser.parse_args()

    mp = multiprocessing.get_context("spawn")
    cases = []
    for opponents in (2, args.opponents):
        results = mp.Queue()
        process = mp.Process(target=measure, args=(opponents, args.iterations, args.threads, results))
        process.start()
        cases.append(results.get())
        process.join()
        case = cases[-1]
        print(f"n = {opponents}: done ({case['steps_per_s']:,.0f} env steps/s)", flush=True)

    small, large = cases
    print(f"\nPBRL on {ENV}, paper preset: protagonist phase = {small['num_envs']} env copies x "
          f"{small['num_steps']} steps, then one PPO update; {args.iterations} timed phase(s) after a warm-up, "
          f"{args.threads} torch thread(s)")
    print(f"{'opponents':>9s} {'RSS imports':>12s} {'RSS built':>10s} {'RSS phase':>10s} {'peak':>8s} "
          f"{'phase steps/s':>14s} {'rollout steps/s':>16s} {'rollout s':>10s} {'learn s':>8s}")
    for case in cases:
        print(f"{case['opponents']:9d} {case['imported']:9.0f} MB {case['built']:7.0f} MB {case['after_phase']:7.0f} MB "
              f"{case['peak']:5.0f} MB {case['steps_per_s']:14,.0f} {case['rollout_steps_per_s']:16,.0f} "
              f"{case['rollout_s']:10.2f} {case['learn_s']:8.2f}")
    ratio = large["steps_per_s"] / small["steps_per_s"]
    print(f"\nphase steps/s, n = {large['opponents']} vs n = 2: {ratio:.0%} (rollout alone: "
          f"{large['rollout_steps_per_s'] / small['rollout_steps_per_s']:.0%}); goal >= {GOAL_RATIO:.0%}: "
          f"{'PASS' if ratio >= GOAL_RATIO else 'MISS'}")
    extra = large["opponents"] - small["opponents"]
    print(f"memory per opponent held: {(large['built'] - small['built']) / extra:.2f} MB after building "
          f"({large['params']:,} parameters, {large['params'] * 4 / 2**20:.2f} MB of float32 weights)")

    copies = large["group"] * large["num_envs"]
    print(f"\nopponents' phase, estimated for n = {large['opponents']} (not run): each opponent's rollout spans "
          f"{large['group']} x {large['num_envs']} = {copies} env copies")
    total = 0.0
    for label, mb in (
        (f"rollout buffers: {copies} copies x {large['num_steps']} steps x "
         f"{large['bytes_per_sample']} B", large["buffers_mb"]),
        (f"Adam moments + gradients of {large['opponents']} opponents (3 x weights)", large["optimizer_mb"]),
        (f"env with {copies} copies and its observations (built, reset, traced)",
         large["env_mb"]),
    ):
        total += mb
        print(f"  {label:78s} {mb:8.1f} MB")
    print(f"  {'on top of the protagonist phase peak (' + format(large['peak'], '.0f') + ' MB)':78s} {total:8.1f} MB"
          f"  -> about {(large['peak'] + total) / 1024:.1f} GiB for one worker process")


if __name__ == "__main__":
    main()
