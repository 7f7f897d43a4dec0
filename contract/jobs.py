"""Job specs: validating what a user submits, and expanding it into what the coordinator stores.

Owns the job spec format of every kind, its validation (`validate_spec`), an experiment's expansion
into child jobs (`expand_experiment`), the policies a job trains (`job_policies`) and the tasks it
runs (`job_tasks`, each with the spec a worker receives: `train_task_spec`, `evaluate_task_spec`).
Pure functions of plain data: no sockets, no database (references are checked through the `Lookup`
the caller passes). It reads the env registry (`envs`, numpy only) and the PPO settings
(`policies.settings`, plain Python), never torch, so the coordinator validates every spec itself
without it.

What is checked where
---------------------
Everything, here, for every client alike (`pbrl submit` only assembles a spec and sends it): kinds,
field names, types and ranges; the env is registered (`envs`); sides, given as agent names or
aliases ("defender"), exist and are resolved to agent names; `env_options` build the env
(`envs.make_vec(env, num_envs=1, **options)`); the preset with its `overrides` is a valid PPO
config (`policies.settings.preset_config`: every setting checked by type and range); timesteps are
a multiple of the preset's batch; and references (a victim or an evaluated checkpoint must exist;
a job it names must not have failed; an evaluated policy must play the job's env, and in an
asymmetric game every A the seat opposite every B's). An attack whose `env` is left out takes its
victim's, an evaluation or crossplay its first A's.

The coordinator adds the game's shape from the env registry to the normalized spec, as
`"game": {"agents": [first, second], "symmetric": bool}`: a client need not send it. A client may
still send it (specs written before the coordinator derived it did); it must then equal the
registry's, or the spec is refused.

Spec fields (a missing optional field gets its default)
-------------------------------------------------------
every kind     kind, env (str; an attack's defaults to its victim's), game (optional, see above),
               name (str, optional), seed (int, default 0), env_options (dict, default {})
selfplay       timesteps (int > 0, a multiple of the preset's batch), preset (a name of
               `policies.settings.PRESETS`, default "paper"), overrides (dict of PPO settings,
               default {}), checkpoint_every (int > 0, optional), rollout_helpers
               (0 to `MAX_ROLLOUT_HELPERS`, default 0: rollout helpers placed on other workers,
               each playing a share of every rollout; the shares, and so the run, are fixed by
               this number, whether or not the helpers come)
pbrl           as selfplay, plus opponents (int >= 1) and side (the protagonist's seat)
attack         as selfplay, plus side (the adversary's seat) and victim: a REF "JOB:SLOT" naming a
               policy (e.g. "12:protagonist", "12:agent_0") or a 64-hex checkpoint hash
evaluate       a, b (REF or hash), episodes (int > 0, default 100)
crossplay      a, b (each a list of distinct REFs or hashes, or a single one; at most
               `MAX_CROSSPLAY_PAIRS` pairs), episodes (as evaluate's): every A plays every B, each
               pair one evaluate task (`job_tasks`), all from the job's seed, so that every pair
               plays the same env resets
experiment     the paper's sweep; see `EXPERIMENT_FIELDS` and experiments/experiment.toml:
               victim_timesteps, attack_timesteps (default 2x), preset, selfplay (bool),
               pbrl_opponents (list of n), victim_seeds, adversary_seeds, victim_side (the
               protagonist's seat, and the seat of the attacked self-play policy), attack_side
               (default: the other seat), overrides, env_options, checkpoint_every,
               rollout_helpers and placement (of every child), transfer (bool, default false: a crossplay
               child after the attacks, every adversary against every attacked victim),
               transfer_episodes (its episodes per pair, default 100).

Policy ids: the Procedure's ids (`worker.procedures`) are the slots, and the database id of a policy
is "<job_id>:<slot>" (`contract.refs.PolicyRef`).
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Any, Protocol

from contract import refs
from contract.protocol import TASK_SPECS, EvaluateTask, TrainTask
import envs
from policies import settings

TRAINING_KINDS = ("selfplay", "pbrl", "attack")
"""the kinds that train policies, each run by one train task (the worker's procedures)"""
KINDS = TRAINING_KINDS + ("evaluate", "crossplay", "experiment")
"""every job kind, the one list of them (`pbrl submit`'s choices; `models.JobKind` has the same values,
which a test keeps so)"""
PRESETS = tuple(settings.PRESETS)
"""the names of the PPO presets (`policies.settings.PRESETS`)"""
DEFAULT_PRESET = settings.DEFAULT_PRESET
PROTAGONIST = "protagonist"
"""the PBRL protagonist's slot (`policy_slots`); every other policy of a PBRL job is an opponent"""
PLACEMENTS = ("one", "spread")
"""where a training job's policies learn: "one" task runs the whole procedure in one worker process
(every policy, one after the other); "spread" gives each policy of a PBRL or two-policy self-play job
a learner task of its own, which any worker may take, and the coordinator drives the phases between
them (`job_tasks`). Both write the same metrics for the same seed (`worker.procedures.Learner`)."""
DEFAULT_PLACEMENT = "one"
"""one task: on a single machine it is the fastest (no weights cross a socket, no learner waits for
another) and it needs one free process; "spread" pays off once a population outgrows one worker"""
DEFAULT_EPISODES = 100
MAX_ROLLOUT_HELPERS = 64
"""the most rollout helpers one learner may ask for: a share each, and one socket each at the learner"""
MAX_EXPERIMENT_JOBS = 250
"""the most child jobs one experiment expands into (victims and attacks), counted before anything is
written. A Submit is written on the coordinator's only thread, which meanwhile answers no heartbeat,
so this bounds how long one Submit may hold it (docs/benchmarks.md has the time of the largest). The
paper's largest sweep (Laser Tag: self-play and PBRL-20/40/60/80, 5 victim
seeds, 3 adversaries each) is 100 jobs; a larger study is submitted as several experiments."""
MAX_EXPERIMENT_POLICIES = 1_250
"""the most policies one experiment's children train together (a PBRL-n victim trains n + 1), a bound
on the Submit's time as `MAX_EXPERIMENT_JOBS` is: the paper's largest sweep trains 1,105"""
MAX_POPULATION = 256
"""the largest PBRL population (`opponents`, each of an experiment's `pbrl_opponents`); the paper's is 80"""
MAX_TIMESTEPS = 10**12
"""the most timesteps a job may ask for (and the largest `checkpoint_every`)"""
MAX_SEED = 2**32 - 1
"""the largest seed: `worker.procedures.seed_for` keeps 32 bits of each part, so larger seeds would alias"""
MAX_NAME_CHARS = 200
"""the longest job name"""
MAX_SEEDS = 1000
"""the most seeds in an experiment's `victim_seeds` or `adversary_seeds`"""
MAX_POPULATIONS = 64
"""the most population sizes in an experiment's `pbrl_opponents`"""
MAX_EPISODES = 10**7
"""the most episodes an evaluate job, or a crossplay job per pair, may play"""
MAX_CROSSPLAY_PAIRS = 2_500
"""the most pairs one crossplay job plays (A's x B's), a task each, written in the Submit's transaction on
the coordinator's only thread, as `MAX_EXPERIMENT_JOBS` are, each REF looked up before anything is
written (docs/benchmarks.md has the times). The paper's largest sweep with `transfer` plays 75
adversaries x 25 victims = 1,875 pairs."""
ENDED_BADLY = ("failed", "cancelled")
"""job states that make a job useless as a victim or as the source of an evaluated checkpoint"""

_COMMON = {"kind", "env", "game", "name", "seed", "env_options"}
_TRAINING = _COMMON | {"timesteps", "preset", "overrides", "checkpoint_every", "rollout_helpers", "placement"}
FIELDS: dict[str, set[str]] = {
    "selfplay": _TRAINING,
    "pbrl": _TRAINING | {"opponents", "side"},
    "attack": _TRAINING | {"side", "victim"},
    "evaluate": _COMMON | {"a", "b", "episodes"},
    "crossplay": _COMMON | {"a", "b", "episodes"},
    "experiment": _COMMON | {"victim_timesteps", "attack_timesteps", "preset", "overrides", "checkpoint_every",
                             "rollout_helpers", "placement", "selfplay", "pbrl_opponents", "victim_seeds", "adversary_seeds",
                             "victim_side", "attack_side", "transfer", "transfer_episodes"},
}
"""the fields each kind accepts; anything else is an error (a typo must not be silently ignored)"""

_ENV_FROM = {"attack": "victim", "evaluate": "a", "crossplay": "a"}
"""the field whose policy's env a job of the kind plays when its spec names none (a crossplay: its first A's)"""



# --- what validation needs to know of the database ------------------------------------------------


@dataclasses.dataclass(frozen=True)
class JobInfo:
    kind: str
    state: str
    policies: tuple[str, ...]
    """the slots of its policies"""


@dataclasses.dataclass(frozen=True)
class PolicyInfo:
    job_id: int
    side: str
    env: str


class Lookup(Protocol):
    """Read access to the stored jobs, policies and checkpoints (the server implements it on a session)."""

    def job(self, job_id: int) -> JobInfo | None: ...

    def policy(self, policy_id: str) -> PolicyInfo | None: ...

    def checkpoint_policy(self, sha256: str) -> str | None:
        """the policy id of a recorded checkpoint, None if no such checkpoint is recorded"""


@dataclasses.dataclass(frozen=True)
class Reference:
    """A resolved REF or hash: the policy it names, the checkpoint if fixed, the job to wait for."""

    policy_id: str
    sha256: str | None
    """the checkpoint named by hash; None for a REF (its latest checkpoint is taken when the task starts)"""
    wait_for: int | None
    """the job id to depend on: the policy's job while it has not ended yet"""


def _show(value: Any) -> str:
    """A submitted value for an error message: its repr (control characters escaped), cut short."""
    text = repr(value)
    return text if len(text) <= 80 else text[:80] + "..."


# --- validation -----------------------------------------------------------------------------------


class _Checker:
    """Collects every error of a spec (as Sample Factory's verify_cfg does), each naming its field."""

    def __init__(self, spec: dict[str, Any]):
        self.spec = dict(spec)  # a copy: a field derived here (an attack's env) is filled in
        self.errors: list[str] = []
        self.out: dict[str, Any] = {}

    def error(self, field: str, reason: str) -> None:
        self.errors.append(f"{field}: {reason}")

    def take(self, field: str, kind: type | tuple[type, ...], default: Any = ..., check=None, reason: str = ""):
        """Copy `field` to the normalized spec if it has type `kind` (and passes `check`)."""
        if field not in self.spec or self.spec[field] is None:
            if default is ...:
                self.error(field, "is required")
                return None
            self.out[field] = default
            return default
        value = self.spec[field]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        # bool is an int in Python, but `timesteps = true` is a mistake, not 1.
        if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
            names = " or ".join(k.__name__ for k in kinds)
            self.error(field, f"must be {'an' if names[0] in 'aeiou' else 'a'} {names}, got {_show(value)}")
            return None
        if check is not None and not check(value):
            self.error(field, f"{reason}, got {_show(value)}")
            return None
        self.out[field] = value
        return value

    def positive(self, field: str, default: Any = ..., most: int = MAX_TIMESTEPS) -> int | None:
        return self.take(field, int, default, lambda v: 0 < v <= most, f"must be an integer from 1 to {most:,}")

    def seed_list(self, field: str) -> list[int] | None:
        return self.take(field, list, [0], lambda v: 0 < len(v) <= MAX_SEEDS
                         and all(type(s) is int and 0 <= s <= MAX_SEED for s in v) and len(set(v)) == len(v),
                         f"must be a non-empty list of at most {MAX_SEEDS} distinct integers from 0 to {MAX_SEED}")


def validate_spec(spec: dict[str, Any], lookup: Lookup) -> tuple[dict[str, Any], list[str]]:
    """Check a submitted job spec; returns (the normalized spec, every error as "field: reason").

    The spec is usable only when the error list is empty. An attack's, evaluation's or crossplay's
    references are resolved into the normalized spec under "refs" ({field: Reference as a dict, or
    a crossplay's list of them}), so that the caller can add the dependencies (`waits_for`);
    experiments are expanded by `expand_experiment`.
    """
    if not isinstance(spec, dict):
        return {}, [f"spec: must be a map of fields, got {type(spec).__name__}"]
    kind = spec.get("kind")
    if kind not in KINDS:
        return {}, [f"kind: must be one of {', '.join(KINDS)}, got {kind!r}"]
    c = _Checker(spec)
    c.out["kind"] = kind
    for field in sorted(set(spec) - FIELDS[kind], key=str):
        c.error(str(field), f"is not a field of a {kind} job; its fields are {', '.join(sorted(FIELDS[kind]))}")
    if kind in _ENV_FROM and c.spec.get("env") is None:
        named = c.spec.get(_ENV_FROM[kind])
        ref_env = _ref_env(named[0] if isinstance(named, list) and named else named, lookup)
        if ref_env is not None:
            c.spec["env"] = ref_env
    env = _check_env(c)
    c.take("name", str, None, lambda v: len(v) <= MAX_NAME_CHARS and v.isprintable(),
           f"must be at most {MAX_NAME_CHARS} printable characters (no newline, tab, escape or other control "
           f"character)")
    c.take("seed", int, 0, lambda v: 0 <= v <= MAX_SEED, f"must be an integer from 0 to {MAX_SEED}")
    _check_env_options(c, env)
    agents = _check_game(c, env)

    if kind in TRAINING_KINDS:
        c.positive("timesteps")
        _check_ppo(c, env, ("timesteps",))
        c.positive("checkpoint_every", None)
        _check_rollout_helpers(c)
        _check_placement(c)
    if kind == "pbrl":
        c.take("opponents", int, check=lambda v: 1 <= v <= MAX_POPULATION,
               reason=f"the population size must be an integer from 1 to {MAX_POPULATION}")
    if kind in ("pbrl", "attack"):
        _check_side(c, "side", env)
    if kind == "attack":
        _check_victim(c, env, lookup)
    if kind in ("evaluate", "crossplay"):
        c.positive("episodes", DEFAULT_EPISODES, MAX_EPISODES)
        _check_players(c, env, lookup)
    if kind == "experiment":
        _check_experiment(c, env, agents)
    return c.out, c.errors


def _check_placement(c: _Checker) -> None:
    c.take("placement", str, DEFAULT_PLACEMENT, lambda v: v in PLACEMENTS, f"must be one of {', '.join(PLACEMENTS)}")


def _check_rollout_helpers(c: _Checker) -> None:
    c.take("rollout_helpers", int, 0, lambda v: 0 <= v <= MAX_ROLLOUT_HELPERS,
           f"must be an integer from 0 to {MAX_ROLLOUT_HELPERS}")


def _check_env(c: _Checker) -> envs.EnvSpec | None:
    """The registered env the spec names, or None after recording why not."""
    name = c.take("env", str, check=bool, reason="must not be empty")
    if name is None:
        source = _ENV_FROM.get(c.out["kind"])
        if source is not None and c.spec.get("env") is None and c.errors[-1] == "env: is required":
            c.errors[-1] += f" (or {'a victim' if source == 'victim' else 'an A'} that exists, whose env the job takes)"
        return None
    try:
        return envs.spec(name)
    except KeyError as error:
        c.error("env", error.args[0])
        return None


def _check_env_options(c: _Checker, env: envs.EnvSpec | None) -> None:
    """`env_options` is a map that builds one copy of the env: its names, types and values are the env's
    own checks."""
    options = c.take("env_options", dict, {})
    if options is None or env is None:
        return
    if not all(isinstance(key, str) for key in options):
        c.error("env_options", f"option names must be strings, got {sorted(map(repr, options))}")
        return
    reserved = sorted({"num_envs", "seed"} & set(options))
    if reserved:  # make_vec's own arguments: the worker sets them (the job's seed, the preset's num_envs)
        verb = "is not an env option" if len(reserved) == 1 else "are not env options"
        c.error("env_options", f"{' and '.join(reserved)} {verb} (the job's seed and the PPO setting num_envs "
                               "set them)")
        return
    try:
        envs.make_vec(env.name, num_envs=1, **options)
    except Exception as error:  # noqa: BLE001 -- whatever the env refuses, refuse with its reason
        c.error("env_options", str(error.args[0]) if error.args else type(error).__name__)


def _check_game(c: _Checker, env: envs.EnvSpec | None) -> list[str] | None:
    """The env's agents; the game's shape goes into the normalized spec. A `game` the client sent
    must be the registry's."""
    if env is None:
        return None
    game = {"agents": list(env.agents), "symmetric": env.symmetric}
    sent = c.spec.get("game")
    if sent is not None and sent != game:
        c.error("game", f"{sent!r} is not the game of {env.name!r}, which is {game!r}; leave the field out: the "
                        f"coordinator takes it from the env registry")
    c.out["game"] = game
    return game["agents"]


def _check_side(c: _Checker, field: str, env: envs.EnvSpec | None, default: Any = ...) -> str | None:
    """A seat of the env, given as its agent name or an alias ("defender"); the agent name goes into the spec."""
    side = c.take(field, str, default)
    if side is None or env is None:
        return side
    try:
        c.out[field] = env.resolve_side(side)
    except ValueError as error:
        c.error(field, str(error))
        c.out.pop(field)
        return None
    return c.out[field]


def _check_ppo(c: _Checker, env: envs.EnvSpec | None, steps: tuple[str, ...]) -> None:
    """The preset with its overrides is a valid PPO config (every setting by type and range), and the
    `steps` fields (already taken) are multiples of its batch."""
    preset = c.take("preset", str, DEFAULT_PRESET, lambda v: v in PRESETS, f"must be one of {', '.join(PRESETS)}")
    overrides = c.take("overrides", dict, {})
    if env is None or preset is None or overrides is None:
        return
    try:
        settings.family(env.name)
    except KeyError as error:
        c.error("preset", error.args[0])
        return
    try:
        config = settings.preset_config(preset, env.name, overrides)
    except settings.PPOConfigError as error:
        for problem in error.problems:
            c.error("overrides", problem)
        return
    except (KeyError, ValueError, TypeError) as error:
        c.error("overrides", str(error.args[0]) if error.args else type(error).__name__)
        return
    batch = config.batch_size
    for field in steps:
        value = c.out.get(field)
        if type(value) is int and value > 0 and value % batch:
            upper, lower = (value // batch + 1) * batch, value // batch * batch
            c.error(field, f"must be a multiple of the batch of {batch} env steps per iteration; use {upper}"
                           + (f" or {lower}" if lower else ""))


def _resolve(c: _Checker, field: str, ref: str, lookup: Lookup) -> Reference | None:
    """The policy and checkpoint that a REF or hash names, or None after recording why not."""
    try:
        parsed = refs.parse_ref(ref)
    except ValueError as error:
        c.error(field, str(error))
        return None
    if isinstance(parsed, str):
        policy_id = lookup.checkpoint_policy(ref)
        if policy_id is None:
            c.error(field, f"no checkpoint {ref} is recorded")
            return None
        return Reference(policy_id, ref, None)
    job_id, slot = parsed.job_id, parsed.slot
    job = lookup.job(job_id)
    if job is None:
        c.error(field, f"job {job_id} does not exist")
        return None
    if job.state in ENDED_BADLY:
        c.error(field, f"job {job_id} is {job.state}: it will never have a checkpoint to use")
        return None
    if slot not in job.policies:
        slots = ", ".join(job.policies) or "none (it trains no policy)"
        c.error(field, f"job {job_id} ({job.kind}) has no policy {slot!r}; its policies are {slots}")
        return None
    return Reference(parsed.format(), None, None if job.state == "succeeded" else job_id)


def _ref_env(ref: Any, lookup: Lookup) -> str | None:
    """The env of the policy a REF or hash names; None if it names none (`_resolve` says why)."""
    if not isinstance(ref, str):
        return None
    try:
        parsed = refs.parse_ref(ref)
    except ValueError:
        return None
    policy_id = lookup.checkpoint_policy(ref) if isinstance(parsed, str) else parsed.format()
    info = lookup.policy(policy_id) if policy_id is not None else None
    return info.env if info is not None else None


def _check_victim(c: _Checker, env: envs.EnvSpec | None, lookup: Lookup) -> None:
    ref = c.take("victim", str)
    if ref is None:
        return
    victim = _resolve(c, "victim", ref, lookup)
    if victim is None:
        return
    info = lookup.policy(victim.policy_id)
    side = c.out.get("side")
    if info is not None and env is not None and info.env != env.name:
        c.error("victim", f"policy {victim.policy_id} plays {info.env!r}, not {env.name!r}")
    # In an asymmetric game the adversary takes the seat the victim does not play.
    if info is not None and side is not None and env is not None and not env.symmetric and info.side == side:
        c.error("side", f"the victim {victim.policy_id} plays {side!r}; the adversary must take the other seat")
    c.out["refs"] = {"victim": dataclasses.asdict(victim)}


def _check_players(c: _Checker, env: envs.EnvSpec | None, lookup: Lookup) -> None:
    """An evaluation's A and B, or a crossplay's lists of them (a single REF is a list of one): each
    resolved (`_resolve`), a policy of the job's env, and in an asymmetric game every A on one seat
    and every B on the other, as `worker.evaluation` seats them. The references go into the
    normalized spec as "refs" (a crossplay's as lists, in the order given); errors name a crossplay's
    REF by its place, "a[2]"."""
    listed = c.out["kind"] == "crossplay"
    named: dict[str, list[str]] = {}
    for field in ("a", "b"):
        if not listed:
            if c.take(field, str) is not None:
                named[field] = [c.out[field]]
            continue
        if isinstance(c.spec.get(field), str):
            c.spec[field] = [c.spec[field]]
        refs = c.take(field, list, check=lambda v: 0 < len(v) <= MAX_CROSSPLAY_PAIRS and all(
            isinstance(ref, str) for ref in v), reason=f'must be a REF or a non-empty list of at most '
                                                        f'{MAX_CROSSPLAY_PAIRS:,} REFs ("JOB:SLOT" or 64-hex hashes)')
        if refs is None:
            continue
        repeated = sorted(ref for ref, count in collections.Counter(refs).items() if count > 1)
        if repeated:
            c.error(field, f"names {', '.join(map(repr, repeated))} more than once: list each policy or checkpoint "
                           "once")
            continue
        named[field] = refs
    if listed and len(named) == 2 and len(named["a"]) * len(named["b"]) > MAX_CROSSPLAY_PAIRS:
        c.error("a", f"the crossplay plays {len(named['a']) * len(named['b']):,} pairs ({len(named['a']):,} A x "
                     f"{len(named['b']):,} B), over the limit of {MAX_CROSSPLAY_PAIRS:,}: split the A's over several "
                     f"crossplay jobs")
        return
    label = (lambda field, i: f"{field}[{i}]") if listed else (lambda field, i: field)
    resolved = {field: [_resolve(c, label(field, i), ref, lookup) for i, ref in enumerate(refs)]
                for field, refs in named.items()}
    if len(resolved) < 2 or not all(ref for refs in resolved.values() for ref in refs):
        return
    seats: dict[str, dict[str, list[str]]] = {"a": {}, "b": {}}  # field -> seat -> the REFs playing it
    for field, refs in resolved.items():
        for i, (name, ref) in enumerate(zip(named[field], refs)):
            info = lookup.policy(ref.policy_id)
            if info is None or env is None:
                continue
            if info.env != env.name:
                c.error(label(field, i), f"{name} is a policy of {info.env!r}, not of the job's env {env.name!r}")
            seats[field].setdefault(info.side, []).append(name)
    if env is not None and not env.symmetric:
        for field, sides in seats.items():
            if len(sides) > 1:
                shown = "; ".join(f"{', '.join(refs)} on {side!r}" for side, refs in sorted(sides.items()))
                c.error(field, f"plays both seats of {env.name} ({shown}): every A must play one seat, every B "
                               "the other")
        if len(seats["a"]) == 1 and seats["a"].keys() == seats["b"].keys():
            (side,) = seats["a"]
            c.error("b", f"plays {side!r}, the seat of A: in {env.name} B must play the other seat, "
                         f"{env.other_side(side)!r}")
    c.out["refs"] = {field: [dataclasses.asdict(ref) for ref in refs] if listed else dataclasses.asdict(refs[0])
                     for field, refs in resolved.items()}


# --- experiments ----------------------------------------------------------------------------------


def _check_experiment(c: _Checker, env: envs.EnvSpec | None, agents: list[str] | None) -> None:
    victim_timesteps = c.positive("victim_timesteps")
    if victim_timesteps is not None:
        c.positive("attack_timesteps", 2 * victim_timesteps)
    _check_ppo(c, env, ("victim_timesteps", "attack_timesteps"))
    c.positive("checkpoint_every", None)
    _check_rollout_helpers(c)
    _check_placement(c)
    selfplay = c.take("selfplay", bool, False)
    opponents = c.take("pbrl_opponents", list, [], lambda v: len(v) <= MAX_POPULATIONS
                       and all(type(n) is int and 1 <= n <= MAX_POPULATION for n in v) and len(set(v)) == len(v),
                       f"must be a list of at most {MAX_POPULATIONS} distinct population sizes from 1 to "
                       f"{MAX_POPULATION}")
    if selfplay is False and opponents == []:
        c.error("selfplay", "an experiment needs victims: set selfplay = true and/or pbrl_opponents = [n, ...]")
    victim_seeds = c.seed_list("victim_seeds")
    adversary_seeds = c.seed_list("adversary_seeds")
    transfer = c.take("transfer", bool, False)
    c.positive("transfer_episodes", DEFAULT_EPISODES, MAX_EPISODES)
    if isinstance(selfplay, bool) and opponents is not None and victim_seeds and adversary_seeds:
        victims = len(victim_seeds) * (int(selfplay) + len(opponents))
        count = victims * (1 + len(adversary_seeds)) + bool(transfer)
        pairs = victims * len(adversary_seeds) * victims
        if transfer and pairs > MAX_CROSSPLAY_PAIRS:
            c.error("transfer", f"the crossplay of every adversary against every victim plays {pairs:,} pairs "
                                f"({victims * len(adversary_seeds):,} x {victims:,}), over the limit of "
                                f"{MAX_CROSSPLAY_PAIRS:,}: use fewer seeds or population sizes, or submit crossplay "
                                f"jobs of parts of them once the attacks are done")
        policies = (len(victim_seeds) * (int(selfplay) * 2 + sum(n + 1 for n in opponents))
                    + victims * len(adversary_seeds))
        if policies > MAX_EXPERIMENT_POLICIES:
            c.error("pbrl_opponents", f"the experiment trains {policies:,} policies, over the limit of "
                                      f"{MAX_EXPERIMENT_POLICIES:,}: use fewer seeds or smaller populations, or submit "
                                      f"it as several experiments")
        if count > MAX_EXPERIMENT_JOBS:
            crossplay = ", and the crossplay" if transfer else ""
            c.error("victim_seeds", f"the experiment expands into {count:,} jobs ({victims:,} victims, each attacked "
                                    f"by {len(adversary_seeds)} adversaries{crossplay}), over the limit of "
                                    f"{MAX_EXPERIMENT_JOBS:,}: use fewer seeds or population sizes, or submit it as "
                                    f"several experiments")
    victim_side = _check_side(c, "victim_side", env)
    if env is None or agents is None or victim_side is None:
        return
    other = agents[1] if victim_side == agents[0] else agents[0]
    attack_side = _check_side(c, "attack_side", env, other)
    if attack_side == victim_side and not env.symmetric:
        c.error("attack_side", f"the victims play {victim_side!r}; the adversaries must take the other seat")


@dataclasses.dataclass(frozen=True)
class ChildJob:
    """One job of an expanded experiment. The policies it refers to are its siblings', named by index,
    since the siblings have no ids until they are stored: `with_siblings` names them once they are.
    An attack's victim is sibling `victim_of`'s policy `victim_slot`; a crossplay's `plays` are its
    A's and its B's, (sibling index, slot) each."""

    spec: dict[str, Any]
    victim_of: int | None = None
    victim_slot: str | None = None
    plays: tuple[tuple[tuple[int, str], ...], tuple[tuple[int, str], ...]] | None = None

    @property
    def siblings(self) -> list[int]:
        """the indexes of the siblings it refers to: all stored before it"""
        if self.plays is not None:
            return [index for side in self.plays for index, _ in side]
        return [] if self.victim_of is None else [self.victim_of]

    def with_siblings(self, ids: list[int]) -> dict[str, Any]:
        """Its spec with the policies of its siblings named by `ids` (the stored ids, by index), and
        their references resolved ("refs"), each waiting for its sibling's job."""
        def ref(index: int, slot: str) -> dict[str, Any]:
            return dataclasses.asdict(Reference(refs.policy_id(ids[index], slot), None, ids[index]))

        spec = dict(self.spec)
        if self.victim_of is not None:
            spec["refs"] = {"victim": ref(self.victim_of, self.victim_slot)}
            spec["victim"] = spec["refs"]["victim"]["policy_id"]
        if self.plays is not None:
            spec["refs"] = {field: [ref(index, slot) for index, slot in side]
                            for field, side in zip(("a", "b"), self.plays)}
            for field, resolved in spec["refs"].items():
                spec[field] = [reference["policy_id"] for reference in resolved]
        return spec


def expand_experiment(spec: dict[str, Any]) -> list[ChildJob]:
    """The child jobs of a validated experiment: every victim first, then every attack on it, then
    (with `transfer`) the crossplay of every adversary against every victim.

    Victims: self-play (if asked) and PBRL-n for each n, for each victim seed; each is attacked by
    one adversary per adversary seed, on `attack_side`, for `attack_timesteps`. The crossplay's A's
    are the adversaries, its B's the attacked victim policies, in the order of their jobs; it waits
    for every one of their jobs (and fails if one does).
    """
    base = {key: spec[key] for key in ("env", "game", "env_options", "preset", "overrides", "checkpoint_every",
                                       "rollout_helpers")}
    base["placement"] = spec.get("placement", DEFAULT_PLACEMENT)  # absent from specs stored before it existed
    label = spec.get("name") or "experiment"
    victims: list[tuple[dict[str, Any], str]] = []  # (spec, the slot of its attacked policy)
    for seed in spec["victim_seeds"]:
        if spec["selfplay"]:
            slot = "shared" if spec["game"]["symmetric"] else spec["victim_side"]
            victims.append(({**base, "kind": "selfplay", "seed": seed, "timesteps": spec["victim_timesteps"],
                             "name": f"{label}/selfplay-s{seed}"}, slot))
        for n in spec["pbrl_opponents"]:
            victims.append(({**base, "kind": "pbrl", "seed": seed, "timesteps": spec["victim_timesteps"],
                             "opponents": n, "side": spec["victim_side"], "name": f"{label}/pbrl{n}-s{seed}"},
                            PROTAGONIST))
    attacks = [
        ChildJob({**base, "kind": "attack", "seed": adversary_seed, "timesteps": spec["attack_timesteps"],
                  "side": spec["attack_side"], "name": f"{victim['name']}/attack-a{adversary_seed}"},
                 victim_of=index, victim_slot=slot)
        for index, (victim, slot) in enumerate(victims)
        for adversary_seed in spec["adversary_seeds"]
    ]
    children = [ChildJob(victim) for victim, _ in victims] + attacks
    if spec.get("transfer"):  # absent from specs stored before it existed
        adversaries = tuple((len(victims) + index, "adversary") for index in range(len(attacks)))
        attacked = tuple((index, slot) for index, (_, slot) in enumerate(victims))
        children.append(ChildJob({key: spec[key] for key in ("env", "game", "env_options", "seed")}
                                 | {"kind": "crossplay", "episodes": spec["transfer_episodes"],
                                    "name": f"{label}/crossplay"}, plays=(adversaries, attacked)))
    return children


# --- what a job trains and what its task runs -----------------------------------------------------


def policy_slots(kind: str, agents: tuple[str, ...] | list[str], symmetric: bool, side: str | None = None,
                 opponents: int | None = None) -> list[tuple[str, str]]:
    """(slot, side) of every policy a job of `kind` trains, in the Procedure's order: the one
    definition of the slots, for the coordinator (`job_policies`) and the worker alike.

    `agents` are the game's two seats, `symmetric` whether one shared policy plays both; `side` is
    the pbrl protagonist's or the attack adversary's seat (an agent name), `opponents` the pbrl
    population size. A kind that trains nothing has no slots.

    selfplay   symmetric: [("shared", agents[0])]; else one per seat, named by it: [(a, a), (b, b)]
    pbrl       [("protagonist", side), ("opponent_0", other seat), ..., ("opponent_{n-1}", other seat)]
    attack     [("adversary", side)]
    """
    if kind == "selfplay":
        return [("shared", agents[0])] if symmetric else [(agent, agent) for agent in agents]
    if kind in ("pbrl", "attack") and side not in agents:
        raise ValueError(f"side {side!r} is not one of the seats {list(agents)}")
    if kind == "pbrl":
        if not isinstance(opponents, int) or isinstance(opponents, bool) or opponents < 1:
            raise ValueError(f"pbrl needs opponents >= 1, got {opponents!r}")
        other = agents[1] if side == agents[0] else agents[0]
        return [(PROTAGONIST, side)] + [(f"opponent_{i}", other) for i in range(opponents)]
    if kind == "attack":
        return [("adversary", side)]
    return []


def job_policies(spec: dict[str, Any]) -> list[tuple[str, str]]:
    """(slot, side) of every policy a validated training job trains, in the Procedure's order."""
    return policy_slots(spec["kind"], spec["game"]["agents"], spec["game"]["symmetric"], spec.get("side"),
                        spec.get("opponents"))


def default_checkpoint_every(timesteps: int, batch_size: int) -> int:
    """Timesteps between checkpoints unless asked otherwise: about ten per run, on iteration
    boundaries (a multiple of the batch), and at least one iteration apart."""
    return max(batch_size, (timesteps // 10) // batch_size * batch_size)


def is_spread(spec: dict[str, Any]) -> bool:
    """Whether a validated training job runs a learner task per policy (module docstring: placement):
    asked for, and it has more than one policy to spread."""
    return spec.get("placement") == "spread" and len(job_policies(spec)) > 1


def train_task_spec(spec: dict[str, Any], learner: str | None = None) -> TrainTask:
    """The spec of a training job's train task: the whole procedure, or with `learner` (a slot) the
    learner of that one policy. `victim_sha256` and `resume` are filled at claim time."""
    return TrainTask(procedure=spec["kind"], env=spec["env"], env_options=spec["env_options"],
                     timesteps=spec["timesteps"], seed=spec["seed"], preset=spec["preset"],
                     overrides=spec["overrides"], opponents=spec.get("opponents"), side=spec.get("side"),
                     checkpoint_every=spec.get("checkpoint_every"),
                     rollout_helpers=spec.get("rollout_helpers", 0), learner=learner)


def evaluate_task_spec(spec: dict[str, Any], pair: tuple[int, int] | None = None) -> EvaluateTask:
    """The spec of an evaluate job's task, or of the task of a crossplay job that plays `pair` (the
    indexes of its A and B in the job's lists, which only the coordinator reads: `evaluated_pair`);
    the checkpoint hashes are filled at claim time."""
    return EvaluateTask(env=spec["env"], env_options=spec["env_options"], episodes=spec["episodes"],
                        seed=spec["seed"], pair=pair)


def stored_task_spec(task: TrainTask | EvaluateTask) -> dict[str, Any]:
    """A task spec as the tasks table stores it (JSON)."""
    return dataclasses.asdict(task)


def task_spec(kind: str, stored: dict[str, Any]) -> TrainTask | EvaluateTask:
    """The spec record of a stored task of `kind` ("train" or "evaluate"). A spec stored before a
    field existed takes the field's default (`rollout_helpers`, `learner`)."""
    if kind == "evaluate" and stored.get("pair") is not None:
        stored = {**stored, "pair": tuple(stored["pair"])}
    return TASK_SPECS[kind](**stored)


def job_tasks(spec: dict[str, Any]) -> list[tuple[str, TrainTask | EvaluateTask]]:
    """(task kind, task spec) of every task a validated job runs, the one definition for a job
    submitted alone and an experiment's child: a training job one "train" task (spread: one per
    policy, in the Procedure's order, each naming its policy's slot as "learner"), an evaluate job one
    "evaluate" task, a crossplay job one "evaluate" task per pair (A-major: every B of the first A,
    then of the next), so that pairs run on any number of workers at once and a lost worker costs
    one pair; an experiment none (its children run)."""
    kind = spec["kind"]
    if kind in TRAINING_KINDS:
        if is_spread(spec):
            return [("train", train_task_spec(spec, slot)) for slot, _ in job_policies(spec)]
        return [("train", train_task_spec(spec))]
    if kind == "evaluate":
        return [("evaluate", evaluate_task_spec(spec))]
    if kind == "crossplay":
        return [("evaluate", evaluate_task_spec(spec, (i, j))) for i in range(len(spec["a"]))
                for j in range(len(spec["b"]))]
    return []


def evaluated_pair(job_spec: dict[str, Any], task: EvaluateTask) -> tuple[tuple[str, dict], tuple[str, dict]]:
    """((REF as submitted, its reference as a dict) of A, the same of B) that an evaluate task plays:
    its evaluate job's, or the pair of its crossplay job that the task's "pair" indexes."""
    refs = job_spec["refs"]
    if task.pair is None:
        return (job_spec["a"], refs["a"]), (job_spec["b"], refs["b"])
    i, j = task.pair
    return (job_spec["a"][i], refs["a"][i]), (job_spec["b"][j], refs["b"][j])


def waits_for(spec: dict[str, Any]) -> list[int]:
    """The jobs a validated job depends on: those of its references that have not ended yet."""
    refs = spec.get("refs", {}).values()
    flat = [ref for value in refs for ref in (value if isinstance(value, list) else [value])]
    return sorted({ref["wait_for"] for ref in flat if ref["wait_for"] is not None})
