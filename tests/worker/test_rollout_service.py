"""Rollout processes feeding a learner (`worker.rollout_service`), with real processes and real
ZeroMQ sockets: one rollout process replays the in-process run bit for bit, K processes split
every block and replay their shares exactly, a SIGKILLed rollout process is restarted and its
share played again, a share gives the same trajectories whoever plays it, rollout helpers connect
over tcp:// with CURVE (and nothing else does), a helper killed or failing is dropped and its
share played elsewhere, the learner's inbox drops duplicate and stale batches, and `worker join
--rollout-procs` reaches the task process through a real coordinator."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import zmq

from contract.protocol import Disconnect, Error, RolloutReady, RolloutRequest, TrajectoryBatch, decode, encode
import envs
from helpers import free_port
from policies import ActorCritic
from worker.cli import build_parser, main as worker_main
from worker.procedures import Procedure, make_procedure, make_run
from worker.rollout import InProcessCollector, RolloutSeeds, SeatPlan, Trajectory
from worker.rollout_service import (
    EPISODE_FIELDS, STEP_DTYPES, HelperCredentials, RolloutError, RolloutProcessConfig, RolloutService,
    TrajectoryInbox, run_rollout_helper_process, share_copies, share_seeds, trajectory_arrays,
)
from worker.training import train_local
from worker_helpers import TINY_PUSH, set_flags, without_timing

BIN = Path(sys.executable).parent
SERVICE_LOGGER = "worker.rollout_service"
# A tiny Laser Tag run: 2 copies x 50 steps.
TINY_TAG = dict(overrides={"batch_size": 100, "minibatch_size": 50, "num_envs": 2, "num_epochs": 2,
                           "hidden_sizes": (32,)}, env_options={"horizon": 50})
SEEDS = RolloutSeeds(env_seed=11, generator_seed=12, rng_seed=13)
LOOPBACK = "tcp://127.0.0.1:*"


def iterate(procedure: Procedure, iterations: int) -> list[dict]:
    """The metrics records of `iterations` iterations, without their timings."""
    records = []
    for _ in range(iterations):
        records += without_timing(procedure.iterate())
    return records


def assert_same_weights(a: Procedure, b: Procedure) -> None:
    for pa, pb in zip(a.policies, b.policies):
        for (name, ta), tb in zip(pa.model.state_dict().items(), pb.model.state_dict().values()):
            assert torch.equal(ta, tb), (pa.policy_id, name)


def assert_same_trajectories(got: dict, expected: dict) -> None:
    assert got.keys() == expected.keys()
    for key in expected:
        for name in STEP_DTYPES:
            assert torch.equal(getattr(got[key], name), getattr(expected[key], name)), (key, name)
        for name in EPISODE_FIELDS:
            np.testing.assert_array_equal(getattr(got[key], name), getattr(expected[key], name), err_msg=f"{key} {name}")


def model_for(env, agent: str, seed: int) -> ActorCritic:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ActorCritic.from_spaces(env.observation_space(agent), env.action_space(agent), (16,))


def opponent_phase_plans() -> dict[str, SeatPlan]:
    """PBRL's first phase on Simple Push comm10: two opponents in blocks against a frozen protagonist."""
    env = envs.make_vec("simple_push_comm10", num_envs=1)
    return {"adversary_0": SeatPlan([model_for(env, "adversary_0", 1), model_for(env, "adversary_0", 2)], trained=True,
                                    versions=[("opponent_0", 3), ("opponent_1", 5)]),
            "agent_0": SeatPlan([model_for(env, "agent_0", 3)], trained=False, versions=[("protagonist", 4)])}


def played_in_shares(plans: dict[str, SeatPlan], num_envs: int, num_steps: int, shares: int) -> dict:
    """What K rollout processes must return: each share played here from its seeds, each model's
    pieces joined along the copy axis in share order."""
    collector = InProcessCollector("simple_push_comm10", {})
    parts = [collector.collect(plans, n, num_steps, share_seeds(SEEDS, k))
             for k, n in enumerate(share_copies(plans, num_envs, shares))]
    return {key: Trajectory(**{name: torch.cat([getattr(p[key], name) for p in parts], dim=1) for name in STEP_DTYPES},
                            **{name: np.concatenate([getattr(p[key], name) for p in parts]) for name in EPISODE_FIELDS})
            for key in parts[0]}


def sent_weights(records: list[logging.LogRecord]) -> list[str]:
    """The policy ids whose weights the learner sent, one entry per `Weights` message."""
    return [r.args[0] for r in records if r.name == SERVICE_LOGGER and r.msg.startswith("sent ")]


# --- one rollout process is the in-process run --------------------------------------------------


@pytest.mark.parametrize("kind, env_name, kwargs, bind", [
    ("selfplay", "laser_tag", TINY_TAG, None),
    ("pbrl", "simple_push_comm10", dict(opponents=2, side="aggressor", overrides=TINY_PUSH), "tcp://127.0.0.1:*"),
], ids=["selfplay-shared-policy-over-ipc", "pbrl-over-loopback-tcp"])
def test_one_rollout_process_replays_the_in_process_run_bit_for_bit(kind, env_name, kwargs, bind):
    run = make_run(kind, env_name, timesteps=10**6, seed=3, **kwargs)
    in_process = make_procedure(run)
    expected = iterate(in_process, 3)
    with RolloutService(run.env_name, run.env_options, procs=1, bind=bind) as rollouts:
        assert rollouts.endpoint.startswith("tcp://127.0.0.1:" if bind else "ipc://")
        served = make_procedure(run, rollouts)
        assert iterate(served, 3) == expected
    assert_same_weights(served, in_process)


def test_an_attack_fetches_its_frozen_victim_once(tmp_path, caplog):
    victim = make_run("selfplay", "laser_tag", timesteps=10**6, seed=8, **TINY_TAG)
    victim_path = tmp_path / "victim.safetensors"
    victim_procedure = make_procedure(victim)
    iterate(victim_procedure, 1)
    victim_path.write_bytes(victim_procedure.checkpoint(victim_procedure.policies[0]))
    run = make_run("attack", "laser_tag", timesteps=10**6, seed=4, side="A", victim=str(victim_path), **TINY_TAG)
    expected = iterate(make_procedure(run), 3)

    caplog.set_level(logging.DEBUG, logger=SERVICE_LOGGER)
    with RolloutService(run.env_name, run.env_options, procs=1) as rollouts:
        assert iterate(make_procedure(run, rollouts), 3) == expected
    # The adversary changes every iteration; the victim never does.
    assert sorted(sent_weights(caplog.records)) == ["adversary"] * 3 + ["victim"]


# --- K processes ----------------------------------------------------------------------------------


def test_a_killed_rollout_process_is_restarted_and_its_share_played_again(caplog):
    """Two rollout processes; the second is SIGKILLed the moment the learner has sent it weights
    (mid-rollout). The rollout still completes, with exactly what two healthy processes return."""
    plans, num_steps = opponent_phase_plans(), 30
    expected = played_in_shares(plans, 8, num_steps, shares=2)
    caplog.set_level(logging.DEBUG, logger=SERVICE_LOGGER)

    with RolloutService("simple_push_comm10", {}, procs=2) as rollouts:
        victim_pid = rollouts.pids[1]

        class KillOnWeights(logging.Handler):
            killed = False

            def emit(self, record):
                if not self.killed and record.msg.startswith("sent ") and record.args[-1] == "learner-rollout1.1":
                    os.kill(victim_pid, signal.SIGKILL)
                    self.killed = True

        killer = KillOnWeights(logging.DEBUG)
        logging.getLogger(SERVICE_LOGGER).addHandler(killer)
        try:
            got = rollouts.collect(plans, 8, num_steps, SEEDS)
        finally:
            logging.getLogger(SERVICE_LOGGER).removeHandler(killer)
        assert killer.killed and rollouts.pids[1] != victim_pid
        assert_same_trajectories(got, expected)
        # The restarted process serves the next rollout like the others.
        assert_same_trajectories(rollouts.collect(plans, 8, num_steps, SEEDS), expected)

    messages = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert any("learner-rollout1.1" in m and "exit code -9" in m and "owed a share" in m for m in messages), messages
    assert any("re-issuing share 1 of rollout 1" in m for m in messages), messages


def test_an_error_in_a_rollout_process_fails_the_rollout():
    plans = opponent_phase_plans()
    env = envs.make_vec("simple_push_comm10", num_envs=1)
    wrong = ActorCritic(obs_dim=env.observation_space("agent_0").shape[0] + 1, action_nvec=(5, 10), hidden_sizes=(4,))
    plans["agent_0"] = SeatPlan([wrong], trained=False, versions=[("protagonist", 0)])
    with RolloutService("simple_push_comm10", {}, procs=1) as rollouts:
        with pytest.raises(RolloutError, match="could not play its share: rollout_failed: .*Traceback"):
            rollouts.collect(plans, 8, 10, SEEDS)


def test_plans_without_versions_and_plaintext_off_loopback_are_refused():
    with pytest.raises(ValueError, match="plaintext.*loopback"):
        RolloutService("simple_push", {}, procs=1, bind="tcp://0.0.0.0:*")
    with pytest.raises(ValueError, match="at least one"):
        RolloutService("simple_push", {}, procs=0)


def test_rollout_processes_exit_when_their_learner_dies(tmp_path):
    # Bound in tmp_path: a learner killed like this leaves its socket behind.
    learner = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from worker.rollout_service import RolloutService; "
                               "service = RolloutService('simple_push', {}, procs=1, bind=sys.argv[1]); "
                               "print(service.pids[0], flush=True); time.sleep(600)", f"ipc://{tmp_path}/learner"],
        stdout=subprocess.PIPE, text=True)
    try:
        rollout_pid = int(learner.stdout.readline())
    finally:
        learner.kill()
        learner.wait()
    deadline = time.monotonic() + 60
    while _alive(rollout_pid):
        assert time.monotonic() < deadline, f"rollout process {rollout_pid} outlived its learner"
        time.sleep(0.2)


def _alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie, exited but not yet reaped by whoever adopted it, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except FileNotFoundError:
        return False


# --- shares played by whoever is there, and helpers on other hosts -------------------------------


@contextlib.contextmanager
def helper(service: RolloutService, process_id: str = "helper-1",
           curve: HelperCredentials | None = ...) -> Iterator[multiprocessing.process.BaseProcess]:
    """A rollout helper started as a worker agent starts one, with this process as its agent and
    the service's keys unless given others (None: plaintext); killed on the way out if it still runs."""
    config = RolloutProcessConfig(service.endpoint, process_id, "cpu", 1, os.getpid(),
                                  curve=service.helper_credentials if curve is ... else curve)
    process = multiprocessing.get_context("spawn").Process(target=run_rollout_helper_process, args=(config,),
                                                           daemon=True)
    process.start()
    try:
        yield process
    finally:
        if process.is_alive():
            process.kill()
        process.join()


def collect_until(rollouts: RolloutService, done: Callable[[], bool], plans: dict, num_steps: int, expected: dict,
                  timeout_s: float = 30.0) -> None:
    """Collect rollouts (each must be `expected`) until `done()`, while a helper starts."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert_same_trajectories(rollouts.collect(plans, 8, num_steps, SEEDS), expected)
        if done():
            return
        assert time.monotonic() < deadline, f"not done after {timeout_s} s: {rollouts.last_played_by}"
        time.sleep(0.1)


def test_a_share_gives_the_same_trajectories_whoever_plays_it():
    """Two shares played by two processes, or one after the other by one process (no helper
    connected); three shares, of unequal sizes, by one process: each is the in-process play."""
    plans, num_steps = opponent_phase_plans(), 30
    with RolloutService("simple_push_comm10", {}, procs=2) as two:
        by_two = two.collect(plans, 8, num_steps, SEEDS)
        assert two.last_played_by == {0: "learner-rollout0.1", 1: "learner-rollout1.1"}
        assert two.shares == 2 and two.helper_credentials is None
    with RolloutService("simple_push_comm10", {}, procs=1, helpers=1, bind=LOOPBACK) as one:
        assert one.shares == 2
        assert_same_trajectories(one.collect(plans, 8, num_steps, SEEDS), by_two)
        assert one.last_played_by == {0: "learner-rollout0.1", 1: "learner-rollout0.1"}
    assert_same_trajectories(by_two, played_in_shares(plans, 8, num_steps, shares=2))
    with RolloutService("simple_push_comm10", {}, procs=1, helpers=2, bind=LOOPBACK) as three:
        assert share_copies(plans, 8, three.shares) == [4, 2, 2]
        assert_same_trajectories(three.collect(plans, 8, num_steps, SEEDS),
                                 played_in_shares(plans, 8, num_steps, shares=3))


def test_a_helper_over_curve_plays_a_share_and_stops_when_the_learner_closes(caplog):
    plans, num_steps = opponent_phase_plans(), 30
    expected = played_in_shares(plans, 8, num_steps, shares=2)
    caplog.set_level(logging.INFO, logger=SERVICE_LOGGER)
    with RolloutService("simple_push_comm10", {}, procs=1, helpers=1, bind=LOOPBACK) as rollouts:
        assert re.fullmatch(r"tcp://127\.0\.0\.1:\d+", rollouts.endpoint), rollouts.endpoint
        credentials = rollouts.helper_credentials
        assert all(len(key) == 40 for key in dataclasses.astuple(credentials))
        assert credentials.client_secret not in repr(credentials)
        with helper(rollouts) as process:
            collect_until(rollouts, lambda: "helper-1" in rollouts.last_played_by.values(), plans, num_steps, expected)
            assert rollouts.last_played_by == {0: "learner-rollout0.1", 1: "helper-1"}
            rollouts.close()  # tells the helper to go
            process.join(30)
            assert process.exitcode == 0
    messages = [r.getMessage() for r in caplog.records]
    assert "rollout helper helper-1 joined (1 connected)" in messages
    assert any(re.fullmatch(r"rollout \d+: helpers played 1 of 2 shares \(1 connected\)", m) for m in messages)


def test_only_the_services_client_key_gets_in(caplog):
    """A helper with another client key, and one speaking plaintext, never play; the rollout
    completes with the local process."""
    plans, num_steps = opponent_phase_plans(), 30
    caplog.set_level(logging.WARNING, logger=SERVICE_LOGGER)
    with RolloutService("simple_push_comm10", {}, procs=1, helpers=1, bind=LOOPBACK) as rollouts:
        public, secret = (key.decode("ascii") for key in zmq.curve_keypair())
        stranger = dataclasses.replace(rollouts.helper_credentials, client_public=public, client_secret=secret)
        with helper(rollouts, "stranger", stranger) as knocking, helper(rollouts, "plaintext", None) as speaking:
            deadline = time.monotonic() + 30
            while not any(f"unknown CURVE key {public}" in r.getMessage() for r in caplog.records):
                assert time.monotonic() < deadline, "the stranger never knocked"
                time.sleep(0.1)
            assert_same_trajectories(rollouts.collect(plans, 8, num_steps, SEEDS),
                                     played_in_shares(plans, 8, num_steps, shares=2))
            assert set(rollouts.last_played_by.values()) == {"learner-rollout0.1"}
            assert knocking.is_alive() and speaking.is_alive()  # refused, not broken
    # Logged once, though the stranger retries at every reconnect interval.
    assert sum(f"unknown CURVE key {public}" in r.getMessage() for r in caplog.records) == 1


@pytest.mark.parametrize("sig, helper_timeout_s, why", [
    # killed: it says nothing, so the learner waits out its silence timeout
    (signal.SIGKILL, 2, "it said nothing for 2 s while it owed share 1"),
    # stopped by its agent (`worker.agent` terminates a helper that gives way): it says so, and a
    # timeout far longer than the test shows that its Disconnect alone ends its share
    (signal.SIGTERM, 600, "it stopped: helper-1 stopped by SIGTERM"),
])
def test_a_helper_gone_while_it_owes_a_share_is_dropped_and_its_share_played_again(caplog, sig, helper_timeout_s,
                                                                                    why):
    plans, num_steps = opponent_phase_plans(), 30
    expected = played_in_shares(plans, 8, num_steps, shares=2)
    caplog.set_level(logging.DEBUG, logger=SERVICE_LOGGER)
    with RolloutService("simple_push_comm10", {}, procs=1, helpers=1, bind=LOOPBACK,
                        helper_timeout_s=helper_timeout_s) as rollouts:
        with helper(rollouts) as process:

            class SignalOnIssue(logging.Handler):
                sent = False

                def emit(self, record):
                    if not self.sent and record.msg.startswith("issued share") and record.args[-1] == "helper-1":
                        os.kill(process.pid, sig)
                        self.sent = True

            signaller = SignalOnIssue(logging.DEBUG)
            logging.getLogger(SERVICE_LOGGER).addHandler(signaller)
            try:
                collect_until(rollouts, lambda: signaller.sent, plans, num_steps, expected)
            finally:
                logging.getLogger(SERVICE_LOGGER).removeHandler(signaller)
            assert rollouts.last_played_by == {0: "learner-rollout0.1", 1: "learner-rollout0.1"}
            assert_same_trajectories(rollouts.collect(plans, 8, num_steps, SEEDS), expected)
            process.join(10)
            assert process.exitcode == (-signal.SIGKILL if sig == signal.SIGKILL else 0)
    messages = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert any(re.fullmatch(rf"dropped rollout helper helper-1: {why}; re-issuing share 1 of rollout \d+", m)
               for m in messages), messages


def test_a_helpers_error_drops_it_and_another_executor_plays_its_share(caplog):
    """A helper whose host fails it (here a peer holding the client key that answers its share with
    an Error: a real helper cannot be made to fail where a local process would not)."""
    plans, num_steps = opponent_phase_plans(), 30
    caplog.set_level(logging.WARNING, logger=SERVICE_LOGGER)
    received = []
    with RolloutService("simple_push_comm10", {}, procs=1, helpers=1, bind=LOOPBACK) as rollouts:
        context = zmq.Context()
        dealer = context.socket(zmq.DEALER)
        credentials = rollouts.helper_credentials
        dealer.curve_serverkey = credentials.server_public.encode()
        dealer.curve_publickey = credentials.client_public.encode()
        dealer.curve_secretkey = credentials.client_secret.encode()
        dealer.routing_id, dealer.rcvtimeo, dealer.linger = b"failing", 30_000, 0
        dealer.connect(rollouts.endpoint)

        def fail_once():
            dealer.send_multipart(encode(RolloutReady("failing")))
            received.append(decode(dealer.recv_multipart()))
            dealer.send_multipart(encode(Error("rollout_failed", "MemoryError")))
            received.append(decode(dealer.recv_multipart()))

        thread = threading.Thread(target=fail_once, daemon=True)
        thread.start()
        try:
            # The local process is still starting: the helper, admitted at once, takes share 1.
            assert_same_trajectories(rollouts.collect(plans, 8, num_steps, SEEDS),
                                     played_in_shares(plans, 8, num_steps, shares=2))
            thread.join(30)
        finally:
            dealer.close()
            context.term()
        assert rollouts.last_played_by == {0: "learner-rollout0.1", 1: "learner-rollout0.1"}
    assert isinstance(received[0], RolloutRequest) and received[0].share == 1
    assert received[1] == Disconnect("the learner dropped this helper")
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("dropped rollout helper failing: it failed: rollout_failed: MemoryError; re-issuing "
                            "share 1 of rollout 1") for m in messages), messages


def test_helpers_need_a_tcp_bind_which_may_be_every_interface():
    for bind in (None, "ipc:///tmp/pbrl-learner", "tcp://127.0.0.1"):
        with pytest.raises(ValueError, match=r"helpers connect from other hosts over tcp:// .*tcp://HOST:PORT"):
            RolloutService("simple_push", {}, procs=1, helpers=1, bind=bind)
    plans, num_steps = opponent_phase_plans(), 10
    with RolloutService("simple_push_comm10", {}, procs=1, helpers=1, bind="tcp://*:*") as rollouts:
        # The endpoint as bound; the local process, which cannot connect to 0.0.0.0, takes loopback.
        assert re.fullmatch(r"tcp://0\.0\.0\.0:\d+", rollouts.endpoint), rollouts.endpoint
        assert_same_trajectories(rollouts.collect(plans, 8, num_steps, SEEDS),
                                 played_in_shares(plans, 8, num_steps, shares=2))


# --- shares, seeds and the inbox, without processes -----------------------------------------------


def test_shares_split_every_block_evenly():
    env = envs.make_vec("simple_push", num_envs=1)
    one, two, three = ([model_for(env, "agent_0", i) for i in range(n)] for n in (1, 2, 3))
    blocks = {"agent_0": SeatPlan(two, trained=True), "adversary_0": SeatPlan(three, trained=False)}
    assert share_copies(blocks, 36, 2) == [18, 18]  # units of lcm(2, 3) = 6 copies
    assert share_copies(blocks, 30, 2) == [18, 12]
    assert share_copies(blocks, 6, 4) == [6]  # one unit: one share
    mixture = {"agent_0": SeatPlan(one, trained=True), "adversary_0": SeatPlan(three, trained=False, per_episode=True)}
    assert share_copies(mixture, 5, 2) == [3, 2]
    with pytest.raises(ValueError, match="equal blocks"):
        share_copies(blocks, 8, 2)


def test_share_zero_keeps_the_rollout_seeds_and_the_others_get_their_own():
    assert share_seeds(SEEDS, 0) == SEEDS
    derived = [share_seeds(SEEDS, k) for k in range(1, 4)]
    values = [s for seeds in [SEEDS, *derived] for s in dataclasses.astuple(seeds)]
    assert len(set(values)) == len(values)
    # Seeds that agree in their low 32 bits still give different streams.
    assert share_seeds(RolloutSeeds(1, 2, 3), 1) != share_seeds(RolloutSeeds(1 + 2**32, 2, 3), 1)


def test_trajectory_fields_on_the_wire_are_the_trajectory():
    assert set(STEP_DTYPES) | set(EPISODE_FIELDS) == {f.name for f in dataclasses.fields(Trajectory)}


def test_the_inbox_takes_each_batch_once_from_its_share_at_its_version():
    plans, num_steps = opponent_phase_plans(), 10
    copies = share_copies(plans, 8, 2)
    collector = InProcessCollector("simple_push_comm10", {})
    shares = [collector.collect(plans, n, num_steps, share_seeds(SEEDS, k)) for k, n in enumerate(copies)]
    sequences = {"w0": 0, "w1": 0}

    def batch(share, index, worker=None, version=None, rollout_id=1, sequence=None):
        worker = worker or f"w{share}"
        policy_id, plan_version = plans["adversary_0"].versions[index]
        if sequence is None:
            sequence = sequences[worker]
            sequences[worker] += 1
        traj = shares[share][("adversary_0", index)]
        # Through the real codec, as the learner receives it: read-only views of the frames.
        return decode([bytes(f) for f in encode(TrajectoryBatch(
            policy_id, plan_version if version is None else version, worker, sequence, rollout_id, share, "adversary_0",
            traj.num_samples, trajectory_arrays(traj)))])

    inbox = TrajectoryInbox()
    inbox.begin(1, plans, copies, num_steps)
    inbox.sent(0, "w0")
    inbox.sent(1, "w1")
    assert inbox.accept(batch(0, 0)) is None
    assert "duplicate: sequence 0 of w0" in inbox.accept(batch(0, 0, sequence=0))
    assert "already sent opponent_0" in inbox.accept(batch(0, 0))
    assert "stale: opponent_1 version 4 acted, version 5" in inbox.accept(batch(0, 1, version=4))
    assert "stale: it is of rollout 0" in inbox.accept(batch(0, 1, rollout_id=0))
    assert "not w1's" in inbox.accept(batch(0, 1, worker="w1"))
    assert not inbox.share_done(0)
    assert inbox.accept(batch(0, 1)) is None
    assert inbox.share_done(0) and not inbox.done()

    inbox.sent(1, "w1")  # re-issued, as after a restart: what came before no longer counts
    assert inbox.accept(batch(1, 0)) is None
    inbox.sent(1, "w1b")
    assert inbox.accept(batch(1, 0, worker="w1b", sequence=0)) is None
    assert inbox.accept(batch(1, 1, worker="w1b", sequence=1)) is None
    assert inbox.done()
    assert_same_trajectories(inbox.trajectories(), played_in_shares(plans, 8, num_steps, shares=2))


def test_the_inbox_refuses_malformed_batches():
    plans, num_steps = opponent_phase_plans(), 30  # episodes of 25 steps end in it
    traj = InProcessCollector("simple_push_comm10", {}).collect(plans, 8, num_steps, SEEDS)[("adversary_0", 0)]
    inbox = TrajectoryInbox()
    inbox.begin(1, plans, [8], num_steps)
    inbox.sent(0, "w0")
    arrays = trajectory_arrays(traj)
    for sequence, (broken, words) in enumerate([
        ({k: v for k, v in arrays.items() if k != "rewards"}, "arrays"),
        (arrays | {"rewards": arrays["rewards"][:, :2]}, "rewards: expected float32 of shape (30, 4, ...)"),
        (arrays | {"actions": arrays["actions"].astype(np.int32)}, "actions: expected int64"),
        (arrays | {"episode_lengths": arrays["episode_lengths"][:1]}, "episode_lengths"),
    ]):
        with pytest.raises(RolloutError, match="malformed batch for opponent_0") as info:
            inbox.accept(TrajectoryBatch("opponent_0", 3, "w0", sequence, 1, 0, "adversary_0", 40, broken))
        assert words in str(info.value)
    with pytest.raises(RolloutError, match="trains in no seat"):
        inbox.accept(TrajectoryBatch("protagonist", 4, "w0", 10, 1, 0, "agent_0", 80, arrays))


# --- `worker join --rollout-procs` ----------------------------------------------------------------


def test_worker_join_takes_rollout_procs_from_the_flag_or_the_environment(monkeypatch):
    assert build_parser().parse_args(["join", "--rollout-procs", "2"]).rollout_procs == 2
    assert build_parser().parse_args(["join"]).rollout_procs is None
    monkeypatch.setenv("PBRL_ROLLOUT_PROCS", "3")
    assert build_parser().parse_args(["join"]).rollout_procs == 3
    with pytest.raises(SystemExit) as info:
        worker_main(["join", "--host", "127.0.0.1:1", "--insecure", "--rollout-procs", "-1"])
    assert info.value.code == 2


def test_a_service_job_with_one_rollout_process_learns_what_train_local_learns(tmp_path):
    """A real coordinator and `worker join --rollout-procs 1`: the job's metrics in the database
    are the in-process run's, bit for bit (one core, so that both learn with one torch thread)."""
    host = f"127.0.0.1:{free_port()}"
    one_core = {next(iter(os.sched_getaffinity(0)))}
    insecure = {**os.environ, "PBRL_INSECURE": "1"}
    logs = tmp_path / "logs"
    logs.mkdir()
    procs = [
        subprocess.Popen([str(BIN / "coordinator"), "serve", "--db", str(tmp_path / "pbrl.db"), "--store",
                          str(tmp_path / "store"), "--bind", f"tcp://{host}", "--insecure"],
                         stdout=open(logs / "coordinator.log", "w"), stderr=subprocess.STDOUT),
        subprocess.Popen([str(BIN / "worker"), "join", "--host", host, "--procs", "1", "--max-tasks", "1",
                          "--rollout-procs", "1", "--cache", str(tmp_path / "cache"), "--insecure"],
                         stdout=open(logs / "worker.log", "w"), stderr=subprocess.STDOUT,
                         preexec_fn=lambda: os.sched_setaffinity(0, one_core)),
    ]
    try:
        sets = set_flags(TINY_PUSH)
        submitted = subprocess.run([str(BIN / "pbrl"), "submit", "selfplay", "--host", host, "--env",
                                    "simple_push_comm10", "--timesteps", "600", "--seed", "3", *sets],
                                   capture_output=True, text=True, timeout=120, env=insecure)
        assert submitted.returncode == 0, submitted.stderr
        job_id = submitted.stdout.strip().splitlines()[-1]
        waited = subprocess.run([str(BIN / "pbrl"), "wait", job_id, "--host", host, "--timeout", "240"],
                                capture_output=True, text=True, timeout=300, env=insecure)
        worker_log = (logs / "worker.log").read_text()
        assert waited.returncode == 0, waited.stdout + waited.stderr + worker_log[-3000:]
    finally:
        for proc in reversed(procs):
            proc.terminate()
            proc.wait(timeout=30)
    assert "started rollout process task1-rollout0.1" in worker_log

    columns = ("iteration", "timesteps", "episode_return_mean", "pg_loss", "v_loss", "entropy", "approx_kl")
    with sqlite3.connect(tmp_path / "pbrl.db") as con:
        served = con.execute(f"SELECT {', '.join(columns)} FROM metrics WHERE job_id = ? "
                             "ORDER BY policy_id, iteration", (int(job_id),)).fetchall()
    local = []
    train_local("selfplay", "simple_push_comm10", 600, seed=3, overrides=TINY_PUSH, out_dir=tmp_path / "local",
                progress=False, on_record=local.append)
    expected = [tuple(r[c] for c in columns) for r in sorted(local, key=lambda r: (r["policy_id"], r["iteration"]))]
    assert served == expected
