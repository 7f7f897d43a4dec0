"""The per-job progress bars of `pbrl jobs --watch` and `pbrl quickstart`."""

import io

from pbrl.progress import JobBars


def row(job_id, done, total, state="running", kind="pbrl", name=None):
    return {"job_id": job_id, "kind": kind, "name": name, "state": state, "timesteps_done": done,
            "timesteps_total": total}


def drawn(*updates) -> str:
    out = io.StringIO()
    bars = JobBars(file=out)
    for rows in updates:
        bars.update(rows)
    bars.close()
    return out.getvalue()


def test_a_bar_per_job_with_a_total_that_follows_the_rows():
    text = drawn([row(1, 0, 1000, name="victim"), row(2, None, None, kind="experiment"), row(3, 0, 500, "queued")],
                 [row(1, 600, 1000), row(3, 500, 500, "succeeded")])
    assert "job 1 pbrl victim" in text and "600/1.00k" in text
    assert "job 3 pbrl" in text and "500/500" in text and "100%" in text and "succeeded" in text
    assert "job 2" not in text  # an experiment has no timesteps of its own: its children have bars


def test_a_job_seen_mid_way_starts_its_bar_there_and_never_overshoots():
    text = drawn([row(7, 4000, 10_000)], [row(7, 12_000, 10_000, "succeeded")])
    assert "4.00k/10.0k" in text and "10.0k/10.0k" in text and "12.0k" not in text
