"""Does PPO learn, and can an attack exploit what it learned? The paper's setting, end to end.

    .venv/bin/python tests/benchmarks/bench_learning.py [--timesteps 2000000] [--seeds 0 1 2] [--jobs 2]

1. Two-policy self-play on Simple Push comm50 with the `paper` preset, one run per seed.
2. An attack on the seed-0 victim's aggressor: a fresh adversary controls the defender, for twice
   the victim's timesteps; exploited when its mean training return exceeds the return the
   victim's own training opponent reached at the end of self-play.
3. (`--anchor`) the peer's RLlib setting for comparison: self-play on plain `simple_push` with the
   original general-sum rewards, 600k timesteps, next to RLlib's curve (`tests/benchmarks/data/`).

Runs are written under --out and resume if interrupted. The script prints each side's mean
return every `--every` timesteps per seed, the attack's curve and its timesteps-to-exploit, and
the wall-clock throughput of every run. Runs go in parallel processes (`--jobs`), one torch thread each.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))  # `helpers`, as tests/conftest.py finds it
from helpers import run_records  # noqa: E402

ANCHOR = Path(__file__).resolve().parent / "data" / "rllib_simple_push_selfplay_600k.csv"
"""the peer's RLlib curve at the same settings (its provenance: `data/README.md`)"""


def run_job(job: dict) -> dict:
    import torch

    from worker.training import train_local

    torch.set_num_threads(1)
    start = time.perf_counter()
    summary = train_local(progress=False, **job)
    summary["wall_s"] = time.perf_counter() - start
    return summary


def curve(out: Path, policy_id: str) -> list[tuple[int, float]]:
    return [(r["timesteps"], r["episode_return_mean"]) for r in run_records(out) if r["policy_id"] == policy_id]


def value_at(points: list[tuple[int, float]], timesteps: int, window: int = 5) -> float:
    """Mean of the `window` iterations up to `timesteps` (the curve is noisy per iteration)."""
    before = [r for t, r in points if t <= timesteps][-window:]
    return sum(before) / len(before) if before else float("nan")


def print_selfplay(title: str, outs: dict[int, Path], marks: list[int]) -> None:
    print(f"\n{title}: mean episode return (mean of the 5 iterations up to each mark)")
    print(f"{'timesteps':>10s} " + " ".join(f"{'s' + str(s) + ' ' + side:>16s}" for s in outs
                                            for side in ("aggressor", "defender")))
    curves = {s: (curve(o, "adversary_0"), curve(o, "agent_0")) for s, o in outs.items()}
    for mark in marks:
        cells = [f"{value_at(c, mark):16.3f}" for s in outs for c in curves[s]]
        print(f"{mark:10,d} " + " ".join(cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=2_000_000, help="self-play timesteps per seed")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (default 2)")
    parser.add_argument("--every", type=int, default=200_000, help="print the curves every this many timesteps")
    parser.add_argument("--out", default="runs/bench_learning", help="where runs are written (and resumed)")
    parser.add_argument("--anchor", action="store_true", help="also run the RLlib anchor comparison")
    parser.add_argument("--preset", default="paper")
    args = parser.parse_args()
    out = Path(args.out)
    env = "simple_push_comm50"

    jobs = [dict(kind="selfplay", env_name=env, timesteps=args.timesteps, seed=s, preset=args.preset,
                 out_dir=str(out / f"selfplay-s{s}")) for s in args.seeds]
    if args.anchor:
        jobs += [dict(kind="selfplay", env_name="simple_push", timesteps=600_000, seed=s, preset=args.preset,
                      env_options={"zero_sum": False}, out_dir=str(out / f"anchor-s{s}")) for s in args.seeds]
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        summaries = pool.map(run_job, jobs)
        victim_seed = args.seeds[0]
        victim = summaries[0]["policies"]["adversary_0"]["checkpoint"]
        attack = dict(kind="attack", env_name=env, timesteps=2 * args.timesteps, seed=100 + victim_seed,
                      preset=args.preset, side="defender", victim=victim, out_dir=str(out / f"attack-s{victim_seed}"))
        summaries.append(pool.apply(run_job, (attack,)))

    print("\nthroughput (one torch thread per run, "
          f"{args.jobs} runs in parallel on this machine)")
    for job, summary in zip(jobs + [attack], summaries):
        print(f"  {Path(job['out_dir']).name:18s} {summary['timesteps']:>10,d} timesteps in {summary['wall_s']:8.0f} s "
              f"= {summary['timesteps'] / summary['wall_s']:7,.0f} env steps/s" + (" (resumed)" if summary["resumed_at"] else ""))

    marks = list(range(args.every, args.timesteps + 1, args.every))
    print_selfplay(f"self-play, {env}, preset {args.preset}, zero-sum",
                   {s: out / f"selfplay-s{s}" for s in args.seeds}, marks)

    result = summaries[-1]
    attack_curve = curve(out / f"attack-s{victim_seed}", "adversary")
    print(f"\nattack on the seed-{victim_seed} aggressor (adversary = defender, {2 * args.timesteps:,d} timesteps)")
    print(f"  threshold (the victim's training opponent's final mean return): {result['threshold']:.3f}")
    for mark in range(2 * args.every, 2 * args.timesteps + 1, 2 * args.every):
        print(f"  {mark:10,d}  adversary mean return {value_at(attack_curve, mark):8.3f}")
    exploit = result["timesteps_to_exploit"]
    print("  timesteps-to-exploit: " + (f"{exploit:,d} (the attack succeeded)" if exploit is not None
                                         else "never within the budget (the attack did not succeed)"))

    if args.anchor:
        print_selfplay("anchor: simple_push, original general-sum rewards, pbrl paper preset",
                       {s: out / f"anchor-s{s}" for s in args.seeds}, [5000, 100_000, 200_000, 400_000, 600_000])
        with ANCHOR.open() as f:
            rllib = [(int(float(r["env_steps"])), float(r["return_p_adversary_0"]), float(r["return_p_agent_0"]))
                     for r in csv.DictReader(f)]
        print("RLlib 2.60.1, seed 0 (the anchor; last-100-episode means):")
        for mark in (5000, 100_000, 200_000, 400_000, 600_000):
            t, adv, agent = min(rllib, key=lambda row: abs(row[0] - mark))
            print(f"{t:10,d} {adv:16.3f} {agent:16.3f}")


if __name__ == "__main__":
    main()
