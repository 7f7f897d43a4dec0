"""The coordinator's side of spread jobs, driven through `Coordinator.handle` on a real SQLite file: a
learner task per policy, one claimed per heartbeat, versions answered or pending, the refusals, the
learner's own resume point, and the pruning that keeps the checkpoint cadence (coordinator.phases).
The same protocol over real sockets and processes: tests/integration/test_spread.py."""

from sqlalchemy import select

from coordinator.models import Checkpoint, Task
from contract.protocol import (Ack, CheckpointUpload, ErrorCode, MetricsReport, VersionPending, VersionReady,
                               VersionRequest)
from coordinator.phases import FORGET_AFTER_S
from handling import TIMEOUT_S, meta, ok, record, refused
from test_server import PUSH, heartbeat, join, submit
from contract.store import sha256_hex

PBRL2 = dict(kind="pbrl", env="simple_push", game=PUSH, timesteps=15000, opponents=2, side="agent_0",
             checkpoint_every=10000, placement="spread")
"""three iterations of 5000 steps; the cadence keeps 10000 and the last, 15000"""


def claim_all(coord, worker_id="w1", procs=3, new_job=True) -> dict[str, object]:
    """A PBRL-2 spread job's learner tasks (of a `new_job`, else those queued), claimed one per
    heartbeat; role -> TaskAssigned."""
    if new_job:
        submit(coord, **PBRL2)
    join(coord, worker_id, procs)
    held, claimed = [], {}
    for _ in range(procs):
        for task in heartbeat(coord, worker_id, held).tasks:
            held.append((task.task_id, task.lease_epoch))
            claimed[task.spec.learner] = task
    return claimed


def publish(coord, task, role, version, keep=False, ret=0.25):
    blob = f"{task.task_id}-{role}-{version}-{task.lease_epoch}".encode()
    if version:
        ok(coord.handle(MetricsReport(task.task_id, task.lease_epoch, [record(role, version, 5000 * version)])))
    return ok(coord.handle(CheckpointUpload(task.task_id, task.lease_epoch, sha256_hex(blob),
                                            meta(role, 5000 * version, version, keep=keep, episode_return_mean=ret),
                                            blob)), Ack)


def ask(coord, task, role, version):
    return coord.handle(VersionRequest(task.task_id, task.lease_epoch, role, version))


def versions(coord):
    with coord.sessions() as session:
        return sorted((c.policy_id.split(":")[1], c.iteration) for c in session.scalars(select(Checkpoint)))


def test_a_spread_job_has_a_learner_task_per_policy_claimed_one_per_heartbeat(coord):
    job = submit(coord, **PBRL2)
    with coord.sessions() as session:
        tasks = [(t.policy_id, t.spec["learner"]) for t in session.scalars(select(Task).order_by(Task.id))]
    assert tasks == [(f"{job}:{role}", role) for role in ("protagonist", "opponent_0", "opponent_1")]
    join(coord, "w1", procs=3)
    (first,) = heartbeat(coord, "w1").tasks  # three free procs, one learner
    (second,) = heartbeat(coord, "w1", [(first.task_id, 1)]).tasks
    assert (first.spec.learner, second.spec.learner) == ("protagonist", "opponent_0")
    assert first.spec.resume is None


def test_one_task_placement_keeps_one_task_for_the_whole_procedure(coord):
    submit(coord, **{**PBRL2, "placement": "one"})
    with coord.sessions() as session:
        ((policy_id, spec),) = [(t.policy_id, t.spec) for t in session.scalars(select(Task))]
    assert policy_id is None and spec["learner"] is None


def test_a_version_is_answered_once_recorded_and_pending_before(coord):
    learners = claim_all(coord)
    opponent, protagonist = learners["opponent_0"], learners["protagonist"]
    pending = ok(ask(coord, opponent, "protagonist", 0), VersionPending)
    assert "none published yet" in pending.waiting and f"task {protagonist.task_id}" in pending.waiting
    publish(coord, protagonist, "protagonist", 0)
    ready = ok(ask(coord, opponent, "protagonist", 0), VersionReady)
    assert (ready.iteration, ready.episode_return_mean) == (0, 0.25)
    # the protagonist waits for every opponent's version 1
    publish(coord, opponent, "opponent_0", 1, ret=-1.5)
    assert ok(ask(coord, protagonist, "opponent_0", 1), VersionReady).episode_return_mean == -1.5
    ok(ask(coord, protagonist, "opponent_1", 1), VersionPending)


def test_requests_for_versions_that_never_come_cost_nothing_once_answered(coord, clock):
    """1,000 requests for new versions, each answered VersionPending: what the coordinator keeps of
    them is forgotten once nobody has asked for them for FORGET_AFTER_S (a waiting learner asks again
    within VERSION_WAIT_S, and keeps its wait's start)."""
    learners = claim_all(coord)
    opponent = learners["opponent_0"]
    for version in range(1, 1001):
        ok(ask(coord, opponent, "protagonist", version), VersionPending)
    phases = coord.results.phases
    assert len(phases._waiting_since) == len(phases._asked_at) == 1000
    clock.now += FORGET_AFTER_S / 2
    ok(ask(coord, opponent, "protagonist", 5), VersionPending)  # still waited for
    clock.now += FORGET_AFTER_S / 2 + 1
    ok(ask(coord, opponent, "protagonist", 5), VersionPending)
    assert set(phases._waiting_since) == set(phases._asked_at) == {(f"{opponent.job_id}:protagonist", 5)}
    assert f"waited {FORGET_AFTER_S + 1:.0f} s" in ok(ask(coord, opponent, "protagonist", 5), VersionPending).waiting


def test_only_a_spread_jobs_learners_ask_and_only_for_their_own_jobs_policies(coord):
    submit(coord, **{**PBRL2, "placement": "one"})
    join(coord, "w0", 1)
    (whole,) = heartbeat(coord, "w0").tasks
    refused(ask(coord, whole, "protagonist", 0), ErrorCode.BAD_VERSION_REQUEST)
    learners = claim_all(coord)
    opponent = learners["opponent_0"]
    refused(ask(coord, opponent, "opponent_0", 0), ErrorCode.BAD_VERSION_REQUEST)  # its own policy
    refused(ask(coord, opponent, "opponent_9", 0), ErrorCode.BAD_VERSION_REQUEST)
    refused(coord.handle(VersionRequest(opponent.task_id, opponent.lease_epoch + 1, "protagonist", 0)),
            ErrorCode.STALE_LEASE)


def test_superseded_versions_are_pruned_and_the_cadence_kept(coord):
    learners = claim_all(coord)
    for role, task in learners.items():
        publish(coord, task, role, 0)
    for version in (1, 2, 3):
        for role in ("opponent_0", "opponent_1", "protagonist"):
            publish(coord, learners[role], role, version, keep=version in (2, 3))
    # 10000 (version 2) and 15000 (version 3) are kept, every other version pruned with its blob
    assert versions(coord) == [(role, v) for role in ("opponent_0", "opponent_1", "protagonist") for v in (2, 3)]
    assert len(list((coord.store.root).glob("??/*"))) == 6


def test_a_version_still_needed_is_not_pruned(coord):
    learners = claim_all(coord)
    for role, task in learners.items():
        publish(coord, task, role, 0)
    publish(coord, learners["opponent_0"], "opponent_0", 1)
    publish(coord, learners["opponent_1"], "opponent_1", 1)
    # the protagonist has not published version 1: its version 0 may still be asked for (by an opponent
    # resumed at version 0), and the opponents' versions 1 are what its next step plays
    assert versions(coord) == [("opponent_0", 0), ("opponent_0", 1), ("opponent_1", 0), ("opponent_1", 1),
                               ("protagonist", 0)]
    publish(coord, learners["protagonist"], "protagonist", 1)
    assert versions(coord) == [("opponent_0", 1), ("opponent_1", 1), ("protagonist", 1)]


def test_a_lost_learner_resumes_from_its_own_newest_version(coord, clock):
    learners = claim_all(coord)
    for role, task in learners.items():
        publish(coord, task, role, 0)
    publish(coord, learners["opponent_1"], "opponent_1", 1)
    lost = learners["opponent_1"]
    # w1 falls silent: its three leases expire, and each learner resumes from its own policy's newest version
    clock.now += TIMEOUT_S + 1
    assert sorted(coord.reap()) == sorted(t.task_id for t in learners.values())
    again = claim_all(coord, "w2", new_job=False)
    assert again["opponent_1"].lease_epoch == 2
    sha = sha256_hex(f"{lost.task_id}-opponent_1-1-1".encode())
    assert again["opponent_1"].spec.resume == {"opponent_1": sha}
    assert again["opponent_0"].spec.resume == {"opponent_0": sha256_hex(f"{learners['opponent_0'].task_id}"
                                                                          f"-opponent_0-0-1".encode())}


def test_a_held_request_is_answered_when_its_version_is_recorded_or_after_its_wait(coord, monkeypatch):
    learners = claim_all(coord)
    sent = []
    coord.phases.send = lambda reply_to, reply: sent.append((reply_to, reply))
    opponent, protagonist = learners["opponent_0"], learners["protagonist"]
    request = VersionRequest(opponent.task_id, opponent.lease_epoch, "protagonist", 0)
    assert coord.phases.version_request(request, [b"opponent-0"]) is None and len(coord.phases) == 1
    publish(coord, protagonist, "protagonist", 0)
    ((reply_to, ready),) = sent
    assert reply_to == [b"opponent-0"] and isinstance(ready, VersionReady) and len(coord.phases) == 0
    # held past its wait: VersionPending, saying what holds the version up
    monkeypatch.setattr("coordinator.phases.VERSION_WAIT_S", 0.0)
    assert coord.phases.version_request(VersionRequest(opponent.task_id, opponent.lease_epoch, "opponent_1", 1),
                                        [b"opponent-0"]) is None
    coord.phases.expire()
    pending = sent[-1][1]
    assert isinstance(pending, VersionPending) and "task 3, runs on worker w1" in pending.waiting
    assert len(coord.phases) == 0
    # a peer holds at most MAX_PARKED_PER_PEER: beyond, it is answered at once
    monkeypatch.setattr("coordinator.phases.MAX_PARKED_PER_PEER", 1)
    assert coord.phases.version_request(VersionRequest(opponent.task_id, opponent.lease_epoch, "protagonist", 1),
                                        [b"p"]) is None
    assert isinstance(coord.phases.version_request(
        VersionRequest(opponent.task_id, opponent.lease_epoch, "protagonist", 1), [b"p"]), VersionPending)
