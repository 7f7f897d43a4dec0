"""Spread jobs (`placement = "spread"`) on real processes: a learner task per policy, the coordinator
driving the phases, the versions travelling over ZeroMQ.

- PBRL-3 and two-policy self-play spread over 1, 2 and 3 workers write the metrics of `pbrl train`,
  bit for bit (timing fields aside), and keep the checkpoints of the job's cadence only;
- a worker holding one opponent's learner SIGKILLed mid-phase: that learner alone is leased again
  and resumes from its newest version while the others wait at the barrier; then the coordinator
  SIGKILLed while learners wait at a barrier, and restarted: the job finishes with the metrics of
  `pbrl train` still.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from harness import TINY, check_results, service, short_heartbeat_coordinator
from helpers import query, run_records, wait_for

EVERY = 400
TIMESTEPS = 600
"""three iterations of 200 steps; kept checkpoints at 400 and 600"""
PBRL = ["pbrl", "--env", "simple_push_comm10", "--timesteps", str(TIMESTEPS), "--opponents", "3", "--side", "aggressor",
        "--checkpoint-every", str(EVERY), "--seed", "5"]
SELFPLAY = ["selfplay", "--env", "simple_push_comm10", "--timesteps", str(TIMESTEPS), "--checkpoint-every", str(EVERY),
            "--seed", "5"]
COMPARED = ("iteration", "timesteps", "episode_count", "episode_return_mean", "episode_length_mean",
            "opponent_return_mean", "pg_loss", "v_loss", "entropy", "approx_kl", "clipfrac", "explained_variance",
            "kl_coef")
"""every stored field of a metrics row but the wall times (steps_per_s, rollout_s, learn_s)"""


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[str, dict[tuple[str, int], tuple]]:
    """`pbrl train`'s records of the two jobs, {kind: {(role, iteration): the compared fields}}, with one
    torch thread, as each task process of a worker with more processes than cores has. Run here, by
    `pbrl train`'s own entry point: this process has torch imported already."""
    import torch

    from pbrl.cli import pbrl_main

    out = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for args in (PBRL, SELFPLAY):
            run_dir = tmp_path_factory.mktemp(args[0])
            assert pbrl_main(["train", *args, *TINY, "--out", str(run_dir), "--no-progress"]) == 0
            out[args[0]] = {(r["policy_id"], r["iteration"]): tuple(r[k] for k in COMPARED)
                            for r in run_records(run_dir)}
    finally:
        torch.set_num_threads(threads)
    return out


def stored(db: Path, job_id: int) -> dict[tuple[str, int], tuple]:
    rows = query(db, f"SELECT p.slot, {', '.join('m.' + k for k in COMPARED)} FROM metrics m "
                     "JOIN policies p ON p.id = m.policy_id WHERE p.job_id = ?", job_id)
    return {(row[0], row[1]): tuple(row[1:]) for row in rows}


def learners(db: Path, job_id: int) -> dict[str, tuple[int, str]]:
    """role -> (lease epoch, worker) of each learner task of a job."""
    return {policy_id.split(":")[1]: (epoch, owner) for policy_id, epoch, owner in query(
        db, "SELECT policy_id, lease_epoch, lease_owner FROM tasks WHERE job_id = ?", job_id)}


def join(svc, db: Path, host: str, name: str, procs: int, env: dict | None = None) -> None:
    svc.worker(name, host, env=env, extra=["--procs", str(procs), "--name", name])

    def registered():
        try:
            return query(db, "SELECT 1 FROM workers WHERE id = ?", name)
        except sqlite3.OperationalError:  # the coordinator has not created its tables yet
            return False

    wait_for(registered, 60, f"worker {name} to register")


def test_spread_jobs_write_the_metrics_of_pbrl_train_on_one_two_and_three_workers(tmp_path, reference):
    db = tmp_path / "pbrl.db"
    with service(tmp_path) as svc:
        host = short_heartbeat_coordinator(svc)
        for workers in (1, 2, 3):
            # Six learners at once (PBRL-3's four, self-play's two): room for all on however many workers.
            join(svc, db, host, f"w{workers}", 6)
            jobs = {kind: svc.submit(host, *args, "--placement", "spread") for kind, args in
                    (("pbrl", PBRL), ("selfplay", SELFPLAY))}
            for job_id in jobs.values():
                svc.wait(host, job_id)
            for kind, job_id in jobs.items():
                assert stored(db, job_id) == reference[kind], (workers, kind)
            check_results(db, jobs, {"pbrl": TIMESTEPS, "selfplay": TIMESTEPS}, EVERY)
            held = {owner for job_id in jobs.values() for _, owner in learners(db, job_id).values()}
            assert len(held) == workers, (workers, held)
            assert len(learners(db, jobs["pbrl"])) == 4 and len(learners(db, jobs["selfplay"])) == 2


def test_a_killed_learner_resumes_alone_and_a_coordinator_killed_at_a_barrier_restarts(tmp_path, reference):
    """Two faults in one job (one service start for both, to keep the suite short): first a worker
    holding one opponent's learner, then the coordinator while learners wait at a barrier."""
    db = tmp_path / "pbrl.db"
    hit = tmp_path / "failpoint-hit"
    with service(tmp_path) as svc:
        host = short_heartbeat_coordinator(svc)
        job = svc.submit(host, *PBRL, "--placement", "spread")
        # One learner per heartbeat: the protagonist's and opponent_0's go to "steady", opponent_1's
        # to "doomed", which freezes in its second update (its version 1 published), then the rest.
        join(svc, db, host, "steady", 2)
        wait_for(lambda: len(query(db, "SELECT 1 FROM tasks WHERE job_id = ? AND state = 'leased'", job)) == 2, 60,
                 "two learners leased")
        join(svc, db, host, "doomed", 1, env={"PBRL_FAILPOINT": "update:2", "PBRL_FAILPOINT_FILE": str(hit)})
        wait_for(lambda: learners(db, job)["opponent_1"][1] == "doomed", 60, "opponent_1's learner on doomed")
        join(svc, db, host, "rescuer", 2)
        wait_for(hit.exists, 120, "opponent_1's learner in its second update")
        svc.kill("doomed")
        # The others wait at the barrier for opponent_1's version 2 until its successor publishes it;
        # the coordinator is killed while they do, and restarted on the same database and store.
        wait_for(lambda: "resumed pbrl at 200 timesteps" in svc.log("rescuer"), 120, "opponent_1 resumed")
        svc.kill("coordinator")
        short_heartbeat_coordinator(svc, host, name="coordinator-restarted")
        svc.wait(host, job)
        held = learners(db, job)
        worker_logs = svc.log("steady") + svc.log("rescuer")
    assert held.pop("opponent_1") == (2, "rescuer"), held
    assert all(epoch == 1 for epoch, _ in held.values()), held  # only that learner resumed
    assert "retrying VersionRequest" in worker_logs, worker_logs  # a learner was waiting when it died
    assert stored(db, job) == reference["pbrl"]
    check_results(db, {"pbrl": job}, {"pbrl": TIMESTEPS}, EVERY)
