"""Crossplay jobs in the coordinator (`Coordinator.handle` on a real SQLite file, no sockets): what a
Submit writes, what each task is assigned, how its result lands in the `crossplay` view, and an
experiment's `transfer`. Checkpoint blobs are opaque bytes here: the coordinator never reads them
(tests/integration/test_crossplay.py plays real ones)."""

import hashlib

from sqlalchemy import select

from contract import jobs
from contract.protocol import (
    Ack, CheckpointUpload, Error, ErrorCode, Heartbeat, HeartbeatReply, Query, Ready, Registered, Submit, Submitted,
    EvaluationResult, TaskDone,
)
from coordinator.models import Evaluation, Job, JobDependency, Task
from handling import meta, ok, trained
from pbrl.progress import job_rows

LASER = {"agents": ["player_0", "player_1"], "symmetric": True}


def submit(coord, **spec):
    return ok(coord.handle(Submit(spec)), Submitted)


def rows_of(coord, sql):
    reply = ok(coord.handle(Query(sql)))
    return [dict(zip(reply.columns, row)) for row in reply.rows]


def tasks_of(coord, procs=8):
    """The tasks a worker with `procs` free processes is assigned now."""
    ok(coord.handle(Ready("w1", "host", 2, "cpu", procs)), Registered)
    return ok(coord.handle(Heartbeat("w1", [], [])), HeartbeatReply).tasks


def finish(coord, task, roles):
    """Complete a training task with a checkpoint of each of its policies; {role: the checkpoint's sha256}."""
    shas = {}
    for role in roles:
        blob = f"{task.job_id}:{role}".encode()
        shas[role] = hashlib.sha256(blob).hexdigest()
        ok(coord.handle(CheckpointUpload(task.task_id, task.lease_epoch, shas[role],
                                         meta(role, 20000, 1), blob)))
    ok(coord.handle(TaskDone(task.task_id, task.lease_epoch, trained(0.0))), Ack)
    return shas


def result(a_mean, b_mean, episodes=5, half_width=0.5, **changed):
    return EvaluationResult(**{"episodes": episodes, "a_side": "player_1", "b_side": "player_0",
                               **{f"{side}_return_{name}": value for side, mean in (("a", a_mean), ("b", b_mean))
                                  for name, value in (("mean", mean), ("std", 0.4), ("ci_low", mean - half_width),
                                                      ("ci_high", mean + half_width))}, **changed})


def test_a_crossplay_waits_for_its_refs_then_plays_every_pair_into_the_view(coord):
    victim = submit(coord, kind="selfplay", env="laser_tag", timesteps=20000).job_id
    (victim_task,) = tasks_of(coord, procs=1)
    victim_sha = finish(coord, victim_task, ["shared"])["shared"]
    attacks = [submit(coord, kind="attack", timesteps=20000, side="player_1", victim=f"{victim}:shared",
                      seed=seed).job_id for seed in (0, 1)]
    cross = submit(coord, kind="crossplay", a=[f"{job}:adversary" for job in attacks],
                   b=[f"{victim}:shared", victim_sha], episodes=5, seed=4).job_id
    with coord.sessions() as session:
        assert session.scalars(select(JobDependency.depends_on_job_id).where(JobDependency.job_id == cross)
                               .order_by(JobDependency.depends_on_job_id)).all() == attacks
        assert session.get(Job, cross).spec["env"] == "laser_tag"  # the first A's
    # The attacks run first; the crossplay's four pairs only once both adversaries exist.
    attack_tasks = tasks_of(coord)
    assert sorted(task.job_id for task in attack_tasks) == attacks
    adversary = {task.job_id: finish(coord, task, ["adversary"])["adversary"] for task in attack_tasks}
    pairs = tasks_of(coord)
    assert [task.kind for task in pairs] == ["evaluate"] * 4 and {task.job_id for task in pairs} == {cross}
    expected = {(i, j): (adversary[attacks[i]], victim_sha) for i in range(2) for j in range(2)}
    assert {task.spec.pair: (task.spec.a_sha256, task.spec.b_sha256) for task in pairs} == expected
    assert all(task.spec.episodes == 5 and task.spec.seed == 4 for task in pairs)

    rows = {}
    for n, task in enumerate(pairs):
        rows[task.spec.pair] = result(a_mean=n + 0.25, b_mean=-(n + 0.25))
        ok(coord.handle(TaskDone(task.task_id, task.lease_epoch, rows[task.spec.pair])), Ack)
    a_refs, b_refs = [f"{job}:adversary" for job in attacks], [f"{victim}:shared", victim_sha]
    view = coord.handle(Query("SELECT * FROM crossplay ORDER BY a_ref, b_ref"))
    assert view.columns == ["job_id", "a_ref", "b_ref", "a_return_mean", "a_return_ci_low", "a_return_ci_high",
                            "b_return_mean", "b_return_ci_low", "b_return_ci_high", "episodes", "a_policy_id",
                            "b_policy_id", "experiment_id"]
    want = sorted([cross, a_refs[i], b_refs[j], r.a_return_mean, r.a_return_ci_low, r.a_return_ci_high,
                   r.b_return_mean, r.b_return_ci_low, r.b_return_ci_high, 5, a_refs[i], f"{victim}:shared",
                   None] for (i, j), r in rows.items())
    assert view.rows == want
    with coord.sessions() as session:
        assert str(session.get(Job, cross).state) == "succeeded"
        assert sorted(session.scalars(select(Evaluation.a_return_std))) == [0.4] * 4
    (listed,) = job_rows(lambda sql: rows_of(coord, sql), [cross])  # what `pbrl jobs` lists
    assert (listed["pairs_done"], listed["pairs_total"]) == (4, 4)


def test_a_result_whose_statistics_disagree_records_nothing(coord):
    victim = submit(coord, kind="selfplay", env="laser_tag", timesteps=20000).job_id
    (task,) = tasks_of(coord, procs=1)
    finish(coord, task, ["shared"])
    cross = submit(coord, kind="crossplay", a=[f"{victim}:shared"], b=[f"{victim}:shared"], episodes=5).job_id
    (pair,) = tasks_of(coord)
    outside = result(1.0, -1.0, a_return_ci_low=1.5)
    for bad, message in [(outside, "result.a_return_mean 1.0 must lie in [a_return_ci_low, a_return_ci_high]"),
                         (result(1.0, -1.0, b_return_std=None), "must be all numbers or all null"),
                         (result(1.0, -1.0, b_return_std=-0.5), "b_return_std -0.5 must be >= 0")]:
        reply = coord.handle(TaskDone(pair.task_id, pair.lease_epoch, bad))
        assert isinstance(reply, Error) and reply.code == ErrorCode.BAD_RESULT and message in reply.message, reply
    assert coord.handle(Query("SELECT COUNT(*) FROM evaluations")).rows == [[0]]
    # One episode: no spread, no interval, NULL in the view
    single = result(1.0, -1.0, episodes=1, **{f"{side}_return_{name}": None for side in "ab"
                                              for name in ("std", "ci_low", "ci_high")})
    ok(coord.handle(TaskDone(pair.task_id, pair.lease_epoch, single)), Ack)
    assert coord.handle(Query(f"SELECT a_return_mean, a_return_ci_low, b_return_ci_high, episodes FROM crossplay "
                              f"WHERE job_id = {cross}")).rows == [[1.0, None, None, 1]]


def test_an_experiment_with_transfer_writes_a_crossplay_that_waits_for_every_attack(coord):
    reply = submit(coord, kind="experiment", name="sweep", env="laser_tag", victim_timesteps=20000, selfplay=True,
                   pbrl_opponents=[1], victim_seeds=[0, 1], adversary_seeds=[0, 1], victim_side="player_0",
                   transfer=True, transfer_episodes=3)
    with coord.sessions() as session:
        children = {job.id: job for job in session.scalars(select(Job).where(Job.parent_id == reply.job_id))}
        (cross,) = [job for job in children.values() if job.kind == "crossplay"]
        victims = sorted(job.id for job in children.values() if job.kind in ("selfplay", "pbrl"))
        attacks = sorted(job.id for job in children.values() if job.kind == "attack")
        assert sorted(reply.children) == sorted(children) and cross.id == max(children)
        assert cross.spec["a"] == [f"{job}:adversary" for job in attacks]
        assert cross.spec["b"] == [f"{job}:{'shared' if children[job].kind == 'selfplay' else 'protagonist'}"
                                   for job in victims]
        assert session.scalars(select(JobDependency.depends_on_job_id).where(JobDependency.job_id == cross.id)
                               .order_by(JobDependency.depends_on_job_id)).all() == sorted(victims + attacks)
        pairs = session.scalars(select(Task.spec).where(Task.job_id == cross.id).order_by(Task.id)).all()
    assert [spec["pair"] for spec in pairs] == [[i, j] for i in range(len(attacks)) for j in range(len(victims))]
    assert all(spec["episodes"] == 3 for spec in pairs)
    # the victims are claimed first; no pair before every attack has succeeded
    assert {task.job_id for task in tasks_of(coord)} == set(victims)


def test_the_largest_crossplay_is_written_in_one_submit(coord):
    victim = submit(coord, kind="selfplay", env="laser_tag", timesteps=20000).job_id
    sides = jobs.MAX_CROSSPLAY_PAIRS // 50
    attack = [submit(coord, kind="attack", timesteps=20000, side="player_1", victim=f"{victim}:shared",
                     seed=seed).job_id for seed in range(sides)]
    b = [submit(coord, kind="selfplay", env="laser_tag", timesteps=20000, seed=seed).job_id for seed in range(50)]
    cross = submit(coord, kind="crossplay", a=[f"{job}:adversary" for job in attack],
                   b=[f"{job}:shared" for job in b]).job_id
    assert coord.handle(Query(f"SELECT COUNT(*) FROM tasks WHERE job_id = {cross}")).rows == [[jobs.MAX_CROSSPLAY_PAIRS]]
