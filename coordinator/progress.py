"""Jobs' progress: the rows `pbrl jobs` lists (`job_rows`: timesteps, steps/s, ETA, from the
`job_progress` view) and one tqdm bar per job (timesteps done / total, steps/s, ETA), fed with such
rows. Used by `pbrl jobs`, `pbrl quickstart` and `pbrl dashboard`.

The bars are redrawn from polled rows, not from the training loop: a bar starts at whatever the
job had done when it was first seen (`initial`), so its rate and ETA are what this watcher saw
happen, not the job's lifetime average distorted by a long wait in the queue.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, TextIO

from tqdm import tqdm

from coordinator.models import TERMINAL_JOB_STATES, JobKind, TaskState

JOBS_SQL = f"""
SELECT j.job_id, j.kind, j.name, j.state, j.parent_id, j.timesteps_done, j.timesteps_total, j.started_at,
       j.finished_at, (SELECT jobs.error FROM jobs WHERE jobs.id = j.job_id) AS error,
       (SELECT MAX(m.recorded_at) FROM metrics AS m WHERE m.job_id = j.job_id) AS last_metrics_at,
       CASE WHEN j.kind = '{JobKind.CROSSPLAY}' THEN (SELECT COUNT(*) FROM tasks AS t WHERE t.job_id = j.job_id
                                                  AND t.state = '{TaskState.SUCCEEDED}') END AS pairs_done,
       CASE WHEN j.kind = '{JobKind.CROSSPLAY}' THEN (SELECT COUNT(*) FROM tasks AS t WHERE t.job_id = j.job_id) END
           AS pairs_total
FROM job_progress AS j {{where}} ORDER BY j.job_id
"""


def job_rows(rows_of: Callable[[str], list[dict[str, Any]]], job_ids: Iterable[int] = ()) -> list[dict[str, Any]]:
    """The jobs `job_ids` (all when empty) as `pbrl jobs` lists them: the `job_progress` row, the
    job's error, `steps_per_s` and `eta_s` (None when unknown), and a crossplay job's progress in
    pairs, `pairs_done` of `pairs_total` (a task each; None for other jobs). `rows_of(sql)` runs one
    read-only query and returns its rows as dicts (a coordinator's Query, or a local read-only engine)."""
    job_ids = [int(i) for i in job_ids]
    where = f"WHERE j.job_id IN ({', '.join(map(str, job_ids))})" if job_ids else ""
    rows = rows_of(JOBS_SQL.format(where=where))
    for row in rows:
        # The rate is the job's own: timesteps done over the time from its start to its latest
        # metrics (a PBRL job's phases and an iteration's parts all count), so ETA is honest.
        elapsed = (row.pop("last_metrics_at") or 0) - (row["started_at"] or 0)
        done, total = row["timesteps_done"], row["timesteps_total"]
        rate = done / elapsed if row["started_at"] and elapsed > 0 and done else None
        row["steps_per_s"] = rate
        row["eta_s"] = ((total - done) / rate if rate and total and row["state"] not in TERMINAL_JOB_STATES
                        else None)
    return rows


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
