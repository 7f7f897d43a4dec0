"""Progress bars for jobs: one tqdm bar per job (timesteps done / total, steps/s, ETA), fed with rows
of the `job_progress` view. Used by `pbrl jobs --watch` and `pbrl quickstart`.

The bars are redrawn from polled rows, not from the training loop: a bar starts at whatever the
job had done when it was first seen (`initial`), so its rate and ETA are what this watcher saw
happen, not the job's lifetime average distorted by a long wait in the queue.
"""

from __future__ import annotations

from typing import Any, TextIO

from tqdm import tqdm



class JobBars:
    """One bar per job with a timesteps total; jobs without one (an experiment, an evaluation)
    have none, their children do."""

    def __init__(self, file: TextIO | None = None, disable: bool = False):
        self._bars: dict[int, tqdm] = {}
        self._file = file
        self._disable = disable

    def update(self, rows: list[dict[str, Any]]) -> None:
        for row in sorted(rows, key=lambda r: r["job_id"]):
            total = row.get("timesteps_total")
            if not total:
                continue
            done = min(row["timesteps_done"] or 0, total)
            bar = self._bars.get(row["job_id"])
            if bar is None:
                label = f"job {row['job_id']} {row['kind']}" + (f" {row['name']}" if row.get("name") else "")
                bar = tqdm(total=total, initial=done, desc=label, unit="step", unit_scale=True, dynamic_ncols=True,
                           position=len(self._bars), leave=True, file=self._file, disable=self._disable)
                self._bars[row["job_id"]] = bar
            bar.update(done - bar.n)
            bar.set_postfix_str(row["state"], refresh=False)
            bar.refresh()

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()
