"""Environment throughput: the references against pbrl's vectorized games, side by side in one run.

    .venv/bin/python tests/benchmarks/bench_envs.py [--seconds 1] [--rounds 3] [--batch-sizes 1,64,1024,4096]

Prints env steps per second (one step = one joint action of both players, with the observations of
both players, the rewards and the resets of finished episodes) of OpenSpiel's laser_tag, mpe2's
simple_push_v3 and pbrl at each batch size, and pbrl's ratio to the reference. The process is pinned
to one core. The cheap-talk variant has no reference implementation; it is compared with plain mpe2
(which does less work per step, so the ratio is conservative).

Like for like, and no flattery either way (issue #13). Each side is driven the cheapest way its
Python API allows, and produces every step what a learner needs:

* pbrl: `vec.step(actions)` on a pool of pre-drawn action batches (so that the figure is the env's,
  not the action sampler's). A step returns fresh observation arrays of both players, the rewards,
  terminations/truncations and infos, and validates the actions; all of that is timed.
* OpenSpiel (`pyspiel`, C++): joint actions pre-drawn as lists of Python ints, applied with one
  `state.apply_actions` (measured cheaper than `apply_action` of the flat joint action); chance
  outcomes, all uniform in laser_tag, from pre-drawn integers, one per chance node, indexing the
  outcome list fetched once per node (`legal_actions()`, measured cheaper than
  `chance_outcomes()`; the old harness's `rng.choice(outcomes, p=probs)` cost more than the C++
  step itself). Both players' observation tensors are written every step through the observer API
  (`game.make_observer`, what `open_spiel.python.observation.make_observation` wraps), which writes
  into a float32 numpy buffer like pbrl's arrays, instead of `state.observation_tensor(p)`, which
  builds a Python list of floats per call and costs more than the rest of the step; the buffers are
  checked against `observation_tensor` before timing. The returns are read every step. An extra row
  times the `observation_tensor` list API, for comparison with earlier figures.
* mpe2 (pure Python): the raw AEC env (`simple_push_v3.raw_env`), each agent's action from a
  pre-drawn pool, then one `observe` per agent and the reward dict. The parallel API that the old
  harness drove (`parallel_env`: PettingZoo's `aec_to_parallel` over order-enforcing and
  bounds-checking wrappers) observes every agent twice per step and forwards each attribute access
  through both wrappers: it took 2.4-3.5x the raw env's time here, none of it simulation (the
  wrapped AEC env alone, `simple_push_v3.env`, ~1.3x). The raw env does not check the actions,
  which pbrl does: if anything, an edge to the reference. The old harness also drew each action
  with a numpy call per agent and step.

Timing: CPU time of this process (`time.process_time`), not wall time, so that time the process
spends descheduled on a shared machine does not count; the best of `--rounds` rounds, the
measurements of each round interleaved, so that both sides see the same machine. Absolute figures
still move with the load of a shared machine (caches, SMT siblings); the ratio is the figure to read.
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import time

import numpy as np
from gymnasium import spaces

import envs

BATCH_SIZES = (1, 64, 1024, 4096)
POOL = 4096  # pre-drawn joint actions / chance draws of the references, cycled


def timed_steps(step, seconds: float) -> float:
    """Steps per CPU second of `step()` (which returns how many env steps it did) over about `seconds`."""
    step()  # warm up caches and lazy allocations
    done, start = 0, time.process_time()
    while (elapsed := time.process_time() - start) < seconds:
        done += step()
    return done / elapsed


def pyspiel_laser_tag(observations: str = "observer", **params):
    """A `step()` for `timed_steps` that plays POOL steps of OpenSpiel's laser_tag, reset included."""
    import pyspiel

    game = pyspiel.load_game("laser_tag", {"zero_sum": True, **params})  # pbrl's default rewards
    rng = np.random.default_rng(0)
    joint = rng.integers(0, 10, (POOL, 2)).tolist()  # lists of Python ints: no conversion per step
    draw = itertools.cycle(rng.integers(0, 2**30, POOL).tolist()).__next__  # one C call per chance node
    # Both players' observation buffers, as `make_observation(game)` builds them (minus its Python wrapper).
    views = [pyspiel._Observation(game, game.make_observer({})) for _ in range(2)]
    tensors = [np.frombuffer(view, np.float32) for view in views]
    write_0, write_1 = views[0].set_from, views[1].set_from

    def new_episode():
        state = game.new_initial_state()
        while state.is_chance_node():  # the two spawn points
            outcomes = state.legal_actions()
            state.apply_action(outcomes[draw() % len(outcomes)])
        return state

    # The buffers hold exactly what `observation_tensor` returns (also in the windowed mode).
    check = new_episode()
    for actions in joint[:300]:
        if check.is_terminal():
            check = new_episode()
        check.apply_actions(actions)
        while check.is_chance_node():
            outcomes = check.legal_actions()
            check.apply_action(outcomes[draw() % len(outcomes)])
        for player, write in enumerate((write_0, write_1)):
            write(check, player)
            assert np.array_equal(tensors[player], np.asarray(check.observation_tensor(player), np.float32))

    current = [new_episode()]

    def step_observer():
        state = current[0]
        for actions in joint:
            if state.is_terminal():
                state = new_episode()
            state.apply_actions(actions)
            while state.is_chance_node():  # initiative, then a respawn where someone was tagged
                outcomes = state.legal_actions()
                state.apply_action(outcomes[draw() % len(outcomes)])
            write_0(state, 0), write_1(state, 1), state.returns()
        current[0] = state
        return POOL

    def step_lists():
        state = current[0]
        for actions in joint:
            if state.is_terminal():
                state = new_episode()
            state.apply_actions(actions)
            while state.is_chance_node():
                outcomes = state.legal_actions()
                state.apply_action(outcomes[draw() % len(outcomes)])
            state.observation_tensor(0), state.observation_tensor(1), state.returns()
        current[0] = state
        return POOL

    return {"observer": step_observer, "lists": step_lists}[observations]


def mpe2_simple_push():
    """A `step()` for `timed_steps` that plays POOL steps of mpe2's simple_push_v3, resets included."""
    from mpe2 import simple_push_v3

    env = simple_push_v3.raw_env(max_cycles=25)
    env.reset(seed=0)
    agent_0, agent_1 = env.possible_agents
    joint = np.random.default_rng(0).integers(0, 5, (POOL, 2)).tolist()
    act, observe, rewards, truncations = env.step, env.observe, env.rewards, env.truncations

    def step():
        nonlocal rewards, truncations
        for action_0, action_1 in joint:
            act(action_0), act(action_1)  # the world moves after the second agent's action
            observe(agent_0), observe(agent_1), rewards[agent_0], rewards[agent_1]
            if truncations[agent_0]:  # episodes end only by time limit
                env.reset()
                rewards, truncations = env.rewards, env.truncations  # reset makes new dicts
        return POOL

    return step


def pbrl_env(name: str, num_envs: int, **options):
    """A `step()` for `timed_steps`: one `vec.step` of `num_envs` copies."""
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
    pool = itertools.cycle(pool).__next__

    def step():
        vec.step(pool())
        return num_envs

    return step


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            return next(line.split(":", 1)[1].strip() for line in cpuinfo if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=1.0, help="CPU time per measurement (default 1)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds, best kept (default 3)")
    parser.add_argument("--batch-sizes", default=",".join(map(str, BATCH_SIZES)),
                        help="pbrl batch sizes (default %(default)s)")
    args = parser.parse_args()
    batch_sizes = [int(b) for b in args.batch_sizes.split(",")]
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    window = dict(fully_obs=False, obs_front=17, obs_back=2, obs_side=10)
    references = {
        "openspiel": lambda: pyspiel_laser_tag(),
        "openspiel_lists": lambda: pyspiel_laser_tag("lists"),
        "openspiel_window": lambda: pyspiel_laser_tag(**window),
        "mpe2": mpe2_simple_push,
    }
    ours = {"laser_tag": ("laser_tag", {}), "laser_tag_window": ("laser_tag", {"fully_obs": False}),
            "simple_push": ("simple_push", {}), "simple_push_comm50": ("simple_push_comm50", {})}
    rows = [  # label, reference, pbrl case
        ("laser_tag (OpenSpiel C++)", "openspiel", "laser_tag"),
        ("laser_tag, ref. observation_tensor()", "openspiel_lists", "laser_tag"),
        ("laser_tag (fully_obs=False)", "openspiel_window", "laser_tag_window"),
        ("simple_push (mpe2)", "mpe2", "simple_push"),
        ("simple_push_comm50 (vs plain mpe2)", "mpe2", "simple_push_comm50"),
    ]
    steppers = {key: make() for key, make in references.items()}
    steppers.update({(case, b): pbrl_env(name, b, **options) for case, (name, options) in ours.items()
                     for b in batch_sizes})
    best = dict.fromkeys(steppers, 0.0)
    for _ in range(args.rounds):
        for key, step in steppers.items():
            best[key] = max(best[key], timed_steps(step, args.seconds))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{cpu_model()}, {os.cpu_count()} CPUs, load average {load:.1f}; "
          f"best of {args.rounds} x {args.seconds:g} s CPU time, one core")
    print(f"{'env':38s} {'reference':>10s} " + " ".join(f"{'pbrl@' + str(b):>11s} {'x':>6s}" for b in batch_sizes))
    for label, reference, case in rows:
        ref = best[reference]
        cells = " ".join(f"{best[case, b]:11,.0f} {best[case, b] / ref:5.1f}x" for b in batch_sizes)
        print(f"{label:38s} {ref:10,.0f} {cells}", flush=True)


if __name__ == "__main__":
    main()
