"""Job spec validation and experiment expansion (`coordinator.jobs`): pure, with a fake lookup."""

import pytest

from coordinator import jobs

PUSH = {"agents": ["adversary_0", "agent_0"], "symmetric": False}
LASER = {"agents": ["player_0", "player_1"], "symmetric": True}


class FakeLookup:
    """Job 1: a succeeded pbrl job; 2: a running selfplay; 3: a failed pbrl; checkpoint "a"*64 of 1:protagonist."""

    known_jobs = {1: jobs.JobInfo("pbrl", "succeeded", ("protagonist", "opponent_0")),
            2: jobs.JobInfo("selfplay", "running", ("adversary_0", "agent_0")),
            3: jobs.JobInfo("pbrl", "failed", ("protagonist", "opponent_0"))}
    policies = {"1:protagonist": jobs.PolicyInfo(1, "agent_0", "simple_push"),
                "2:agent_0": jobs.PolicyInfo(2, "agent_0", "simple_push"),
                "2:adversary_0": jobs.PolicyInfo(2, "adversary_0", "simple_push")}

    def job(self, job_id):
        return self.known_jobs.get(job_id)

    def policy(self, policy_id):
        return self.policies.get(policy_id)

    def checkpoint_policy(self, sha256):
        return "1:protagonist" if sha256 == "a" * 64 else None


def validate(**spec):
    return jobs.validate_spec({"env": "simple_push", "game": PUSH, **spec}, FakeLookup())


def fields_of(errors):
    return {error.split(":", 1)[0] for error in errors}


def test_a_valid_pbrl_spec_is_normalized_with_defaults():
    spec, errors = validate(kind="pbrl", timesteps=5000, opponents=2, side="agent_0")
    assert errors == []
    assert spec["seed"] == 0 and spec["preset"] == "paper" and spec["overrides"] == {} and spec["env_options"] == {}
    assert jobs.job_policies(spec) == [("protagonist", "agent_0"), ("opponent_0", "adversary_0"),
                                       ("opponent_1", "adversary_0")]


@pytest.mark.parametrize("spec, field", [
    (dict(kind="selfplay", timesteps=0), "timesteps"),
    (dict(kind="selfplay", timesteps=-5), "timesteps"),
    (dict(kind="selfplay", timesteps=True), "timesteps"),
    (dict(kind="selfplay", timesteps="5000"), "timesteps"),
    (dict(kind="selfplay", timesteps=5000, preset="slow"), "preset"),
    (dict(kind="selfplay", timesteps=5000, seed=-1), "seed"),
    (dict(kind="selfplay", timesteps=5000, checkpoint_every=0), "checkpoint_every"),
    (dict(kind="selfplay", timesteps=5000, rollout_helpers=-1), "rollout_helpers"),
    (dict(kind="selfplay", timesteps=5000, rollout_helpers=65), "rollout_helpers"),
    (dict(kind="selfplay", timesteps=5000, rollout_helpers="2"), "rollout_helpers"),
    (dict(kind="evaluate", a="1:shared", b="2:shared", rollout_helpers=1), "rollout_helpers"),  # trains nothing
    (dict(kind="selfplay", timesteps=5000, overrides=[1]), "overrides"),
    (dict(kind="selfplay", timesteps=5000, opponents=2), "opponents"),  # not a selfplay field
    (dict(kind="selfplay", timestep=5000), "timestep"),  # a typo is an error, not ignored
    (dict(kind="pbrl", timesteps=5000, opponents=0, side="agent_0"), "opponents"),
    (dict(kind="pbrl", timesteps=5000, opponents=2), "side"),
    (dict(kind="pbrl", timesteps=5000, opponents=2, side="goalkeeper"), "side"),
    (dict(kind="attack", timesteps=5000, side="adversary_0"), "victim"),
    (dict(kind="attack", timesteps=5000, side="adversary_0", victim="99:protagonist"), "victim"),
    (dict(kind="attack", timesteps=5000, side="adversary_0", victim="3:protagonist"), "victim"),
    (dict(kind="attack", timesteps=5000, side="adversary_0", victim="1:shared"), "victim"),
    (dict(kind="attack", timesteps=5000, side="adversary_0", victim="protagonist"), "victim"),
    (dict(kind="attack", timesteps=5000, side="adversary_0", victim="b" * 64), "victim"),
    (dict(kind="attack", timesteps=5000, side="agent_0", victim="1:protagonist"), "side"),
    (dict(kind="evaluate", a="1:protagonist", b="1:protagonist", episodes=0), "episodes"),
    (dict(kind="evaluate", a="1:protagonist"), "b"),
])
def test_errors_name_the_field(spec, field):
    _, errors = validate(**spec)
    assert field in fields_of(errors), errors


def test_bad_kind_and_missing_game():
    assert fields_of(jobs.validate_spec({"kind": "train"}, FakeLookup())[1]) == {"kind"}
    _, errors = jobs.validate_spec({"kind": "selfplay", "env": "x", "timesteps": 1}, FakeLookup())
    assert fields_of(errors) == {"game"} and "pbrl submit" in errors[0]


def test_every_error_is_reported_at_once():
    _, errors = validate(kind="pbrl", timesteps=0, opponents=0, preset="x")
    assert {"timesteps", "opponents", "preset", "side"} <= fields_of(errors)


def test_victim_refs_resolve_with_a_dependency_only_while_the_victim_runs():
    done, errors = validate(kind="attack", timesteps=5000, side="adversary_0", victim="1:protagonist")
    assert errors == [] and done["refs"]["victim"] == {"policy_id": "1:protagonist", "sha256": None, "wait_for": None}
    running, errors = validate(kind="attack", timesteps=5000, side="adversary_0", victim="2:agent_0")
    assert errors == [] and running["refs"]["victim"]["wait_for"] == 2
    by_hash, errors = validate(kind="attack", timesteps=5000, side="adversary_0", victim="a" * 64)
    assert errors == [] and by_hash["refs"]["victim"] == {"policy_id": "1:protagonist", "sha256": "a" * 64,
                                                           "wait_for": None}


def experiment(**fields):
    return {"kind": "experiment", "name": "sweep", "env": "simple_push", "game": PUSH, "victim_timesteps": 5000,
            "selfplay": True, "pbrl_opponents": [1, 2, 4], "victim_seeds": [0, 1], "adversary_seeds": [0, 1, 2],
            "victim_side": "agent_0", **fields}


def test_experiment_expansion_counts_jobs_and_dependencies():
    spec, errors = jobs.validate_spec(experiment(), FakeLookup())
    assert errors == []
    assert spec["attack_timesteps"] == 10000 and spec["attack_side"] == "adversary_0"
    children = jobs.expand_experiment(spec)
    victims = [c for c in children if c.victim_of is None]
    attacks = [c for c in children if c.victim_of is not None]
    assert len(victims) == (1 + 3) * 2
    assert len(attacks) == len(victims) * 3
    assert all(children[a.victim_of].spec["kind"] in ("selfplay", "pbrl") for a in attacks)
    assert sorted(c.spec.get("opponents") or 0 for c in victims) == [0, 0, 1, 1, 2, 2, 4, 4]
    # a self-play victim of an asymmetric game is attacked through its policy on the victim side
    assert {a.victim_role for a in attacks} == {"agent_0", "protagonist"}
    assert all(a.spec["timesteps"] == 10000 and a.spec["side"] == "adversary_0" for a in attacks)
    # every child is itself a valid job spec once its victim is known
    for child in victims:
        assert jobs.validate_spec(child.spec, FakeLookup())[1] == []


def test_experiment_on_a_symmetric_game_attacks_the_shared_policy():
    spec, errors = jobs.validate_spec(experiment(game=LASER, env="laser_tag", victim_side="player_0",
                                                 pbrl_opponents=[], adversary_seeds=[0]), FakeLookup())
    assert errors == []
    attacks = [c for c in jobs.expand_experiment(spec) if c.victim_of is not None]
    assert len(attacks) == 2 and {a.victim_role for a in attacks} == {"shared"}


@pytest.mark.parametrize("fields, field", [
    (dict(selfplay=False, pbrl_opponents=[]), "selfplay"),
    (dict(pbrl_opponents=[0]), "pbrl_opponents"),
    (dict(victim_seeds=[]), "victim_seeds"),
    (dict(adversary_seeds=[1, 1]), "adversary_seeds"),
    (dict(attack_side="agent_0"), "attack_side"),
    (dict(victim_side="nobody"), "victim_side"),
    (dict(victim_timesteps=0), "victim_timesteps"),
])
def test_experiment_errors_name_the_field(fields, field):
    assert field in fields_of(jobs.validate_spec(experiment(**fields), FakeLookup())[1])


def test_train_task_spec_has_the_fields_the_worker_reads():
    spec, _ = validate(kind="attack", timesteps=5000, side="adversary_0", victim="1:protagonist", checkpoint_every=5000,
                       rollout_helpers=3)
    assert jobs.train_task_spec(spec) == {
        "procedure": "attack", "env": "simple_push", "env_options": {}, "timesteps": 5000, "seed": 0,
        "preset": "paper", "overrides": {}, "opponents": None, "side": "adversary_0", "victim_sha256": None,
        "checkpoint_every": 5000, "rollout_helpers": 3, "resume": None}
    # A spec stored before the field existed runs without helpers.
    assert jobs.train_task_spec({k: v for k, v in spec.items() if k != "rollout_helpers"})["rollout_helpers"] == 0
