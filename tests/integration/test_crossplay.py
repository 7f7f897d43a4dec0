"""Transfer through the service: an experiment with `transfer = true` run by a real `coordinator serve`,
a real `worker join` and a real SQLite file, at tiny timesteps. Its crossplay job waits for the attacks,
plays every adversary against every victim as one evaluate task per pair, and the `crossplay` view
holds, for every pair, exactly the numbers `worker.evaluation.evaluate` computes in this process from the
same checkpoints (read back from the coordinator's store) with the same seed.

One victim and two adversaries: two pairs. Every task is a process that imports torch first (~3 s,
more on a loaded machine), so each pair costs one; the grouping of victims by kind is tested on
the report's own database (tests/coordinator/test_report_crossplay.py)."""

from __future__ import annotations

import re

import torch
from harness import service
from helpers import free_port, query

from contract.store import BlobStore
from worker.evaluation import evaluate

EXPERIMENT = """
kind = "experiment"
name = "transfer"
env = "simple_push_comm10"
seed = 5
victim_timesteps = 400
attack_timesteps = 400
selfplay = true
victim_seeds = [0]
adversary_seeds = [0, 1]
victim_side = "aggressor"
transfer = true
transfer_episodes = 6
"""
STATISTICS = [f"{side}_return_{name}" for side in "ab" for name in ("mean", "std", "ci_low", "ci_high")]


def test_a_transfer_experiments_crossplay_equals_evaluate_in_process(tmp_path):
    host = f"127.0.0.1:{free_port()}"
    job_file = tmp_path / "transfer.toml"
    job_file.write_text(EXPERIMENT)
    with service(tmp_path) as svc:
        svc.coordinator(f"tcp://{host}")
        svc.worker("worker", host, extra=["--procs", "2"])
        experiment = svc.submit(host, "experiment", "--file", str(job_file))
        svc.wait(host, experiment)
        (cross,) = [job for (job,) in query(tmp_path / "pbrl.db", "SELECT id FROM jobs WHERE parent_id = ? AND "
                                                                   "kind = 'crossplay'", experiment)]
        listed = svc.pbrl("jobs", str(cross), "--host", host)
        shown = svc.pbrl("show", str(cross), "--host", host)
        # pbrl render fetches its checkpoints from the coordinator: a victim by JOB:SLOT, an adversary by SHA-256.
        (victim, adversary_sha), = query(tmp_path / "pbrl.db", "SELECT e.victim_policy_id, p.latest_checkpoint FROM "
                                         "exploitability_results AS e JOIN policies AS p ON p.id = e.adversary_policy_id "
                                         "ORDER BY e.attack_job_id LIMIT 1")
        gif = tmp_path / "episode.gif"
        rendered = svc.pbrl("render", "--env", "simple_push_comm10", "--a", victim, "--b", adversary_sha,
                            "--episodes", "1", "--max-steps", "10", "--out", str(gif), "--host", host)
        threads = {int(n) for n in re.findall(r"torch threads (\d+)", svc.log("worker"))}

    assert listed.returncode == 0 and re.search(rf"^{cross}\s+crossplay\s+transfer/crossplay\s+succeeded\s+2/2 pairs",
                                                listed.stdout, re.M), listed.stdout
    assert shown.returncode == 0 and "pairs        2 / 2 played (2 succeeded)" in shown.stdout, shown.stdout
    assert rendered.returncode == 0 and re.search(r"\b1 episodes?, \d+ frames", rendered.stdout), rendered.stderr
    assert gif.read_bytes()[:6] == b"GIF89a"
    db = tmp_path / "pbrl.db"
    # every adversary (A) against every attacked victim (B), after every attack
    adversaries = {a for (a,) in query(db, "SELECT adversary_policy_id FROM exploitability_results")}
    victims = {b for (b,) in query(db, "SELECT victim_policy_id FROM exploitability_results")}
    rows = query(db, f"SELECT v.a_ref, v.b_ref, v.episodes, {', '.join('e.' + s for s in STATISTICS)} "
                     "FROM crossplay AS v JOIN evaluations AS e ON e.job_id = v.job_id AND e.a_ref = v.a_ref AND "
                     "e.b_ref = v.b_ref WHERE v.experiment_id = ? ORDER BY v.a_ref, v.b_ref", experiment)
    assert {(a, b) for a, b, *_ in rows} == {(a, b) for a in adversaries for b in victims} and len(rows) == 2
    (last_attack,) = query(db, "SELECT MAX(finished_at) FROM jobs WHERE parent_id = ? AND kind = 'attack'", experiment)
    (started,) = query(db, "SELECT started_at FROM jobs WHERE id = ?", cross)  # its first pair's claim
    assert started[0] >= last_attack[0]

    # The same pairs in this process, on the worker's torch thread count, from the stored checkpoints.
    store = BlobStore(tmp_path / "store", create=False)
    latest = dict(query(db, "SELECT id, latest_checkpoint FROM policies"))
    (threads,) = threads
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for a, b, episodes, *stored in rows:
            direct = evaluate("simple_push_comm10", store.get(latest[a]), store.get(latest[b]), episodes=6, seed=5)
            assert episodes == direct["episodes"] == 6
            assert stored == [direct[name] for name in STATISTICS], (a, b)
            assert stored[1] > 0 and stored[2] < stored[0] < stored[3]  # a spread, and an interval around the mean
    finally:
        torch.set_num_threads(before)
