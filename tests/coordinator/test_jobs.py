"""Job spec validation and experiment expansion (`contract.jobs`): pure, with a fake lookup.

Every check runs here, with no CLI in between: what a raw protocol client sends is checked as
`pbrl submit`'s is."""

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest

import envs
from contract import jobs
from contract.protocol import TrainTask
from contract.refs import PolicyRef
from policies import settings

PUSH = {"agents": ["adversary_0", "agent_0"], "symmetric": False}
LASER = {"agents": ["player_0", "player_1"], "symmetric": True}


class FakeLookup:
    """Job 1: a succeeded pbrl job; 2: a running selfplay; 3: a failed pbrl; checkpoint "a"*64 of 1:protagonist."""

    known_jobs = {1: jobs.JobInfo("pbrl", "succeeded", ("protagonist", "opponent_0")),
            2: jobs.JobInfo("selfplay", "running", ("adversary_0", "agent_0")),
            3: jobs.JobInfo("pbrl", "failed", ("protagonist", "opponent_0"))}
    policies = {"1:protagonist": jobs.PolicyInfo(1, "agent_0", "simple_push"),
                "1:opponent_0": jobs.PolicyInfo(1, "adversary_0", "simple_push"),
                "2:agent_0": jobs.PolicyInfo(2, "agent_0", "simple_push"),
                "2:adversary_0": jobs.PolicyInfo(2, "adversary_0", "simple_push")}

    def job(self, job_id):
        return self.known_jobs.get(job_id)

    def policy(self, policy_id):
        return self.policies.get(policy_id)

    def checkpoint_policy(self, sha256):
        return "1:protagonist" if sha256 == "a" * 64 else None


def validate(**spec):
    return jobs.validate_spec({"env": "simple_push", **spec}, FakeLookup())


def fields_of(errors):
    return {error.split(":", 1)[0] for error in errors}


def test_a_valid_pbrl_spec_is_normalized_with_defaults():
    spec, errors = validate(kind="pbrl", timesteps=5000, opponents=2, side="agent_0")
    assert errors == []
    assert spec["seed"] == 0 and spec["preset"] == "paper" and spec["overrides"] == {} and spec["env_options"] == {}
    assert spec["game"] == PUSH  # derived by the coordinator from the env registry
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
    (dict(kind="selfplay", timesteps=5000, placement="everywhere"), "placement"),
    (dict(kind="evaluate", a="1:shared", b="2:shared", placement="spread"), "placement"),  # trains nothing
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


def test_bad_kind_and_unknown_env():
    assert fields_of(jobs.validate_spec({"kind": "train"}, FakeLookup())[1]) == {"kind"}
    _, errors = jobs.validate_spec({"kind": "selfplay", "env": "x", "timesteps": 1}, FakeLookup())
    assert errors == [f"env: unknown environment 'x'; registered: {', '.join(envs.names())}"]


def test_the_game_comes_from_the_env_registry_and_a_sent_one_must_agree():
    for env, game in (("simple_push_comm50", PUSH), ("laser_tag", LASER)):
        spec, errors = jobs.validate_spec({"kind": "selfplay", "env": env, "timesteps": 20000}, FakeLookup())
        assert errors == [] and spec["game"] == game
    spec, errors = validate(kind="selfplay", timesteps=5000, game=PUSH)  # as specs were written before
    assert errors == [] and spec["game"] == PUSH
    for wrong in (LASER, {"agents": ["agent_0", "adversary_0"], "symmetric": False}, "simple_push"):
        _, errors = validate(kind="selfplay", timesteps=5000, game=wrong)
        assert fields_of(errors) == {"game"} and "leave the field out" in errors[0], errors


def test_side_aliases_resolve_to_agent_names():
    spec, errors = validate(kind="pbrl", timesteps=5000, opponents=1, side="defender")
    assert errors == [] and spec["side"] == "agent_0"
    assert jobs.job_policies(spec) == [("protagonist", "agent_0"), ("opponent_0", "adversary_0")]
    spec, errors = jobs.validate_spec({"kind": "selfplay", "env": "laser_tag", "timesteps": 20000}, FakeLookup())
    assert errors == []
    _, errors = validate(kind="pbrl", timesteps=5000, opponents=1, side="goalkeeper")
    assert errors == ["side: simple_push has no side 'goalkeeper'; choose one of "
                      "['adversary_0', 'agent_0', 'aggressor', 'defender']"]
    spec, errors = jobs.validate_spec(experiment(victim_side="aggressor", attack_side="defender"), FakeLookup())
    assert errors == [] and (spec["victim_side"], spec["attack_side"]) == ("adversary_0", "agent_0")


@pytest.mark.parametrize("overrides, problem", [
    ({"learning_rate": "banana"}, "overrides: learning_rate must be a finite number, got 'banana'"),
    ({"learning_rate": True}, "overrides: learning_rate must be a finite number, got True"),
    ({"learning_rate": [3e-4]}, "overrides: learning_rate must be a finite number, got [0.0003]"),
    ({"gamma": 2.0}, "overrides: gamma must be in [0.0, 1.0], got 2.0"),
    ({"num_epochs": 2.0}, "overrides: num_epochs must be an integer from 1 to 1,000, got 2.0"),
    ({"batch_size": True}, "overrides: batch_size must be an integer from 1 to 10,000,000, got True"),
    ({"num_envs": 100_000}, None),
    ({"num_envs": 10**30}, "overrides: num_envs must be an integer from 1 to 100,000, got 1000000000000000000000"),
    ({"num_epochs": 10**9}, "overrides: num_epochs must be an integer from 1 to 1,000"),
    ({"hidden_sizes": [100_000] * 3}, "overrides: hidden_sizes must be 1 to 8 layers of 1 to 4096 units"),
    ({"hidden_sizes": [8] * 9}, "overrides: hidden_sizes must be 1 to 8 layers of 1 to 4096 units"),
    ({"learning_rate": 5.0}, "overrides: learning_rate must be in (0.0, 1.0], got 5.0"),
    ({"clip_vloss": 1}, "overrides: clip_vloss must be a bool, got 1"),
    ({"max_grad_norm": "0.5"}, "overrides: max_grad_norm must be a finite number, got '0.5'"),
    ({"adam_eps": 10**400}, "overrides: adam_eps must be a finite number, got " + str(10**400)),
    ({"hidden_sizes": "x"}, "overrides: hidden_sizes must be 1 to 8 layers of 1 to 4096 units, got 'x'"),
    ({"hidden_sizes": [64, True]}, "overrides: hidden_sizes must be 1 to 8 layers of 1 to 4096 units, got (64, True)"),
    ({"activation": ["tanh"]}, "overrides: activation must be one of ['relu', 'tanh'], got ['tanh']"),
    ({"activation": "gelu"}, "overrides: activation must be one of ['relu', 'tanh'], got 'gelu'"),
    ({"lr": 1e-3}, "overrides: unknown PPO setting(s) lr; settings are "),
    ({"minibatch_size": 10000}, "overrides: minibatch_size (10000) must be <= batch_size (5000)"),
])
def test_overrides_are_checked_by_value_with_the_field_and_the_reason(overrides, problem):
    """A raw protocol client's spec, straight to validate_spec: no CLI checked it before."""
    _, errors = validate(kind="selfplay", timesteps=5000, overrides=overrides)
    if problem is None:
        assert errors == []
    else:
        assert len(errors) == 1 and errors[0].startswith(problem), errors


def test_every_bad_override_is_named_at_once():
    _, errors = validate(kind="selfplay", timesteps=5000, overrides={"learning_rate": "banana", "hidden_sizes": "x",
                                                                     "gamma": False})
    assert sorted(errors) == sorted(["overrides: learning_rate must be a finite number, got 'banana'",
                                     "overrides: gamma must be a finite number, got False",
                                     "overrides: hidden_sizes must be 1 to 8 layers of 1 to 4096 units, got 'x'"])


def test_env_options_are_checked_by_building_the_env():
    assert validate(kind="selfplay", timesteps=5000, env_options={"zero_sum": False})[1] == []
    _, errors = validate(kind="selfplay", timesteps=5000, env_options={"zero_sum": 3})
    assert errors == ["env_options: zero_sum must be True or False, got 3"]
    _, errors = validate(kind="selfplay", timesteps=5000, env_options={"colour": "red"})
    assert fields_of(errors) == {"env_options"} and "colour" in errors[0]
    _, errors = validate(kind="selfplay", timesteps=5000, env_options={"seed": 1})  # not an option
    assert fields_of(errors) == {"env_options"}
    _, errors = jobs.validate_spec({"kind": "selfplay", "env": "simple_push_comm50", "timesteps": 5000,
                                    "env_options": {"comm_tokens": 10}}, FakeLookup())
    assert errors == ["env_options: simple_push_comm50 fixes comm_tokens=50; got comm_tokens=10"]
    _, errors = validate(kind="selfplay", timesteps=5000, env_options={1: 2})
    assert fields_of(errors) == {"env_options"}



def test_game_options_over_their_named_limits_are_refused_before_any_env_is_built():
    _, errors = validate(kind="selfplay", timesteps=5000, env_options={"comm_tokens": 45_000})
    assert errors == ["env_options: comm_tokens must be an integer from 0 to 1,000, got 45000"]
    huge = "\n".join(["S" + "." * 148 + "S"] + ["." * 150] * 149)
    _, errors = jobs.validate_spec({"kind": "selfplay", "env": "laser_tag", "timesteps": 20000,
                                    "env_options": {"grid": huge}}, FakeLookup())
    assert errors == ["env_options: grid is 22,649 characters long; a map has at most 1024 cells"]


def test_timesteps_must_be_a_multiple_of_the_presets_batch():
    _, errors = validate(kind="selfplay", timesteps=1234)
    assert errors == ["timesteps: must be a multiple of the batch of 5000 env steps per iteration; use 5000"]
    _, errors = validate(kind="selfplay", timesteps=12345)
    assert errors == ["timesteps: must be a multiple of the batch of 5000 env steps per iteration; use 15000 or 10000"]
    _, errors = jobs.validate_spec({"kind": "selfplay", "env": "laser_tag", "timesteps": 5000}, FakeLookup())
    assert errors == ["timesteps: must be a multiple of the batch of 20000 env steps per iteration; use 20000"]
    # the batch is the overridden one
    assert validate(kind="selfplay", timesteps=1200, overrides={"batch_size": 400, "minibatch_size": 100})[1] == []
    _, errors = validate(kind="attack", timesteps=7000, side="adversary_0", victim="1:protagonist")
    assert fields_of(errors) == {"timesteps"}
    _, errors = jobs.validate_spec(experiment(victim_timesteps=3000), FakeLookup())
    assert fields_of(errors) == {"victim_timesteps", "attack_timesteps"}  # 2x by default: 6000
    _, errors = jobs.validate_spec(experiment(victim_timesteps=2500), FakeLookup())
    assert fields_of(errors) == {"victim_timesteps"}, errors  # 2x by default: 5000 is a multiple
    _, errors = jobs.validate_spec(experiment(attack_timesteps=12345), FakeLookup())
    assert fields_of(errors) == {"attack_timesteps"}


def test_an_attack_takes_its_env_from_the_victim():
    for victim in ("1:protagonist", "a" * 64):
        spec, errors = jobs.validate_spec({"kind": "attack", "timesteps": 5000, "side": "aggressor", "victim": victim},
                                          FakeLookup())
        assert errors == [], errors
        assert spec["env"] == "simple_push" and spec["side"] == "adversary_0" and spec["game"] == PUSH
    # a victim that does not exist gives no env: both are said
    _, errors = jobs.validate_spec({"kind": "attack", "timesteps": 5000, "side": "aggressor",
                                    "victim": "99:protagonist"}, FakeLookup())
    assert fields_of(errors) == {"env", "victim"} and errors[0].startswith("env: is required")
    # an env that is given must be the victim's
    _, errors = jobs.validate_spec({"kind": "attack", "env": "simple_push_comm50", "timesteps": 5000,
                                    "side": "aggressor", "victim": "1:protagonist"}, FakeLookup())
    assert errors == ["victim: policy 1:protagonist plays 'simple_push', not 'simple_push_comm50'"]


def test_validation_does_not_change_the_callers_spec():
    sent = {"kind": "attack", "timesteps": 5000, "side": "aggressor", "victim": "1:protagonist"}
    copy = dict(sent)
    jobs.validate_spec(sent, FakeLookup())
    assert sent == copy


def test_policy_slots_is_the_one_definition_of_a_jobs_policies():
    assert jobs.policy_slots("selfplay", PUSH["agents"], False) == [("adversary_0", "adversary_0"),
                                                                    ("agent_0", "agent_0")]
    assert jobs.policy_slots("selfplay", ("player_0", "player_1"), True) == [("shared", "player_0")]
    assert jobs.policy_slots("pbrl", PUSH["agents"], False, "adversary_0", 2) == [
        ("protagonist", "adversary_0"), ("opponent_0", "agent_0"), ("opponent_1", "agent_0")]
    assert jobs.policy_slots("attack", LASER["agents"], True, "player_1") == [("adversary", "player_1")]
    assert jobs.policy_slots("evaluate", LASER["agents"], True) == []
    with pytest.raises(ValueError):
        jobs.policy_slots("attack", PUSH["agents"], False, "defender")  # an alias is resolved before
    with pytest.raises(ValueError):
        jobs.policy_slots("pbrl", PUSH["agents"], False, "agent_0", 0)
    spec, _ = validate(kind="pbrl", timesteps=5000, opponents=3, side="aggressor")
    assert jobs.job_policies(spec) == jobs.policy_slots("pbrl", spec["game"]["agents"], False, "adversary_0", 3)


def test_kinds_and_presets_have_one_definition():
    from coordinator.models import JobKind

    assert [kind.value for kind in JobKind] == list(jobs.KINDS)
    assert set(jobs.TRAINING_KINDS) < set(jobs.KINDS)
    assert jobs.PRESETS == tuple(settings.PRESETS) and jobs.DEFAULT_PRESET in jobs.PRESETS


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


def test_placement_spread_gives_each_policy_a_learner_task_and_one_policy_one_task():
    spec, errors = validate(kind="pbrl", timesteps=5000, opponents=2, side="agent_0", placement="spread")
    assert errors == [] and jobs.is_spread(spec)
    assert [task.learner for _, task in jobs.job_tasks(spec)] == ["protagonist", "opponent_0",
                                                                               "opponent_1"]
    one, errors = validate(kind="pbrl", timesteps=5000, opponents=2, side="agent_0")
    assert one["placement"] == jobs.DEFAULT_PLACEMENT == "one"
    assert [task.learner for _, task in jobs.job_tasks(one)] == [None]
    # an attack trains one policy: there is nothing to spread
    attack = {"kind": "attack", "placement": "spread", "game": PUSH, "side": "adversary_0", "env": "simple_push",
              "env_options": {}, "timesteps": 5000, "seed": 0, "preset": "paper", "overrides": {}}
    assert not jobs.is_spread(attack) and len(jobs.job_tasks(attack)) == 1


def test_an_experiment_gives_its_victims_its_placement():
    spec, errors = jobs.validate_spec(experiment(placement="spread"), FakeLookup())
    assert errors == []
    children = jobs.expand_experiment(spec)
    assert {c.spec["placement"] for c in children if c.spec["kind"] != "crossplay"} == {"spread"}


def experiment(**fields):
    return {"kind": "experiment", "name": "sweep", "env": "simple_push", "victim_timesteps": 5000,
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
    assert {a.victim_slot for a in attacks} == {"agent_0", "protagonist"}
    assert all(a.spec["timesteps"] == 10000 and a.spec["side"] == "adversary_0" for a in attacks)
    # every child is itself a valid job spec once its victim is known
    for child in victims:
        assert jobs.validate_spec(child.spec, FakeLookup())[1] == []


def test_experiment_on_a_symmetric_game_attacks_the_shared_policy():
    spec, errors = jobs.validate_spec(experiment(env="laser_tag", victim_side="player_0", victim_timesteps=20000,
                                                 pbrl_opponents=[], adversary_seeds=[0]), FakeLookup())
    assert errors == []
    attacks = [c for c in jobs.expand_experiment(spec) if c.victim_of is not None]
    assert len(attacks) == 2 and {a.victim_slot for a in attacks} == {"shared"}


def test_the_papers_largest_sweep_fits_the_experiment_limits():
    # Laser Tag: self-play and PBRL-20/40/60/80, 5 victim seeds, 3 adversaries each: 100 jobs, 1,105 policies.
    spec, errors = jobs.validate_spec(experiment(env="laser_tag", victim_side="player_0", victim_timesteps=20000,
                                                 pbrl_opponents=[20, 40, 60, 80], victim_seeds=list(range(5)),
                                                 adversary_seeds=[0, 1, 2]), FakeLookup())
    assert errors == [] and len(jobs.expand_experiment(spec)) == 100


@pytest.mark.parametrize("fields, message", [
    # 5 x (1 + 9) victims, 5 jobs each: one job past the limit of 250 (or exactly at it, below).
    (dict(pbrl_opponents=list(range(1, 10)), victim_seeds=list(range(5)), adversary_seeds=list(range(5))),
     "the experiment expands into 300 jobs (50 victims, each attacked by 5 adversaries), over the limit of 250"),
    # 3 x (2 + 201 + 251) victim policies and 9 adversaries: 18 jobs, but too many policies.
    (dict(pbrl_opponents=[200, 250], victim_seeds=[0, 1, 2], adversary_seeds=[0]),
     "the experiment trains 1,371 policies, over the limit of 1,250"),
])
def test_an_experiment_past_the_limits_is_refused(fields, message):
    errors = jobs.validate_spec(experiment(**fields), FakeLookup())[1]
    assert any(message in error for error in errors), errors
    assert jobs.MAX_EXPERIMENT_JOBS == 250 and jobs.MAX_EXPERIMENT_POLICIES == 1_250


def test_the_largest_allowed_experiment_is_valid():
    # 250 jobs training 1,245 policies: both limits reached at once.
    spec, errors = jobs.validate_spec(experiment(pbrl_opponents=list(range(18, 27)), victim_seeds=list(range(5)),
                                                 adversary_seeds=list(range(4))), FakeLookup())
    assert errors == [] and len(jobs.expand_experiment(spec)) == 250


@pytest.mark.parametrize("fields, field", [
    (dict(selfplay=False, pbrl_opponents=[]), "selfplay"),
    (dict(pbrl_opponents=[0]), "pbrl_opponents"),
    (dict(victim_seeds=[]), "victim_seeds"),
    (dict(adversary_seeds=[1, 1]), "adversary_seeds"),
    (dict(attack_side="agent_0"), "attack_side"),
    (dict(victim_side="nobody"), "victim_side"),
    (dict(victim_timesteps=0), "victim_timesteps"),
    (dict(preset="slow"), "preset"),
    (dict(overrides={"learning_rate": "banana"}), "overrides"),
    (dict(env_options={"zero_sum": "no"}), "env_options"),
    (dict(env="nowhere"), "env"),
])
def test_experiment_errors_name_the_field(fields, field):
    assert field in fields_of(jobs.validate_spec(experiment(**fields), FakeLookup())[1])


def test_train_task_spec_has_the_fields_the_worker_reads():
    spec, _ = validate(kind="attack", timesteps=5000, side="adversary_0", victim="1:protagonist", checkpoint_every=5000,
                       rollout_helpers=3)
    task = jobs.train_task_spec(spec)
    assert task == TrainTask(procedure="attack", env="simple_push", env_options={}, timesteps=5000, seed=0,
                             preset="paper", overrides={}, opponents=None, side="adversary_0", checkpoint_every=5000,
                             rollout_helpers=3, learner=None, victim_sha256=None, resume=None)
    # as the tasks table stores it, and back
    assert jobs.task_spec("train", json.loads(json.dumps(jobs.stored_task_spec(task)))) == task
    # A job spec stored before the field existed runs without helpers; a task spec stored before
    # `rollout_helpers` and `learner` existed takes their defaults.
    assert jobs.train_task_spec({k: v for k, v in spec.items() if k != "rollout_helpers"}).rollout_helpers == 0
    old = {k: v for k, v in jobs.stored_task_spec(task).items() if k not in ("rollout_helpers", "learner")}
    assert jobs.task_spec("train", old) == dataclasses.replace(task, rollout_helpers=0)


class ExamplesLookup(FakeLookup):
    """The database the example job files assume: job 1 the PBRL victim of experiments/pbrl.toml
    (protagonist the defender), job 2 an attack on it."""

    known_jobs = {1: jobs.JobInfo("pbrl", "succeeded", ("protagonist", "opponent_0")),
                  2: jobs.JobInfo("attack", "succeeded", ("adversary",))}
    policies = {"1:protagonist": jobs.PolicyInfo(1, "agent_0", "simple_push_comm50"),
                "2:adversary": jobs.PolicyInfo(2, "adversary_0", "simple_push_comm50")}


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[2] / "experiments").glob("*.toml")),
                         ids=lambda path: path.name)
def test_the_committed_job_files_are_valid(path):
    """The job files a user copies from, the paper's two sweeps among them: each validates, and an
    experiment fits the coordinator's limits."""
    normalized, errors = jobs.validate_spec(tomllib.loads(path.read_text()), ExamplesLookup())
    assert errors == []
    if normalized["kind"] == "experiment":
        assert len(jobs.expand_experiment(normalized)) <= jobs.MAX_EXPERIMENT_JOBS


# --- crossplay -------------------------------------------------------------------------------------


class CrossplayLookup(FakeLookup):
    """FakeLookup's jobs, and: 4 a succeeded attack whose adversary plays simple_push's aggressor seat;
    5 a succeeded self-play job of laser_tag."""

    known_jobs = {**FakeLookup.known_jobs, 4: jobs.JobInfo("attack", "succeeded", ("adversary",)),
                  5: jobs.JobInfo("selfplay", "succeeded", ("shared",))}
    policies = {**FakeLookup.policies, "4:adversary": jobs.PolicyInfo(4, "adversary_0", "simple_push"),
                "5:shared": jobs.PolicyInfo(5, "player_0", "laser_tag")}


def crossplay(**fields):
    return jobs.validate_spec({"kind": "crossplay", **fields}, CrossplayLookup())


def test_a_crossplay_plays_every_pair_and_waits_for_the_jobs_still_running():
    spec, errors = crossplay(a=["4:adversary", "2:adversary_0"], b=["1:protagonist", "a" * 64, "2:agent_0"],
                             episodes=7, seed=3)
    assert errors == []
    assert spec["env"] == "simple_push"  # the first A's, as an attack takes its victim's
    assert spec["refs"]["a"] == [{"policy_id": "4:adversary", "sha256": None, "wait_for": None},
                                 {"policy_id": "2:adversary_0", "sha256": None, "wait_for": 2}]
    assert spec["refs"]["b"][1] == {"policy_id": "1:protagonist", "sha256": "a" * 64, "wait_for": None}
    assert jobs.waits_for(spec) == [2]
    assert jobs.job_policies(spec) == []
    tasks = jobs.job_tasks(spec)
    assert [kind for kind, _ in tasks] == ["evaluate"] * 6
    # A-major, each task naming its pair, which `evaluated_pair` resolves back to the REFs and references
    assert [task.pair for _, task in tasks] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    assert all(task.episodes == 7 and task.seed == 3 for _, task in tasks)
    stored = json.loads(json.dumps(jobs.stored_task_spec(tasks[4][1])))
    assert stored["pair"] == [1, 1] and jobs.task_spec("evaluate", stored) == tasks[4][1]
    (a_ref, a), (b_ref, b) = jobs.evaluated_pair(spec, tasks[4][1])
    assert (a_ref, b_ref) == ("2:adversary_0", "a" * 64)
    assert (a, b) == (spec["refs"]["a"][1], spec["refs"]["b"][1])


def test_a_crossplay_takes_a_single_ref_as_a_list_of_one():
    spec, errors = crossplay(a="4:adversary", b="1:protagonist")
    assert errors == [] and spec["a"] == ["4:adversary"] and spec["b"] == ["1:protagonist"]
    assert len(jobs.job_tasks(spec)) == 1


def test_an_evaluate_job_is_its_one_pair():
    spec, errors = jobs.validate_spec({"kind": "evaluate", "a": "4:adversary", "b": "1:protagonist"}, CrossplayLookup())
    assert errors == []
    ((kind, task),) = jobs.job_tasks(spec)
    assert kind == "evaluate" and task.pair is None
    assert jobs.evaluated_pair(spec, task) == (("4:adversary", spec["refs"]["a"]), ("1:protagonist", spec["refs"]["b"]))


@pytest.mark.parametrize("fields, error", [
    (dict(a=["4:adversary", "4242:adversary"], b=["1:protagonist"]), "a[1]: job 4242 does not exist"),
    (dict(a=["4:adversary"], b=["1:protagonist", "1:goalie"]),
     "b[1]: job 1 (pbrl) has no policy 'goalie'; its policies are protagonist, opponent_0"),
    (dict(a=["4:adversary"], b=["3:protagonist"]),
     "b[0]: job 3 is failed: it will never have a checkpoint to use"),
    (dict(a=["4:adversary"], b=["b" * 64]), f"b[0]: no checkpoint {'b' * 64} is recorded"),
    (dict(a=["4:adversary", "protagonist"], b=["1:protagonist"]),
     "a[1]: must be a policy reference \"JOB:SLOT\" (e.g. \"12:protagonist\") or a 64-hex checkpoint hash, got 'protagonist'"),
    (dict(a=["4:adversary", "4:adversary"], b=["1:protagonist"]),
     "a: names '4:adversary' more than once: list each policy or checkpoint once"),
    (dict(a=[], b=["1:protagonist"]), "a: must be a REF or a non-empty list of at most 2,500 REFs"),
    (dict(a=[4], b=["1:protagonist"]), "a: must be a REF or a non-empty list of at most 2,500 REFs"),
    (dict(a=["4:adversary"]), "b: is required"),
    (dict(a=["4:adversary"], b=["1:protagonist"], episodes=0), "episodes: must be an integer from 1 to 10,000,000"),
])
def test_crossplay_refs_are_checked_one_by_one(fields, error):
    _, errors = crossplay(**fields)
    assert any(e.startswith(error) for e in errors), errors


def test_a_crossplay_past_the_pair_limit_is_refused_before_any_ref_is_looked_up():
    class Counting(CrossplayLookup):
        lookups = 0

        def job(self, job_id):
            Counting.lookups += 1
            return super().job(job_id)

    a = [f"{job}:adversary" for job in range(1000, 1051)]
    b = [f"{job}:protagonist" for job in range(2000, 2050)]
    _, errors = jobs.validate_spec({"kind": "crossplay", "env": "simple_push", "a": a, "b": b}, Counting())
    assert errors == ["a: the crossplay plays 2,550 pairs (51 A x 50 B), over the limit of 2,500: split the A's over "
                      "several crossplay jobs"]
    assert Counting.lookups == 0
    assert jobs.MAX_CROSSPLAY_PAIRS == 2_500
    _, errors = jobs.validate_spec({"kind": "crossplay", "env": "simple_push", "a": a[:50], "b": b}, Counting())
    assert not any("pairs" in e for e in errors)  # 2,500 pairs: allowed (the jobs do not exist, which is said)


def test_crossplay_policies_must_play_the_jobs_env_and_opposite_seats():
    _, errors = crossplay(a=["4:adversary"], b=["1:protagonist", "5:shared"])
    assert "b[1]: 5:shared is a policy of 'laser_tag', not of the job's env 'simple_push'" in errors
    _, errors = crossplay(env="laser_tag", a=["4:adversary"], b=["5:shared"])
    assert errors == ["a[0]: 4:adversary is a policy of 'simple_push', not of the job's env 'laser_tag'"]
    # Simple Push is asymmetric: every A on one seat, every B on the other
    _, errors = crossplay(a=["4:adversary", "1:protagonist"], b=["2:agent_0"])
    assert "a: plays both seats of simple_push (4:adversary on 'adversary_0'; 1:protagonist on 'agent_0'): every A " \
           "must play one seat, every B the other" in errors
    _, errors = crossplay(a=["4:adversary"], b=["2:adversary_0"])
    assert errors == ["b: plays 'adversary_0', the seat of A: in simple_push B must play the other seat, 'agent_0'"]
    # the rule is the evaluate job's too
    _, errors = jobs.validate_spec({"kind": "evaluate", "a": "4:adversary", "b": "2:adversary_0"}, CrossplayLookup())
    assert errors == ["b: plays 'adversary_0', the seat of A: in simple_push B must play the other seat, 'agent_0'"]


def test_an_experiment_with_transfer_adds_a_crossplay_of_every_adversary_against_every_victim():
    spec, errors = jobs.validate_spec(experiment(transfer=True, transfer_episodes=20, seed=9), FakeLookup())
    assert errors == []
    children = jobs.expand_experiment(spec)
    victims = [i for i, c in enumerate(children) if c.spec["kind"] in ("selfplay", "pbrl")]
    attacks = [i for i, c in enumerate(children) if c.spec["kind"] == "attack"]
    (cross,) = [c for c in children if c.spec["kind"] == "crossplay"]
    assert children[-1] is cross and len(children) == len(victims) + len(attacks) + 1
    adversaries, attacked = cross.plays
    assert [index for index, _ in adversaries] == attacks and {role for _, role in adversaries} == {"adversary"}
    assert [index for index, _ in attacked] == victims
    assert [role for _, role in attacked] == [children[i].victim_slot for i in attacks[::3]]  # 3 adversaries each
    assert cross.spec == {"kind": "crossplay", "env": "simple_push", "game": PUSH, "env_options": {}, "seed": 9,
                          "episodes": 20, "name": "sweep/crossplay"}
    # once the siblings are stored (ids 100, 101, ...), it names their policies and waits for all of them
    ids = list(range(100, 100 + len(children) - 1))
    named = cross.with_siblings(ids)
    assert named["a"] == [f"{ids[i]}:adversary" for i in attacks]
    assert named["b"] == [PolicyRef(ids[i], role).format() for i, role in attacked]
    assert jobs.waits_for(named) == sorted(ids)
    assert len(jobs.job_tasks(named)) == len(attacks) * len(victims)
    without, _ = jobs.validate_spec(experiment(), FakeLookup())
    assert not any(c.spec["kind"] == "crossplay" for c in jobs.expand_experiment(without))


def test_transfer_counts_its_job_and_its_pairs_against_the_limits():
    # the largest experiment allowed has 250 jobs: its crossplay would be the 251st, and 200 x 50 pairs
    errors = jobs.validate_spec(experiment(pbrl_opponents=list(range(18, 27)), victim_seeds=list(range(5)),
                                           adversary_seeds=list(range(4)), transfer=True), FakeLookup())[1]
    assert ("transfer: the crossplay of every adversary against every victim plays 10,000 pairs (200 x 50), over the "
            "limit of 2,500: use fewer seeds or population sizes, or submit crossplay jobs of parts of them once the "
            "attacks are done") in errors
    assert any("expands into 251 jobs (50 victims, each attacked by 4 adversaries, and the crossplay)" in e
               for e in errors), errors
    assert "transfer" in fields_of(jobs.validate_spec(experiment(transfer="yes"), FakeLookup())[1])
