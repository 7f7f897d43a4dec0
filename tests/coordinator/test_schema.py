"""The database schema and its setup (`coordinator.models`, `coordinator.db`) on real database files.

The views are read the way a user reads them: SQLite with the standard library's `sqlite3` and no
pbrl code, PostgreSQL (when PBRL_TEST_POSTGRES_URL is set) with plain SQL.
"""

import sqlite3

import logging

import pytest
from sqlalchemy import exc, inspect, text

from coordinator.db import BUSY_TIMEOUT_MS, SchemaMismatch, init_db, make_engine, session_factory
from coordinator.models import (
    VIEWS,
    Base,
    Checkpoint,
    Evaluation,
    ExploitabilityResult,
    Job,
    JobKind,
    JobState,
    Metric,
    Policy,
    Task,
    TaskKind,
    TaskState,
    Worker,
)





def read(engine, sql):
    """(column names, rows) of a query, without the ORM: sqlite3 on the file, or a plain connection."""
    if engine.dialect.name == "sqlite":
        with sqlite3.connect(engine.url.database) as conn:
            cursor = conn.execute(sql)
            return [d[0] for d in cursor.description], cursor.fetchall()
    with engine.connect() as conn:
        result = conn.execute(text(sql))
        return list(result.keys()), [tuple(row) for row in result]


# --- SQLite setup -------------------------------------------------------------------------------


def test_sqlite_is_wal_with_foreign_keys_and_busy_timeout(tmp_path):
    path = tmp_path / "plain-path.db"
    engine = make_engine(str(path))  # a path without a scheme is a SQLite file
    init_db(engine)
    with engine.connect() as conn:
        pragmas = {name: conn.exec_driver_sql(f"PRAGMA {name}").scalar()
                   for name in ("journal_mode", "foreign_keys", "busy_timeout")}
    engine.dispose()
    assert pragmas == {"journal_mode": "wal", "foreign_keys": 1, "busy_timeout": BUSY_TIMEOUT_MS}
    # WAL is a property of the file: any other reader sees it
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone() == ("wal",)


def test_sqlite_transactions_take_the_write_lock_at_begin(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'pbrl.db'}")
    init_db(engine)
    with session_factory(engine)() as session, session.begin():
        session.get(Job, 1)  # a read: a deferred BEGIN would not have locked anything yet
        other = sqlite3.connect(tmp_path / "pbrl.db", timeout=0, isolation_level=None)
        with pytest.raises(sqlite3.OperationalError, match="locked"):
            other.execute("BEGIN IMMEDIATE")
        # readers are never blocked (WAL)
        assert other.execute("SELECT count(*) FROM jobs").fetchone() == (0,)
        other.close()
    engine.dispose()


def test_foreign_keys_are_enforced(engine):
    with session_factory(engine)() as session:
        with pytest.raises(exc.IntegrityError):
            with session.begin():
                session.add(Task(job_id=12345, kind=TaskKind.TRAIN, spec={}))


# --- schema -------------------------------------------------------------------------------------


def test_init_db_twice_is_harmless(engine):
    with session_factory(engine)() as session, session.begin():
        session.add(Job(kind=JobKind.SELFPLAY, spec={"env": "laser_tag"}, name="keep me"))
    init_db(engine)
    init_db(engine)
    names = inspect(engine)
    assert set(Base.metadata.tables) <= set(names.get_table_names())
    assert set(VIEWS) <= set(names.get_view_names())
    assert read(engine, "SELECT name, state, spec FROM jobs")[1] in (
        [("keep me", "queued", '{"env": "laser_tag"}')],  # SQLite: JSON is text
        [("keep me", "queued", {"env": "laser_tag"})],  # PostgreSQL's driver decodes JSON
    )


def test_one_policy_cannot_hold_two_leases(engine):
    with session_factory(engine)() as session:
        with session.begin():
            job = Job(kind=JobKind.SELFPLAY, spec={})
            session.add_all([job, Worker(id="w", hostname="h", cores=1, device="cpu", procs=1)])
            session.flush()
            session.add(Policy(id=f"{job.id}:shared", job_id=job.id, slot="shared", side="A", seed=0, env="laser_tag"))
            session.flush()
            first, second = (Task(job_id=job.id, kind=TaskKind.TRAIN, policy_id=f"{job.id}:shared", spec={})
                             for _ in range(2))
            session.add_all([first, second])
        with session.begin():
            first.state = TaskState.LEASED
        with pytest.raises(exc.IntegrityError):
            with session.begin():
                second.state = TaskState.LEASED
        # evaluate tasks train no policy: any number of them may be leased
        with session.begin():
            session.add_all(Task(job_id=job.id, kind=TaskKind.EVALUATE, state=TaskState.LEASED, spec={})
                            for _ in range(2))


# --- views --------------------------------------------------------------------------------------


def _populate_experiment(engine):
    """An experiment: a self-play and a PBRL-2 victim, one attack on each (the second never exploits)."""
    with session_factory(engine)() as session, session.begin():
        experiment = Job(kind=JobKind.EXPERIMENT, name="sweep", spec={}, state=JobState.RUNNING)
        session.add(experiment)
        session.flush()
        jobs = {}
        for key, kind, spec in [("sp", JobKind.SELFPLAY, {}), ("pbrl", JobKind.PBRL, {"opponents": 2}),
                                ("atk_sp", JobKind.ATTACK, {}), ("atk_pbrl", JobKind.ATTACK, {})]:
            jobs[key] = Job(kind=kind, spec=spec, parent_id=experiment.id, timesteps_total=400,
                            timesteps_done=200, state=JobState.RUNNING)
        session.add_all(jobs.values())
        session.flush()
        policies = {
            "sp": Policy(id=f"{jobs['sp'].id}:shared", job_id=jobs["sp"].id, slot="shared", side="A", seed=3,
                         env="laser_tag"),
            "pbrl": Policy(id=f"{jobs['pbrl'].id}:protagonist", job_id=jobs["pbrl"].id, slot="protagonist",
                           side="A", seed=4, env="laser_tag"),
            "atk_sp": Policy(id=f"{jobs['atk_sp'].id}:adversary", job_id=jobs["atk_sp"].id, slot="adversary",
                             side="B", seed=10, env="laser_tag"),
            "atk_pbrl": Policy(id=f"{jobs['atk_pbrl'].id}:adversary", job_id=jobs["atk_pbrl"].id, slot="adversary",
                               side="B", seed=11, env="laser_tag"),
        }
        session.add_all(policies.values())
        session.flush()
        learner = Task(job_id=jobs["sp"].id, kind=TaskKind.TRAIN, policy_id=policies["sp"].id, spec={})
        session.add(learner)
        session.flush()
        for iteration, (timesteps, ret) in enumerate([(100, -0.5), (200, 0.25)], start=1):
            session.add(Metric(policy_id=policies["sp"].id, iteration=iteration, job_id=jobs["sp"].id,
                               timesteps=timesteps, episode_return_mean=ret, episode_count=4, task_id=learner.id,
                               lease_epoch=1))
        for key in ("sp", "pbrl"):
            session.add(Checkpoint(sha256=key.ljust(64, "0"), policy_id=policies[key].id, timesteps=200, iteration=2,
                                   size_bytes=1, meta={}, task_id=learner.id, lease_epoch=1))
        session.flush()
        for victim, attack, exploited in [("sp", "atk_sp", 5000), ("pbrl", "atk_pbrl", None)]:
            session.add(ExploitabilityResult(
                attack_job_id=jobs[attack].id, victim_job_id=jobs[victim].id, victim_policy_id=policies[victim].id,
                victim_checkpoint=victim.ljust(64, "0"), victim_kind=jobs[victim].kind,
                population_size=jobs[victim].spec.get("opponents"), side="B",
                adversary_policy_id=policies[attack].id, adversary_seed=policies[attack].seed, threshold=0.0,
                timesteps_to_exploit=exploited, attack_timesteps=8000))
        return experiment.id, {key: job.id for key, job in jobs.items()}


def test_views_answer_the_common_questions(engine):
    experiment, jobs = _populate_experiment(engine)

    columns, rows = read(engine, "SELECT * FROM learning_curves ORDER BY policy_id, timesteps")
    assert columns == ["job_id", "policy_id", "slot", "side", "seed", "timesteps", "episode_return_mean", "iteration"]
    assert rows == [(jobs["sp"], f"{jobs['sp']}:shared", "shared", "A", 3, 100, -0.5, 1),
                    (jobs["sp"], f"{jobs['sp']}:shared", "shared", "A", 3, 200, 0.25, 2)]

    columns, rows = read(engine, "SELECT * FROM exploitability ORDER BY attack_job_id")
    assert columns[:7] == ["attack_job_id", "victim_job_id", "victim_kind", "population_size", "adversary_seed",
                           "threshold", "timesteps_to_exploit"]
    assert [row[:7] for row in rows] == [(jobs["atk_sp"], jobs["sp"], "selfplay", None, 10, 0.0, 5000),
                                         (jobs["atk_pbrl"], jobs["pbrl"], "pbrl", 2, 11, 0.0, None)]
    extra = [dict(zip(columns[7:], row[7:])) for row in rows]
    assert extra[1] == {"timesteps_to_exploit_held": None, "victim_policy_id": f"{jobs['pbrl']}:protagonist",
                        "victim_seed": 4, "env": "laser_tag",
                        "side": "B", "attack_timesteps": 8000, "experiment_id": experiment}

    columns, rows = read(engine, "SELECT job_id, kind, state, timesteps_done, timesteps_total FROM job_progress "
                                 "WHERE parent_id IS NOT NULL ORDER BY job_id")
    assert rows[:2] == [(jobs["sp"], "selfplay", "running", 200, 400), (jobs["pbrl"], "pbrl", "running", 200, 400)]


# --- the schema check at the start (`coordinator.db.check_schema`; real processes: test_startup.py) ----


def test_a_missing_nullable_column_is_added_at_the_start(engine):
    with engine.begin() as conn:
        conn.execute(text("DROP VIEW IF EXISTS job_progress"))  # it names jobs' columns
        conn.execute(text("ALTER TABLE jobs DROP COLUMN error"))
    init_db(engine)
    assert "error" in {column["name"] for column in inspect(engine).get_columns("jobs")}
    with session_factory(engine)() as session, session.begin():
        session.add(Job(kind=JobKind.SELFPLAY, spec={}, error="kept"))
    assert read(engine, "SELECT error FROM jobs")[1] == [("kept",)]


def test_a_missing_not_null_column_refuses_the_start_and_changes_nothing(engine):
    with engine.begin() as conn:
        conn.execute(text("ALTER TABLE workers DROP COLUMN cores"))
        conn.execute(text("DROP VIEW job_progress"))
    with pytest.raises(SchemaMismatch, match=r"table workers has no column cores \(INTEGER, NOT NULL\)"):
        init_db(engine)
    assert "job_progress" not in inspect(engine).get_view_names()  # rolled back: not even the views recreated


def test_a_renamed_column_is_renamed_at_the_start_and_keeps_its_values(engine, caplog):
    with session_factory(engine)() as session, session.begin():
        job = Job(kind=JobKind.SELFPLAY, spec={})
        session.add(job)
        session.flush()
        session.add(Policy(id=f"{job.id}:shared", job_id=job.id, slot="shared", side="A", seed=0, env="laser_tag"))
    with engine.begin() as conn:  # the policies table as an older pbrl named its column
        conn.execute(text("DROP VIEW learning_curves"))
        conn.execute(text("ALTER TABLE policies RENAME COLUMN slot TO role"))
    with caplog.at_level(logging.INFO, logger="coordinator.db"):
        init_db(engine)
    assert "renamed the column policies.role to slot" in caplog.text
    assert read(engine, "SELECT id, slot FROM policies")[1] == [(f"{job.id}:shared", "shared")]
    assert "learning_curves" in inspect(engine).get_view_names()
    init_db(engine)  # and once renamed, a start leaves it


# --- the crossplay view, and the evaluations table of an older pbrl --------------------------------------

# `evaluations` as pbrl made it before crossplay (one row per evaluate job, no spread, no interval).
OLDER_EVALUATIONS = """
CREATE TABLE evaluations (
    id {id_type} NOT NULL PRIMARY KEY,
    job_id INTEGER NOT NULL REFERENCES jobs (id),
    a_ref VARCHAR(200) NOT NULL,
    b_ref VARCHAR(200) NOT NULL,
    episodes INTEGER NOT NULL,
    a_return_mean FLOAT NOT NULL,
    b_return_mean FLOAT NOT NULL,
    created_at FLOAT NOT NULL
)
"""
NEW_EVALUATION_COLUMNS = {"task_id", "a_policy_id", "b_policy_id", "a_return_std", "b_return_std", "a_return_ci_low",
                          "a_return_ci_high", "b_return_ci_low", "b_return_ci_high"}


def test_the_crossplay_view_has_the_evaluations_of_crossplay_jobs_only(engine):
    with session_factory(engine)() as session, session.begin():
        experiment = Job(kind=JobKind.EXPERIMENT, spec={})
        session.add(experiment)
        session.flush()
        cross, alone = Job(kind=JobKind.CROSSPLAY, spec={}, parent_id=experiment.id), Job(kind=JobKind.EVALUATE,
                                                                                          spec={})
        session.add_all([cross, alone])
        session.flush()
        for job, a_mean in ((cross, 1.5), (alone, 2.5)):
            session.add(Evaluation(job_id=job.id, a_ref="3:adversary", b_ref="1:shared", episodes=10,
                                   a_return_mean=a_mean, b_return_mean=-a_mean, a_return_ci_low=a_mean - 0.25,
                                   a_return_ci_high=a_mean + 0.25, b_return_ci_low=-a_mean - 0.25,
                                   b_return_ci_high=-a_mean + 0.25))
    columns, rows = read(engine, "SELECT * FROM crossplay")
    assert columns == ["job_id", "a_ref", "b_ref", "a_return_mean", "a_return_ci_low", "a_return_ci_high",
                       "b_return_mean", "b_return_ci_low", "b_return_ci_high", "episodes", "a_policy_id",
                       "b_policy_id", "experiment_id"]
    assert rows == [(cross.id, "3:adversary", "1:shared", 1.5, 1.25, 1.75, -1.5, -1.75, -1.25, 10, None, None,
                     experiment.id)]


def test_an_older_evaluations_table_gains_the_new_columns_at_the_start_and_keeps_its_rows(engine, tmp_path):
    with session_factory(engine)() as session, session.begin():
        job = Job(kind=JobKind.EVALUATE, spec={})
        session.add(job)
    with engine.begin() as conn:
        conn.execute(text("DROP VIEW crossplay"))
        conn.execute(text("DROP TABLE evaluations"))
        conn.execute(text(OLDER_EVALUATIONS.format(id_type="SERIAL" if engine.dialect.name == "postgresql"
                                                   else "INTEGER")))
        conn.execute(text(f"INSERT INTO evaluations (job_id, a_ref, b_ref, episodes, a_return_mean, b_return_mean, "
                          f"created_at) VALUES ({job.id}, '1:shared', '2:shared', 100, 0.5, -0.5, 7.0)"))
    assert not NEW_EVALUATION_COLUMNS & {column["name"] for column in inspect(engine).get_columns("evaluations")}
    # what `coordinator serve` runs at its start (the migration rule of coordinator.db)
    from coordinator.server import Coordinator

    Coordinator(engine.url.render_as_string(hide_password=False), str(tmp_path / "store"), insecure=True).close()
    found = {column["name"]: column for column in inspect(engine).get_columns("evaluations")}
    assert NEW_EVALUATION_COLUMNS <= set(found) and all(found[name]["nullable"] for name in NEW_EVALUATION_COLUMNS)
    columns, rows = read(engine, f"SELECT id, a_return_mean, {', '.join(sorted(NEW_EVALUATION_COLUMNS))} "
                                 "FROM evaluations")
    assert rows == [(1, 0.5) + (None,) * len(NEW_EVALUATION_COLUMNS)]
    assert read(engine, "SELECT COUNT(*) AS n FROM crossplay")[1] == [(0,)]
    with session_factory(engine)() as session, session.begin():
        session.add(Evaluation(job_id=job.id, a_ref="1:shared", b_ref="2:shared", episodes=2, a_return_mean=1.0,
                               b_return_mean=-1.0, a_return_std=0.5, a_return_ci_low=-3.5, a_return_ci_high=5.5))
    assert read(engine, "SELECT a_return_ci_high FROM evaluations WHERE id = 2")[1] == [(5.5,)]
