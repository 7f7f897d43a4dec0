"""`pbrl quickstart`'s machinery end to end with a tiny experiment: the embedded coordinator, a real
`worker join` process, the experiment's jobs, the exploitability table, the report; a re-run after
a Ctrl-C resumes (finished jobs are not redone, nothing is submitted twice), and a re-run of a
finished experiment only reports it again. The real quickstart's size is measured by hand (README).
"""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import sys

from helpers import query, wait_for

TINY_EXPERIMENT = {
    "kind": "experiment", "name": "tiny-quickstart", "env": "simple_push_comm10", "preset": "fast",
    "victim_timesteps": 400, "attack_timesteps": 800, "selfplay": True, "pbrl_opponents": [2],
    "victim_seeds": [0], "adversary_seeds": [0], "victim_side": "aggressor", "attack_side": "defender",
    "checkpoint_every": 200,
    "overrides": {"batch_size": 200, "minibatch_size": 100, "num_envs": 8, "num_epochs": 2, "hidden_sizes": [32, 32]},
}
RUN = ("import json, sys; from pbrl.quickstart import run_quickstart; "
       "run_quickstart(sys.argv[1], progress=False, experiment=json.loads(sys.argv[2]))")


def command(out) -> list[str]:
    return [sys.executable, "-c", RUN, str(out), json.dumps(TINY_EXPERIMENT)]


def finished_training_jobs(db) -> int:
    """Training jobs that succeeded; 0 while the coordinator has not created its schema yet (the
    database file exists a moment before its tables do)."""
    if not db.exists():
        return 0
    try:
        return query(db, "SELECT COUNT(*) FROM jobs WHERE kind != 'experiment' AND state = 'succeeded'")[0][0]
    except sqlite3.OperationalError:
        return 0


def test_quickstart_runs_reports_and_resumes_after_an_interrupt(tmp_path):
    out = tmp_path / "qs"
    db = out / "pbrl.db"

    first = subprocess.Popen(command(out), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for(lambda: finished_training_jobs(db) >= 1, 240, "a first finished job")
    first.send_signal(signal.SIGINT)  # Ctrl-C: the worker gives its tasks back, the coordinator stops
    first.communicate(timeout=60)
    jobs_before = query(db, "SELECT id, state FROM jobs ORDER BY id")
    finished = [job for job, state in jobs_before if state == "succeeded"]

    second = subprocess.run(command(out), capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stdout + second.stderr
    assert [job for job, _ in query(db, "SELECT id, state FROM jobs ORDER BY id")] == [j for j, _ in jobs_before]
    for job in finished:  # done before the interrupt, not redone after it
        assert query(db, "SELECT attempts FROM tasks WHERE job_id = ?", job) == [(1,)]
    rows = query(db, "SELECT victim_kind, adversary_seed, timesteps_to_exploit FROM exploitability ORDER BY 1, 2")
    assert [(kind, seed) for kind, seed, _ in rows] == [("pbrl", 0), ("selfplay", 0)]
    assert "Exploitability on simple_push_comm10" in second.stdout
    assert second.stdout.count("not exploited") == sum(t is None for *_, t in rows)
    summary = out / "report" / "summary.md"
    assert summary.exists() and list((out / "report").glob("*.png"))
    # one episode per victim group, played from the store: self-play and PBRL-2
    assert sorted(p.name for p in (out / "report").glob("episode_*.gif")) == ["episode_pbrl2.gif", "episode_selfplay.gif"]

    # Finished: a third run submits nothing and reports the same table again.
    third = subprocess.run(command(out), capture_output=True, text=True, timeout=120)
    assert third.returncode == 0, third.stdout + third.stderr
    table = lambda text: text[text.index("Exploitability"):text.index("report:")]  # noqa: E731
    assert table(third.stdout) == table(second.stdout)
    assert len(query(db, "SELECT id FROM jobs")) == len(jobs_before)
