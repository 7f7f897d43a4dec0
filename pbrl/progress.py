"""Jobs' progress: the rows `pbrl jobs` lists (`job_rows`: timesteps, steps/s, ETA, from the
`job_progress` view) and one tqdm bar per job (timesteps done / total, steps/s, ETA), fed with such
rows. Used by `pbrl jobs`, `pbrl quickstart` and `pbrl dashboard`.

A spread job's learners (`spread_learners`: a row per policy, its task and its newest version) and
the phase they are in (`spread_phase`, the one derivation, for `pbrl jobs`, `pbrl show` and anyone
else), read from the tasks and checkpoints tables alone (`coordinator.phases`: a version exists when
its row does, and pruning always keeps a policy's newest).

The bars are redrawn from polled rows, not from the training loop: a bar starts at whatever the
job had done when it was first seen (`initial`), so its rate and ETA are what this watcher saw
happen, not the job's lifetime average distorted by a long wait in the queue.
"""

from __future__ import annotations

import json

from typing import Any, Callable, Iterable, TextIO

from tqdm import tqdm

from contract.jobs import PROTAGONIST
from coordinator.models import TERMINAL_JOB_STATES, JobKind, TaskState

JOBS_SQL = f"""
SELECT j.job_id, j.kind, j.name, j.state, j.parent_id, j.timesteps_done, j.timesteps_total, j.started_at,
       j.finished_at, (SELECT jobs.error FROM jobs WHERE jobs.id = j.job_id) AS error,
       (SELECT MAX(m.recorded_at) FROM metrics AS m WHERE m.job_id = j.job_id) AS last_metrics_at,
       CASE WHEN j.kind = '{JobKind.CROSSPLAY}' THEN (SELECT COUNT(*) FROM tasks AS t WHERE t.job_id = j.job_id
                                                  AND t.state = '{TaskState.SUCCEEDED}') END AS pairs_done,
       CASE WHEN j.kind = '{JobKind.CROSSPLAY}' THEN (SELECT COUNT(*) FROM tasks AS t WHERE t.job_id = j.job_id) END
           AS pairs_total,
       (SELECT COUNT(*) FROM tasks AS t WHERE t.job_id = j.job_id AND t.policy_id IS NOT NULL) AS learners
FROM job_progress AS j {{where}} ORDER BY j.job_id
"""

LEARNERS_SQL = """
SELECT t.job_id, p.slot, t.id AS task_id, t.state, t.lease_epoch, t.lease_owner AS worker,
       (SELECT MAX(c.iteration) FROM checkpoints AS c WHERE c.policy_id = t.policy_id) AS version, p.timesteps
FROM tasks AS t JOIN policies AS p ON p.id = t.policy_id WHERE t.job_id IN ({job_ids}) ORDER BY t.job_id, t.id
"""

MAX_NAMED = 8
"""the most learners a phase's text names (all of them are in `holding`)"""
STALE_REASON = ("queued: waiting for a worker with a free process; a spread job needs one free process per "
                "policy at once")


def job_rows(rows_of: Callable[[str], list[dict[str, Any]]], job_ids: Iterable[int] = ()) -> list[dict[str, Any]]:
    """The jobs `job_ids` (all when empty) as `pbrl jobs` lists them: the `job_progress` row, the
    job's error, `steps_per_s` and `eta_s` (None when unknown), a crossplay job's progress in
    pairs, `pairs_done` of `pairs_total` (a task each; None for other jobs), and a spread job's
    `learners` (how many; 0 for other jobs) and, while it runs, its `phase` (`spread_phase`; None
    otherwise). `rows_of(sql)` runs one read-only query and returns its rows as dicts (a
    coordinator's Query, or a local read-only engine)."""
    job_ids = [int(i) for i in job_ids]
    where = f"WHERE j.job_id IN ({', '.join(map(str, job_ids))})" if job_ids else ""
    rows = rows_of(JOBS_SQL.format(where=where))
    # Only running jobs' learners: a phase is what a job waits for, and it bounds the rows read.
    learners = spread_learners(rows_of, [row["job_id"] for row in rows
                                         if row["learners"] and row["state"] not in TERMINAL_JOB_STATES])
    for row in rows:
        found = learners.get(row["job_id"], [])
        # A reply cut at the query's row budget leaves a job with fewer learners than it has: no phase.
        row["phase"] = spread_phase(row["kind"], found) if found and len(found) == row["learners"] else None
        # The rate is the job's own: timesteps done over the time from its start to its latest
        # metrics (a PBRL job's phases and an iteration's parts all count), so ETA is honest.
        elapsed = (row.pop("last_metrics_at") or 0) - (row["started_at"] or 0)
        done, total = row["timesteps_done"], row["timesteps_total"]
        rate = done / elapsed if row["started_at"] and elapsed > 0 and done else None
        row["steps_per_s"] = rate
        row["eta_s"] = ((total - done) / rate if rate and total and row["state"] not in TERMINAL_JOB_STATES
                        else None)
    return rows


def spread_learners(rows_of: Callable[[str], list[dict[str, Any]]],
                    job_ids: Iterable[int]) -> dict[int, list[dict[str, Any]]]:
    """{job id: its learners, in task order} of the spread jobs among `job_ids` (the others have none):
    each learner's `slot`, `task_id`, task `state`, `lease_epoch`, `worker` (the task's lease owner:
    the one holding it, or that held it last), `version` (its policy's newest, None before version 0
    is published) and `timesteps` (its policy's, from its metrics)."""
    job_ids = [int(i) for i in job_ids]
    if not job_ids:
        return {}
    learners: dict[int, list[dict[str, Any]]] = {}
    for row in rows_of(LEARNERS_SQL.format(job_ids=", ".join(map(str, job_ids)))):
        learners.setdefault(row.pop("job_id"), []).append(row)
    return learners


def spread_phase(kind: str, learners: list[dict[str, Any]]) -> dict[str, Any]:
    """Where a spread job of `kind` (pbrl, selfplay) is, from its learners (`spread_learners`), by
    the phase protocol (`coordinator.phases`):

    - PBRL, with p the protagonist's newest version: phase 2 of iteration p once every opponent has
      published version p + 1 (the protagonist plays them), else phase 1 of iteration p, held up by
      the opponents still below p + 1;
    - self-play: iteration i, the lower of the two seats' versions; the seat ahead waits for the one
      at i;
    - before every learner published its version 0: starting, held up by those that have not.

    Returns `iteration` (None while starting), `phase` (1 or 2 for PBRL, else None), `holding` (the
    slots that other learners wait for; none while every learner has work, as self-play seats at
    the same version have), `stale` (those of them whose task is queued while another learner holds
    a lease: they wait for a worker with a free process), `done` (every learner's task succeeded:
    nothing is waited for) and `text`, the same for people."""
    by_slot = {learner["slot"]: learner for learner in learners}
    done = all(learner["state"] == TaskState.SUCCEEDED for learner in learners)
    unpublished = [learner["slot"] for learner in learners if learner["version"] is None]
    iteration = phase = None
    if done:
        holding, text = [], f"done: every learner finished ({_versions(learners)})"
    elif unpublished:
        holding = unpublished
        text = f"starting: {len(holding)} of {len(learners)} learners still to publish version 0 ({_named(holding)})"
    elif kind == JobKind.PBRL:
        iteration = by_slot[PROTAGONIST]["version"]
        opponents = [learner for learner in learners if learner["slot"] != PROTAGONIST]
        behind = [learner["slot"] for learner in opponents if learner["version"] < iteration + 1]
        if behind:
            phase, holding = 1, behind
            text = (f"iteration {iteration}, phase 1: {len(behind)} of {len(opponents)} opponents still to publish "
                    f"version {iteration + 1} ({_named(behind)})")
        else:
            phase, holding = 2, [PROTAGONIST]
            text = f"iteration {iteration}, phase 2: the protagonist plays the opponents' version {iteration + 1}"
    else:
        iteration = min(learner["version"] for learner in learners)
        holding = [learner["slot"] for learner in learners if learner["version"] == iteration]
        waiting = [learner["slot"] for learner in learners if learner["version"] > iteration]
        text = (f"iteration {iteration}: {_versions(learners)}"
                + (f" ({', '.join(waiting)} waits for {', '.join(holding)})" if waiting else ""))
    if len(holding) == len(learners):
        holding = []
    someone_runs = any(learner["state"] == TaskState.LEASED for learner in learners)
    stale = [slot for slot in holding if someone_runs and by_slot[slot]["state"] == TaskState.QUEUED]
    if stale:
        text += f"; stale: {_named(stale)} ({STALE_REASON})"
    elif not done and not any(learner["state"] in (TaskState.LEASED, TaskState.QUEUED) for learner in learners):
        text += "; stopped: every learner's task has ended"
    return {"iteration": iteration, "phase": phase, "holding": holding, "stale": stale, "done": done, "text": text}


def _named(items: list[str]) -> str:
    """`items` for a sentence, at most `MAX_NAMED` of them by name."""
    named = ", ".join(items[:MAX_NAMED])
    return named + (f" and {len(items) - MAX_NAMED} more" if len(items) > MAX_NAMED else "")


def _versions(learners: list[dict[str, Any]]) -> str:
    """Each learner's newest version, for a sentence ("agent_0 at 12, adversary_0 at 13")."""
    return _named([f"{learner['slot']} at {learner['version']}" for learner in learners])


class JobBars:
    """One bar per job with a timesteps total, or a crossplay's pairs total; jobs without one (an
    experiment, an evaluation) have none, their children do."""

    def __init__(self, file: TextIO | None = None, disable: bool = False):
        self._bars: dict[int, tqdm] = {}
        self._file = file
        self._disable = disable

    def update(self, rows: list[dict[str, Any]]) -> None:
        for row in sorted(rows, key=lambda r: r["job_id"]):
            total, done, unit = row.get("timesteps_total"), row.get("timesteps_done"), "step"
            if not total and row.get("pairs_total"):
                total, done, unit = row["pairs_total"], row["pairs_done"], "pair"
            if not total:
                continue
            done = min(done or 0, total)
            bar = self._bars.get(row["job_id"])
            if bar is None:
                label = f"job {row['job_id']} {row['kind']}" + (f" {row['name']}" if row.get("name") else "")
                bar = tqdm(total=total, initial=done, desc=label, unit=unit, unit_scale=True, dynamic_ncols=True,
                           position=len(self._bars), leave=True, file=self._file, disable=self._disable)
                self._bars[row["job_id"]] = bar
            bar.update(done - bar.n)
            bar.set_postfix_str(row["state"], refresh=False)
            bar.refresh()

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()


def job_details(rows_of: Callable[[str], list[dict[str, Any]]], job_id: int,
                lease_history: bool = True) -> dict[str, Any] | None:
    """What `pbrl show` says about one job (None when there is none): its row, policies, tasks,
    dependencies, children, results, checkpoints and leases; a spread job's `learners` (a row per
    policy, `spread_learners`; empty for other jobs) and `phase` (`spread_phase`;
    None for other jobs). `rows_of(sql)` runs one read-only query and returns its rows as dicts (a
    coordinator's Query, or a local `QueryEngine`).

    `leases`: one entry per (task, lease epoch) granted (`lease_history`: its worker and when it
    was claimed) or that recorded metrics or checkpoints: the iterations and timesteps it
    recorded, when, and whether it resumed (its first iteration is not the first). A database
    that no coordinator of this pbrl has served yet has no `lease_history` table (say
    `lease_history=False`), nor does one keep the leases granted before it had one: there the
    worker is known only for a task's current epoch (`tasks.lease_owner`)."""
    job_id = int(job_id)
    found = rows_of(f"SELECT * FROM jobs WHERE id = {job_id}")
    if not found:
        return None
    details = {
        "job": found[0],
        "policies": rows_of(f"SELECT id, slot, side, seed, env, timesteps, latest_checkpoint FROM policies "
                            f"WHERE job_id = {job_id} ORDER BY id"),
        "tasks": rows_of(f"SELECT id, kind, state, attempts, max_attempts, lease_owner, lease_epoch, "
                         f"last_error, result FROM tasks WHERE job_id = {job_id} ORDER BY id"),
        "depends_on": [r["depends_on_job_id"] for r in rows_of(
            f"SELECT depends_on_job_id FROM job_dependencies WHERE job_id = {job_id}")],
        "children": [r["id"] for r in rows_of(f"SELECT id FROM jobs WHERE parent_id = {job_id} ORDER BY id")],
        "exploitability": rows_of(f"SELECT * FROM exploitability WHERE attack_job_id = {job_id}"),
        "evaluations": rows_of(f"SELECT * FROM evaluations WHERE job_id = {job_id} ORDER BY id"),
        "checkpoints": rows_of(f"SELECT c.sha256, c.policy_id, c.timesteps, c.iteration, c.size_bytes, c.created_at, "
                               f"c.task_id, c.lease_epoch FROM checkpoints AS c JOIN policies AS p "
                               f"ON p.id = c.policy_id WHERE p.job_id = {job_id} ORDER BY c.policy_id, c.timesteps"),
    }
    # JSON columns come back as their stored text; show them as the structures they are.
    for row in [details["job"], *details["tasks"]]:
        for key in ("spec", "result"):
            if isinstance(row.get(key), str):
                row[key] = json.loads(row[key])
    details["leases"] = _leases(rows_of, job_id, details["tasks"], lease_history)
    details["learners"] = spread_learners(rows_of, [job_id]).get(job_id, [])
    details["phase"] = spread_phase(details["job"]["kind"], details["learners"]) if details["learners"] else None
    return details


def _leases(rows_of: Callable[[str], list[dict[str, Any]]], job_id: int,
            tasks: list[dict[str, Any]], lease_history: bool) -> list[dict[str, Any]]:
    """`job_details`' leases, ordered by task and epoch."""
    leases: dict[tuple[int, int], dict[str, Any]] = {}

    def lease(task_id: int, epoch: int) -> dict[str, Any]:
        return leases.setdefault((task_id, epoch), {
            "task_id": task_id, "lease_epoch": epoch, "first_iteration": None, "last_iteration": None,
            "timesteps": None, "first_recorded_at": None, "last_recorded_at": None, "checkpoints": 0,
            "worker": None, "claimed_at": None})

    for row in rows_of(f"SELECT task_id, lease_epoch, MIN(iteration) AS first_iteration, MAX(iteration) AS "
                       f"last_iteration, MAX(timesteps) AS timesteps, MIN(recorded_at) AS first_recorded_at, "
                       f"MAX(recorded_at) AS last_recorded_at FROM metrics WHERE job_id = {job_id} "
                       f"GROUP BY task_id, lease_epoch"):
        lease(row["task_id"], row["lease_epoch"]).update(row)
    for row in rows_of(f"SELECT c.task_id, c.lease_epoch, COUNT(*) AS checkpoints FROM checkpoints AS c "
                       f"JOIN policies AS p ON p.id = c.policy_id WHERE p.job_id = {job_id} "
                       f"GROUP BY c.task_id, c.lease_epoch"):
        lease(row["task_id"], row["lease_epoch"])["checkpoints"] = row["checkpoints"]
    if lease_history:
        for row in rows_of(f"SELECT h.task_id, h.lease_epoch, h.worker_id, h.claimed_at FROM lease_history AS h "
                           f"JOIN tasks AS t ON t.id = h.task_id WHERE t.job_id = {job_id}"):
            lease(row["task_id"], row["lease_epoch"]).update(worker=row["worker_id"], claimed_at=row["claimed_at"])
    for task in tasks:
        if (task["id"], task["lease_epoch"]) in leases and leases[task["id"], task["lease_epoch"]]["worker"] is None:
            leases[task["id"], task["lease_epoch"]]["worker"] = task["lease_owner"]
    for entry in leases.values():
        entry["resumed"] = bool(entry["first_iteration"] and entry["first_iteration"] > 1)
    return [leases[key] for key in sorted(leases)]
