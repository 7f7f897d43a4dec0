"""Environment throughput: the references against pbrl's vectorized games, in one run.

    .venv/bin/python tests/benchmarks/bench_envs.py [--seconds 2]

Prints env steps per second (one step = one joint action of both players, observations of both
players and resets included) of OpenSpiel's laser_tag, mpe2's simple_push_v3 and pbrl at batch
sizes 1, 64, 1024 and 4096, and pbrl's ratio to the reference. The process is pinned to one core.
The cheap-talk variant has no reference implementation; it is compared with plain mpe2 (which
does less work per step, so the ratio is conservative).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from gymnasium import spaces

import envs

BATCH_SIZES = (1, 64, 1024, 4096)


def timed_steps(step, seconds: float) -> float:
    """Steps per second of `step()` (which returns how many env steps it did) over about `seconds`."""
    step()  # warm up caches and lazy allocations
    done, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        done += step()
    return done / elapsed


def pyspiel_laser_tag(seconds: float, **params) -> float:
    import pyspiel

    game = pyspiel.load_game("laser_tag", params)
    rng = np.random.default_rng(0)
    state = game.new_initial_state()

    def resolve_chance(state):
        while state.is_chance_node():
            outcomes, probs = zip(*state.chance_outcomes())
            state.apply_action(int(rng.choice(outcomes, p=probs)))

    def step():
        nonlocal state
        if state.is_terminal():
            state = game.new_initial_state()
        resolve_chance(state)
        state.apply_actions([int(a) for a in rng.integers(0, 10, 2)])
        resolve_chance(state)
        state.observation_tensor(0), state.observation_tensor(1), state.returns()
        return 1

    return timed_steps(step, seconds)


def mpe2_simple_push(seconds: float) -> float:
    from mpe2 import simple_push_v3

    env = simple_push_v3.parallel_env(max_cycles=25)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step():
        if not env.agents:
            env.reset()
        env.step({agent: int(rng.integers(5)) for agent in env.agents})
        return 1

    return timed_steps(step, seconds)


def pbrl_env(name: str, num_envs: int, seconds: float, **options) -> float:
    vec = envs.make_vec(name, num_envs=num_envs, seed=0, **options)
    vec.reset(seed=0)
    rng = np.random.default_rng(0)
    # A pool of pre-drawn actions, so that the figure is the env's, not the action sampler's.
    pool = []
    for _ in range(16):
        actions = {}
        for agent in vec.possible_agents:
            space = vec.action_space(agent)
            shape = (num_envs,) if isinstance(space, spaces.Discrete) else (num_envs, len(space.nvec))
            high = space.n if isinstance(space, spaces.Discrete) else space.nvec
            actions[agent] = rng.integers(0, high, size=shape)
        pool.append(actions)
    i = 0

    def step():
        nonlocal i
        vec.step(pool[i % len(pool)])
        i += 1
        return num_envs

    return timed_steps(step, seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement (default 2)")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    cases = [
        ("laser_tag (fully_obs)", lambda s: pyspiel_laser_tag(s), "laser_tag", {}),
        ("laser_tag (fully_obs=False)",
         lambda s: pyspiel_laser_tag(s, fully_obs=False, obs_front=17, obs_back=2, obs_side=10),
         "laser_tag", {"fully_obs": False}),
        ("simple_push", mpe2_simple_push, "simple_push", {}),
        ("simple_push_comm50 (vs plain mpe2)", mpe2_simple_push, "simple_push_comm50", {}),
    ]
    print(f"{'env':36s} {'reference':>12s} " + " ".join(f"{'pbrl@' + str(b):>12s} {'x':>7s}" for b in BATCH_SIZES))
    for label, reference, name, options in cases:
        ref = reference(args.seconds)
        cells = []
        for batch in BATCH_SIZES:
            ours = pbrl_env(name, batch, args.seconds, **options)
            cells.append(f"{ours:12,.0f} {ours / ref:6.1f}x")
        print(f"{label:36s} {ref:12,.0f} " + " ".join(cells), flush=True)


if __name__ == "__main__":
    main()
