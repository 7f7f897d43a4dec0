"""Job specs: validating what a user submits, and expanding it into what the coordinator stores.

Owns the job spec format of every kind, its validation (`validate_spec`), an experiment's expansion
into child jobs (`expand_experiment`), the policies a job trains (`job_policies`) and the task
spec a worker receives (`train_task_spec`, `evaluate_task_spec`). Pure functions of plain data: no
sockets, no database (references are checked through the `Lookup` the caller passes), and never
torch or `envs`, so the coordinator can validate without them.

What is checked where
---------------------
The coordinator cannot know the games, so env-specific checks happen in `pbrl submit` before it
sends a spec: the env name is registered, sides exist, timesteps are a multiple of the preset's
batch. The CLI then resolves every side to an agent name and adds the game's shape as
`"game": {"agents": [first, second], "symmetric": bool}`. Here, everything else is checked:
kinds, field names, types and ranges, that sides are among `game.agents`, and references (a
victim or an evaluated checkpoint must exist; a job it names must not have failed).

Spec fields (a missing optional field gets its default)
-------------------------------------------------------
every kind     kind, env (str), game (see above), name (str, optional), seed (int, default 0),
               env_options (dict, default {})
selfplay       timesteps (int > 0), preset ("paper" | "fast", default "paper"), overrides (dict of
               PPO settings, default {}), checkpoint_every (int > 0, optional), rollout_helpers
               (0 to `MAX_ROLLOUT_HELPERS`, default 0: rollout helpers placed on other workers,
               each playing a share of every rollout; the shares, and so the run, are fixed by
               this number, whether or not the helpers come)
pbrl           as selfplay, plus opponents (int >= 1) and side (the protagonist's seat)
attack         as selfplay, plus side (the adversary's seat) and victim: a REF "JOB:ROLE" naming a
               policy (e.g. "12:protagonist", "12:agent_0") or a 64-hex checkpoint hash
evaluate       a, b (REF or hash), episodes (int > 0, default 100)
experiment     the paper's sweep; see `EXPERIMENT_FIELDS` and experiments/experiment.toml:
               victim_timesteps, attack_timesteps (default 2x), preset, selfplay (bool),
               pbrl_opponents (list of n), victim_seeds, adversary_seeds, victim_side (the
               protagonist's seat, and the seat of the attacked self-play policy), attack_side
               (default: the other seat), overrides, env_options, checkpoint_every,
               rollout_helpers (of every child).

Policy ids: the Procedure's ids (`worker.training`) are the roles, and the database id of a policy
is "<job_id>:<role>" (`policy_ref`).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Protocol

PRESETS = ("paper", "fast")
TRAINING_KINDS = ("selfplay", "pbrl", "attack")
KINDS = TRAINING_KINDS + ("evaluate", "experiment")
DEFAULT_EPISODES = 100
MAX_ROLLOUT_HELPERS = 64
"""the most rollout helpers one learner may ask for: a share each, and one socket each at the learner"""
ENDED_BADLY = ("failed", "cancelled")
"""job states that make a job useless as a victim or as the source of an evaluated checkpoint"""

_COMMON = {"kind", "env", "game", "name", "seed", "env_options"}
_TRAINING = _COMMON | {"timesteps", "preset", "overrides", "checkpoint_every", "rollout_helpers"}
FIELDS: dict[str, set[str]] = {
    "selfplay": _TRAINING,
    "pbrl": _TRAINING | {"opponents", "side"},
    "attack": _TRAINING | {"side", "victim"},
    "evaluate": _COMMON | {"a", "b", "episodes"},
    "experiment": _COMMON | {"victim_timesteps", "attack_timesteps", "preset", "overrides", "checkpoint_every",
                             "rollout_helpers", "selfplay", "pbrl_opponents", "victim_seeds", "adversary_seeds",
                             "victim_side",
                             "attack_side"},
}
"""the fields each kind accepts; anything else is an error (a typo must not be silently ignored)"""

_SHA256 = re.compile(r"[0-9a-f]{64}")
_REF = re.compile(r"(\d+):([A-Za-z0-9_]+)")


# --- what validation needs to know of the database ------------------------------------------------


@dataclasses.dataclass(frozen=True)
class JobInfo:
    kind: str
    state: str
    policies: tuple[str, ...]
    """the roles of its policies"""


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


def policy_ref(job_id: int, role: str) -> str:
    """The database id of the policy `role` (the Procedure's policy id) of job `job_id`."""
    return f"{job_id}:{role}"


# --- validation -----------------------------------------------------------------------------------


class _Checker:
    """Collects every error of a spec (as Sample Factory's verify_cfg does), each naming its field."""

    def __init__(self, spec: dict[str, Any]):
        self.spec = spec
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
            self.error(field, f"must be {'an' if names[0] in 'aeiou' else 'a'} {names}, got {value!r}")
            return None
        if check is not None and not check(value):
            self.error(field, f"{reason}, got {value!r}")
            return None
        self.out[field] = value
        return value

    def positive(self, field: str, default: Any = ...) -> int | None:
        return self.take(field, int, default, lambda v: v > 0, "must be an integer > 0")

    def seed_list(self, field: str) -> list[int] | None:
        return self.take(field, list, [0], lambda v: bool(v) and all(type(s) is int and s >= 0 for s in v)
                         and len(set(v)) == len(v), "must be a non-empty list of distinct integers >= 0")


def validate_spec(spec: dict[str, Any], lookup: Lookup) -> tuple[dict[str, Any], list[str]]:
    """Check a submitted job spec; returns (the normalized spec, every error as "field: reason").

    The spec is usable only when the error list is empty. An attack's or evaluation's references
    are resolved into the normalized spec under "refs" ({field: Reference as a dict}), so that the
    caller can add the dependencies; experiments are expanded by `expand_experiment`.
    """
    if not isinstance(spec, dict):
        return {}, [f"spec: must be a map of fields, got {type(spec).__name__}"]
    kind = spec.get("kind")
    if kind not in KINDS:
        return {}, [f"kind: must be one of {', '.join(KINDS)}, got {kind!r}"]
    c = _Checker(spec)
    c.out["kind"] = kind
    for field in sorted(set(spec) - FIELDS[kind]):
        c.error(field, f"is not a field of a {kind} job; its fields are {', '.join(sorted(FIELDS[kind]))}")
    c.take("env", str, check=bool, reason="must not be empty")
    c.take("name", str, None, lambda v: len(v) <= 200, "must be at most 200 characters")
    c.take("seed", int, 0, lambda v: v >= 0, "must be an integer >= 0")
    c.take("env_options", dict, {})
    agents = _check_game(c)

    if kind in TRAINING_KINDS:
        c.positive("timesteps")
        c.take("preset", str, "paper", lambda v: v in PRESETS, f"must be one of {', '.join(PRESETS)}")
        c.take("overrides", dict, {})
        c.positive("checkpoint_every", None)
        _check_rollout_helpers(c)
    if kind == "pbrl":
        c.take("opponents", int, check=lambda v: v >= 1, reason="the population size must be an integer >= 1")
    if kind in ("pbrl", "attack"):
        _check_side(c, "side", agents)
    if kind == "attack":
        _check_victim(c, agents, lookup)
    if kind == "evaluate":
        c.positive("episodes", DEFAULT_EPISODES)
        refs = {}
        for field in ("a", "b"):
            if c.take(field, str) is not None:
                refs[field] = _resolve(c, field, c.out[field], lookup)
        if all(refs.values()):
            c.out["refs"] = {field: dataclasses.asdict(ref) for field, ref in refs.items()}
    if kind == "experiment":
        _check_experiment(c, agents)
    return c.out, c.errors


def _check_rollout_helpers(c: _Checker) -> None:
    c.take("rollout_helpers", int, 0, lambda v: 0 <= v <= MAX_ROLLOUT_HELPERS,
           f"must be an integer from 0 to {MAX_ROLLOUT_HELPERS}")


def _check_game(c: _Checker) -> list[str] | None:
    game = c.take("game", dict)
    if game is None:
        if "game" not in c.spec:
            c.errors[-1] += " (pbrl submit adds it from the env registry: {\"agents\": [a, b], \"symmetric\": bool})"
        return None
    agents, symmetric = game.get("agents"), game.get("symmetric")
    if (not isinstance(agents, list) or len(agents) != 2 or not all(isinstance(a, str) and a for a in agents)
            or agents[0] == agents[1] or not isinstance(symmetric, bool) or set(game) != {"agents", "symmetric"}):
        c.error("game", f'must be {{"agents": [two distinct names], "symmetric": bool}}, got {game!r}')
        return None
    return agents


def _check_side(c: _Checker, field: str, agents: list[str] | None, default: Any = ...) -> str | None:
    side = c.take(field, str, default)
    if side is not None and agents is not None and side not in agents:
        c.error(field, f"{side!r} is not a seat of {c.out.get('env')!r}; its seats are {', '.join(agents)}")
        c.out.pop(field)
        return None
    return side


def _resolve(c: _Checker, field: str, ref: str, lookup: Lookup) -> Reference | None:
    """The policy and checkpoint that a REF or hash names, or None after recording why not."""
    if _SHA256.fullmatch(ref):
        policy_id = lookup.checkpoint_policy(ref)
        if policy_id is None:
            c.error(field, f"no checkpoint {ref} is recorded")
            return None
        return Reference(policy_id, ref, None)
    match = _REF.fullmatch(ref)
    if match is None:
        c.error(field, f'must be a policy REF "JOB:ROLE" (e.g. "12:protagonist") or a 64-hex checkpoint hash, got {ref!r}')
        return None
    job_id, role = int(match[1]), match[2]
    job = lookup.job(job_id)
    if job is None:
        c.error(field, f"job {job_id} does not exist")
        return None
    if job.state in ENDED_BADLY:
        c.error(field, f"job {job_id} is {job.state}: it will never have a checkpoint to use")
        return None
    if role not in job.policies:
        roles = ", ".join(job.policies) or "none (it trains no policy)"
        c.error(field, f"job {job_id} ({job.kind}) has no policy {role!r}; its policies are {roles}")
        return None
    return Reference(policy_ref(job_id, role), None, None if job.state == "succeeded" else job_id)


def _check_victim(c: _Checker, agents: list[str] | None, lookup: Lookup) -> None:
    ref = c.take("victim", str)
    if ref is None:
        return
    victim = _resolve(c, "victim", ref, lookup)
    if victim is None:
        return
    info = lookup.policy(victim.policy_id)
    env, side = c.out.get("env"), c.out.get("side")
    if info is not None and env is not None and info.env != env:
        c.error("victim", f"policy {victim.policy_id} plays {info.env!r}, not {env!r}")
    # In an asymmetric game the adversary takes the seat the victim does not play.
    symmetric = c.spec.get("game", {}).get("symmetric") if isinstance(c.spec.get("game"), dict) else None
    if info is not None and side is not None and symmetric is False and info.side == side:
        c.error("side", f"the victim {victim.policy_id} plays {side!r}; the adversary must take the other seat")
    c.out["refs"] = {"victim": dataclasses.asdict(victim)}


# --- experiments ----------------------------------------------------------------------------------


def _check_experiment(c: _Checker, agents: list[str] | None) -> None:
    victim_timesteps = c.positive("victim_timesteps")
    if victim_timesteps is not None:
        c.positive("attack_timesteps", 2 * victim_timesteps)
    c.take("preset", str, "paper", lambda v: v in PRESETS, f"must be one of {', '.join(PRESETS)}")
    c.take("overrides", dict, {})
    c.positive("checkpoint_every", None)
    _check_rollout_helpers(c)
    selfplay = c.take("selfplay", bool, False)
    opponents = c.take("pbrl_opponents", list, [], lambda v: all(type(n) is int and n >= 1 for n in v)
                       and len(set(v)) == len(v), "must be a list of distinct population sizes >= 1")
    if selfplay is False and opponents == []:
        c.error("selfplay", "an experiment needs victims: set selfplay = true and/or pbrl_opponents = [n, ...]")
    c.seed_list("victim_seeds")
    c.seed_list("adversary_seeds")
    victim_side = _check_side(c, "victim_side", agents)
    if agents is None or victim_side is None:
        return
    other = agents[1] if victim_side == agents[0] else agents[0]
    attack_side = _check_side(c, "attack_side", agents, other)
    if attack_side == victim_side and c.spec["game"]["symmetric"] is False:
        c.error("attack_side", f"the victims play {victim_side!r}; the adversaries must take the other seat")


@dataclasses.dataclass(frozen=True)
class ChildJob:
    """One job of an expanded experiment. An attack's victim is a sibling, named by index, since the
    sibling has no id until it is stored: the caller sets spec["victim"] = policy_ref(id, victim_role)."""

    spec: dict[str, Any]
    victim_of: int | None = None
    victim_role: str | None = None


def expand_experiment(spec: dict[str, Any]) -> list[ChildJob]:
    """The child jobs of a validated experiment: every victim first, then every attack on it.

    Victims: self-play (if asked) and PBRL-n for each n, for each victim seed; each is attacked by
    one adversary per adversary seed, on `attack_side`, for `attack_timesteps`.
    """
    base = {key: spec[key] for key in ("env", "game", "env_options", "preset", "overrides", "checkpoint_every",
                                       "rollout_helpers")}
    label = spec.get("name") or "experiment"
    victims: list[tuple[dict[str, Any], str]] = []  # (spec, the role of its attacked policy)
    for seed in spec["victim_seeds"]:
        if spec["selfplay"]:
            role = "shared" if spec["game"]["symmetric"] else spec["victim_side"]
            victims.append(({**base, "kind": "selfplay", "seed": seed, "timesteps": spec["victim_timesteps"],
                             "name": f"{label}/selfplay-s{seed}"}, role))
        for n in spec["pbrl_opponents"]:
            victims.append(({**base, "kind": "pbrl", "seed": seed, "timesteps": spec["victim_timesteps"],
                             "opponents": n, "side": spec["victim_side"], "name": f"{label}/pbrl{n}-s{seed}"},
                            "protagonist"))
    attacks = [
        ChildJob({**base, "kind": "attack", "seed": adversary_seed, "timesteps": spec["attack_timesteps"],
                  "side": spec["attack_side"], "name": f"{victim['name']}/attack-a{adversary_seed}"},
                 victim_of=index, victim_role=role)
        for index, (victim, role) in enumerate(victims)
        for adversary_seed in spec["adversary_seeds"]
    ]
    return [ChildJob(victim) for victim, _ in victims] + attacks


# --- what a job trains and what its task runs -----------------------------------------------------


def job_policies(spec: dict[str, Any]) -> list[tuple[str, str]]:
    """(role, side) of every policy a validated training job trains, in the Procedure's order."""
    agents, symmetric = spec["game"]["agents"], spec["game"]["symmetric"]
    if spec["kind"] == "selfplay":
        return [("shared", agents[0])] if symmetric else [(agent, agent) for agent in agents]
    if spec["kind"] == "pbrl":
        other = agents[1] if spec["side"] == agents[0] else agents[0]
        return [("protagonist", spec["side"])] + [(f"opponent_{i}", other) for i in range(spec["opponents"])]
    if spec["kind"] == "attack":
        return [("adversary", spec["side"])]
    return []


def train_task_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """The spec of a training job's one train task; "resume" and "victim_sha256" are filled at claim time."""
    return {
        "procedure": spec["kind"],
        "env": spec["env"],
        "env_options": spec["env_options"],
        "timesteps": spec["timesteps"],
        "seed": spec["seed"],
        "preset": spec["preset"],
        "overrides": spec["overrides"],
        "opponents": spec.get("opponents"),
        "side": spec.get("side"),
        "victim_sha256": None,
        "checkpoint_every": spec.get("checkpoint_every"),
        "rollout_helpers": spec.get("rollout_helpers", 0),  # absent from specs stored before it existed
        "resume": None,
    }


def evaluate_task_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """The spec of an evaluate job's task; the checkpoint hashes are filled at claim time."""
    return {"env": spec["env"], "env_options": spec["env_options"], "a_sha256": None, "b_sha256": None,
            "episodes": spec["episodes"], "seed": spec["seed"]}
