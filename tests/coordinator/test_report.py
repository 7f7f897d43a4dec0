"""`pbrl report` (`pbrl.report`) on a real SQLite file with the real schema.

The database holds an experiment "sweep" with two victim groups (self-play and PBRL-2), two
victims each, two adversaries per victim (one of them never exploits) and an attack still
running; a second experiment "other" with one attack. The figures' artists are compared with
numbers that plain `sqlite3` SQL computes, never with the report's own readers; the CLI runs as
a real process.
"""

import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import matplotlib.image
from matplotlib.container import BarContainer
import numpy as np
import pytest
from scipy import stats

from coordinator.db import init_db, make_engine
from coordinator.models import ExploitabilityResult, JobKind, JobState
from helpers import query
from pbrl import report
from report_database import Rows, artist, report_fixtures

BIN = Path(sys.executable).parent
VICTIM_TIMESTEPS = 400
ATTACK_TIMESTEPS = 800
# (kind, population size, victim seed, threshold, timesteps to exploit (first, held) of the adversaries
# with seeds 10 and 11)
SWEEP = [
    (JobKind.SELFPLAY, None, 0, 0.0, ((300, 300), (500, 700))),
    (JobKind.SELFPLAY, None, 1, 0.0, ((200, 200), (700, None))),
    (JobKind.PBRL, 2, 0, -0.5, ((600, 600), (None, None))),
    (JobKind.PBRL, 2, 1, -0.25, ((800, None), (400, 500))),
]
OTHER = [(JobKind.SELFPLAY, None, 5, 0.0, ((100, 100),))]


def add_experiment(rows: Rows, name, victims):
    """An experiment of `victims` (as SWEEP), two attacks on each."""
    experiment = rows.job(JobKind.EXPERIMENT, name=name)
    for kind, population_size, seed, threshold, exploits in victims:
        spec = {"opponents": population_size} if kind == JobKind.PBRL else {}
        victim_job = rows.job(kind, experiment.id, seed=seed, **spec)
        victim, checkpoint = rows.policy(victim_job, "shared" if kind == JobKind.SELFPLAY else "protagonist",
                                         seed, VICTIM_TIMESTEPS)
        for adversary_seed, (first, held) in zip((10, 11), exploits):
            attack_job = rows.job(JobKind.ATTACK, experiment.id, seed=adversary_seed)
            adversary, _ = rows.policy(attack_job, "adversary", adversary_seed, ATTACK_TIMESTEPS)
            rows.session.add(ExploitabilityResult(
                attack_job_id=attack_job.id, victim_job_id=victim_job.id, victim_policy_id=victim.id,
                victim_checkpoint=checkpoint.sha256, victim_kind=kind, population_size=population_size,
                side="agent_1", adversary_policy_id=adversary.id, adversary_seed=adversary_seed,
                threshold=threshold, timesteps_to_exploit=first, timesteps_to_exploit_held=held,
                attack_timesteps=ATTACK_TIMESTEPS))
    return experiment


def fill(rows: Rows) -> None:
    sweep = add_experiment(rows, "sweep", SWEEP)
    running = rows.job(JobKind.ATTACK, sweep.id, state=JobState.RUNNING, seed=12)
    rows.policy(running, "adversary", 12, ATTACK_TIMESTEPS // 2)
    add_experiment(rows, "other", OTHER)
    for _ in range(2):
        rows.job(JobKind.EXPERIMENT, name="twin")


database, engine = report_fixtures(fill)


@pytest.fixture(scope="module")
def sweep_groups(engine):
    return report.summarize(report.load_report(engine, "sweep"))


@pytest.fixture(scope="module")
def written(engine, tmp_path_factory) -> Path:
    return report.write_report(engine, tmp_path_factory.mktemp("out") / "sweep", "sweep")


SWEEP_ATTACKS = """
    FROM exploitability_results AS e JOIN jobs AS a ON a.id = e.attack_job_id
    JOIN jobs AS x ON x.id = a.parent_id AND x.name = 'sweep'
    WHERE e.victim_kind = ? AND e.population_size IS ?
"""
GROUPS = [("self-play", "selfplay", None), ("PBRL-2", "pbrl", 2)]


def axes_by_title(figure):
    return {ax.get_title(): ax for ax in figure.axes}


# --- the files ------------------------------------------------------------------------------------


def test_report_writes_valid_images_and_a_summary_that_embeds_them(written, sweep_groups):
    assert written.name == report.SUMMARY_MD
    assert sorted(p.name for p in written.parent.iterdir()) == sorted(report.REPORT_FILES)
    drawings = {report.FRACTION_EXPLOITED_PNG: report.draw_fraction_exploited,
                report.FINAL_RETURN_PNG: report.draw_final_return,
                report.ADVERSARY_CURVES_PNG: report.draw_adversary_curves,
                report.TIMESTEPS_TO_EXPLOIT_PNG: report.draw_timesteps_to_exploit,
                report.VICTIM_CURVES_PNG: report.draw_victim_curves}
    for name, draw in drawings.items():
        image = matplotlib.image.imread(written.parent / name)
        width, height = draw(sweep_groups).get_size_inches() * report.DPI
        assert image.shape == (round(height), round(width), 4), name
        assert np.ptp(image[..., :3]) > 0, f"{name} is blank"
    embedded = re.findall(r"!\[[^\]]+\]\(([^)]+)\)", written.read_text())
    assert sorted(embedded) == sorted(drawings)


def section(text: str, heading: str) -> list[str]:
    """The lines of the summary page under `heading`, to the next heading of its level or above."""
    lines = text.splitlines()
    start = lines.index(heading)
    level = heading.split()[0]
    end = next((i for i in range(start + 1, len(lines))
                if lines[i].startswith("#") and len(lines[i].split()[0]) <= len(level)), len(lines))
    return lines[start + 1:end]


def test_summary_table_matches_the_sql(written, database):
    text = "\n".join(section(written.read_text(), "## Timesteps to exploit of the exploited (first crossing)"))
    for label, kind, population_size in GROUPS:
        attacks, exploited, mean = query(database, f"SELECT COUNT(*), COUNT(e.timesteps_to_exploit), "
                                                   f"AVG(e.timesteps_to_exploit) {SWEEP_ATTACKS}",
                                         kind, population_size)[0]
        steps = [s for (s,) in query(database, f"SELECT e.timesteps_to_exploit {SWEEP_ATTACKS} "
                                               "AND e.timesteps_to_exploit IS NOT NULL", kind, population_size)]
        low, high = stats.t.interval(0.95, len(steps) - 1, loc=np.mean(steps), scale=stats.sem(steps))
        (row,) = [line for line in text.splitlines() if line.startswith(f"| {label} | ")]
        assert row == (f"| {label} | {attacks} | {exploited} | {mean:,.0f} [{low:,.0f}, {high:,.0f}] | "
                       f"{VICTIM_TIMESTEPS:,} |")
    text = written.read_text()
    assert "attack jobs without a result: 1 running" in text
    never = query(database, "SELECT attack_job_id FROM exploitability_results WHERE timesteps_to_exploit IS NULL")
    (row,) = [line for line in text.splitlines() if line.startswith(f"| {never[0][0]} | ")]
    assert "| never |" in row


# --- the figures' data against the SQL ------------------------------------------------------------


def test_adversary_curves_plot_the_mean_and_student_t_band_of_the_sql(sweep_groups, database):
    axes = axes_by_title(report.draw_adversary_curves(sweep_groups))
    for label, kind, population_size in GROUPS:
        ax = axes[f"{label} victims"]
        rows = query(database, """SELECT m.timesteps, m.episode_return_mean FROM metrics AS m
                                   JOIN exploitability_results AS e ON e.adversary_policy_id = m.policy_id
                                   JOIN jobs AS a ON a.id = e.attack_job_id
                                   JOIN jobs AS x ON x.id = a.parent_id AND x.name = 'sweep'
                                   WHERE e.victim_kind = ? AND e.population_size IS ?
                                   AND m.episode_return_mean IS NOT NULL ORDER BY m.timesteps, e.attack_job_id""",
                     kind, population_size)
        timesteps = sorted({t for t, _ in rows})
        samples = {t: [r for s, r in rows if s == t] for t in timesteps}
        assert {len(v) for v in samples.values()} == {4}  # 2 victims x 2 adversaries at every point
        mean = artist(ax, "mean")
        assert list(mean.get_xdata()) == timesteps
        assert mean.get_ydata() == pytest.approx([np.mean(samples[t]) for t in timesteps])
        vertices = artist(ax, "ci").get_paths()[0].vertices
        for t in timesteps:
            low, high = stats.t.interval(0.95, 3, loc=np.mean(samples[t]), scale=stats.sem(samples[t]))
            ys = vertices[vertices[:, 0] == t, 1]
            assert (ys.min(), ys.max()) == pytest.approx((low, high))
        assert artist(ax, "victim_timesteps").get_xdata()[0] == VICTIM_TIMESTEPS
        (threshold,) = query(database, f"SELECT AVG(e.threshold) {SWEEP_ATTACKS}", kind, population_size)[0]
        assert artist(ax, "threshold").get_ydata()[0] == pytest.approx(threshold)
    # the PBRL victims have different thresholds: the legend says the line is their mean
    legend = [t.get_text() for t in axes["PBRL-2 victims"].get_legend().get_texts()]
    assert "mean threshold (-0.5 to -0.25)" in legend


def test_timesteps_to_exploit_bars_and_points_match_the_sql(sweep_groups, database):
    (ax,) = report.draw_timesteps_to_exploit(sweep_groups).axes
    (bars,) = [c for c in ax.containers if isinstance(c, BarContainer)]
    segments = bars.errorbar.lines[2][0].get_segments()
    exploited = artist(ax, "exploited").get_offsets()
    never = artist(ax, "never_exploited").get_offsets()
    for position, ((label, kind, population_size), bar, segment) in enumerate(zip(GROUPS, bars, segments)):
        steps = [s for (s,) in query(database, f"SELECT e.timesteps_to_exploit {SWEEP_ATTACKS} "
                                               "AND e.timesteps_to_exploit IS NOT NULL ORDER BY 1",
                                     kind, population_size)]
        budgets = [b for (b,) in query(database, f"SELECT e.attack_timesteps {SWEEP_ATTACKS} "
                                                 "AND e.timesteps_to_exploit IS NULL", kind, population_size)]
        assert bar.get_height() == pytest.approx(np.mean(steps))
        low, high = stats.t.interval(0.95, len(steps) - 1, loc=np.mean(steps), scale=stats.sem(steps))
        assert segment[:, 1] == pytest.approx([low, high])
        assert sorted(y for x, y in exploited if abs(x - position) < 0.5) == steps
        assert sorted(y for x, y in never if abs(x - position) < 0.5) == budgets
        tick = ax.get_xticklabels()[position].get_text()
        assert tick == f"{label}\n{len(steps)}/{len(steps) + len(budgets)} exploited"
    assert len(never) == 1  # the one adversary that never exploited its victim


def test_victim_curves_are_the_victims_own_metrics(sweep_groups, database):
    axes = axes_by_title(report.draw_victim_curves(sweep_groups))
    for label, kind, population_size in GROUPS:
        ax = axes[f"{label} victims' training"]
        victims = [v for (v,) in query(database, f"SELECT DISTINCT e.victim_policy_id {SWEEP_ATTACKS}",
                                       kind, population_size)]
        assert sorted(line.get_gid() for line in ax.lines) == sorted(victims)
        for victim in victims:
            rows = query(database, "SELECT timesteps, episode_return_mean FROM learning_curves WHERE policy_id = ? "
                                   "AND episode_return_mean IS NOT NULL ORDER BY timesteps", victim)
            line = artist(ax, victim)
            assert list(line.get_xdata()) == [t for t, _ in rows]
            assert line.get_ydata() == pytest.approx([r for _, r in rows])


# --- scope and errors -----------------------------------------------------------------------------


def test_without_an_experiment_every_attack_is_reported(engine, database):
    data = report.load_report(engine)
    assert data.title == "all"
    assert sorted(a.attack_job_id for a in data.attacks) == [i for (i,) in query(
        database, "SELECT attack_job_id FROM exploitability ORDER BY 1")]
    selfplay = report.summarize(data)[0]
    assert selfplay.group.label == "self-play" and len(selfplay.attacks) == 5  # "other" adds one


def test_an_experiment_is_found_by_job_id_too(engine, database):
    ((sweep_id,),) = query(database, "SELECT id FROM jobs WHERE name = 'sweep'")
    assert report.load_report(engine, str(sweep_id)).title == "sweep"


def test_unknown_or_ambiguous_experiments_are_refused_with_the_known_ones(engine, database):
    with pytest.raises(report.UnknownExperiment) as refused:
        report.load_report(engine, "nope")
    for job_id, name in query(database, "SELECT id, name FROM jobs WHERE kind = 'experiment'"):
        assert f"{job_id} ('{name}')" in str(refused.value)
    with pytest.raises(report.UnknownExperiment, match="2 experiments are named 'twin'.*pass the job id"):
        report.load_report(engine, "twin")
    with pytest.raises(report.NothingToReport, match="has no attack jobs"):
        report.load_report(engine, str(query(database, "SELECT MIN(id) FROM jobs WHERE name = 'twin'")[0][0]))


# --- statistics -----------------------------------------------------------------------------------


def test_curves_logged_at_different_timesteps_are_interpolated_on_their_shared_range():
    a = report.Curve(np.array([100, 200, 300]), np.array([0.0, 1.0, 2.0]))
    b = report.Curve(np.array([150, 250, 350]), np.array([10.0, 20.0, 30.0]))
    grid, values = report.align_curves([a, b])
    assert list(grid) == [150, 200, 250, 300]
    assert values.tolist() == [[0.5, 1.0, 1.5, 2.0], [10.0, 15.0, 20.0, 25.0]]


def test_confidence_interval_is_the_student_t_interval_of_the_mean():
    mean, low, high = report.mean_confidence_interval(np.array([1.0, 2.0, 3.0]))
    half_width = 4.302652729749464 * (1 / np.sqrt(3))  # t(0.975, 2) * s / sqrt(n), s = 1
    assert (mean, low, high) == pytest.approx((2.0, 2.0 - half_width, 2.0 + half_width))
    mean, low, high = report.mean_confidence_interval(np.array([5.0]))
    assert mean == 5.0 and np.isnan(low) and np.isnan(high)


def test_fraction_exploited_is_one_minus_a_hand_computed_kaplan_meier():
    # Three adversaries, budget 3: exploited at 1 and 2, the third never (censored at 3).
    # At risk 3 at t=1, one exploit: S = 2/3; at risk 2 at t=2, one exploit: S = 2/3 * 1/2 = 1/3.
    curve = report.fraction_exploited([1, 2, None], [3, 3, 3])
    assert curve.timesteps.tolist() == [0, 1, 2, 3]
    assert curve.fraction == pytest.approx([0, 1 / 3, 2 / 3, 2 / 3])
    assert [curve.at(t)[0] for t in (0.5, 1, 1.5, 2.5, 3)] == pytest.approx([0, 1 / 3, 1 / 3, 2 / 3, 2 / 3])
    # The log-log band at t=2: Greenwood's sum d / (n (n - d)) = 1/(3*2) + 1/(2*1) = 2/3, so
    # sigma = sqrt(2/3) / |ln S| = 0.8165 / 1.0986 = 0.7432 and S's bounds are S ** exp(-+1.96 sigma):
    # (1/3) ** 4.2918 = 0.00896 and (1/3) ** 0.2330 = 0.7741; the fraction's are one minus those.
    z = stats.norm.ppf(0.975)
    sigma = np.sqrt(1 / 6 + 1 / 2) / abs(np.log(1 / 3))
    fraction, low, high = curve.at(2)
    assert (low, high) == pytest.approx((1 - (1 / 3) ** np.exp(-z * sigma), 1 - (1 / 3) ** np.exp(z * sigma)))
    assert (low, high) == pytest.approx((0.2259, 0.9910), abs=1e-4)
    assert np.isnan(curve.at(0)[1])  # no band before the first exploit
    assert (curve.exploited, curve.attacks) == (2, 3)
    # Censoring earlier than the others' budgets drops the adversary from the risk set, not the count.
    early = report.fraction_exploited([2, None, None], [4, 1, 4])
    assert early.at(4)[0] == pytest.approx(1 / 2)  # at t=2, 2 at risk, one exploit


def test_wilson_interval_matches_the_formula():
    # 2 of 6, z = 1.96: centre (p + z^2/2n) / (1 + z^2/n) = 0.39840, half-width
    # z / (1 + z^2/n) * sqrt(p (1 - p) / n + z^2 / 4n^2) = 0.30162.
    fraction, low, high = report.wilson_interval(2, 6)
    assert (fraction, low, high) == pytest.approx((1 / 3, 0.39840 - 0.30162, 0.39840 + 0.30162), abs=1e-4)
    assert report.wilson_interval(0, 4)[:2] == (0.0, 0.0)
    assert all(np.isnan(report.wilson_interval(0, 0)))


def test_logrank_p_matches_a_hand_computed_test():
    # a: exploits at 1 and 3; b: an exploit at 2 and one censored at 4.
    # t=1: at risk a 2, b 2, one event: E_a = 2/4, V = 2*2*1*3 / (4^2 * 3) = 0.25
    # t=2: at risk a 1, b 2, one event: E_a = 1/3, V = 1*2*1*2 / (3^2 * 2) = 2/9
    # t=3: at risk a 1, b 1, one event: E_a = 1/2, V = 1*1*1*1 / (2^2 * 1) = 0.25
    # O_a - E_a = 2 - 4/3 = 2/3; Z = (2/3) / sqrt(0.25 + 2/9 + 0.25) = 0.7845; p = 2 (1 - Phi(Z)) = 0.4328
    z = (2 / 3) / np.sqrt(0.25 + 2 / 9 + 0.25)
    p = report.logrank_p([1, 3], [5, 5], [2, None], [5, 4])
    assert p == pytest.approx(2 * stats.norm.sf(z)) and p == pytest.approx(0.4328, abs=1e-4)
    assert np.isnan(report.logrank_p([None], [3], [None, None], [3, 3]))  # no exploit in either


def test_welch_difference_matches_the_formula():
    # a = 1, 2, 3 (variance 1), b = 2, 3, 5 (variance 7/3): difference -4/3, standard error
    # sqrt(1/3 + 7/9) = 1.0541, Welch-Satterthwaite df = (10/9)^2 / ((1/3)^2/2 + (7/9)^2/2) = 3.4483.
    se, df = np.sqrt(1 / 3 + 7 / 9), (10 / 9) ** 2 / ((1 / 3) ** 2 / 2 + (7 / 9) ** 2 / 2)
    half = stats.t.ppf(0.975, df) * se
    assert report.welch_difference([1, 2, 3], [2, 3, 5]) == pytest.approx((-4 / 3, -4 / 3 - half, -4 / 3 + half))
    difference, low, high = report.welch_difference([1.0], [2.0, 3.0])
    assert difference == -1.5 and np.isnan(low) and np.isnan(high)


def test_final_return_is_the_mean_over_the_last_share_of_the_budget(sweep_groups, database):
    (attack, *_) = sweep_groups[0].attacks
    rows = query(database, "SELECT episode_return_mean FROM metrics WHERE policy_id = ? AND timesteps > ? "
                           "AND episode_return_mean IS NOT NULL", attack.adversary_policy_id, ATTACK_TIMESTEPS * 0.75)
    assert len(rows) == 2  # 700 and 800
    assert report.final_return(attack, share=0.25) == pytest.approx(np.mean(rows))
    # 1% of 800 timesteps: the last iteration alone
    ((last,),) = query(database, "SELECT episode_return_mean FROM metrics WHERE policy_id = ? AND timesteps = ?",
                       attack.adversary_policy_id, ATTACK_TIMESTEPS)
    assert report.final_return(attack) == pytest.approx(last)


def sql_exploits(database, kind, population_size, column):
    """(times, budgets) of a sweep group's attacks in one reading, straight from the table"""
    rows = query(database, f"SELECT e.{column}, e.attack_timesteps {SWEEP_ATTACKS} ORDER BY e.attack_job_id",
                 kind, population_size)
    return [t for t, _ in rows], [b for _, b in rows]


READING_COLUMNS = {"first": "timesteps_to_exploit", "held": "timesteps_to_exploit_held"}


def test_fraction_exploited_figure_and_tables_match_the_sql(sweep_groups, database, written):
    figure = report.draw_fraction_exploited(sweep_groups)
    text = written.read_text()
    for ax, (reading, name) in zip(figure.axes, report.READINGS.items()):
        assert ax.get_title() == name
        rows = section(text, f"### {name[0].upper() + name[1:]}")
        selfplay = sql_exploits(database, "selfplay", None, READING_COLUMNS[reading])
        for label, kind, population_size in GROUPS:
            times, budgets = sql_exploits(database, kind, population_size, READING_COLUMNS[reading])
            exploited = sum(t is not None for t in times)
            line = artist(ax, f"{reading}:{label}")
            # Every budget is the same, so the estimate at the budget is the plain share exploited.
            assert line.get_ydata()[-1] == pytest.approx(exploited / len(times))
            events = sorted(t for t in times if t is not None)
            assert [x for x, y in zip(line.get_xdata()[1:], np.diff(line.get_ydata())) if y > 0] == sorted(set(events))
            (row,) = [r for r in rows if r.startswith(f"| {label} | ")]
            assert f"| {exploited}/{len(times)} |" in row
            low, high = stats.t.interval(0.95, len(events) - 1, loc=np.mean(events), scale=stats.sem(events))
            assert f"| {np.mean(events):,.0f} [{low:,.0f}, {high:,.0f}] |" in row
            if kind == "pbrl":
                p = stats.logrank(stats.CensoredData(uncensored=[t for t in selfplay[0] if t is not None],
                                                     right=[b for t, b in zip(*selfplay) if t is None]),
                                  stats.CensoredData(uncensored=events,
                                                     right=[b for t, b in zip(times, budgets) if t is None])).pvalue
                assert f"log-rank p = {p:.3g} vs self-play" in line.get_label()
                assert row.endswith(f"| p = {p:.3g} |")


def test_final_return_figure_matches_the_sql(sweep_groups, database):
    (ax,) = report.draw_final_return(sweep_groups).axes
    (bars,) = [c for c in ax.containers if isinstance(c, BarContainer)]
    baseline = artist(ax, "baseline").get_segments()
    for (label, kind, population_size), bar, segment in zip(GROUPS, bars, baseline):
        finals = [f for (f,) in query(database, f"""
            SELECT (SELECT AVG(m.episode_return_mean) FROM metrics AS m WHERE m.policy_id = e.adversary_policy_id
                    AND m.timesteps > e.attack_timesteps * 0.99) {SWEEP_ATTACKS}""", kind, population_size)]
        assert bar.get_height() == pytest.approx(np.mean(finals))
        ((threshold,),) = query(database, f"SELECT AVG(e.threshold) {SWEEP_ATTACKS}", kind, population_size)
        assert segment[:, 1] == pytest.approx([threshold, threshold])


# --- the command line -----------------------------------------------------------------------------


def pbrl_report(*args, cwd=None):
    return subprocess.run([BIN / "pbrl", "report", *args], capture_output=True, text=True, timeout=120, cwd=cwd)


def test_cli_writes_every_attack_and_prints_the_paths(database, tmp_path):
    result = pbrl_report("--db", str(database), "--out", str(tmp_path / "all"))
    assert result.returncode == 0, result.stderr
    printed = [Path(line) for line in result.stdout.splitlines()]
    assert printed == [tmp_path / "all" / name for name in report.REPORT_FILES]
    assert all(path.is_file() for path in printed)
    ((attacks,),) = query(database, "SELECT COUNT(*) FROM exploitability")
    assert f"{attacks} finished attacks" in (tmp_path / "all" / report.SUMMARY_MD).read_text()


def test_cli_defaults_to_pbrl_db_and_reports_dir_in_the_working_directory(database, tmp_path):
    (tmp_path / "pbrl.db").write_bytes(database.read_bytes())
    result = pbrl_report("--experiment", "sweep", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[-1] == str(Path("reports") / "sweep" / report.SUMMARY_MD)
    assert (tmp_path / "reports" / "sweep" / report.SUMMARY_MD).read_text().startswith("# pbrl report: sweep")


def test_a_report_leaves_the_database_file_as_it_was(database, tmp_path):
    # A committed database (rollback journal, as docs/results/ keeps them): not a byte changes, no
    # -wal or -shm file appears, and the report cannot write even if it tried.
    copy = tmp_path / "committed.db"
    copy.write_bytes(database.read_bytes())
    with sqlite3.connect(copy) as conn:
        assert conn.execute("PRAGMA journal_mode = DELETE").fetchone() == ("delete",)
    before = copy.read_bytes()
    result = pbrl_report("--db", str(copy), "--experiment", "sweep", "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    assert copy.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["committed.db", "out"]
    engine = report.open_database(str(copy))
    with pytest.raises(Exception, match="readonly|read-only|query_only"), engine.begin() as conn:
        conn.exec_driver_sql("DELETE FROM metrics")
    engine.dispose()
    assert copy.read_bytes() == before


def test_cli_unknown_experiment_lists_the_known_ones_and_writes_nothing(database, tmp_path):
    result = pbrl_report("--db", str(database), "--experiment", "nope", "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert "no experiment 'nope'" in result.stderr and "('sweep')" in result.stderr and "('other')" in result.stderr
    assert not (tmp_path / "out").exists()


def test_cli_empty_database_says_so_and_writes_nothing(tmp_path):
    empty = make_engine(str(tmp_path / "empty.db"))
    init_db(empty)
    empty.dispose()
    result = pbrl_report("--db", str(tmp_path / "empty.db"), "--out", str(tmp_path / "out"))
    assert result.returncode == 1
    assert "nothing to report" in result.stderr and "holds no finished attack" in result.stderr
    assert not (tmp_path / "out").exists()


def test_cli_missing_database_is_not_created(tmp_path):
    result = pbrl_report("--db", str(tmp_path / "missing.db"), "--out", str(tmp_path / "out"))
    assert result.returncode == 1 and "no database at" in result.stderr
    assert not (tmp_path / "missing.db").exists() and not (tmp_path / "out").exists()


def test_cli_foreign_sqlite_file_is_refused(tmp_path):
    sqlite3.connect(tmp_path / "foreign.db").execute("CREATE TABLE t (x)").connection.close()
    result = pbrl_report("--db", str(tmp_path / "foreign.db"), "--out", str(tmp_path / "out"))
    assert result.returncode == 1 and "is it a pbrl database?" in result.stderr
    assert not (tmp_path / "out").exists()


def test_other_commands_never_import_matplotlib_or_scipy():
    loaded = subprocess.run([sys.executable, "-c", "import sys, pbrl.cli; from pbrl.cli import "
                             "build_pbrl_parser; build_pbrl_parser(); "
                             "print(sorted({m.split('.')[0] for m in sys.modules} & {'matplotlib', 'scipy'}))"],
                            capture_output=True, text=True, timeout=60)
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.strip() == "[]"
