"""Faults the service must survive, each injected into real processes with real signals:

- a worker SIGKILLed (with its task process) while rollouts run, while a learner updates, and
  while a checkpoint set is half uploaded: the job finishes on another worker from the last
  complete checkpoint set, and the metrics the dead learner wrote after it are superseded;
- the coordinator SIGKILLed mid-job and restarted on the same database and store;
- a worker cut off from the network (its network namespace's link down; SIGSTOP where namespaces
  are unavailable) until its lease expired, then back: whatever it sends late is refused, nothing
  is applied twice;
- a checkpoint damaged in a worker's cache (fetched again) and in the store (the task fails,
  naming the checkpoint);
- a task that fails the same way every time (a non-finite loss): retried `max_attempts` times,
  then its job fails with the error while another job goes on.

The moments "while rollouts run" etc. are `worker.failpoints`: the worker freezes itself there and
the test kills it from outside. Heartbeat timeouts are shortened to keep each test in seconds.
"""

from __future__ import annotations

import contextlib
import signal
from pathlib import Path

import pytest

from harness import BIN, HEARTBEAT_TIMEOUT_S, check_results, curve_flags, make_keys, service, short_heartbeat_coordinator
from helpers import free_port, query, wait_for
import netns

EVERY = 400
PBRL = ["pbrl", "--env", "simple_push_comm10", "--timesteps", "1200", "--opponents", "2", "--side", "aggressor",
        "--checkpoint-every", str(EVERY)]
"""Six iterations of 200 steps; checkpoint sets at 400, 800 and 1200."""


def epochs_by_iteration(db: Path, job_id: int) -> dict[tuple[str, int], int]:
    return {(policy, it): epoch for policy, it, epoch in query(
        db, "SELECT m.policy_id, m.iteration, m.lease_epoch FROM metrics m JOIN policies p ON p.id = m.policy_id "
            "WHERE p.job_id = ?", job_id)}


def assert_superseded(before: dict, after: dict, resumed_from_iteration: int) -> None:
    """Rows the first lease wrote after its last complete checkpoint set were rewritten by the
    second lease; rows up to that set were kept."""
    late = {key: epoch for key, epoch in before.items() if key[1] > resumed_from_iteration}
    assert late, "the dead learner wrote no metrics after its last checkpoint: the test proves nothing"
    for key, epoch in before.items():
        if key[1] > resumed_from_iteration:
            assert after[key] > epoch, (key, epoch, after[key])
        else:
            assert after[key] == epoch, (key, epoch, after[key])


# (failpoint, hit): each lands in iteration 4, after the checkpoint set of iteration 2 (400 steps)
# and with iteration 3's metrics already written. A PBRL-2 iteration is 3 rollouts (each opponent's,
# then the protagonist's), 3 updates and, at a checkpoint, 3 uploads; "upload:5" freezes with the
# protagonist's and opponent_0's checkpoints at 800 stored but not opponent_1's, so the set at 800 is
# incomplete.
PHASES = {"rollout": ("rollout:10", 2), "update": ("update:12", 2), "upload": ("upload:5", 2)}


@pytest.mark.parametrize("phase", PHASES)
def test_a_worker_killed_in_each_phase_is_replaced_and_nothing_is_counted_twice(tmp_path, phase):
    failpoint, resumed_from_iteration = PHASES[phase]
    db = tmp_path / "pbrl.db"
    hit = tmp_path / "failpoint-hit"
    with service(tmp_path) as svc:
        host = short_heartbeat_coordinator(svc)
        svc.worker("doomed", host, env={"PBRL_FAILPOINT": failpoint, "PBRL_FAILPOINT_FILE": str(hit)})
        job = svc.submit(host, *PBRL)
        wait_for(hit.exists, 120, f"the worker to reach failpoint {failpoint}")
        svc.worker("rescuer", host)
        before = epochs_by_iteration(db, job)
        svc.kill("doomed")
        svc.wait(host, job)
        ((epoch, attempts),) = query(db, "SELECT lease_epoch, attempts FROM tasks WHERE job_id = ?", job)
    # Leased twice; the dead lease had checkpointed (at 400), so it did not count against the budget.
    assert (epoch, attempts) == (2, 1)
    check_results(db, {"pbrl": job}, {"pbrl": 1200}, EVERY)
    assert_superseded(before, epochs_by_iteration(db, job), resumed_from_iteration)


def test_the_coordinator_killed_mid_job_and_restarted_resumes_it(tmp_path):
    db = tmp_path / "pbrl.db"
    with service(tmp_path) as svc:
        host = short_heartbeat_coordinator(svc)
        for name in ("w1", "w2"):
            svc.worker(name, host)
        jobs = {"pbrl": svc.submit(host, *PBRL),
                "selfplay": svc.submit(host, "selfplay", "--env", "simple_push_comm10", "--timesteps", "1200",
                                       "--checkpoint-every", str(EVERY))}
        wait_for(lambda: query(db, "SELECT COUNT(*) FROM metrics")[0][0] >= 4, 120, "some iterations")
        svc.kill("coordinator")
        short_heartbeat_coordinator(svc, host, name="coordinator-restarted")
        for job_id in jobs.values():
            svc.wait(host, job_id)
        restarted_log = svc.log("coordinator-restarted")
    # The workers came back by themselves: the restarted coordinator heard every job end.
    assert all(f"of job {job_id} done" in restarted_log for job_id in jobs.values()), restarted_log
    check_results(db, jobs, {"pbrl": 1200, "selfplay": 1200}, EVERY)


def test_a_worker_cut_off_past_its_lease_has_its_late_results_refused(tmp_path, capsys):
    """With network namespaces the cut-off worker's link goes down: it trains on, unheard, and
    sends what it has when the link is back. Without them its processes are frozen (SIGSTOP)
    instead, the nearest loopback allows; the test says which it did."""
    db = tmp_path / "pbrl.db"
    usable, reason = netns.available()
    with service(tmp_path) as svc, contextlib.ExitStack() as stack:
        if usable:
            port = free_port()
            coordinator, hosts = stack.enter_context(netns.hosts(2))
            keys = make_keys(tmp_path, {"cut": "worker", "other": "worker", "cli": "user"})  # plaintext is for loopback only
            svc.client_flags = curve_flags(keys, "cli")
            svc.start("coordinator", coordinator.command(
                [str(BIN / "coordinator"), "serve", "--db", str(db), "--store", str(tmp_path / "store"), "--bind",
                 f"tcp://0.0.0.0:{port}", "--keys", str(keys), "--heartbeat-timeout", HEARTBEAT_TIMEOUT_S]))
            host, prefix = f"127.0.0.1:{port}", coordinator.command([])
            workers = dict(zip(["cut", "other"], hosts))

            def join(name):
                worker_host = workers[name]
                svc.start(name, worker_host.command(
                    [str(BIN / "worker"), "join", "--host", f"{worker_host.coordinator_address}:{port}", "--procs",
                     "1", "--cache", str(tmp_path / f"cache-{name}"), *curve_flags(keys, name)]))

            cut, heal = (lambda: workers["cut"].set_link(False)), (lambda: workers["cut"].set_link(True))
            how = f"link of netns {workers['cut'].namespace} down"
        else:
            host, prefix = short_heartbeat_coordinator(svc), []

            def join(name):
                svc.worker(name, host)

            cut, heal = (lambda: svc.signal("cut", signal.SIGSTOP)), (lambda: svc.signal("cut", signal.SIGCONT))
            how = f"SIGSTOP, since network namespaces are unavailable ({reason})"
        with capsys.disabled():
            print(f"\n[network cut] {how}")
        join("cut")
        job = svc.submit(host, *PBRL, prefix=prefix)
        wait_for(lambda: (query(db, "SELECT MAX(iteration) FROM metrics")[0][0] or 0) >= 3, 120, "three iterations")
        cut()
        (first_epoch,) = query(db, "SELECT lease_epoch FROM tasks WHERE job_id = ?", job)[0]
        join("other")
        wait_for(lambda: query(db, "SELECT lease_epoch FROM tasks WHERE job_id = ?", job)[0][0] > first_epoch, 60,
                 "the task to be leased again")
        heal()  # the cut-off worker sends what it has
        svc.wait(host, job, prefix=prefix)
        wait_for(lambda: "no longer held" in svc.log("cut"), 90, "the cut-off worker to be told its lease is gone")
        coordinator_log = svc.log("coordinator")
    check_results(db, {"pbrl": job}, {"pbrl": 1200}, EVERY)
    assert "no longer held" in coordinator_log
    # Everything after the resume point is the second lease's; nothing of the first was applied late.
    ((resumed_from,),) = query(db, "SELECT MAX(timesteps) FROM (SELECT c.timesteps FROM checkpoints c JOIN policies p "
                                   "ON p.id = c.policy_id WHERE p.job_id = ? AND c.lease_epoch = ? GROUP BY c.timesteps "
                                   "HAVING COUNT(*) = 3)", job, first_epoch)
    late = query(db, "SELECT COUNT(*) FROM metrics m JOIN policies p ON p.id = m.policy_id "
                     "WHERE p.job_id = ? AND m.lease_epoch = ? AND m.timesteps > ?", job, first_epoch, resumed_from)
    assert late == [(0,)]


def _blob_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and not p.name.startswith(".")]


def test_damaged_checkpoints_are_fetched_again_or_fail_the_task_by_name(tmp_path):
    db = tmp_path / "pbrl.db"
    selfplay = ["selfplay", "--env", "simple_push_comm10", "--timesteps", "400", "--checkpoint-every", "400"]
    with service(tmp_path) as svc:
        host = short_heartbeat_coordinator(svc)
        svc.worker("w", host)
        victim = svc.submit(host, *selfplay)
        svc.wait(host, victim)
        attack = ["attack", "--env", "simple_push_comm10", "--timesteps", "400", "--side", "defender",
                  "--victim", f"{victim}:adversary_0", "--checkpoint-every", "400"]
        svc.wait(host, svc.submit(host, *attack))
        (victim_sha,) = query(db, "SELECT sha256 FROM checkpoints WHERE policy_id = ?", f"{victim}:adversary_0")[0]

        # A damaged copy in the worker's cache: detected by its hash, fetched again, the attack runs.
        cached = [p for p in _blob_files(tmp_path / "cache-w") if victim_sha[2:] in p.name]
        assert cached
        cached[0].write_bytes(cached[0].read_bytes()[:100])
        svc.wait(host, svc.submit(host, *attack))
        assert cached[0].stat().st_size > 100

        # Damaged in the store (and gone from the cache): nothing good to fetch, so the task fails,
        # after its retries, with an error that names the checkpoint.
        stored = [p for p in _blob_files(tmp_path / "store") if victim_sha[2:] in p.name]
        stored[0].write_bytes(b"\0" + stored[0].read_bytes()[1:])
        cached[0].unlink()
        broken = svc.submit(host, *attack)
        svc.wait(host, broken, expect_success=False)
    ((state, error),) = query(db, "SELECT state, error FROM jobs WHERE id = ?", broken)
    assert state == "failed" and victim_sha in error


def test_a_deterministic_failure_is_retried_then_fails_its_job_alone(tmp_path):
    db = tmp_path / "pbrl.db"
    selfplay = ["selfplay", "--env", "simple_push_comm10", "--timesteps", "600", "--checkpoint-every", "200"]
    with service(tmp_path) as svc:
        host = short_heartbeat_coordinator(svc)
        svc.worker("w1", host)
        svc.worker("w2", host)
        # A value-loss weight of 1e300 (inf in float32) makes the first update's loss infinite, every time.
        doomed = svc.submit(host, *selfplay, "--set", "vf_coef=1e300")
        healthy = svc.submit(host, *selfplay)
        svc.wait(host, doomed, expect_success=False)
        svc.wait(host, healthy)
        shown = svc.pbrl("show", str(doomed), "--host", host)
    ((state, error),) = query(db, "SELECT state, error FROM jobs WHERE id = ?", doomed)
    ((attempts, max_attempts),) = query(db, "SELECT attempts, max_attempts FROM tasks WHERE job_id = ?", doomed)
    assert state == "failed" and "non-finite PPO loss" in error
    assert attempts == max_attempts
    assert "non-finite PPO loss" in shown.stdout
    check_results(db, {"healthy": healthy}, {"healthy": 600}, 200)
