"""`fast` against `paper`: wall-clock time to reach a given return, measured side by side.

    .venv/bin/python tests/benchmarks/bench_presets.py [--target -9.5] [--timesteps 600000] [--seeds 0 1]

Both presets run two-policy self-play on plain `simple_push` with the original general-sum
rewards (the setting of the RLlib anchor in `tests/benchmarks/data/`, where RLlib's defender reaches
about -8.7 at 400k timesteps), one after the other on the same machine and thread count. For each
the script prints the first timesteps and wall-clock seconds at which the defender's mean return
(mean of 5 iterations) reached `--target`, and the ratio of the two times.
"""

from __future__ import annotations

import argparse
import time

import torch

from policies.settings import preset_config
from worker.procedures import Run, make_procedure


def time_to_target(preset: str, seed: int, target: float, timesteps: int) -> tuple[int | None, float | None, float]:
    run = Run(kind="selfplay", env_name="simple_push", seed=seed, config=preset_config(preset, "simple_push"),
              timesteps=timesteps, env_options={"zero_sum": False}, device="cpu")
    procedure = make_procedure(run)
    recent: list[float] = []
    start = time.perf_counter()
    while not procedure.done():
        records = {r["policy_id"]: r for r in procedure.iterate()}
        recent = (recent + [records["agent_0"]["episode_return_mean"]])[-5:]
        if len(recent) == 5 and sum(recent) / 5 >= target:
            return records["agent_0"]["timesteps"], time.perf_counter() - start, sum(recent) / 5
    return None, None, sum(recent) / len(recent)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--target", type=float, default=-9.5, help="defender mean return to reach (default -9.5)")
    parser.add_argument("--timesteps", type=int, default=600_000, help="budget per run (default 600k)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"simple_push self-play (original rewards): time until the defender's mean return >= {args.target}")
    print(f"{'preset':8s} {'seed':>4s} {'timesteps':>10s} {'seconds':>8s}")
    seconds = {"paper": [], "fast": []}
    for seed in args.seeds:
        for preset in ("paper", "fast"):
            steps, wall, final = time_to_target(preset, seed, args.target, args.timesteps)
            seconds[preset].append(wall)
            shown = f"{steps:10,d} {wall:8.1f}" if steps is not None else f"{'not reached':>10s} {'-':>8s}  (at the end: {final:.2f})"
            print(f"{preset:8s} {seed:4d} {shown}", flush=True)
    if all(s is not None for s in seconds["paper"] + seconds["fast"]):
        ratio = sum(seconds["paper"]) / sum(seconds["fast"])
        print(f"fast reached the target {ratio:.1f}x sooner than paper (total over seeds)")


if __name__ == "__main__":
    main()
