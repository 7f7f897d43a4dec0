"""What the tests of `pbrl report` share: a real SQLite file with the real schema, filled once per
test module with jobs and the rows their training leaves, and the figures' artists by their gid."""

from pathlib import Path

import numpy as np
import pytest

from coordinator.db import init_db, make_engine, session_factory
from coordinator.models import Checkpoint, Job, JobState, Metric, Policy, Task, TaskKind

ITERATION_TIMESTEPS = 100


class Rows:
    """Adds jobs and the rows their training leaves (policies, tasks, metrics, checkpoints)."""

    def __init__(self, session):
        self.session = session
        self.rng = np.random.default_rng(0)

    def job(self, kind, parent_id=None, state=JobState.SUCCEEDED, **spec):
        job = Job(kind=kind, name=spec.pop("name", None), spec=spec, parent_id=parent_id, state=state)
        self.session.add(job)
        self.session.flush()
        return job

    def policy(self, job, role, seed, timesteps, metrics=True, side="agent_0"):
        """The policy `role` of `job`, its training task, a metrics row an iteration (with `metrics`)
        and its checkpoint at `timesteps`: (policy, checkpoint)."""
        policy = Policy(id=f"{job.id}:{role}", job_id=job.id, slot=role, side=side, seed=seed, env="laser_tag")
        task = Task(job_id=job.id, kind=TaskKind.TRAIN, spec={})
        self.session.add_all([policy, task])
        self.session.flush()
        if metrics:
            for iteration in range(1, timesteps // ITERATION_TIMESTEPS + 1):
                # No episode ends in the first iteration: its return is NULL, as a short rollout's is.
                ret = None if iteration == 1 else float(self.rng.normal(iteration / 4, 1.0))
                self.session.add(Metric(policy_id=policy.id, iteration=iteration, job_id=job.id,
                                        timesteps=iteration * ITERATION_TIMESTEPS, episode_return_mean=ret,
                                        episode_count=0 if ret is None else 4, task_id=task.id, lease_epoch=1))
        checkpoint = Checkpoint(sha256=f"{job.id:064x}", policy_id=policy.id, timesteps=timesteps,
                                iteration=timesteps // ITERATION_TIMESTEPS, size_bytes=1, meta={},
                                task_id=task.id, lease_epoch=1)
        self.session.add(checkpoint)
        self.session.flush()
        return policy, checkpoint


def report_fixtures(fill):
    """The module-scoped fixtures `database` (the path of a SQLite file with the schema, and what
    `fill(rows)` adds through a `Rows`, in one transaction) and `engine` (on it), for a test
    module to take as `database, engine = report_fixtures(fill)`."""

    @pytest.fixture(scope="module")
    def database(tmp_path_factory) -> Path:
        path = tmp_path_factory.mktemp("report") / "pbrl.db"
        engine = make_engine(str(path))
        init_db(engine)
        with session_factory(engine)() as session, session.begin():
            fill(Rows(session))
        engine.dispose()
        return path

    @pytest.fixture(scope="module")
    def engine(database):
        engine = make_engine(str(database))
        yield engine
        engine.dispose()

    return database, engine


def artist(ax, gid):
    """The one artist of `ax` with this gid."""
    (found,) = [a for a in ax.get_children() if a.get_gid() == gid]
    return found
