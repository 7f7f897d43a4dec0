"""`pbrl report`'s transfer heatmap (`pbrl.report.draw_crossplay`) on a real SQLite file with the
real schema, checked against plain `sqlite3` SQL on the `crossplay` view, never the report's readers.

The database holds an experiment "transfer": two self-play and two PBRL-2 victims, one adversary
attacking each, and its crossplay job (every adversary against every victim) with one pair left
unplayed; a second experiment "plain" without a crossplay; and a crossplay job submitted alone that
plays one of the experiment's pairs again, later.
"""

import json

import matplotlib.image
import numpy as np
import pytest

from coordinator.models import Evaluation, ExploitabilityResult, Job, JobKind
from helpers import query
from pbrl import report
from report_database import Rows, artist, report_fixtures

VICTIMS = [(JobKind.PBRL, 2), (JobKind.SELFPLAY, None), (JobKind.PBRL, 2), (JobKind.SELFPLAY, None)]


def fill(rows: Rows) -> None:
    rng = np.random.default_rng(1)
    session, job = rows.session, rows.job

    def policy(owner, role, side):
        """A policy of one checkpoint (at 100 timesteps) and no metrics."""
        return rows.policy(owner, role, 0, 100, metrics=False, side=side)[0]

    experiment = job(JobKind.EXPERIMENT, name="transfer")
    victims, adversaries = [], []
    for kind, n in VICTIMS:
        victim_job = job(kind, experiment.id, **({"opponents": n} if n else {}))
        victims.append(policy(victim_job, "shared" if kind == JobKind.SELFPLAY else "protagonist", "player_0"))
    for victim in victims:
        attack = job(JobKind.ATTACK, experiment.id)
        adversaries.append(policy(attack, "adversary", "player_1"))
        victim_job = session.get(Job, victim.job_id)
        session.add(ExploitabilityResult(
            attack_job_id=attack.id, victim_job_id=victim_job.id, victim_policy_id=victim.id,
            victim_checkpoint=f"{victim_job.id:064x}", victim_kind=victim_job.kind,
            population_size=victim_job.spec.get("opponents"), side="player_1", adversary_policy_id=adversaries[-1].id,
            adversary_seed=0, threshold=0.0, timesteps_to_exploit=None, attack_timesteps=200))
    crossplay = job(JobKind.CROSSPLAY, experiment.id)
    for i, adversary in enumerate(adversaries):
        for j, victim in enumerate(victims):
            if (i, j) == (3, 0):
                continue  # not played (yet)
            mean = float(rng.normal())
            session.add(Evaluation(job_id=crossplay.id, a_ref=adversary.id, b_ref=victim.id, episodes=20,
                                   a_return_mean=mean, b_return_mean=-mean, a_return_ci_low=mean - 0.3,
                                   a_return_ci_high=mean + 0.3, b_return_ci_low=-mean - 0.3,
                                   b_return_ci_high=-mean + 0.3, a_policy_id=adversary.id, b_policy_id=victim.id))
    plain = job(JobKind.EXPERIMENT, name="plain")
    plain_victim = policy(job(JobKind.SELFPLAY, plain.id), "shared", "player_0")
    plain_attack = job(JobKind.ATTACK, plain.id)
    session.add(ExploitabilityResult(
        attack_job_id=plain_attack.id, victim_job_id=plain_victim.job_id, victim_policy_id=plain_victim.id,
        victim_checkpoint=f"{plain_victim.job_id:064x}", victim_kind=JobKind.SELFPLAY, population_size=None,
        side="player_1", adversary_policy_id=policy(plain_attack, "adversary", "player_1").id, adversary_seed=0,
        threshold=0.0, timesteps_to_exploit=None, attack_timesteps=200))
    again = job(JobKind.CROSSPLAY)
    session.add(Evaluation(job_id=again.id, a_ref=adversaries[0].id, b_ref=victims[0].id, episodes=20,
                           a_return_mean=9.5, b_return_mean=-9.5, a_policy_id=adversaries[0].id,
                           b_policy_id=victims[0].id))


database, engine = report_fixtures(fill)


def experiment_id(database, name):
    return query(database, "SELECT id FROM jobs WHERE kind = 'experiment' AND name = ?", name)[0][0]


@pytest.fixture(scope="module")
def figure(engine):
    return report.draw_crossplay(report.load_report(engine, "transfer").crossplay)


def labels(ticks):
    return [tick.get_text() for tick in ticks]


def test_each_cell_is_the_adversarys_mean_return_in_the_view(figure, database):
    ax = figure.axes[0]
    rows, columns = labels(ax.get_yticklabels()), labels(ax.get_xticklabels())
    scope = experiment_id(database, "transfer")
    assert sorted(rows) == sorted(r for (r,) in query(database, "SELECT DISTINCT a_ref FROM crossplay "
                                                                "WHERE experiment_id = ?", scope))
    assert sorted(columns) == sorted(b for (b,) in query(database, "SELECT DISTINCT b_ref FROM crossplay "
                                                                   "WHERE experiment_id = ?", scope))
    drawn = np.ma.filled(artist(ax, "crossplay").get_array(), np.nan)
    expected = np.full((len(rows), len(columns)), np.nan)
    for a, b, mean in query(database, "SELECT a_ref, b_ref, a_return_mean FROM crossplay WHERE experiment_id = ?",
                            scope):
        expected[rows.index(a), columns.index(b)] = mean
    np.testing.assert_array_equal(drawn, expected)
    assert np.isnan(drawn).sum() == 1  # the pair not played is left blank


def group_of(database, policy_id):
    kind, spec = query(database, "SELECT j.kind, j.spec FROM policies AS p JOIN jobs AS j ON j.id = p.job_id "
                                 "WHERE p.id = ?", policy_id)[0]
    return "self-play" if kind == "selfplay" else f"PBRL-{json.loads(spec)['opponents']}"


def test_victims_and_adversaries_are_grouped_by_victim_kind(figure, database):
    ax = figure.axes[0]
    columns, rows = labels(ax.get_xticklabels()), labels(ax.get_yticklabels())
    assert [group_of(database, b) for b in columns] == ["self-play"] * 2 + ["PBRL-2"] * 2
    attacked = dict(query(database, "SELECT adversary_policy_id, victim_policy_id FROM exploitability_results"))
    assert [group_of(database, attacked[a]) for a in rows] == ["self-play"] * 2 + ["PBRL-2"] * 2
    # one white line between the groups of each axis; the groups named at their centres
    assert artist(ax, "victim_groups").get_segments()[0][:, 0].tolist() == [1.5, 1.5]
    assert artist(ax, "adversary_groups").get_segments()[0][:, 1].tolist() == [1.5, 1.5]
    names = {child.get_gid(): child for child in ax.child_axes}
    top = names["victim_group_names"]
    assert labels(top.get_xticklabels()) == ["self-play", "PBRL-2"] and list(top.get_xticks()) == [0.5, 2.5]
    assert labels(names["adversary_group_names"].get_yticklabels()) == ["self-play", "PBRL-2"]


def test_each_adversarys_own_victim_is_boxed(figure, database):
    ax = figure.axes[0]
    columns, rows = labels(ax.get_xticklabels()), labels(ax.get_yticklabels())
    own = query(database, "SELECT adversary_policy_id, victim_policy_id FROM exploitability_results "
                          "WHERE victim_policy_id IN (SELECT b_ref FROM crossplay)")
    expected = sorted((columns.index(victim), rows.index(adversary)) for adversary, victim in own)
    assert sorted(map(tuple, artist(ax, "own_victim").get_offsets().tolist())) == expected


def test_the_report_writes_the_heatmap_and_tabulates_every_pair(engine, database, tmp_path):
    summary = report.write_report(engine, tmp_path / "transfer", "transfer")
    image = matplotlib.image.imread(summary.parent / report.CROSSPLAY_PNG)
    assert np.ptp(image[..., :3]) > 0
    text = summary.read_text()
    assert f"![Adversaries x victims: the adversaries' mean return]({report.CROSSPLAY_PNG})" in text
    section = text.split("\n## Transfer: crossplay\n")[1].split("\n## ")[0]
    table = [line for line in section.splitlines() if line.startswith("| ")][1:]
    rows = query(database, "SELECT a_ref, b_ref, a_return_mean, a_return_ci_low, a_return_ci_high, b_return_mean, "
                           "b_return_ci_low, b_return_ci_high, episodes FROM crossplay WHERE experiment_id = ?",
                 experiment_id(database, "transfer"))
    assert len(table) == len(rows) == 15
    for a, b, a_mean, a_low, a_high, b_mean, b_low, b_high, episodes in rows:
        (line,) = [line for line in table if line.startswith(f"| {a} | ") and f"| {b} | " in line]
        assert line.endswith(f"| {a_mean:.3f} [{a_low:.3f}, {a_high:.3f}] | {b_mean:.3f} [{b_low:.3f}, {b_high:.3f}] "
                             f"| {episodes} |")
    # its own victim is marked in the table as in the figure
    own = query(database, "SELECT adversary_policy_id, victim_policy_id FROM exploitability_results")
    assert sum("(this victim)" in line for line in table) == sum(
        1 for a, v in own if any(line.startswith(f"| {a} | ") and f"| {v} | " in line for line in table))


def test_a_scope_without_crossplay_draws_none_and_removes_an_earlier_one(engine, tmp_path):
    out = tmp_path / "plain"
    out.mkdir()
    (out / report.CROSSPLAY_PNG).write_bytes(b"an earlier report's")
    summary = report.write_report(engine, out, "plain")
    assert not (out / report.CROSSPLAY_PNG).exists()
    assert "## Transfer: crossplay" not in summary.read_text()
    assert sorted(path.name for path in out.iterdir()) == sorted(report.REPORT_FILES)


def test_in_the_whole_database_a_pair_played_again_shows_the_later_row(engine, database):
    crossplay = report.load_report(engine).crossplay
    (a, b, mean), = query(database, "SELECT a_ref, b_ref, a_return_mean FROM crossplay WHERE experiment_id IS NULL")
    assert crossplay.pairs[a, b].a_return[0] == mean == 9.5
    assert len(crossplay.pairs) == query(database, "SELECT COUNT(DISTINCT a_ref || ' ' || b_ref) FROM crossplay")[0][0]
