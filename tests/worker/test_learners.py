"""A spread job's learners, driven in one process: each policy trained by a `Learner` of its own,
the versions passed between them as checkpoint blobs, writes the metrics of the whole procedure bit
for bit (the contract of `placement = "spread"`; the service's own test is
tests/integration/test_spread.py)."""

import pytest

from contract.jobs import policy_slots
from helpers import run_records
from worker.procedures import TrainingError, make_learner, make_procedure, make_run
from worker.training import train_local
from worker_helpers import TINY_PUSH, without_timing


def in_order(rows: list[dict]) -> list[dict]:
    """`rows` without their wall times, by policy and iteration: the learners write in any order."""
    return sorted(without_timing(rows), key=lambda r: (r["policy_id"], r["iteration"]))


def train_learners(kind: str, timesteps: int, **settings) -> tuple[list[dict], dict]:
    """Every policy of the run trained by its own `Learner`, each stepping as soon as the versions it
    plays are published, as the coordinator's barrier lets them; (every record, the checkpoints'
    metadata of the final versions)."""
    run = make_run(kind, "simple_push", timesteps, overrides=TINY_PUSH, **settings)
    published: dict[tuple[str, int], tuple[bytes, float | None]] = {}

    def versions(policy_id: str, iteration: int):
        return published[(policy_id, iteration)]

    spec = run.env_spec
    roles = policy_slots(kind, spec.agents, spec.symmetric, spec.resolve_side(run.side) if run.side else None,
                         run.opponents)
    learners = [make_learner(run, policy_id, versions) for policy_id, _ in roles]
    for learner in learners:
        (policy,) = learner.policies
        published[(policy.policy_id, 0)] = (learner.checkpoint(policy), None)
    rows = []
    while not all(learner.done() for learner in learners):
        ready = [learner for learner in learners if not learner.done()
                 and all(need in published for need in learner.needs())]
        assert ready, "no learner can step: the phases deadlock"
        for learner in ready:
            (record,) = learner.iterate()
            rows.append(record)
            (policy,) = learner.policies
            published[(policy.policy_id, policy.iteration)] = (learner.checkpoint(policy),
                                                               record["episode_return_mean"])
    return rows, {learner.policies[0].policy_id: learner.policies[0] for learner in learners}


@pytest.mark.parametrize("kind, settings", [
    ("pbrl", {"opponents": 3, "side": "defender"}),
    ("selfplay", {}),
])
def test_learners_write_the_metrics_of_the_whole_procedure(tmp_path, kind, settings):
    timesteps = 3 * TINY_PUSH["batch_size"]
    whole = run_records(train_local_dir(tmp_path, kind, timesteps, settings))
    spread, policies = train_learners(kind, timesteps, seed=3, **settings)
    assert len(spread) == len(whole) == (4 if kind == "pbrl" else 2) * 3
    assert in_order(spread) == in_order(whole)
    if kind == "pbrl":
        # The protagonist's opponent return (its attackers' threshold) is its population's mean.
        procedure = make_procedure(make_run(kind, "simple_push", timesteps, overrides=TINY_PUSH, seed=3, **settings))
        while not procedure.done():
            procedure.iterate()
        assert policies["protagonist"].opponent_return_mean == procedure.policies[0].opponent_return_mean


def train_local_dir(tmp_path, kind, timesteps, settings):
    out = tmp_path / "whole"
    train_local(kind, "simple_push", timesteps, seed=3, overrides=TINY_PUSH, out_dir=out, progress=False, **settings)
    return out


def test_a_learner_needs_the_versions_of_its_phase():
    run = make_run("pbrl", "simple_push", 400, overrides=TINY_PUSH, opponents=2, side="defender")
    protagonist = make_learner(run, "protagonist", lambda *_: None)
    opponent = make_learner(run, "opponent_1", lambda *_: None)
    assert opponent.needs() == [("protagonist", 0)]
    assert protagonist.needs() == [("opponent_0", 1), ("opponent_1", 1)]
    seat = make_learner(make_run("selfplay", "simple_push", 400, overrides=TINY_PUSH), "agent_0", lambda *_: None)
    assert seat.needs() == [("adversary_0", 0)]


def test_a_run_of_one_policy_has_no_learners():
    with pytest.raises(TrainingError, match="runs as one task"):
        make_learner(make_run("selfplay", "laser_tag", 20000), "shared", lambda *_: None)
    with pytest.raises(TrainingError, match="no policy 'opponent_5'"):
        make_learner(make_run("pbrl", "simple_push", 400, overrides=TINY_PUSH, opponents=2, side="defender"),
                     "opponent_5", lambda *_: None)
