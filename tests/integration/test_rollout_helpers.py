"""Rollout helpers end to end, on loopback with real processes: a training job that asks for a
helper runs without one when no other worker is free, and with one when another worker joins;
the helper (a process of the other worker) plays shares of the learner's rollouts over CURVE, and
both runs learn exactly the same, since the shares are fixed by the spec, not by who plays them."""

from __future__ import annotations

from harness import HELPER_PLAYED, service
from helpers import free_port, query, wait_for

METRICS = ("iteration", "timesteps", "episode_return_mean", "pg_loss", "v_loss", "entropy")


def curves(db, job_id: int) -> list[tuple]:
    return query(db, f"SELECT {', '.join(METRICS)} FROM metrics WHERE policy_id LIKE ? ORDER BY policy_id, iteration",
                 f"{job_id}:%")


def test_a_helper_on_another_worker_plays_shares_and_changes_nothing_learned(tmp_path):
    port = free_port()
    host = f"127.0.0.1:{port}"
    db = tmp_path / "pbrl.db"
    # Long enough (30 iterations, ~7 s alone) for the helper to start (spawn, torch: ~4 s, more when
    # the suite's other tests load the machine) and play many of them.
    job = ("selfplay", "--env", "simple_push_comm10", "--timesteps", "6000", "--rollout-helpers", "1")
    with service(tmp_path) as svc:
        svc.coordinator(f"tcp://{host}")
        svc.worker("worker1", host)
        alone = svc.submit(host, *job)  # no other worker: its one rollout process plays both shares
        svc.wait(host, alone)
        svc.worker("worker2", host)
        wait_for(lambda: query(db, "SELECT COUNT(*) FROM workers")[0][0] == 2, 30, "the second worker")
        helped = svc.submit(host, *job)  # one worker learns, the other helps
        svc.wait(host, helped)
        logs = svc.log("worker1") + svc.log("worker2")
    assert "rollout helper" in logs and HELPER_PLAYED.search(logs), logs[-4000:]
    assert curves(db, alone) and curves(db, alone) == curves(db, helped)
