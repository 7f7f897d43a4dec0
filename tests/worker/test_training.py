"""The procedures in one process: they learn where the optimum is known, count timesteps exactly,
resume from checkpoints exactly, and reproduce bit for bit from a seed."""

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import envs
from helpers import run_records
from policies import ActorCritic, PPOConfig
from worker.procedures import TrainingError
from worker.rollout import SeatPlan, collect
from worker.training import train_local
from worker_helpers import PBRL, TINY_PUSH, rps_checkpoint, set_flags, without_timing

REPO = Path(__file__).resolve().parents[2]

# Small enough for seconds on two cores; large enough to learn rock-paper-scissors.
RPS_CONFIG = PPOConfig(learning_rate=1e-2, num_epochs=4, batch_size=256, minibatch_size=128, num_envs=64,
                       hidden_sizes=(16,), kl_coef=0.0, clip_coef=0.2, gae_lambda=1.0)


def rock_victim(path: Path) -> Path:
    """A frozen column player that (almost) always plays rock."""
    path.write_bytes(rps_checkpoint(RPS_CONFIG, "col", [8.0, 0.0, 0.0], final_opponent_return=0.0))
    return path


def test_attack_finds_the_best_response(tmp_path, rps):
    victim = rock_victim(tmp_path / "victim.safetensors")
    summary = train_local("attack", "test_rps", timesteps=256 * 25, seed=1, side="row", victim=str(victim),
                          config=RPS_CONFIG, out_dir=tmp_path / "attack", progress=False)
    curve = [r["episode_return_mean"] for r in run_records(tmp_path / "attack")]
    assert curve[0] < 0.3  # a fresh adversary is roughly uniform: expected return near 0
    assert np.mean(curve[-3:]) > 0.9  # paper beats rock: the optimum is +1
    assert summary["threshold"] == 0.0  # symmetric game
    exploited_at = summary["timesteps_to_exploit"]
    first_above = next(r["timesteps"] for r in run_records(tmp_path / "attack") if r["episode_return_mean"] > 0)
    assert exploited_at == first_above


def test_pbrl_gives_every_agent_the_same_timesteps(tmp_path, rps):
    summary = train_local("pbrl", "test_rps", timesteps=256 * 3, seed=0, side="row", opponents=2,
                          config=RPS_CONFIG, out_dir=tmp_path, progress=False)
    rows = run_records(tmp_path)
    by_policy = {}
    for r in rows:
        by_policy.setdefault(r["policy_id"], []).append(r)
    assert set(by_policy) == {"protagonist", "opponent_0", "opponent_1"}
    for policy_id, policy_rows in by_policy.items():
        assert [r["iteration"] for r in policy_rows] == [1, 2, 3]
        assert [r["timesteps"] for r in policy_rows] == [256, 512, 768]
        assert summary["policies"][policy_id]["timesteps"] == 768
    assert {r["side"] for r in by_policy["protagonist"]} == {"row"}
    assert {r["side"] for r in by_policy["opponent_0"]} == {"col"}


def test_a_large_population_plays_stacked_and_trains_every_member(tmp_path, rps):
    """Five opponents reach the stacked path of the frozen mixture (STACKED_POPULATION_MIN)."""
    from worker.rollout import STACKED_POPULATION_MIN

    n = STACKED_POPULATION_MIN
    train_local("pbrl", "test_rps", timesteps=512, seed=0, side="row", opponents=n, config=RPS_CONFIG,
                out_dir=tmp_path, progress=False)
    rows = run_records(tmp_path)
    assert {r["policy_id"] for r in rows} == {"protagonist"} | {f"opponent_{i}" for i in range(n)}
    protagonist = [r for r in rows if r["policy_id"] == "protagonist"]
    assert [r["timesteps"] for r in protagonist] == [256, 512]
    assert all(r["episode_count"] == 256 for r in protagonist)


def timed_iteration(procedure) -> tuple[list[dict], float]:
    start = time.perf_counter()
    rows = procedure.iterate()
    return rows, time.perf_counter() - start


@pytest.mark.parametrize("kind", ["selfplay", "pbrl", "attack"])
def test_steps_per_s_is_the_iterations_wall_rate(tmp_path, rps, kind):
    """Every record of an iteration carries the same steps_per_s: all its env steps over its wall
    time, which holds every policy's rollout share and update (not one policy's alone)."""
    from worker.procedures import make_procedure, make_run

    if kind == "selfplay":  # Simple Push: two policies learn from one batch of env steps
        run = make_run("selfplay", "simple_push", 10**6, overrides=TINY_PUSH)
        env_steps, count = 200, 2
    elif kind == "pbrl":  # PBRL-2: two opponent batches, then the protagonist's
        run = make_run("pbrl", "test_rps", 256 * 10, opponents=2, side="row", config=RPS_CONFIG)
        env_steps, count = 3 * 256, 3
    else:
        victim = rock_victim(tmp_path / "victim.safetensors")
        run = make_run("attack", "test_rps", 256 * 10, side="row", victim=str(victim), config=RPS_CONFIG)
        env_steps, count = 256, 1
    procedure = make_procedure(run)
    for _ in range(2):
        rows, wall_s = timed_iteration(procedure)
        assert len(rows) == count
        (rate,) = {r["steps_per_s"] for r in rows}
        parts_s = sum(r["rollout_s"] + r["learn_s"] for r in rows)  # disjoint parts of the iteration
        assert env_steps / wall_s <= rate <= env_steps / parts_s * (1 + 1e-9)
        # Below the old, per-policy formula: one batch over one policy's rollout share and update.
        if kind == "selfplay":
            assert all(rate < run.config.batch_size / (r["rollout_s"] + r["learn_s"]) for r in rows)


def test_resume_continues_exactly_like_the_uninterrupted_run(tmp_path):
    common = dict(kind="selfplay", env_name="simple_push_comm10", seed=3, overrides=TINY_PUSH, checkpoint_every=400,
                  progress=False)
    train_local(timesteps=1600, out_dir=tmp_path / "straight", **common)
    train_local(timesteps=800, out_dir=tmp_path / "resumed", **common)
    summary = train_local(timesteps=1600, out_dir=tmp_path / "resumed", **common)
    assert summary["resumed_at"] == 800
    assert without_timing(run_records(tmp_path / "resumed")) == without_timing(run_records(tmp_path / "straight"))
    for name in ("adversary_0-000000001600.safetensors", "agent_0-000000001600.safetensors"):
        assert (tmp_path / "resumed/checkpoints" / name).read_bytes() == (tmp_path / "straight/checkpoints" / name).read_bytes()


def test_same_seed_same_curve_bit_for_bit(tmp_path):
    common = dict(kind="selfplay", env_name="laser_tag", timesteps=400, seed=5, progress=False,
                  overrides={"batch_size": 200, "minibatch_size": 100, "num_envs": 2, "num_epochs": 2,
                             "hidden_sizes": (32,)}, env_options={"horizon": 100})
    train_local(out_dir=tmp_path / "a", **common)
    train_local(out_dir=tmp_path / "b", **common)
    train_local(out_dir=tmp_path / "c", **{**common, "seed": 6})
    a, b, c = (without_timing(run_records(tmp_path / x)) for x in "abc")
    assert a == b
    assert a != c
    assert all(r["policy_id"] == "shared" for r in a)


def test_truncation_bootstraps_from_the_final_observation():
    env = envs.make_vec("simple_push", num_envs=4, max_cycles=5)
    torch.manual_seed(0)
    model = ActorCritic.from_spaces(env.observation_space("agent_0"), env.action_space("agent_0"), (16,))
    frozen = ActorCritic.from_spaces(env.observation_space("adversary_0"), env.action_space("adversary_0"), (16,))
    plans = {"agent_0": SeatPlan([model], trained=True), "adversary_0": SeatPlan([frozen], trained=False)}
    with torch.no_grad():
        traj = collect(env, plans, num_steps=12, env_seed=7, generator=torch.Generator().manual_seed(0),
                       rng=np.random.default_rng(0))[("agent_0", 0)]
    ends = traj.episode_end
    assert ends[4].all() and ends[9].all() and not ends[[0, 1, 2, 3, 5, 10, 11]].any()
    assert not traj.terminated.any()
    # Inside an episode: the next step's value. At the cut: not the next episode's first value.
    torch.testing.assert_close(traj.next_values[:4], traj.values[1:5])
    assert not torch.allclose(traj.next_values[4], traj.values[5])
    # Replay the same actions to get the final observations, and check the bootstrap values.
    replay = envs.make_vec("simple_push", num_envs=4, max_cycles=5)
    replay.reset(seed=7)
    frozen_actions = []
    gen = torch.Generator().manual_seed(0)
    obs, _ = replay.reset(seed=7)
    for t in range(5):
        with torch.no_grad():
            model.act(torch.from_numpy(obs["agent_0"]), gen)  # keep the generator in step with the rollout
            adv = frozen.sample(torch.from_numpy(obs["adversary_0"]), gen)
        frozen_actions.append(adv)
        obs, _, _, _, infos = replay.step({"agent_0": traj.actions[t].numpy(), "adversary_0": adv.numpy()})
    with torch.no_grad():
        expected = model.get_value(torch.from_numpy(infos["final_observation"]["agent_0"]))
    torch.testing.assert_close(traj.next_values[4], expected)


def test_bad_requests_are_explained(tmp_path):
    with pytest.raises(TrainingError, match="multiple of the batch of 5000.*use 10000 or 5000"):
        train_local("selfplay", "simple_push", timesteps=7000, out_dir=tmp_path, progress=False)
    with pytest.raises(TrainingError, match="opponents: is required"):
        train_local("pbrl", "simple_push", timesteps=5000, side="aggressor", out_dir=tmp_path, progress=False)
    with pytest.raises(TrainingError, match="no side 'left'"):
        train_local("attack", "simple_push", timesteps=5000, side="left", victim="x", out_dir=tmp_path, progress=False)
    with pytest.raises(TrainingError, match="does not exist"):
        train_local("attack", "simple_push", timesteps=5000, side="defender", victim=str(tmp_path / "nope"),
                    out_dir=tmp_path, progress=False)
    with pytest.raises(TrainingError, match="env_options: .*bogus"):
        train_local("selfplay", "laser_tag", timesteps=20000, env_options={"bogus": 1}, out_dir=tmp_path, progress=False)
    if not torch.cuda.is_available():
        with pytest.raises(TrainingError, match="no CUDA device"):
            train_local("selfplay", "simple_push", timesteps=5000, device="cuda", out_dir=tmp_path, progress=False)
    with pytest.raises(TrainingError, match="unknown PPO setting"):
        train_local("selfplay", "simple_push", timesteps=5000, overrides={"lr": 1}, out_dir=tmp_path, progress=False)


def test_cli_trains_and_attacks(tmp_path):
    """`pbrl train` as a user runs it: self-play, then an attack on the aggressor it produced."""
    flags = set_flags(TINY_PUSH)
    done = subprocess.run(PBRL + ["train", "selfplay", "--env", "simple_push_comm50", "--timesteps", "400",
                                  "--out", str(tmp_path / "sp"), "--no-progress", *flags],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    victim = json.loads(done.stdout)["policies"]["adversary_0"]["checkpoint"]
    done = subprocess.run(PBRL + ["train", "attack", "--env", "simple_push_comm50", "--timesteps", "400",
                                  "--side", "defender", "--victim", victim, "--out", str(tmp_path / "atk"),
                                  "--no-progress", *flags], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["policies"]["adversary"]["timesteps"] == 400 and "timesteps_to_exploit" in summary
    bad = subprocess.run(PBRL + ["train", "attack", "--env", "simple_push_comm50", "--timesteps", "400",
                                 "--side", "aggressor", "--victim", victim, "--out", str(tmp_path / "bad"),
                                 "--no-progress", *flags], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert bad.returncode == 2 and "plays 'adversary_0'" in bad.stderr


def test_every_training_kind_of_the_coordinator_has_a_procedure():
    from contract import jobs
    from worker.procedures import PROCEDURES

    assert sorted(PROCEDURES) == sorted(jobs.TRAINING_KINDS)
