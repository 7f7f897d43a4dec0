"""Timesteps-to-exploit survives a resume: the number the project exists to measure.

An attack's worker is SIGKILLed after its adversary first beat the threshold and after a later
checkpoint; another worker resumes the attack from that checkpoint, so its task process never sees
the crossing. The exploitability row must still hold the first crossing of the stored curve: the
coordinator computes it from the metrics rows when the attack finishes, not from what the last
task process saw (which reported a later crossing, or none, before).
"""

from __future__ import annotations

import json

from harness import service
from helpers import free_port, query, wait_for

ENV = "simple_push_comm10"
ATTACK_TIMESTEPS = 4000  # 20 iterations of 200 env steps
EVERY = 200
ATTACK = ["attack", "--env", ENV, "--timesteps", str(ATTACK_TIMESTEPS), "--side", "defender", "--seed", "1",
          "--checkpoint-every", str(EVERY)]


def first_crossing(db, attack_job: int) -> tuple[int, int] | None:
    """(iteration, timesteps) of the first learning_curves row of the attack above its threshold, by SQL alone."""
    rows = query(db, "SELECT c.iteration, c.timesteps FROM learning_curves c JOIN exploitability e "
                     "ON e.attack_job_id = c.job_id WHERE c.job_id = ? AND c.episode_return_mean > e.threshold "
                     "ORDER BY c.iteration LIMIT 1", attack_job)
    return rows[0] if rows else None


def test_a_resumed_attack_reports_the_first_crossing_of_its_whole_curve(tmp_path):
    db = tmp_path / "pbrl.db"
    hit = tmp_path / "failpoint-hit"
    with service(tmp_path) as svc:
        host = f"127.0.0.1:{free_port()}"
        svc.coordinator(f"tcp://{host}", extra=["--heartbeat-timeout", "3"])
        svc.worker("steady", host)
        victim = svc.submit(host, "selfplay", "--env", ENV, "--timesteps", "1000", "--seed", "0")
        # An uninterrupted attack first: where its adversary crosses, so that the resumed one can be
        # killed after the crossing (the runs are deterministic: the same spec crosses at the same place).
        reference = svc.submit(host, *ATTACK, "--victim", f"{victim}:adversary_0")
        svc.wait(host, reference)
        crossing = first_crossing(db, reference)
        assert crossing is not None, "the reference adversary never beat its threshold: pick another --seed"
        crossed_at_iteration, crossed_at_timesteps = crossing
        assert crossed_at_iteration + 2 <= ATTACK_TIMESTEPS // EVERY, f"crossed too late to resume after it: {crossing}"
        svc.kill("steady")

        # The same attack on a worker that freezes before update number crossing + 2, with the
        # checkpoint after the crossing stored; killed there, it resumes on another worker.
        svc.worker("doomed", host, env={"PBRL_FAILPOINT": f"update:{crossed_at_iteration + 2}",
                                        "PBRL_FAILPOINT_FILE": str(hit)})
        resumed = svc.submit(host, *ATTACK, "--victim", f"{victim}:adversary_0")
        wait_for(hit.exists, 120, "the doomed worker to freeze after the crossing")
        svc.kill("doomed")
        svc.worker("rescuer", host)
        svc.wait(host, resumed)

    ((epoch, result),) = query(db, "SELECT lease_epoch, result FROM tasks WHERE job_id = ?", resumed)
    resumed_at = json.loads(result)["resumed_at"]
    assert epoch == 2 and resumed_at == (crossed_at_iteration + 1) * EVERY > crossed_at_timesteps
    ((stored,),) = query(db, "SELECT timesteps_to_exploit FROM exploitability WHERE attack_job_id = ?", resumed)
    assert first_crossing(db, resumed) == crossing
    assert stored == crossed_at_timesteps
    ((reference_stored,),) = query(db, "SELECT timesteps_to_exploit FROM exploitability WHERE attack_job_id = ?",
                                   reference)
    assert reference_stored == crossed_at_timesteps
