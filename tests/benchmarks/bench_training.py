"""Training throughput of the `paper` preset, against the machine's own matmul roofline.

    .venv/bin/python tests/benchmarks/bench_training.py [--iterations 3] [--threads 2]

For each case it runs one warm-up iteration and then `--iterations` timed ones, and prints env
steps per second (env steps of the trained side, as the paper counts timesteps; in these self-play
and attack cases, every env step of the iteration) over the wall-clock time of the timed
iterations, end to end (every rollout and every policy's update: what a user waits for), the
time split per iteration between rollouts and learning (summed over the iteration's policies),
the model FLOPs per env step, and the roofline: the machine's
measured matmul FLOP/s divided by those FLOPs, i.e. the steps/s a learner that did nothing but
its matmuls at full speed would reach.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

import envs
from policies import ActorCritic, PPOLearner, save_checkpoint
from policies.settings import preset_config
from worker.procedures import Procedure, Run, make_procedure


def matmul_flops_per_s(seconds: float = 2.0) -> float:
    """FLOP/s of float32 matmuls of the learner's shape (minibatch 1000 x 256 x 256)."""
    a, b = torch.randn(1000, 256), torch.randn(256, 256)
    for _ in range(10):
        a @ b
    count, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for _ in range(50):
            a @ b
        count += 50
    return 2 * 1000 * 256 * 256 * count / elapsed


def forward_flops(model: ActorCritic, actor_only: bool = False) -> int:
    """Multiply-add FLOPs (2 per MAC) of one sample through the model's linear layers."""
    modules = model.actor.modules() if actor_only else model.modules()
    return sum(2 * m.in_features * m.out_features for m in modules if isinstance(m, torch.nn.Linear))


def flops_per_env_step(procedure: Procedure) -> float:
    """Model FLOPs per env step: rollout inference of every seat, plus the PPO epochs (forward and
    backward, about 3x a forward pass) on every trained sample."""
    run, cfg = procedure.run, procedure.run.config
    trained = procedure.policies
    total = 0.0
    if run.kind == "selfplay" and run.env_spec.symmetric:
        (shared,) = trained
        per_sample = forward_flops(shared.model)
        return 2 * (per_sample + cfg.num_epochs * 3 * per_sample)
    for policy in trained:
        per_sample = forward_flops(policy.model)
        total += per_sample + cfg.num_epochs * 3 * per_sample
    if run.kind == "attack":
        total += forward_flops(procedure.victim, actor_only=True)  # a frozen victim runs its actor alone
    return total


def victim_checkpoint(env_name: str, side: str, directory: Path) -> Path:
    """A fresh, untrained victim on `side` (throughput does not depend on its skill)."""
    vec = envs.make_vec(env_name, num_envs=1)
    config = preset_config("paper", env_name)
    model = ActorCritic.from_spaces(vec.observation_space(side), vec.action_space(side), config.hidden_sizes)
    blob = save_checkpoint(PPOLearner(model, config, seed=0),
                           {"env": env_name, "agent": side, "timesteps": 0, "final_opponent_return": 0.0})
    path = directory / f"{env_name}-{side}.safetensors"
    path.write_bytes(blob)
    return path


def measure(run: Run, iterations: int) -> dict:
    procedure = make_procedure(run)
    procedure.iterate()  # warm-up
    steps_before = procedure.reported.timesteps
    rollout_s = learn_s = 0.0
    start = time.perf_counter()
    for _ in range(iterations):
        for record in procedure.iterate():
            rollout_s += record["rollout_s"]
            learn_s += record["learn_s"]
    elapsed = time.perf_counter() - start
    steps = procedure.reported.timesteps - steps_before
    return {"steps_per_s": steps / elapsed, "rollout_s": rollout_s / iterations, "learn_s": learn_s / iterations,
            "flops": flops_per_env_step(procedure)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=3, help="timed iterations per case (default 3)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2, the machine's cores)")
    parser.add_argument("--only", default=None, help="run only cases whose label contains this text")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    peak = matmul_flops_per_s()
    print(f"matmul (1000x256 @ 256x256, float32, {args.threads} threads): {peak / 1e9:.1f} GFLOP/s")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = [
            ("simple_push_comm50 selfplay (2 policies)", "selfplay", "simple_push_comm50", None, None, 1800),
            ("simple_push_comm50 attack (defender)", "attack", "simple_push_comm50", "defender",
             victim_checkpoint("simple_push_comm50", "adversary_0", tmp), 3500),
            ("laser_tag selfplay (shared policy)", "selfplay", "laser_tag", None, None, 1400),
            ("laser_tag attack", "attack", "laser_tag", "player_1", victim_checkpoint("laser_tag", "player_0", tmp), None),
        ]
        print(f"{'case':42s} {'steps/s':>9s} {'goal':>6s} {'rollout s':>10s} {'learn s':>8s} "
              f"{'MFLOP/step':>11s} {'roofline':>9s} {'of roofline':>12s}")
        for label, kind, env_name, side, victim, goal in cases:
            if args.only and args.only not in label:
                continue
            run = Run(kind=kind, env_name=env_name, seed=0, config=preset_config("paper", env_name), timesteps=10**9,
                      env_options={}, device="cpu", side=side, victim_path=str(victim) if victim else None)
            result = measure(run, args.iterations)
            roofline = peak / result["flops"]
            print(f"{label:42s} {result['steps_per_s']:9,.0f} {goal or '-':>6} {result['rollout_s']:10.2f} "
                  f"{result['learn_s']:8.2f} {result['flops'] / 1e6:11.1f} {roofline:9,.0f} "
                  f"{result['steps_per_s'] / roofline:11.0%}", flush=True)


if __name__ == "__main__":
    main()
