"""The worker's side of the protocol, unit-tested against a scripted fake coordinator (a ROUTER on
loopback in this file): registration, heartbeats, re-registration, reconnect with backoff, and task
processes that report under their lease. The real coordinator is tested with real workers in
tests/integration."""

import threading
import time

import pytest
import torch
import zmq

from contract import protocol
from contract.protocol import (
    Ack, CheckpointData, CheckpointRequest, CheckpointUpload, Disconnect, Error, ErrorCode, Heartbeat, HeartbeatReply,
    MetricsReport, OfferTaken, PolicyResult, Ready, Registered, RolloutAssigned, RolloutOffer, TaskAssigned, TaskDone,
    TaskFailed, TrainTask,
)
from contract.store import BlobCache, sha256_hex
import envs
from policies import ActorCritic, PPOConfig, PPOLearner, save_checkpoint
from worker.agent import Agent, WorkerConfig
from worker.cli import parse_host, route_address
from worker.lease import Backoff

INTERVAL_S = 0.05  # the fake's heartbeat interval: a missed reply is noticed after 3 of them
TINY_PUSH = {"batch_size": 200, "minibatch_size": 100, "num_envs": 8, "num_epochs": 1, "hidden_sizes": [16]}


class FakeCoordinator:
    """Answers Ready and Heartbeat like the coordinator; `on(type, fn)` scripts other answers."""

    def __init__(self):
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.ROUTER)
        self.socket.linger = 0
        port = self.socket.bind_to_random_port("tcp://127.0.0.1")
        self.endpoint = f"tcp://127.0.0.1:{port}"
        self.received: list[tuple[bytes, float, object]] = []  # (identity, time, message)
        self.silent_until = 0.0
        self.tasks_to_assign: list[TaskAssigned] = []
        self.stale: list[tuple[int, int]] = []
        self.rollouts_to_assign: list[RolloutAssigned] = []
        self.stale_rollouts: list[tuple[int, int]] = []
        self.handlers = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def on(self, kind, fn):
        self.handlers[kind] = fn

    def messages(self, kind=None):
        return [m for _, _, m in self.received if kind is None or isinstance(m, kind)]

    def wait_for(self, predicate, timeout_s=60.0):
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, f"timed out; received {[type(m).__name__ for m in self.messages()]}"
            time.sleep(0.01)

    def _answer(self, msg):
        if type(msg) in self.handlers:
            return self.handlers[type(msg)](msg)
        if isinstance(msg, Ready):
            return Registered(heartbeat_interval_s=INTERVAL_S, heartbeat_timeout_s=1.0, lease_s=1.0)
        if isinstance(msg, Heartbeat):
            tasks, self.tasks_to_assign = self.tasks_to_assign, []
            stale, self.stale = self.stale, []
            rollouts, self.rollouts_to_assign = self.rollouts_to_assign, []
            stale_rollouts, self.stale_rollouts = self.stale_rollouts, []
            return HeartbeatReply(stale, tasks, rollouts, stale_rollouts)
        if isinstance(msg, Disconnect):
            return None
        if isinstance(msg, RolloutOffer):
            return OfferTaken(0)
        return Ack("leased")

    def _serve(self):
        while not self._stop.is_set():
            if not self.socket.poll(10):
                continue
            identity, *frames = self.socket.recv_multipart()
            msg = protocol.decode(frames)
            self.received.append((identity, time.monotonic(), msg))
            if time.monotonic() < self.silent_until:
                continue
            reply = self._answer(msg)
            if reply is not None:
                self.socket.send_multipart([identity, *protocol.encode(reply)])

    def close(self):
        self._stop.set()
        self._thread.join()
        self.socket.close()
        self.context.term()


@pytest.fixture
def fake():
    coordinator = FakeCoordinator()
    yield coordinator
    coordinator.close()


def start_agent(fake, tmp_path, **overrides):
    config = WorkerConfig(endpoint=fake.endpoint, worker_id="test-worker", procs=2, cores=2,
                          cache_dir=tmp_path / "cache", reconnect_initial_s=0.05, reconnect_max_s=0.2,
                          **overrides)
    agent = Agent(config)
    thread = threading.Thread(target=agent.run, daemon=True)
    thread.start()
    return agent, thread


def stop(agent, thread):
    agent.request_stop()
    thread.join(30)
    assert not thread.is_alive()


def test_backoff_doubles_up_to_its_maximum_and_resets():
    backoff = Backoff(1.0, 32.0)
    assert [backoff.next() for _ in range(8)] == [1, 2, 4, 8, 16, 32, 32, 32]
    backoff.reset()
    assert backoff.next() == 1


@pytest.mark.parametrize("host, endpoint", [("coord", "tcp://coord:5555"), ("coord:6000", "tcp://coord:6000"),
                                            ("tcp://10.0.0.1:7", "tcp://10.0.0.1:7"), ("[::1]", "tcp://[::1]:5555")])
def test_host_forms(host, endpoint):
    assert parse_host(host) == endpoint


def test_the_data_host_is_this_hosts_address_on_the_route_to_the_coordinator():
    assert route_address("tcp://127.0.0.1:5555") == "127.0.0.1"
    with pytest.raises(ValueError, match="--data-host"):
        route_address("tcp://no-such-host.invalid:5555")


def test_registers_then_heartbeats_and_says_goodbye(fake, tmp_path):
    agent, thread = start_agent(fake, tmp_path)
    fake.wait_for(lambda: len(fake.messages(Heartbeat)) >= 3)
    stop(agent, thread)
    first = fake.messages()[0]
    assert first == Ready("test-worker", first.hostname, 2, "cpu", 2)
    assert all(hb == Heartbeat("test-worker", []) for hb in fake.messages(Heartbeat))
    gaps = [b - a for (_, a, m), (_, b, n) in zip(fake.received, fake.received[1:])
            if isinstance(m, Heartbeat) and isinstance(n, Heartbeat)]
    assert min(gaps) >= INTERVAL_S * 0.8  # the coordinator's interval, not the default
    fake.wait_for(lambda: fake.messages(Disconnect), timeout_s=5)
    assert isinstance(fake.messages()[-1], Disconnect)


def test_registers_again_when_the_coordinator_forgot_it(fake, tmp_path):
    heartbeats = []

    def forget_once(msg):
        heartbeats.append(msg)
        if len(heartbeats) == 1:
            return Error(ErrorCode.UNKNOWN_WORKER, "no worker test-worker")
        return HeartbeatReply([], [], [], [])

    fake.on(Heartbeat, forget_once)
    agent, thread = start_agent(fake, tmp_path)
    fake.wait_for(lambda: len(fake.messages(Ready)) >= 2 and len(fake.messages(Heartbeat)) >= 2)
    stop(agent, thread)
    kinds = [type(m) for m in fake.messages()]
    assert kinds[:4] == [Ready, Heartbeat, Ready, Heartbeat]


def test_reconnects_with_backoff_when_the_coordinator_is_silent(fake, tmp_path):
    agent, thread = start_agent(fake, tmp_path)
    fake.wait_for(lambda: len(fake.messages(Heartbeat)) >= 1)
    fake.silent_until = time.monotonic() + 1.5
    fake.wait_for(lambda: time.monotonic() > fake.silent_until + 0.5)
    stop(agent, thread)
    identities = []
    for identity, _, _ in fake.received:
        if identity not in identities:
            identities.append(identity)
    # Each reconnect is a new socket (a late reply cannot answer a later request) and starts with Ready.
    assert len(identities) >= 3
    first_of = {identity: next(m for i, _, m in fake.received if i == identity) for identity in identities}
    assert all(isinstance(m, Ready) for m in first_of.values())
    # Attempts while silent: a reply timeout (3 intervals) plus a backoff of 0.05, 0.1, 0.2, 0.2 s...
    silent = [t for _, t, m in fake.received if isinstance(m, Ready) and t < fake.silent_until][1:]
    gaps = [b - a for a, b in zip(silent, silent[1:])]
    assert gaps and all(3 * INTERVAL_S + 0.04 < gap < 3 * INTERVAL_S + 0.2 + 0.3 for gap in gaps)
    assert gaps[-1] > gaps[0]
    # Back to normal afterwards.
    assert isinstance(fake.messages()[-2], Heartbeat)


def victim_blob() -> bytes:
    env = envs.make_vec("simple_push", num_envs=1)
    torch.manual_seed(0)
    model = ActorCritic.from_spaces(env.observation_space("adversary_0"), env.action_space("adversary_0"), (16,))
    learner = PPOLearner(model, PPOConfig(**{**TINY_PUSH, "hidden_sizes": (16,)}), seed=0)
    return save_checkpoint(learner, {"env": "simple_push", "agent": "adversary_0", "timesteps": 0,
                                     "final_opponent_return": -1.0})


def test_runs_an_attack_task_and_reports_under_its_lease(fake, tmp_path):
    victim = victim_blob()
    victim_sha = sha256_hex(victim)
    # A corrupt copy in the cache is detected by its hash and fetched again.
    cache = BlobCache(tmp_path / "cache")
    cache.put(victim)
    cache.path(victim_sha).write_bytes(victim[:-10])
    fake.on(CheckpointRequest, lambda msg: CheckpointData(msg.sha256, victim))
    spec = TrainTask(procedure="attack", env="simple_push", env_options={}, timesteps=600, seed=1, preset="fast",
                     overrides=TINY_PUSH, opponents=None, side="agent_0", checkpoint_every=400,
                     victim_sha256=victim_sha)
    fake.tasks_to_assign = [TaskAssigned(task_id=7, lease_epoch=3, job_id=2, kind="train", spec=spec)]
    agent, thread = start_agent(fake, tmp_path, max_tasks=1)
    thread.join(90)
    assert not thread.is_alive() and agent.tasks_ended == 1

    assert [m.sha256 for m in fake.messages(CheckpointRequest)] == [victim_sha]
    metrics = fake.messages(MetricsReport)
    assert [r.timesteps for m in metrics for r in m.records] == [200, 400, 600]
    uploads = fake.messages(CheckpointUpload)
    assert [u.metadata.timesteps for u in uploads] == [400, 600]  # the interval, and the end
    assert all(sha256_hex(u.blob) == u.sha256 for u in uploads)
    (done,) = fake.messages(TaskDone)
    assert not fake.messages(TaskFailed)
    assert all((m.task_id, m.lease_epoch) == (7, 3) for m in [*metrics, *uploads, done])
    assert done.result.timesteps == 600
    assert done.result.policies == {"adversary": PolicyResult("agent_0", 600, uploads[-1].sha256)}
    # The coordinator computes timesteps-to-exploit from the stored curve; the worker never sends it.
    assert done.result.threshold == -1.0
    # Heartbeats carried the lease while the task ran.
    assert any(hb.leases == [(7, 3)] for hb in fake.messages(Heartbeat))


def test_a_stale_lease_stops_the_task_at_once(fake, tmp_path):
    def stale_after_first_report(msg):
        return Error(ErrorCode.STALE_LEASE, "task 8 is leased to another worker")

    fake.on(MetricsReport, stale_after_first_report)
    spec = TrainTask(procedure="selfplay", env="simple_push", env_options={}, timesteps=200 * 1000, seed=0,
                     preset="fast", overrides=TINY_PUSH, opponents=None, side=None, checkpoint_every=None)
    fake.tasks_to_assign = [TaskAssigned(task_id=8, lease_epoch=1, job_id=3, kind="train", spec=spec)]
    agent, thread = start_agent(fake, tmp_path, max_tasks=1)
    thread.join(90)
    assert not thread.is_alive() and agent.tasks_ended == 1
    assert len(fake.messages(MetricsReport)) == 1
    assert not fake.messages(CheckpointUpload) and not fake.messages(TaskDone) and not fake.messages(TaskFailed)


def test_runs_a_rollout_helper_for_a_learner_until_the_coordinator_calls_it_stale(fake, tmp_path):
    from worker.rollout import RolloutSeeds, SeatPlan
    from worker.rollout_service import RolloutService

    env = envs.make_vec("simple_push_comm10", num_envs=1)
    models = {agent: ActorCritic.from_spaces(env.observation_space(agent), env.action_space(agent), (16,))
              for agent in env.possible_agents}
    plans = {agent: SeatPlan([model], trained=True, versions=[(agent, 1)]) for agent, model in models.items()}
    seeds = RolloutSeeds(1, 2, 3)
    with RolloutService("simple_push_comm10", {}, procs=1, helpers=1, bind="tcp://127.0.0.1:*") as learner:
        keys = learner.helper_credentials
        fake.rollouts_to_assign = [RolloutAssigned(task_id=7, lease_epoch=2, endpoint=learner.endpoint,
                                                   server_key=keys.server_public, client_public=keys.client_public,
                                                   client_secret=keys.client_secret)]
        agent, thread = start_agent(fake, tmp_path)
        fake.wait_for(lambda: any(hb.rollouts == [(7, 2)] for hb in fake.messages(Heartbeat)))
        deadline = time.monotonic() + 60
        while "test-worker-helper1" not in learner.last_played_by.values():  # once the helper has joined
            assert time.monotonic() < deadline, learner.last_played_by
            learner.collect(plans, 8, 30, seeds)
        fake.stale_rollouts = [(7, 2)]
        count = len(fake.messages(Heartbeat))
        fake.wait_for(lambda: len(fake.messages(Heartbeat)) > count + 1 and fake.messages(Heartbeat)[-1].rollouts == [])
        learner.collect(plans, 8, 30, seeds)  # the stopped helper said so: its share is played here
        assert set(learner.last_played_by.values()) == {"learner-rollout0.1"}
        stop(agent, thread)
