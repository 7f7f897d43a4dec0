"""`pbrl dashboard` (`pbrl.dashboard`) in process: its JSON routes against plain SQL on a
real database file (and a real PostgreSQL server when PBRL_TEST_POSTGRES_URL is set), the token
and Host checks, and that serving every page writes nothing. The pages in a real browser, over a
running job, are tests/integration/test_dashboard_browser.py.

The database: an experiment of one self-play victim and three attacks, two finished (with
exploitability rows, their adversaries logging at the same timesteps) and one running, resumed
once (lease epoch 2 on worker w1, after epoch 1 recorded iterations 1-2 and a checkpoint); a
second worker, lost.
"""

import hashlib
import json
import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from starlette.testclient import TestClient

from coordinator.db import init_db, make_engine, session_factory
from coordinator.models import (Checkpoint, ExploitabilityResult, Job, JobDependency, JobKind, JobState, Metric,
                                Policy, Task, TaskKind, TaskState, Worker, WorkerState)
from pbrl import dashboard, report

BIN = Path(sys.executable).parent
NOW = time.time()
STEP = 100
TOKEN = "a-token-of-the-tests-0123456789"


def build(engine) -> dict[str, int]:
    """The module docstring's database; the ids of its jobs by name."""
    init_db(engine)
    rng = np.random.default_rng(0)
    with session_factory(engine)() as session, session.begin():
        session.add_all([
            Worker(id="w1", hostname="host-a", cores=2, device="cpu", procs=1, last_heartbeat=NOW - 2),
            Worker(id="w2", hostname="host-b", cores=4, device="cpu", procs=2, last_heartbeat=NOW - 400,
                   state=WorkerState.LOST),
        ])

        def job(kind, name, parent=None, state=JobState.SUCCEEDED, total=None, started=None):
            row = Job(kind=kind, name=name, spec={"kind": str(kind)}, parent_id=parent, state=state,
                      timesteps_total=total, started_at=started)
            session.add(row)
            session.flush()
            return row

        def train(row, role, iterations, epochs=(1,), owner=None, state=TaskState.SUCCEEDED, first_recorded=None):
            policy = Policy(id=f"{row.id}:{role}", job_id=row.id, slot=role, side="agent_0", seed=0, env="simple_push")
            task = Task(job_id=row.id, kind=TaskKind.TRAIN, spec={}, state=state, lease_owner=owner,
                        lease_epoch=epochs[-1], lease_expires_at=NOW + 20 if state == TaskState.LEASED else None)
            session.add_all([policy, task])
            session.flush()
            per_epoch = -(-iterations // len(epochs))
            for iteration in range(1, iterations + 1):
                epoch = epochs[(iteration - 1) // per_epoch]
                recorded = (first_recorded or NOW - 500) + iteration
                session.add(Metric(policy_id=policy.id, iteration=iteration, job_id=row.id, timesteps=iteration * STEP,
                                   episode_return_mean=float(rng.normal(iteration, 1.0)), episode_count=4,
                                   task_id=task.id, lease_epoch=epoch, recorded_at=recorded))
                if iteration % per_epoch == 0:
                    session.add(Checkpoint(sha256=hashlib.sha256(f"{policy.id}{iteration}".encode()).hexdigest(),
                                           policy_id=policy.id, timesteps=iteration * STEP, iteration=iteration,
                                           size_bytes=1000, meta={}, task_id=task.id, lease_epoch=epoch))
            policy.timesteps = iterations * STEP
            row.timesteps_done = iterations * STEP
            session.flush()
            return policy, task

        experiment = job(JobKind.EXPERIMENT, "exp")
        victim_job = job(JobKind.SELFPLAY, "exp/victim", experiment.id, total=400, started=NOW - 900)
        victim, _ = train(victim_job, "shared", 4)
        victim_checkpoint = session.query(Checkpoint).filter_by(policy_id=victim.id, timesteps=400).one()
        ids = {"experiment": experiment.id, "victim": victim_job.id}
        for name, seed, first in (("attack-a", 0, 300), ("attack-b", 1, 500)):
            attack = job(JobKind.ATTACK, f"exp/{name}", experiment.id, total=800, started=NOW - 800)
            session.add(JobDependency(job_id=attack.id, depends_on_job_id=victim_job.id))
            adversary, _ = train(attack, "adversary", 8)
            session.add(ExploitabilityResult(
                attack_job_id=attack.id, victim_job_id=victim_job.id, victim_policy_id=victim.id,
                victim_checkpoint=victim_checkpoint.sha256, victim_kind=JobKind.SELFPLAY, population_size=None,
                side="agent_1", adversary_policy_id=adversary.id, adversary_seed=seed, threshold=0.5,
                timesteps_to_exploit=first, timesteps_to_exploit_held=first + 100, attack_timesteps=800))
            ids[name] = attack.id
        running = job(JobKind.ATTACK, "exp/attack-running", experiment.id, state=JobState.RUNNING, total=800,
                      started=NOW - 100)
        session.add(JobDependency(job_id=running.id, depends_on_job_id=victim_job.id))
        # 4 iterations under two epochs, the last recorded 50 s after the job started: 400 / 50 = 8 steps/s.
        train(running, "adversary", 4, epochs=(1, 2), owner="w1", state=TaskState.LEASED, first_recorded=NOW - 54)
        ids["running"] = running.id
    return ids


@pytest.fixture
def served(engine):
    """(a client of the dashboard over `engine`'s database, the job ids, the database URL)"""
    ids = build(engine)
    url = engine.url.render_as_string(hide_password=False)
    reader = dashboard.Reader(report.open_database(url))
    with TestClient(dashboard.create_app(reader), base_url="http://127.0.0.1:8765") as client:
        yield client, ids, engine
    reader.close()


def sql(engine, statement: str, *params) -> list[tuple]:
    """Rows by the DB-API driver itself, no pbrl reader in between."""
    raw = engine.raw_connection()
    try:
        cursor = raw.cursor()
        cursor.execute(statement.replace("?", "%s") if engine.dialect.name != "sqlite" else statement, params)
        return [tuple(row) for row in cursor.fetchall()]
    finally:
        raw.close()


def test_the_jobs_json_is_the_job_progress_rows_with_rates_and_dependencies(served):
    client, ids, engine = served
    listing = client.get("/api/jobs").json()
    expected = sql(engine, "SELECT id, kind, state, parent_id, timesteps_done, timesteps_total FROM jobs ORDER BY id")
    assert [(j["job_id"], j["kind"], j["state"], j["parent_id"], j["timesteps_done"], j["timesteps_total"])
            for j in listing["jobs"]] == expected
    by_id = {j["job_id"]: j for j in listing["jobs"]}
    running = by_id[ids["running"]]
    assert running["steps_per_s"] == pytest.approx(400 / 50, rel=1e-3)
    assert running["eta_s"] == pytest.approx((800 - 400) / (400 / 50), rel=1e-3)
    assert by_id[ids["attack-a"]]["eta_s"] is None  # finished
    assert running["depends_on"] == [ids["victim"]] and by_id[ids["victim"]]["depends_on"] == []
    assert listing["truncated"] is False


def test_a_jobs_json_holds_its_curves_checkpoints_and_leases(served):
    client, ids, engine = served
    page = client.get(f"/api/jobs/{ids['running']}").json()
    policy_id = f"{ids['running']}:adversary"
    (curve,) = page["curves"]
    rows = sql(engine, "SELECT timesteps, episode_return_mean FROM metrics WHERE policy_id = ? "
                       "AND episode_return_mean IS NOT NULL ORDER BY timesteps", policy_id)
    assert curve["policy_id"] == policy_id and list(zip(curve["timesteps"], curve["returns"])) == rows
    assert [(c["timesteps"], c["lease_epoch"]) for c in page["checkpoints"]] == sql(
        engine, "SELECT timesteps, lease_epoch FROM checkpoints WHERE policy_id = ? ORDER BY timesteps", policy_id)
    first, second = page["leases"]
    assert (first["lease_epoch"], first["first_iteration"], first["last_iteration"], first["resumed"],
            first["worker"], first["checkpoints"]) == (1, 1, 2, False, None, 1)
    assert (second["lease_epoch"], second["first_iteration"], second["last_iteration"], second["resumed"],
            second["worker"], second["timesteps"]) == (2, 3, 4, True, "w1", 400)
    assert page["progress"]["steps_per_s"] == pytest.approx(8, rel=1e-3)
    assert page["job"]["spec"] == {"kind": "attack"} and page["depends_on"] == [ids["victim"]]
    assert client.get("/api/jobs/999999").status_code == 404
    for path in ("/api/jobs/", "/jobs/", "/api/experiments/"):  # an id no column holds is no page
        assert client.get(path + "9" * 5000).status_code == 404, path


def test_an_experiments_json_is_the_reports_numbers(served):
    client, ids, engine = served
    page = client.get(f"/api/experiments/{ids['experiment']}").json()
    assert page["message"] is None and page["attacks_without_result"] == {"running": 1}
    (group,) = page["groups"]
    assert group["label"] == "self-play" and group["threshold"] == 0.5 and group["victim_timesteps"] == [400]
    assert [(a["attack_job_id"], a["timesteps_to_exploit"], a["timesteps_to_exploit_held"]) for a in group["attacks"]] \
        == sql(engine, "SELECT attack_job_id, timesteps_to_exploit, timesteps_to_exploit_held FROM exploitability "
                       "WHERE experiment_id = ? ORDER BY attack_job_id", ids["experiment"])
    (mean,) = sql(engine, "SELECT AVG(timesteps_to_exploit) FROM exploitability WHERE experiment_id = ?",
                  ids["experiment"])[0]
    assert group["timesteps_to_exploit"][0] == pytest.approx(mean)
    # The adversaries log at the same timesteps, so the band's mean is the plain mean at each one.
    averaged = sql(engine, "SELECT m.timesteps, AVG(m.episode_return_mean) FROM metrics AS m JOIN exploitability AS e "
                           "ON m.job_id = e.attack_job_id WHERE e.experiment_id = ? GROUP BY m.timesteps "
                           "ORDER BY m.timesteps", ids["experiment"])
    band = group["adversary_band"]
    assert band["timesteps"] == [t for t, _ in averaged] and band["curves"] == 2
    assert band["mean"] == pytest.approx([v for _, v in averaged])
    assert all(low <= mean <= high for low, mean, high in zip(band["low"], band["mean"], band["high"]))
    # the final return: the mean over the last 1% of the budget, here the last iteration alone
    finals = sql(engine, "SELECT episode_return_mean FROM metrics WHERE timesteps = 800 ORDER BY job_id")
    assert [a["final_return"] for a in group["attacks"]] == pytest.approx([v for (v,) in finals])
    assert client.get(f"/api/experiments/{ids['victim']}").status_code == 404  # not an experiment


def test_an_experiment_without_a_finished_attack_says_so(engine):
    init_db(engine)
    with session_factory(engine)() as session, session.begin():
        experiment = Job(kind=JobKind.EXPERIMENT, name="fresh", spec={})
        session.add(experiment)
        session.flush()
        session.add(Job(kind=JobKind.ATTACK, name="fresh/a", spec={}, parent_id=experiment.id, timesteps_total=800))
    reader = dashboard.Reader(report.open_database(engine.url.render_as_string(hide_password=False)))
    try:
        page = TestClient(dashboard.create_app(reader), base_url="http://localhost").get(
            f"/api/experiments/{experiment.id}").json()
    finally:
        reader.close()
    assert page["groups"] == [] and "no finished attack" in page["message"] and len(page["jobs"]) == 2


def test_the_workers_json_has_their_heartbeats_and_leases(served):
    client, ids, engine = served
    page = client.get("/api/workers").json()
    workers = {w["id"]: w for w in page["workers"]}
    assert workers["w1"]["state"] == "alive" and workers["w2"]["state"] == "lost"
    # Ages at the moment the page was read (the database was written when this module was imported).
    assert workers["w1"]["heartbeat_age_s"] == pytest.approx(page["now"] - (NOW - 2))
    assert workers["w2"]["heartbeat_age_s"] == pytest.approx(page["now"] - (NOW - 400))
    (lease,) = workers["w1"]["leases"]
    assert (lease["job_id"], lease["lease_epoch"]) == (ids["running"], 2) and workers["w2"]["leases"] == []


def test_every_page_is_served_with_plotly_from_the_installed_package(served):
    client, ids, _ = served
    for path in ("/", f"/jobs/{ids['running']}", f"/experiments/{ids['experiment']}", "/workers"):
        html = client.get(path)
        assert html.status_code == 200 and html.headers["content-type"].startswith("text/html")
        for src in ("/static/dashboard.js", "/static/dashboard.css"):
            assert src in html.text and client.get(src).status_code == 200
    from plotly.offline import get_plotlyjs, get_plotlyjs_version

    name = f"/static/plotly-{get_plotlyjs_version()}.min.js"
    assert name in html.text and "https://" not in html.text
    served_js = client.get(name)
    assert served_js.status_code == 200 and served_js.text == get_plotlyjs()


@pytest.fixture
def sqlite_database(tmp_path) -> tuple[Path, dict[str, int]]:
    path = tmp_path / "pbrl.db"
    engine = make_engine(str(path))
    ids = build(engine)
    engine.dispose()
    return path, ids


def test_serving_every_route_writes_nothing(sqlite_database):
    path, ids = sqlite_database
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    reader = dashboard.Reader(report.open_database(str(path)))
    try:
        client = TestClient(dashboard.create_app(reader), base_url="http://localhost")
        for route in ("/", "/api/jobs", f"/api/jobs/{ids['running']}", f"/api/jobs/{ids['experiment']}",
                      f"/api/experiments/{ids['experiment']}", "/api/workers", "/workers"):
            assert client.get(route).status_code == 200, route
        wal = path.with_name(path.name + "-wal")
        assert not wal.exists() or wal.stat().st_size == 0  # nothing was written, not even uncommitted
        with pytest.raises(dashboard.DashboardError, match="SELECT"):
            reader.rows("DELETE FROM jobs")
    finally:
        reader.close()
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before
    with sqlite3.connect(path) as con:
        assert con.execute("SELECT COUNT(*) FROM jobs").fetchone()[0] == len(ids)


def test_the_token_is_required_on_every_request(sqlite_database):
    path, ids = sqlite_database
    reader = dashboard.Reader(report.open_database(str(path)))
    try:
        app = dashboard.create_app(reader, token=TOKEN, allowed_hosts=None)
        client = TestClient(app, base_url="http://10.1.2.3:8765")
        for route in ("/", "/api/jobs", f"/api/jobs/{ids['running']}", "/static/dashboard.js", "/nowhere"):
            refused = client.get(route)
            assert refused.status_code == 401 and "token" in refused.text, route
        assert client.get("/api/jobs", headers={"Authorization": "Bearer not-the-token-at-all-0000"}).status_code == 401
        assert client.get("/api/jobs", params={"token": TOKEN[:-1] + "x"}).status_code == 401
        assert client.get("/api/jobs", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        # A browser: the token once in the URL, then its cookie, which the page's own requests carry.
        opened = client.get("/", params={"token": TOKEN})
        assert opened.status_code == 200
        assert f"{dashboard.TOKEN_COOKIE}={TOKEN}" in opened.headers["set-cookie"]
        assert "HttpOnly" in opened.headers["set-cookie"]
        assert client.get("/api/workers").status_code == 200  # the client kept the cookie
    finally:
        reader.close()


def test_a_dashboard_bound_to_another_loopback_address_answers_it(sqlite_database):
    path, _ = sqlite_database
    reader = dashboard.Reader(report.open_database(str(path)))
    try:
        app = dashboard.create_app(reader, allowed_hosts=dashboard.loopback_hosts("127.0.0.2"))
        for host, status in (("127.0.0.2:8765", 200), ("127.0.0.1:8765", 200), ("127.0.0.3:8765", 400)):
            assert TestClient(app, base_url=f"http://{host}").get("/api/jobs").status_code == status, host
        assert dashboard.loopback_hosts("::1") == dashboard.LOOPBACK_HOSTS
    finally:
        reader.close()


def test_a_loopback_dashboard_answers_only_loopback_host_names(sqlite_database):
    path, _ = sqlite_database
    reader = dashboard.Reader(report.open_database(str(path)))
    try:
        app = dashboard.create_app(reader)
        for host, status in (("127.0.0.1:8765", 200), ("localhost:8765", 200), ("[::1]:8765", 200),
                             ("rebound.example.com:8765", 400)):
            assert TestClient(app, base_url=f"http://{host}").get("/api/jobs").status_code == status, host
    finally:
        reader.close()


@pytest.mark.parametrize("bind, parsed", [("127.0.0.1:9000", ("127.0.0.1", 9000)), ("localhost", ("localhost", 8765)),
                                          ("[::1]:9001", ("::1", 9001)), (":9002", ("127.0.0.1", 9002))])
def test_bind_addresses(bind, parsed):
    assert dashboard.parse_bind(bind) == parsed


def test_only_loopback_is_served_without_a_token():
    for host in ("127.0.0.1", "127.0.0.5", "localhost", "::1"):
        dashboard.check_token(host, None)
    for host in ("0.0.0.0", "::", "192.168.1.10", "example.com"):
        with pytest.raises(dashboard.DashboardError, match="--token"):
            dashboard.check_token(host, None)
        dashboard.check_token(host, TOKEN)
    with pytest.raises(dashboard.DashboardError, match="16 to 256"):
        dashboard.check_token("0.0.0.0", "short")


def run_dashboard(*args):
    environment = {key: value for key, value in os.environ.items() if key != dashboard.TOKEN_ENV}
    return subprocess.run([BIN / "pbrl", "dashboard", *args], capture_output=True, text=True, timeout=60,
                          env=environment)


def test_the_command_refuses_to_expose_the_results_and_bad_input(tmp_path, sqlite_database):
    path, _ = sqlite_database
    exposed = run_dashboard("--db", str(path), "--bind", "0.0.0.0:8765")
    assert exposed.returncode == 2 and "--token" in exposed.stderr and "ssh -L 8765:127.0.0.1:8765" in exposed.stderr
    weak = run_dashboard("--db", str(path), "--bind", "0.0.0.0:8765", "--token", "abc")
    assert weak.returncode == 2 and "16 to 256" in weak.stderr
    bad_bind = run_dashboard("--db", str(path), "--bind", "127.0.0.1:http")
    assert bad_bind.returncode == 2 and "HOST:PORT" in bad_bind.stderr
    missing = run_dashboard("--db", str(tmp_path / "nothing.db"), "--bind", "127.0.0.1:0")
    assert missing.returncode == 1 and "no database at" in missing.stderr
    assert not (tmp_path / "nothing.db").exists()


def test_the_json_has_no_nan(served):
    """An interval that does not exist (one sample) is null, so that the browser's JSON.parse takes it."""
    client, ids, _ = served
    text = client.get(f"/api/experiments/{ids['experiment']}").text
    assert "NaN" not in text and json.loads(text)["groups"][0]["versus_selfplay"] is None
