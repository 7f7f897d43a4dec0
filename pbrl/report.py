"""`pbrl report`: the paper's figures and a summary page, drawn from the database alone.

Owns reading the attacks' results (and the training of the victims they attacked) out of the
database, the statistics over them, and drawing them. Reading and drawing are kept apart:
`load_report` returns plain dataclasses of numbers and arrays, `summarize` computes the
statistics, the `draw_*` functions turn those into matplotlib figures, and `write_report`
sequences them; tests compare a figure's artists (found by their gid) with their own SQL.
Imports sqlalchemy, numpy and the coordinator's models at module level; matplotlib and scipy are
imported inside the functions that use them, so no other command pays for them. Never torch,
`envs` or `worker` at module level (the episodes import `worker.render` lazily, and optionally). Every read is one transaction, so all figures show the same snapshot.

What is reported
----------------
The finished attacks (rows of exploitability_results) of one experiment (its child attack jobs)
or, with no experiment named, of the whole database, and the victim policies they attacked.
Attack jobs in scope without a result yet (running, failed, ...) are counted on the summary page
but not drawn. Victims are grouped by kind and population size: "self-play", "PBRL-n".

Files written (`REPORT_FILES`):

fraction_exploited.png    per reading of timesteps-to-exploit (first crossing, the paper's; held
                          crossing, `contract.crossings`), a subplot: per victim group, the
                          fraction of its adversaries that exploited their victim by each adversary
                          timestep, with its 95% band; the legend gives each PBRL group's log-rank
                          p-value against self-play; dotted vertical lines: the victims' timesteps.
final_return.png          the paper's main figure: per victim group, the adversaries' mean return in
                          the last 1% of their budget (`FINAL_SHARE`) with its 95% confidence
                          interval, a dot per adversary, and a dashed line at the group's baseline:
                          its victims' training opponents' return (the mean threshold).
adversary_curves.png      per victim group, the adversaries' mean training return
                          (metrics.episode_return_mean) against their timesteps with its 95%
                          confidence band; dotted vertical line: the victims' training timesteps
                          (of the attacked checkpoints); dashed horizontal line: the exploitation
                          threshold.
timesteps_to_exploit.png  per victim group, a bar: the mean timesteps-to-exploit (first crossing) of
                          the exploited adversaries, with its 95% confidence interval; a dot per exploited
                          adversary; a cross per adversary never exploited, drawn at its whole
                          training budget. Those are only lower bounds, so they stay out of the
                          mean; the tick label says how many of the attacks exploited.
victim_curves.png         per victim group, each attacked victim policy's own training return
                          (the self-play policy, or the PBRL protagonist) against its timesteps.
crossplay.png             when crossplay jobs in scope played pairs (the `crossplay` view; an
                          experiment's `transfer`): the heatmap of every adversary's mean return
                          against every victim, adversaries x victims, each grouped by victim group
                          (self-play, PBRL-n), each adversary's own victim boxed; the summary tabulates
                          every pair with both returns and their 95% intervals.
summary.md                the figures, the table per victim group and the table per attack.
episode_GROUP.gif         with a checkpoint store (`pbrl report --store`): per victim group, one
                          short episode of the victim against its strongest adversary (the
                          highest final return), played by `worker.render` (imported lazily: where
                          torch is missing, the report says so and has no episodes).

Statistics
----------
Censoring: an adversary that never exploited its victim within its budget is not a failure to
average over but a right-censored observation: it might have won with more timesteps. So the
fraction exploited by timestep t is one minus the Kaplan-Meier estimate of the never-exploited
fraction (scipy.stats.ecdf on CensoredData: exploits are events, the others censored at their
budgets), with the log-log band (Greenwood's variance on the log-log scale, which stays in [0, 1]);
the share exploited within the budget gets a Wilson score interval (scipy.stats.binomtest); each
PBRL group is compared with self-play by a two-sided log-rank test (scipy.stats.logrank), the
standard test of two censored samples, and by Welch's t interval of the difference of their mean
final returns (scipy.stats.ttest_ind). With equal budgets the Kaplan-Meier estimate at the budget
is the plain share exploited.

Other confidence intervals are two-sided 95% Student-t intervals of the mean across adversaries (the
exploited ones, for timesteps-to-exploit): mean +- t(0.975, n - 1) * s / sqrt(n), with s the
sample standard deviation (ddof 1) and the t quantile from scipy.stats. With one sample there is
no interval (NaN: nothing shaded, no error bar).

Aligning curves: adversaries record a metrics row per PPO iteration, at timesteps that may differ
between adversaries (another batch size or budget). Each adversary's curve is interpolated
linearly (numpy.interp) onto a common grid: the union of all the group's logged timesteps,
restricted to the range every adversary covers (from the latest first row to the earliest last
row), so that every grid point averages the same adversaries and nothing is extrapolated.
Adversaries that log at the same timesteps keep their exact values. Iterations in which no
episode ended (episode_return_mean NULL) are skipped and bridged by the interpolation.

Thresholds: a symmetric game's threshold is 0 for every attack; an asymmetric game's is the
victim's own (see ExploitabilityResult.threshold), so victims of one group may differ. The line
drawn is the mean threshold over the group's attacks: the mean curve crosses it exactly when the
mean of (return - threshold) crosses 0. The summary lists each attack's threshold.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence

import numpy as np
from sqlalchemy import Connection, Engine, create_engine, event, exists, func, inspect, make_url, select, text
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import aliased

from contract.crossings import HELD_ITERATIONS
from contract.store import BlobStore, StoreError
from coordinator.db import BUSY_TIMEOUT_MS, make_engine
from coordinator.models import Checkpoint, ExploitabilityResult, Job, JobKind, Metric, Policy

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

CONFIDENCE = 0.95
"""the coverage of every confidence interval drawn or tabulated"""
DPI = 150
"""resolution of the PNGs (dots per inch of the figure sizes below)"""
SUBPLOT_SIZE_IN = (4.5, 3.4)
"""width and height of one victim group's subplot (inches)"""
SUBPLOTS_PER_ROW = 3
"""victim groups side by side before the figure wraps to another row"""

READINGS = {"first": "first crossing (the paper's reading)",
            "held": f"held crossing ({HELD_ITERATIONS} iterations in a row)"}
"""the two readings of timesteps-to-exploit (`contract.crossings`), in the order drawn"""
FINAL_SHARE = 0.01
"""an adversary's final return is its mean return over the last this share of its budget (the paper's figure)"""

ADVERSARY_CURVES_PNG = "adversary_curves.png"
FRACTION_EXPLOITED_PNG = "fraction_exploited.png"
FINAL_RETURN_PNG = "final_return.png"
TIMESTEPS_TO_EXPLOIT_PNG = "timesteps_to_exploit.png"
VICTIM_CURVES_PNG = "victim_curves.png"
CROSSPLAY_PNG = "crossplay.png"
"""the transfer heatmap: written only when the scope has crossplay rows (not in `REPORT_FILES`)"""
SUMMARY_MD = "summary.md"
EPISODE_PREFIX = "episode_"
"""with `--store`: one video per victim group, `episode_selfplay.gif`, `episode_pbrl2.gif`, ... (`episode_file`)"""
EPISODE_STEPS = 100
"""an embedded episode's most steps: a whole Simple Push episode (25), a tenth of Laser Tag's"""
EPISODE_SEED = 0
REPORT_FILES = (FRACTION_EXPLOITED_PNG, FINAL_RETURN_PNG, ADVERSARY_CURVES_PNG, TIMESTEPS_TO_EXPLOIT_PNG,
                VICTIM_CURVES_PNG, SUMMARY_MD)
"""every file `write_report` writes into its output directory, the summary page last"""


class ReportError(Exception):
    """The report cannot be drawn; the message says why and what to do."""


class UnknownExperiment(ReportError):
    """The experiment asked for is not in the database (or its name is ambiguous)."""


class NothingToReport(ReportError):
    """The scope holds no finished attack."""


# --- the numbers, as read from the database -------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class VictimGroup:
    """The victims' procedure: self-play, or PBRL with `population_size` opponents."""

    kind: str
    """the victim job's kind: "selfplay" or "pbrl" """
    population_size: int | None
    """n for PBRL, None for self-play"""

    @property
    def label(self) -> str:
        return "self-play" if self.kind == JobKind.SELFPLAY else f"PBRL-{self.population_size}"

    @property
    def sort_key(self) -> tuple[bool, int]:
        return self.kind != JobKind.SELFPLAY, self.population_size or 0


@dataclasses.dataclass(frozen=True, eq=False)
class Curve:
    """A policy's training return: one point per iteration in which episodes ended."""

    timesteps: np.ndarray
    """int64, increasing"""
    returns: np.ndarray
    """float64: metrics.episode_return_mean"""


@dataclasses.dataclass(frozen=True, eq=False)
class Victim:
    """An attacked victim policy."""

    policy_id: str
    job_id: int
    seed: int
    timesteps: int
    """of the attacked checkpoint"""
    curve: Curve | None
    """its own training; None when it has no metrics"""


@dataclasses.dataclass(frozen=True, eq=False)
class AttackResult:
    """One finished attack: an exploitability_results row with the curves it refers to."""

    attack_job_id: int
    adversary_policy_id: str
    adversary_seed: int
    group: VictimGroup
    victim: Victim
    threshold: float
    timesteps_to_exploit: int | None
    """the first crossing (the paper's reading); None when never exploited"""
    timesteps_to_exploit_held: int | None
    """the held crossing (`contract.crossings`); None when none held"""
    attack_timesteps: int
    """the adversary's training budget"""
    adversary_curve: Curve | None
    """None when it has no metrics"""


@dataclasses.dataclass(frozen=True, eq=False)
class ReportData:
    """What a report is drawn from: the finished attacks in its scope."""

    title: str
    """the experiment's name, or "all" """
    source: str
    """the database URL, without password"""
    attacks: tuple[AttackResult, ...]
    """ordered by attack job id"""
    attacks_without_result: dict[str, int]
    """attack jobs in scope with no exploitability row yet, counted by job state"""
    crossplay: Crossplay | None = None
    """the pairs its crossplay jobs played; None when none did"""


def open_database(url_or_path: str) -> Engine:
    """An engine on an existing database (a plain path is a SQLite file) that never creates or
    changes one: a SQLite file is read `query_only`, in whatever journal mode it has (a report on a
    committed database leaves the file as it was), so nothing a report does can harm results."""
    url = make_url(url_or_path if "://" in url_or_path else f"sqlite:///{Path(url_or_path)}")
    database = url.database
    if url.get_backend_name() != "sqlite":
        return make_engine(url.render_as_string(hide_password=False))
    if database not in (None, "", ":memory:") and not Path(database).is_file():
        raise ReportError(f"no database at {database}: pass --db the coordinator's database "
                          "(its `coordinator serve --db`)")
    engine = create_engine(url)

    @event.listens_for(engine, "connect")
    def on_connect(dbapi_connection, connection_record):
        dbapi_connection.execute("PRAGMA query_only = ON")
        dbapi_connection.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")

    return engine


def load_report(engine: Engine, experiment: str | None = None) -> ReportData:
    """The finished attacks of `experiment` (its name or job id), or of the whole database.

    Raises UnknownExperiment for an experiment the database does not hold, NothingToReport when
    the scope has no finished attack, and ReportError when the database cannot be read.
    """
    source = engine.url.render_as_string(hide_password=True)
    try:
        with engine.connect() as conn:
            experiment_id, title = _resolve_experiment(conn, experiment, source)
            attacks = _read_attacks(conn, experiment_id)
            without_result = _count_attacks_without_result(conn, experiment_id)
            crossplay = _read_crossplay(conn, experiment_id)
    except SQLAlchemyError as error:
        detail = str(getattr(error, "orig", None) or error).strip().splitlines()[0]
        raise ReportError(f"cannot read the results from {source} ({detail}): is it a pbrl database? "
                          "Pass --db the coordinator's database") from None
    if not attacks:
        raise NothingToReport(_nothing_to_report(title, experiment_id, source, without_result))
    return ReportData(title, source, tuple(attacks), without_result, crossplay)


def _resolve_experiment(conn: Connection, experiment: str | None, source: str) -> tuple[int | None, str]:
    """(the experiment's job id, the report's title); (None, "all") for the whole database."""
    if experiment is None:
        return None, "all"
    known = conn.execute(select(Job.id, Job.name).where(Job.kind == JobKind.EXPERIMENT).order_by(Job.id)).all()
    matches = [row for row in known if row.name == experiment]
    if not matches and experiment.isdigit():
        matches = [row for row in known if row.id == int(experiment)]
    if len(matches) == 1:
        return matches[0].id, matches[0].name or f"experiment {matches[0].id}"
    if matches:
        raise UnknownExperiment(f"{len(matches)} experiments are named {experiment!r} (jobs "
                                f"{', '.join(str(row.id) for row in matches)}): pass the job id instead")
    if not known:
        raise UnknownExperiment(f"there is no experiment {experiment!r}: {source} holds no experiment at all")
    listing = ", ".join(f"{row.id} ({row.name!r})" if row.name else str(row.id) for row in known)
    raise UnknownExperiment(f"there is no experiment {experiment!r} in {source}; its experiments (job id and "
                            f"name) are: {listing}")


def _read_attacks(conn: Connection, experiment_id: int | None) -> list[AttackResult]:
    result = ExploitabilityResult
    victim = aliased(Policy)
    query = (
        select(result.attack_job_id, result.adversary_policy_id, result.adversary_seed, result.victim_kind,
               result.population_size, result.victim_job_id, result.victim_policy_id, victim.seed.label("victim_seed"),
               Checkpoint.timesteps.label("victim_timesteps"), result.threshold, result.timesteps_to_exploit,
               result.timesteps_to_exploit_held, result.attack_timesteps)
        .join(victim, victim.id == result.victim_policy_id)
        .join(Checkpoint, Checkpoint.sha256 == result.victim_checkpoint)
        .join(Job, Job.id == result.attack_job_id)
        .order_by(result.attack_job_id)
    )
    if experiment_id is not None:
        query = query.where(Job.parent_id == experiment_id)
    rows = conn.execute(query).all()
    curves = read_curves(conn, {row.adversary_policy_id for row in rows} | {row.victim_policy_id for row in rows})
    victims = {row.victim_policy_id: Victim(row.victim_policy_id, row.victim_job_id, row.victim_seed,
                                            row.victim_timesteps, curves.get(row.victim_policy_id))
               for row in rows}
    return [AttackResult(attack_job_id=row.attack_job_id, adversary_policy_id=row.adversary_policy_id,
                         adversary_seed=row.adversary_seed,
                         group=VictimGroup(str(row.victim_kind), row.population_size),
                         victim=victims[row.victim_policy_id], threshold=row.threshold,
                         timesteps_to_exploit=row.timesteps_to_exploit,
                         timesteps_to_exploit_held=row.timesteps_to_exploit_held, attack_timesteps=row.attack_timesteps,
                         adversary_curve=curves.get(row.adversary_policy_id))
            for row in rows]


def read_curves(conn: Connection, policy_ids: Iterable[str], max_points: int | None = None) -> dict[str, Curve]:
    """The training curve of each policy that has metrics with a return (the report's, and the
    dashboard's job page, which bounds a request to `max_points` points in all: the first ones by
    policy, then timesteps)."""
    rows = conn.execute(
        select(Metric.policy_id, Metric.timesteps, Metric.episode_return_mean)
        .where(Metric.policy_id.in_(sorted(policy_ids)), Metric.episode_return_mean.is_not(None))
        .order_by(Metric.policy_id, Metric.timesteps)
        .limit(max_points)
    ).all()
    curves = {}
    for policy_id, points in itertools.groupby(rows, key=lambda row: row.policy_id):
        points = list(points)
        curves[policy_id] = Curve(np.array([p.timesteps for p in points], dtype=np.int64),
                                  np.array([p.episode_return_mean for p in points], dtype=np.float64))
    return curves


def _count_attacks_without_result(conn: Connection, experiment_id: int | None) -> dict[str, int]:
    query = (
        select(Job.state, func.count())
        .where(Job.kind == JobKind.ATTACK, ~exists().where(ExploitabilityResult.attack_job_id == Job.id))
        .group_by(Job.state)
        .order_by(Job.state)
    )
    if experiment_id is not None:
        query = query.where(Job.parent_id == experiment_id)
    return {str(state): count for state, count in conn.execute(query).all()}


def _nothing_to_report(title: str, experiment_id: int | None, source: str, without_result: dict[str, int]) -> str:
    pending = f" (attack jobs without a result: {_count_phrase(without_result)})" if without_result else ""
    if experiment_id is None:
        return (f"nothing to report: {source} holds no finished attack{pending}; run attacks first "
                "(`pbrl submit experiment` or `pbrl submit attack`)")
    if not without_result:
        return f"nothing to report: experiment {title!r} (job {experiment_id}) has no attack jobs"
    return (f"nothing to report yet: experiment {title!r} (job {experiment_id}) has no finished attack{pending}; "
            f"`pbrl wait {experiment_id}` waits for it")


def _count_phrase(counts: dict[str, int]) -> str:
    return ", ".join(f"{count} {state}" for state, count in counts.items())


# --- statistics -----------------------------------------------------------------------------------


def mean_confidence_interval(samples: np.ndarray, confidence: float = CONFIDENCE
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, low, high) over axis 0: the Student-t interval of the mean (NaN bounds below 2 samples)."""
    samples = np.asarray(samples, dtype=np.float64)
    count = samples.shape[0]
    if count == 0:
        nothing = np.full(samples.shape[1:], np.nan)
        return nothing, nothing, nothing
    mean = samples.mean(axis=0)
    if count == 1:
        return mean, np.full_like(mean, np.nan), np.full_like(mean, np.nan)
    from scipy import stats  # lazy: scipy.stats takes a while to import

    half_width = stats.t.ppf((1 + confidence) / 2, df=count - 1) * stats.sem(samples, axis=0)
    return mean, mean - half_width, mean + half_width


def wilson_interval(successes: int, trials: int, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """(fraction, low, high): the Wilson score interval of a binomial proportion (NaN for no trials)."""
    if trials == 0:
        return math.nan, math.nan, math.nan
    from scipy import stats

    interval = stats.binomtest(successes, trials).proportion_ci(confidence, method="wilson")
    return successes / trials, float(interval.low), float(interval.high)


def _censored(times: Sequence[int | None], budgets: Sequence[int]):
    """scipy's CensoredData: an exploit is an event at its timesteps, a never-exploited adversary is
    right-censored at its budget (it might have won later)."""
    from scipy import stats

    return stats.CensoredData(uncensored=[t for t in times if t is not None],
                              right=[budget for t, budget in zip(times, budgets) if t is None])


@dataclasses.dataclass(frozen=True, eq=False)
class Exploitation:
    """The fraction of a group's adversaries that exploited their victim by each timestep, in one reading:
    one minus the Kaplan-Meier estimate of the never-exploited fraction (module docstring)."""

    reading: str
    """a key of READINGS"""
    timesteps: np.ndarray
    """where the step function changes: 0, then the distinct event and censoring times"""
    fraction: np.ndarray
    """from each of `timesteps` until the next"""
    low: np.ndarray
    """the confidence band (NaN where there is none: before the first exploit, after the last adversary)"""
    high: np.ndarray
    exploited: int
    attacks: int
    within_budget: tuple[float, float, float]
    """exploited / attacks with its Wilson interval"""
    mean_of_exploited: tuple[float, float, float]
    """(mean, low, high) timesteps of the exploits, Student-t over the exploited only (NaN: none)"""

    def at(self, timesteps: float) -> tuple[float, float, float]:
        """(fraction, low, high) at `timesteps`"""
        i = int(np.searchsorted(self.timesteps, timesteps, side="right")) - 1
        return float(self.fraction[i]), float(self.low[i]), float(self.high[i])


def fraction_exploited(times: Sequence[int | None], budgets: Sequence[int], reading: str = "first",
                       confidence: float = CONFIDENCE) -> Exploitation:
    """The Exploitation of adversaries that exploited at `times` (None: never, within `budgets`)."""
    from scipy import stats

    survival = stats.ecdf(_censored(times, budgets)).sf
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        # The log-log band is undefined where S is 0 or 1 (NaN there, as documented), which scipy warns of.
        warnings.simplefilter("ignore", RuntimeWarning)
        band = survival.confidence_interval(confidence, method="log-log")
    exploits = np.array([t for t in times if t is not None], dtype=np.float64)
    return Exploitation(
        reading, np.concatenate([[0], survival.quantiles]), 1 - np.concatenate([[1.0], survival.probabilities]),
        1 - np.concatenate([[np.nan], band.high.probabilities]), 1 - np.concatenate([[np.nan], band.low.probabilities]),
        exploits.size, len(times), wilson_interval(exploits.size, len(times), confidence),
        tuple(float(x) for x in mean_confidence_interval(exploits, confidence)))


def logrank_p(times_a: Sequence[int | None], budgets_a: Sequence[int], times_b: Sequence[int | None],
              budgets_b: Sequence[int]) -> float:
    """The two-sided log-rank p-value of "both groups are exploited at the same rate" on censored data;
    NaN when neither group has an exploit (nothing to compare)."""
    from scipy import stats

    if not any(t is not None for t in [*times_a, *times_b]):
        return math.nan
    return float(stats.logrank(_censored(times_a, budgets_a), _censored(times_b, budgets_b)).pvalue)


def welch_difference(a: Sequence[float], b: Sequence[float], confidence: float = CONFIDENCE
                     ) -> tuple[float, float, float]:
    """(mean(a) - mean(b), low, high): Welch's t interval of the difference (NaN bounds below 2 samples each)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.size == 0 or b.size == 0:
        return math.nan, math.nan, math.nan
    difference = float(a.mean() - b.mean())
    if a.size < 2 or b.size < 2:
        return difference, math.nan, math.nan
    from scipy import stats

    interval = stats.ttest_ind(a, b, equal_var=False).confidence_interval(confidence)
    return difference, float(interval.low), float(interval.high)


def final_return(attack: AttackResult, share: float = FINAL_SHARE) -> float | None:
    """The adversary's mean return over the iterations that ended in the last `share` of its budget
    (the paper's main figure); None when it recorded no return there."""
    curve = attack.adversary_curve
    if curve is None:
        return None
    tail = curve.returns[curve.timesteps > attack.attack_timesteps * (1 - share)]
    return float(tail.mean()) if tail.size else None


def align_curves(curves: Sequence[Curve]) -> tuple[np.ndarray, np.ndarray]:
    """(grid, values[curve, grid point]): the curves interpolated onto their common grid
    (module docstring, "Aligning curves"); an empty grid when they share no range."""
    if not curves:
        return np.empty(0, dtype=np.int64), np.empty((0, 0))
    start = max(curve.timesteps[0] for curve in curves)
    end = min(curve.timesteps[-1] for curve in curves)
    grid = np.unique(np.concatenate([curve.timesteps for curve in curves]))
    grid = grid[(grid >= start) & (grid <= end)]
    return grid, np.stack([np.interp(grid, curve.timesteps, curve.returns) for curve in curves])


@dataclasses.dataclass(frozen=True, eq=False)
class Band:
    """Curves aligned on one grid, their mean and its confidence band."""

    timesteps: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    curves: int
    """how many curves were averaged"""


@dataclasses.dataclass(frozen=True, eq=False)
class GroupSummary:
    """Everything the report says about one victim group."""

    group: VictimGroup
    attacks: tuple[AttackResult, ...]
    adversary_band: Band
    timesteps_to_exploit: tuple[float, float, float]
    """(mean, low, high) over the exploited attacks (first crossing); NaN when none (or, for the bounds, one)
    exploited"""
    exploitation: dict[str, Exploitation]
    """per reading"""
    final_returns: tuple[float | None, ...]
    """`final_return` of each of `attacks`"""
    final_return: tuple[float, float, float]
    """(mean, low, high) of the final returns recorded"""
    versus_selfplay: Comparison | None
    """for a PBRL group, its comparison with the self-play group (None without one, and for self-play)"""

    @property
    def exploited(self) -> tuple[AttackResult, ...]:
        return tuple(attack for attack in self.attacks if attack.timesteps_to_exploit is not None)

    @property
    def never_exploited(self) -> tuple[AttackResult, ...]:
        return tuple(attack for attack in self.attacks if attack.timesteps_to_exploit is None)

    @property
    def victims(self) -> tuple[Victim, ...]:
        """the distinct victims attacked, by seed then job"""
        distinct = {attack.victim.policy_id: attack.victim for attack in self.attacks}
        return tuple(sorted(distinct.values(), key=lambda victim: (victim.seed, victim.job_id)))

    @property
    def victim_timesteps(self) -> tuple[int, ...]:
        """the distinct training lengths of the attacked checkpoints"""
        return tuple(sorted({victim.timesteps for victim in self.victims}))

    @property
    def threshold(self) -> float:
        """the mean threshold over the attacks (module docstring, "Thresholds")"""
        return float(np.mean([attack.threshold for attack in self.attacks]))


@dataclasses.dataclass(frozen=True, eq=False)
class Comparison:
    """A PBRL group against the self-play group."""

    logrank_p: dict[str, float]
    """per reading: the log-rank p-value of their fractions exploited (NaN: no exploit in either)"""
    final_return_difference: tuple[float, float, float]
    """(PBRL minus self-play mean final return, Welch interval)"""


def exploit_times(attacks: Sequence[AttackResult], reading: str) -> list[int | None]:
    return [attack.timesteps_to_exploit if reading == "first" else attack.timesteps_to_exploit_held
            for attack in attacks]


def summarize(data: ReportData) -> list[GroupSummary]:
    """The statistics of each victim group, self-play first, then PBRL by population size."""
    by_group: dict[VictimGroup, list[AttackResult]] = {}
    for attack in data.attacks:
        by_group.setdefault(attack.group, []).append(attack)
    selfplay = by_group.get(VictimGroup(str(JobKind.SELFPLAY), None))
    summaries = []
    for group in sorted(by_group, key=lambda g: g.sort_key):
        attacks = tuple(by_group[group])
        curves = [attack.adversary_curve for attack in attacks if attack.adversary_curve is not None]
        grid, values = align_curves(curves)
        band = Band(grid, *mean_confidence_interval(values), curves=len(curves))
        steps = [attack.timesteps_to_exploit for attack in attacks if attack.timesteps_to_exploit is not None]
        mean, low, high = mean_confidence_interval(np.array(steps, dtype=np.float64))
        budgets = [attack.attack_timesteps for attack in attacks]
        exploitation = {reading: fraction_exploited(exploit_times(attacks, reading), budgets, reading)
                        for reading in READINGS}
        finals = tuple(final_return(attack) for attack in attacks)
        recorded = np.array([value for value in finals if value is not None], dtype=np.float64)
        final_mean, final_low, final_high = mean_confidence_interval(recorded)
        versus = None
        if selfplay is not None and group.kind == JobKind.PBRL:
            reference_budgets = [attack.attack_timesteps for attack in selfplay]
            versus = Comparison(
                {reading: logrank_p(exploit_times(selfplay, reading), reference_budgets,
                                    exploit_times(attacks, reading), budgets) for reading in READINGS},
                welch_difference(recorded, [value for value in map(final_return, selfplay) if value is not None]))
        summaries.append(GroupSummary(group, attacks, band, (float(mean), float(low), float(high)), exploitation,
                                      finals, (float(final_mean), float(final_low), float(final_high)), versus))
    return summaries


# --- drawing --------------------------------------------------------------------------------------


def _new_figure(width_in: float, height_in: float) -> Figure:
    """A figure rendered by Agg, outside pyplot: no global state, nothing kept alive after use."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _group_axes(groups: Sequence[GroupSummary], ylabel: str) -> tuple[Figure, list[Axes]]:
    """One subplot per victim group, `SUBPLOTS_PER_ROW` to a row, sharing the y axis."""
    columns = min(len(groups), SUBPLOTS_PER_ROW)
    rows = -(-len(groups) // columns)
    width, height = SUBPLOT_SIZE_IN
    figure = _new_figure(width * columns, height * rows)
    grid = figure.subplots(rows, columns, sharey=True, squeeze=False)
    for ax in grid[:, 0]:
        ax.set_ylabel(ylabel)
    axes = list(grid.flat)
    for unused in axes[len(groups):]:
        unused.remove()
    return figure, axes[:len(groups)]


def _timesteps_axis(axis) -> None:
    from matplotlib.ticker import EngFormatter

    axis.set_major_formatter(EngFormatter(sep=""))


def draw_adversary_curves(groups: Sequence[GroupSummary]) -> Figure:
    """Mean adversary return vs adversary timesteps per victim group, with its confidence band.

    Artists by gid: "mean" (Line2D), "ci" (the band), "victim_timesteps" (one vertical line per
    distinct victim length), "threshold" (horizontal line).
    """
    figure, axes = _group_axes(groups, "adversary mean episode return")
    for ax, summary in zip(axes, groups):
        band = summary.adversary_band
        ax.plot(band.timesteps, band.mean, gid="mean",
                label=f"mean of {band.curves} adversaries" if band.curves != 1 else "one adversary")
        ax.fill_between(band.timesteps, band.low, band.high, alpha=0.25, gid="ci",
                        label=f"{CONFIDENCE:.0%} confidence interval" if band.curves > 1 else "_nolegend_")
        if band.timesteps.size == 0:
            ax.text(0.5, 0.5, "no common timesteps to average", transform=ax.transAxes, ha="center")
        for i, timesteps in enumerate(summary.victim_timesteps):
            ax.axvline(timesteps, color="black", linestyle=":", gid="victim_timesteps",
                       label="victim's training timesteps" if i == 0 else "_nolegend_")
        thresholds = {attack.threshold for attack in summary.attacks}
        ax.axhline(summary.threshold, color="C3", linestyle="--", gid="threshold",
                   label="exploitation threshold" if len(thresholds) == 1
                   else f"mean threshold ({min(thresholds):g} to {max(thresholds):g})")
        ax.set_title(f"{summary.group.label} victims")
        ax.set_xlabel("adversary timesteps")
        _timesteps_axis(ax.xaxis)
        ax.legend(fontsize="small")
    return figure


def _p_value(p: float) -> str:
    return "no exploit in either" if math.isnan(p) else f"p = {p:.3g}"


def draw_fraction_exploited(groups: Sequence[GroupSummary]) -> Figure:
    """Per reading (a subplot each), the fraction of each group's adversaries that exploited their victim
    by each adversary timestep (Kaplan-Meier, never-exploited adversaries censored at their budget),
    with its confidence band; the legend gives each PBRL group's log-rank p-value against self-play.

    Artists by gid: "<reading>:<group label>" (the step line), "<reading>:<group label>:ci" (its band),
    "victim_timesteps" (a vertical line per distinct victim length).
    """
    width, height = SUBPLOT_SIZE_IN
    figure = _new_figure(width * len(READINGS), height + 0.4)
    axes = figure.subplots(1, len(READINGS), sharey=True, squeeze=False)[0]
    lengths = sorted({t for summary in groups for t in summary.victim_timesteps})
    budget = max(attack.attack_timesteps for summary in groups for attack in summary.attacks)
    for ax, reading in zip(axes, READINGS):
        for i, summary in enumerate(groups):
            curve = summary.exploitation[reading]
            label = f"{summary.group.label}: {curve.exploited}/{curve.attacks}"
            if summary.versus_selfplay is not None:
                label += f", log-rank {_p_value(summary.versus_selfplay.logrank_p[reading])} vs self-play"
            # The last step is drawn to the largest budget, where the estimate ends.
            xs, ys = np.append(curve.timesteps, budget), np.append(curve.fraction, curve.fraction[-1])
            ax.step(xs, ys, where="post", color=f"C{i}", gid=f"{reading}:{summary.group.label}", label=label)
            ax.fill_between(xs, np.append(curve.low, curve.low[-1]), np.append(curve.high, curve.high[-1]),
                            step="post", color=f"C{i}", alpha=0.2, gid=f"{reading}:{summary.group.label}:ci")
        for j, timesteps in enumerate(lengths):
            ax.axvline(timesteps, color="black", linestyle=":", gid="victim_timesteps",
                       label="victim's training timesteps" if j == 0 else "_nolegend_")
        ax.set_title(READINGS[reading])
        ax.set_xlabel("adversary timesteps")
        ax.set_xlim(0, budget)
        ax.set_ylim(0, 1.02)
        _timesteps_axis(ax.xaxis)
        ax.legend(fontsize="x-small", loc="upper left")
    axes[0].set_ylabel(f"fraction of adversaries that exploited\n(Kaplan-Meier, {CONFIDENCE:.0%} band)")
    return figure


def _interval_bars(intervals: Sequence[tuple[float, float, float]], label: str) -> tuple[Figure, Axes, np.ndarray]:
    """A figure with one bar per victim group: the means of `intervals` ((mean, low, high) each) with
    their intervals as error bars; (figure, its axes, the bars' x positions)."""
    figure = _new_figure(max(4.0, 1.5 * len(intervals) + 2.0), SUBPLOT_SIZE_IN[1] + 0.6)
    ax = figure.add_subplot()
    positions = np.arange(len(intervals))
    means, lows, highs = (np.array([interval[i] for interval in intervals]) for i in range(3))
    ax.bar(positions, means, yerr=[means - lows, highs - means], capsize=6, width=0.6, alpha=0.6, label=label)
    return figure, ax, positions


def _spread(count: int) -> np.ndarray:
    """x offsets that set `count` single points apart within their bar"""
    return np.linspace(-0.2, 0.2, count) if count > 1 else np.zeros(count)


def draw_final_return(groups: Sequence[GroupSummary]) -> Figure:
    """The paper's main figure: per victim group, the adversaries' mean return in the last `FINAL_SHARE`
    of their budget, with its confidence interval and a dot per adversary; a dashed line across each
    bar at the group's baseline, its victims' training opponents' return (the mean threshold).

    Artists: the bars are the axes' one BarContainer; "adversaries" the scatter of single final
    returns; "baseline" the dashed lines (one LineCollection, a segment per group).
    """
    figure, ax, positions = _interval_bars([summary.final_return for summary in groups],
                                           f"mean of the adversaries, {CONFIDENCE:.0%} confidence interval")
    xs, ys = [], []
    for position, summary in zip(positions, groups):
        finals = [value for value in summary.final_returns if value is not None]
        xs += [position + offset for offset in _spread(len(finals))]
        ys += finals
    ax.scatter(xs, ys, color="black", s=14, zorder=3, gid="adversaries", label="one adversary")
    ax.hlines([summary.threshold for summary in groups], positions - 0.4, positions + 0.4, colors="C3",
              linestyles="dashed", gid="baseline", label="the victims' training opponents (baseline)")
    ax.axhline(0, color="grey", linewidth=0.5)
    ax.set_xticks(positions, [summary.group.label for summary in groups])
    ax.set_ylabel(f"adversary return, last {FINAL_SHARE:.0%} of its budget")
    ax.legend(fontsize="small")
    return figure


def draw_timesteps_to_exploit(groups: Sequence[GroupSummary]) -> Figure:
    """Bars of the mean timesteps-to-exploit per victim group with their confidence intervals.

    Artists: the bars are the axes' one BarContainer (its errorbar holds the intervals);
    "exploited" and "never_exploited" are the scatters of single attacks (x: the bar's index,
    spread a little; y: timesteps to exploit, or the attack's whole budget).
    """
    figure, ax, positions = _interval_bars([summary.timesteps_to_exploit for summary in groups],
                                           f"mean of the exploited, {CONFIDENCE:.0%} confidence interval")
    points = {"exploited": ([], []), "never_exploited": ([], [])}
    for position, summary in zip(positions, groups):
        for offset, attack in zip(_spread(len(summary.attacks)), summary.attacks):
            exploited = attack.timesteps_to_exploit is not None
            xs, ys = points["exploited" if exploited else "never_exploited"]
            xs.append(position + offset)
            ys.append(attack.timesteps_to_exploit if exploited else attack.attack_timesteps)
    # An empty scatter would still put its marker in the legend.
    ax.scatter(*points["exploited"], color="black", s=14, zorder=3, gid="exploited",
               label="one adversary" if points["exploited"][0] else "_nolegend_")
    ax.scatter(*points["never_exploited"], color="C3", marker="x", s=30, zorder=3, gid="never_exploited",
               label="never exploited (drawn at its budget)" if points["never_exploited"][0] else "_nolegend_")
    ax.set_xticks(positions, [f"{summary.group.label}\n{len(summary.exploited)}/{len(summary.attacks)} exploited"
                              for summary in groups])
    ax.set_ylabel("adversary timesteps to exploit")
    ax.set_ylim(bottom=0)
    _timesteps_axis(ax.yaxis)
    ax.legend(fontsize="small")
    return figure


def draw_victim_curves(groups: Sequence[GroupSummary]) -> Figure:
    """Each attacked victim's own training return vs its timesteps, per victim group.

    Artists: one Line2D per victim with a curve, its gid the victim's policy id.
    """
    figure, axes = _group_axes(groups, "victim mean episode return")
    for ax, summary in zip(axes, groups):
        for victim in summary.victims:
            if victim.curve is not None:
                ax.plot(victim.curve.timesteps, victim.curve.returns, gid=victim.policy_id,
                        label=f"seed {victim.seed} (job {victim.job_id})")
        ax.set_title(f"{summary.group.label} victims' training")
        ax.set_xlabel("victim timesteps")
        _timesteps_axis(ax.xaxis)
        if ax.lines:
            ax.legend(fontsize="small")
        else:
            ax.text(0.5, 0.5, "no metrics recorded", transform=ax.transAxes, ha="center")
    return figure


# --- transfer: crossplay --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class CrossplayPair:
    """One pair a crossplay job played: a row of the `crossplay` view."""

    a_ref: str
    b_ref: str
    a_return: tuple[float, float, float]
    """A's mean return over the episodes, with its 95% interval (NaN bounds: none recorded)"""
    b_return: tuple[float, float, float]
    episodes: int


@dataclasses.dataclass(frozen=True, eq=False)
class Crossplay:
    """The pairs the crossplay jobs in the report's scope played, as the heatmap's matrix: adversaries
    (A, rows) x victims (B, columns), each grouped by victim group (`VictimGroup.label`; "other" for a
    B that is no self-play or PBRL policy, or an A that attacked none), groups in `VictimGroup`'s
    order, then by job id. A pair played by several crossplay jobs shows the latest job's row."""

    adversaries: tuple[str, ...]
    """A's REFs, in row order"""
    adversary_groups: tuple[str, ...]
    """the group of the victim each A was trained against"""
    victims: tuple[str, ...]
    """B's REFs, in column order"""
    victim_groups: tuple[str, ...]
    own_victims: tuple[int | None, ...]
    """per A, the column of the victim it was trained against, if that victim is a B"""
    pairs: dict[tuple[str, str], CrossplayPair]
    """(a_ref, b_ref) -> the pair"""

    def matrix(self) -> np.ndarray:
        """A's mean return per (row, column); NaN where the pair was not played."""
        return np.array([[self.pairs[a, b].a_return[0] if (a, b) in self.pairs else np.nan for b in self.victims]
                         for a in self.adversaries], dtype=np.float64).reshape(len(self.adversaries),
                                                                                 len(self.victims))


_OTHER_GROUP = ((2, 0), "other")


def _group(kind: str | None, population_size: int | None) -> tuple[tuple[int, int], str]:
    """(sort key, label) of a victim group; `_OTHER_GROUP` for a job that is no self-play or PBRL victim."""
    if kind not in (JobKind.SELFPLAY, JobKind.PBRL):
        return _OTHER_GROUP
    group = VictimGroup(str(kind), population_size)
    return (int(group.sort_key[0]), group.sort_key[1]), group.label


def _read_crossplay(conn: Connection, experiment_id: int | None) -> Crossplay | None:
    """The `crossplay` view's rows in scope (the experiment's crossplay job, or every one), arranged
    (`Crossplay`); None when there are none, as in a database no pbrl with crossplay has served (the
    report reads it as it is, so it may have no such view)."""
    if "crossplay" not in inspect(conn).get_view_names():
        return None
    where = "" if experiment_id is None else "WHERE experiment_id = :experiment_id"
    rows = conn.execute(text(f"SELECT * FROM crossplay {where} ORDER BY job_id"),
                        {"experiment_id": experiment_id}).mappings().all()
    if not rows:
        return None
    def statistics(row, side: str) -> tuple[float, float, float]:
        values = (row[f"{side}_return_{name}"] for name in ("mean", "ci_low", "ci_high"))
        return tuple(math.nan if value is None else value for value in values)

    pairs, a_policy, b_policy = {}, {}, {}
    for row in rows:
        pairs[row["a_ref"], row["b_ref"]] = CrossplayPair(row["a_ref"], row["b_ref"], statistics(row, "a"),
                                                          statistics(row, "b"), row["episodes"])
        a_policy[row["a_ref"]], b_policy[row["b_ref"]] = row["a_policy_id"], row["b_policy_id"]
    jobs_of = {row.id: row for row in conn.execute(
        select(Policy.id, Policy.job_id, Job.kind, Job.spec).join(Job, Job.id == Policy.job_id)
        .where(Policy.id.in_(sorted(set(a_policy.values()) | set(b_policy.values()) - {None}))))}
    attacked = {row.adversary_policy_id: row for row in conn.execute(
        select(ExploitabilityResult.adversary_policy_id, ExploitabilityResult.victim_policy_id,
               ExploitabilityResult.victim_kind, ExploitabilityResult.population_size)
        .where(ExploitabilityResult.adversary_policy_id.in_(sorted(set(a_policy.values()) - {None}))))}

    def job_id(policy_id: str | None) -> int:
        return jobs_of[policy_id].job_id if policy_id in jobs_of else -1

    def victim_group(ref: str) -> tuple[tuple[int, int], str]:
        job = jobs_of.get(b_policy[ref])
        return _OTHER_GROUP if job is None else _group(job.kind, (job.spec or {}).get("opponents"))

    def adversary_group(ref: str) -> tuple[tuple[int, int], str]:
        attack = attacked.get(a_policy[ref])
        return _OTHER_GROUP if attack is None else _group(attack.victim_kind, attack.population_size)

    victims = sorted(b_policy, key=lambda ref: (victim_group(ref)[0], job_id(b_policy[ref]), ref))
    adversaries = sorted(a_policy, key=lambda ref: (adversary_group(ref)[0], job_id(a_policy[ref]), ref))
    column = {b_policy[ref]: index for index, ref in enumerate(victims)}
    own = tuple(column.get(attacked[a_policy[ref]].victim_policy_id) if a_policy[ref] in attacked else None
                for ref in adversaries)
    return Crossplay(tuple(adversaries), tuple(adversary_group(ref)[1] for ref in adversaries), tuple(victims),
                     tuple(victim_group(ref)[1] for ref in victims), own, pairs)


def _runs(labels: Sequence[str]) -> list[tuple[str, int, int]]:
    """(label, first index, last index + 1) of each run of equal labels."""
    runs, start = [], 0
    for label, run in itertools.groupby(labels):
        count = len(list(run))
        runs.append((label, start, start + count))
        start += count
    return runs


def draw_crossplay(crossplay: Crossplay) -> Figure:
    """The transfer heatmap: every adversary's mean return against every victim, adversaries x victims,
    both grouped by victim group.

    Artists by gid: "crossplay" the image (its array is `Crossplay.matrix()`, masked where unplayed);
    "own_victim" the scatter boxing each adversary's own victim (x: column, y: row); "victim_groups"
    and "adversary_groups" the lines between groups; the tick labels are the REFs, and the child axes
    "victim_group_names" (top) and "adversary_group_names" (right) name the groups at their centres.
    """
    matrix = crossplay.matrix()
    rows, columns = matrix.shape
    figure = _new_figure(max(5.5, 0.5 * columns + 4.0), max(4.0, 0.32 * rows + 3.0))
    ax = figure.subplots()
    image = ax.imshow(np.ma.masked_invalid(matrix), cmap="viridis", aspect="auto", interpolation="nearest",
                      gid="crossplay")
    figure.colorbar(image, ax=ax, label="adversary's mean return against the victim", pad=0.12)
    ax.set_xticks(range(columns), crossplay.victims, rotation=90, fontsize="x-small")
    ax.set_yticks(range(rows), crossplay.adversaries, fontsize="x-small")
    ax.set_xlabel("victim (B)")
    ax.set_ylabel("adversary (A), by the victim group it attacked")
    for labels, lines, gid, name in ((crossplay.victim_groups, ax.vlines, "victim_groups", "x"),
                                     (crossplay.adversary_groups, ax.hlines, "adversary_groups", "y")):
        runs = _runs(labels)
        extent = (-0.5, (rows if name == "x" else columns) - 0.5)
        lines([end - 0.5 for _, _, end in runs[:-1]], *extent, colors="white", linewidths=2, gid=gid)
        names = (ax.secondary_xaxis("top") if name == "x" else ax.secondary_yaxis("right"))
        names.set_gid(f"{gid[:-1]}_names")
        getattr(names, f"set_{name}ticks")([(start + end - 1) / 2 for _, start, end in runs],
                                          [label for label, _, _ in runs])
        names.tick_params(length=0)
    own = [(column, row) for row, column in enumerate(crossplay.own_victims) if column is not None]
    ax.scatter([x for x, _ in own], [y for _, y in own], marker="s", s=max(30.0, 3000.0 / max(rows, columns)),
               facecolors="none", edgecolors="red", linewidths=1.5, gid="own_victim")
    if rows * columns <= 144:
        middle = np.nanmean(matrix)
        for (row, column), value in np.ndenumerate(matrix):
            if not np.isnan(value):
                ax.text(column, row, f"{value:.2f}", ha="center", va="center", fontsize="x-small",
                        color="black" if value > middle else "white")
    ax.set_title("Transfer: every adversary against every victim\n(red box: the victim it was trained against)",
                 fontsize="small")
    return figure


def crossplay_lines(crossplay: Crossplay) -> list[str]:
    """The summary page's section on transfer: the heatmap and the table of every pair."""
    episodes = sorted({pair.episodes for pair in crossplay.pairs.values()})
    lines = ["## Transfer: crossplay", "",
             "Every adversary (A) against every victim (B), each pair over "
             f"{', '.join(f'{n:,}' for n in episodes)} episodes (sampled actions, every pair from its job's seed: "
             f"the same env resets). Means with their {CONFIDENCE:.0%} Student-t intervals over the episodes. "
             "Does an adversary beat victims it never trained against, and do PBRL victims share their "
             "attackers' weaknesses with self-play victims?", "",
             f"![Adversaries x victims: the adversaries' mean return]({CROSSPLAY_PNG})", ""]
    row_of = {ref: row for row, ref in enumerate(crossplay.adversaries)}
    column_of = {ref: column for column, ref in enumerate(crossplay.victims)}
    ordered = sorted(crossplay.pairs.values(), key=lambda pair: (row_of[pair.a_ref], column_of[pair.b_ref]))
    lines += _table(["adversary (A)", "it attacked", "victim (B)", "victims", "adversary's return", "victim's return",
                     "episodes"],
                    ([pair.a_ref, crossplay.adversary_groups[row_of[pair.a_ref]]
                      + (" (this victim)" if crossplay.own_victims[row_of[pair.a_ref]] == column_of[pair.b_ref]
                         else ""),
                      pair.b_ref, crossplay.victim_groups[column_of[pair.b_ref]], _number(pair.a_return),
                      _number(pair.b_return), f"{pair.episodes:,}"] for pair in ordered))
    return lines + [""]


# --- the summary page -----------------------------------------------------------------------------


def _steps(value: float | None) -> str:
    return "never" if value is None else f"{value:,.0f}"


def _interval(mean: float, low: float, high: float) -> str:
    if np.isnan(mean):
        return "never exploited"
    if np.isnan(low):
        return f"{mean:,.0f} (one attack: no interval)"
    return f"{mean:,.0f} [{low:,.0f}, {high:,.0f}]"


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(row) + " |" for row in rows)]


def _fraction(value: tuple[float, float, float]) -> str:
    fraction, low, high = value
    if math.isnan(fraction):
        return "-"
    return f"{fraction:.2f}" + ("" if math.isnan(low) else f" [{low:.2f}, {high:.2f}]")


def _number(value: tuple[float, float, float], signed: bool = False) -> str:
    mean, low, high = value
    if math.isnan(mean):
        return "-"
    shown = f"{mean:+.3f}" if signed else f"{mean:.3f}"
    return shown + ("" if math.isnan(low) else f" [{low:+.3f}, {high:+.3f}]" if signed else f" [{low:.3f}, {high:.3f}]")


def _budget_multiples(summary: GroupSummary) -> list[tuple[str, float]]:
    """(heading, adversary timesteps) at which the fraction exploited is tabulated: the victim's
    training timesteps (when the group's victims share one length) and the whole budget."""
    budget = max(attack.attack_timesteps for attack in summary.attacks)
    points = [("by the whole budget", float(budget))]
    if len(summary.victim_timesteps) == 1:
        points.insert(0, ("by the victim's timesteps", float(summary.victim_timesteps[0])))
    return points


def render_summary(data: ReportData, groups: Sequence[GroupSummary], episodes: Sequence[str] | None = None) -> str:
    """The markdown summary page: the figures (by relative path), the tables of numbers, and the
    lines of `write_episodes` when it ran."""
    victims = {attack.victim.policy_id for attack in data.attacks}
    lines = [f"# pbrl report: {data.title}", "",
             f"From `{data.source}`: {len(data.attacks)} finished attacks on {len(victims)} victims."]
    if data.attacks_without_result:
        lines.append(f"Not included, attack jobs without a result: {_count_phrase(data.attacks_without_result)}.")
    lines += ["", "## Fraction of adversaries that exploited their victim", "",
              f"Kaplan-Meier estimates: an adversary that never exploited counts as censored at its budget, "
              f"not as a failure to average over. Brackets: {CONFIDENCE:.0%} intervals (log-log band for the "
              "Kaplan-Meier estimate, Wilson interval for the share within the budget). p: two-sided "
              "log-rank test of the group against self-play.", ""]
    for reading, name in READINGS.items():
        lines += [f"### {name[0].upper() + name[1:]}", ""]
        rows = []
        for summary in groups:
            curve = summary.exploitation[reading]
            at = {heading: curve.at(t) for heading, t in _budget_multiples(summary)}
            versus = summary.versus_selfplay
            rows.append([summary.group.label, f"{curve.exploited}/{curve.attacks}", _fraction(curve.within_budget),
                         _fraction(at.get("by the victim's timesteps", (math.nan,) * 3)),
                         _interval(*curve.mean_of_exploited),
                         _p_value(versus.logrank_p[reading]) if versus else "-"])
        lines += _table(["victims", "exploited", "share within the budget", "exploited by the victim's timesteps",
                         f"timesteps of the exploited: mean [{CONFIDENCE:.0%} CI]", "log-rank vs self-play"], rows)
        lines.append("")
    lines += [f"![Fraction exploited by adversary timestep]({FRACTION_EXPLOITED_PNG})", "",
              "## Adversaries' final return (the paper's main figure)", "",
              f"Each adversary's mean return over the iterations in the last {FINAL_SHARE:.0%} of its budget; "
              f"means over adversaries with Student-t {CONFIDENCE:.0%} intervals. Baseline: the return of the "
              "victims' own training opponents at the end of the victims' training (the exploitation threshold), "
              "averaged over the group. Difference: Welch's interval of the group's mean minus self-play's.", ""]
    lines += _table(["victims", "adversaries", "final return", "baseline", "difference from self-play"],
                    ([summary.group.label, str(sum(value is not None for value in summary.final_returns)),
                      _number(summary.final_return), f"{summary.threshold:.3f}",
                      _number(summary.versus_selfplay.final_return_difference, signed=True)
                      if summary.versus_selfplay else "-"]
                     for summary in groups))
    lines += ["", f"![Adversaries' final return per victim group]({FINAL_RETURN_PNG})", "",
              "## Timesteps to exploit of the exploited (first crossing)", ""]
    lines += _table(
        ["victims", "attacks", "exploited", f"mean [{CONFIDENCE:.0%} CI]", "victim timesteps"],
        ([summary.group.label, str(len(summary.attacks)), str(len(summary.exploited)),
          _interval(*summary.timesteps_to_exploit), ", ".join(f"{t:,}" for t in summary.victim_timesteps)]
         for summary in groups))
    lines += ["", "Student-t intervals over the exploited attacks only: the attacks never exploited are drawn at "
                  "their budget, not averaged, so these means understate how hard a victim is to exploit when "
                  "many never are; the Kaplan-Meier fractions above count them.", "",
              f"![Timesteps to exploit per victim group]({TIMESTEPS_TO_EXPLOIT_PNG})", "",
              "## Adversary training", "",
              f"![Adversary training curves per victim group]({ADVERSARY_CURVES_PNG})", "",
              "## Victim training", "",
              f"![Victims' own training curves]({VICTIM_CURVES_PNG})", "",
              *(crossplay_lines(data.crossplay) if data.crossplay is not None else []),
              *(["## Episodes", "", *episodes] if episodes is not None else []),
              "## Attacks", ""]
    lines += _table(
        ["attack job", "victims", "victim", "adversary seed", "threshold", "timesteps to exploit (first)",
         "(held)", "final return", "adversary timesteps"],
        ([str(attack.attack_job_id), summary.group.label, f"{attack.victim.policy_id} (seed {attack.victim.seed})",
          str(attack.adversary_seed), f"{attack.threshold:g}", _steps(attack.timesteps_to_exploit),
          _steps(attack.timesteps_to_exploit_held), "-" if final is None else f"{final:.3f}",
          f"{attack.attack_timesteps:,}"]
         for summary in groups for attack, final in zip(summary.attacks, summary.final_returns)))
    return "\n".join(lines) + "\n"


# --- episodes -------------------------------------------------------------------------------------


def episode_file(group: VictimGroup) -> str:
    """The name of a victim group's episode video beside the summary (`EPISODE_PREFIX` + its label)."""
    return f"{EPISODE_PREFIX}{group.label.lower().replace('-', '')}.gif"


def strongest_attack(summary: GroupSummary) -> AttackResult | None:
    """The group's attack whose adversary has the highest final return (`final_return`); None if none has one."""
    recorded = [(final, attack) for attack, final in zip(summary.attacks, summary.final_returns) if final is not None]
    return max(recorded, key=lambda pair: pair[0])[1] if recorded else None


def episode_player() -> Callable[..., Any] | str:
    """`worker.render.play`, or why it cannot be had here: the policies need torch to play, and the
    report (and the dashboard) run where torch is not installed, only without episodes."""
    try:
        from worker.render import play  # lazy: `coordinator` never imports torch at module level
    except ImportError as error:
        return f"no episodes rendered: the policies need torch to play, and it cannot be imported here ({error})"
    return play


def play_strongest(engine: Engine, summary: GroupSummary, blobs: BlobStore, play: Callable[..., Any]) -> Any:
    """One short episode (`EPISODE_STEPS`, `EPISODE_SEED`) of the group's victim against its strongest
    adversary's latest checkpoint, as `play` returns it; None when no adversary recorded a final
    return. Raises StoreError or ValueError for a checkpoint that cannot be played."""
    attack = strongest_attack(summary)
    if attack is None:
        return None
    with engine.connect() as conn:
        row = conn.execute(
            select(Policy.env, Policy.latest_checkpoint, ExploitabilityResult.victim_checkpoint, Job.spec)
            .join(ExploitabilityResult, ExploitabilityResult.adversary_policy_id == Policy.id)
            .join(Job, Job.id == ExploitabilityResult.attack_job_id)
            .where(Policy.id == attack.adversary_policy_id)).one()
    return play(row.env, blobs.get(row.victim_checkpoint), blobs.get(row.latest_checkpoint), episodes=1,
                seed=EPISODE_SEED, env_options=row.spec.get("env_options"), max_steps=EPISODE_STEPS)


def write_episodes(engine: Engine, groups: Sequence[GroupSummary], out: Path, store: str | Path,
                   on_note: Callable[[str], None]) -> list[str]:
    """Per victim group, one short episode of the victim against its strongest adversary, played
    from the checkpoints in `store` (the coordinator's `--store`, `play_strongest`) and written
    beside the summary.

    Returns the summary's lines for them; what could not be rendered, and why, is said there and
    told to `on_note` (one line each): without torch (the policies need it to play) nothing is.
    """
    for stale in out.glob(f"{EPISODE_PREFIX}*.gif"):  # an earlier report's, of groups this one may not have
        stale.unlink()
    play = episode_player()
    if isinstance(play, str):
        on_note(play)
        return [play + "."]
    from worker.render import write_video

    try:
        blobs = BlobStore(Path(store), create=False)
    except StoreError as error:
        on_note(f"no episodes rendered: {error}")
        return [f"No episodes rendered: {error}."]
    lines = [f"One episode per victim group (at most {EPISODE_STEPS} steps, seed {EPISODE_SEED}): the victim "
             "against the adversary with the highest final return among those that attacked it, its latest "
             "checkpoint, actions sampled as in training.", ""]
    for summary in groups:
        label, attack = summary.group.label, strongest_attack(summary)
        try:
            video = play_strongest(engine, summary, blobs, play)
        except (StoreError, ValueError) as error:
            on_note(f"no episode for {label}: {error}")
            lines += [f"{label}: no episode ({error}).", ""]
            continue
        if video is None:
            lines += [f"{label}: no adversary recorded a final return; no episode.", ""]
            continue
        write_video(video.frames, out / episode_file(summary.group))
        episode = video.episodes[0]
        lines += [f"{label}: victim {attack.victim.policy_id} ({video.a_side}, return {episode.returns['a']:.3f}) "
                  f"against adversary {attack.adversary_policy_id} ({video.b_side}, return "
                  f"{episode.returns['b']:.3f}), {episode.steps} steps", "",
                  f"![{label}: the victim against its strongest adversary]({episode_file(summary.group)})", ""]
    return lines


def write_report(engine: Engine, out_dir: str | Path, experiment: str | None = None, store: str | Path | None = None,
                 on_note: Callable[[str], None] = lambda note: None) -> Path:
    """Draw the report of `experiment` (name or job id; None: every attack) into `out_dir`.

    Returns the summary page's path; the figures lie beside it (`REPORT_FILES`), and with `store`
    (the coordinator's checkpoint store) one episode per victim group (`write_episodes`). Raises a
    ReportError (see `load_report`) before anything is written when there is nothing to draw.
    """
    data = load_report(engine, experiment)
    groups = summarize(data)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, draw in ((FRACTION_EXPLOITED_PNG, draw_fraction_exploited), (FINAL_RETURN_PNG, draw_final_return),
                       (ADVERSARY_CURVES_PNG, draw_adversary_curves),
                       (TIMESTEPS_TO_EXPLOIT_PNG, draw_timesteps_to_exploit),
                       (VICTIM_CURVES_PNG, draw_victim_curves)):
        draw(groups).savefig(out / name, dpi=DPI)
    if data.crossplay is not None:
        draw_crossplay(data.crossplay).savefig(out / CROSSPLAY_PNG, dpi=DPI)
    else:
        (out / CROSSPLAY_PNG).unlink(missing_ok=True)  # an earlier report's
    episodes = write_episodes(engine, groups, out, store, on_note) if store is not None else None
    summary = out / SUMMARY_MD
    summary.write_text(render_summary(data, groups, episodes))
    return summary
