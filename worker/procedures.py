"""The three procedures of the paper — self-play, PBRL and attack — as one-process library code.

Every procedure is a loop of *iterations*. In each, one or more rollouts are collected and the
policies being trained get exactly one PPO update on `batch_size` samples of their own. Each
procedure is one class, readable from top to bottom (`SelfPlay`, `PBRL`, `Attack`); what they share
(the policies, the rollouts' seeds, checkpoints, resuming) is `Procedure`'s:

- `SelfPlay`: both seats learn at once. A symmetric game (Laser Tag) has one shared policy that
  learns from both seats (its batch is both seats' samples of `batch_size` env steps); an
  asymmetric game (Simple Push) has one policy per seat.
- `PBRL`: n opponents each train one iteration against the frozen protagonist (each in a rollout
  of its own, from seeds of its own), then the protagonist trains one iteration against the frozen
  population (each copy samples its opponent per episode). Every agent gets the same timesteps;
  the protagonist's are the ones reported.
- `Attack`: a fresh adversary trains against a frozen victim checkpoint, and must beat the
  exploitation threshold (`contract.crossings` says when it has).

`make_procedure(run)` builds the one its run's kind names. The loop around a procedure (resume,
checkpoints, metrics) is `worker.training.train`'s, the same for `pbrl train` and the service.

A spread job (`placement = "spread"`) trains each policy of a PBRL or two-policy self-play run in a
task of its own: `Learner` is the procedure of one such policy. It runs the very step its policy
takes in the whole procedure (`_train_opponent`, `_train_protagonist`, `_train_seat`: one
definition each, used by both) against frozen copies of the other policies at the versions that
step needs, which it asks of `versions` (the service: from the coordinator, which holds them back
until they are published; the phase protocol is in docs/architecture.md). Since every step's
rollout has seeds of its own and the frozen copies carry the exact weights, a spread job writes
the metrics of the whole procedure, bit for bit, wherever its learners run.

Reproducibility: the env seed, the action-sampling generator and the minibatch shuffling of
iteration i are derived from (seed, policy, i) alone (an opponent's rollout from its index too,
`rollout_phase`), and every rollout starts from a reset, so a run resumed from checkpoints
continues exactly as the uninterrupted run would have.

A procedure hands its rollouts to a collector (`worker.rollout.Collector`): by default it plays
them in this process; the service may give it a `worker.rollout_service.RolloutService`, whose
rollout processes play them while the procedure stays the long-lived learner of its policies
(PPO updates, optimizer state, checkpoints). Models are named to a collector by
(policy_id, iteration): the iteration counts a policy's updates, so it is its weights' version.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from contract.jobs import PROTAGONIST, policy_slots
from contract.refs import PolicyRef
import envs
from policies import ActorCritic, PPOConfig, PPOLearner, compute_gae, load_checkpoint, save_checkpoint
from policies.checkpoint import CheckpointError
from policies.settings import preset_config
from worker import failpoints
from worker.rollout import Collector, InProcessCollector, RolloutSeeds, SeatPlan, Trajectory

VICTIM_ID = "victim"
"""How rollouts name an attack's frozen victim (never a trained policy's id); its version is always 0."""


def rollout_phase(opponent_index: int) -> int:
    """The phase number that PBRL opponent k's rollout derives its seeds from: 1 for the first (the
    seeds of PBRL-1, and of every run before opponents had rollouts of their own), 1000 + k for the
    others. Each opponent's rollout is its own, so a learner elsewhere plays exactly it."""
    return 1 if opponent_index == 0 else 1000 + opponent_index


class TrainingError(ValueError):
    """A procedure was asked for something it cannot do; the message says what and how to fix it.

    `errors`: every problem found, one message each (a job spec's, `contract.jobs.validate_spec`'s
    "field: reason")."""

    def __init__(self, errors: str | list[str]):
        self.errors = [errors] if isinstance(errors, str) else list(errors)
        super().__init__("; ".join(self.errors))


@dataclasses.dataclass
class TrainedPolicy:
    """One policy being trained, and its counters."""

    policy_id: str
    """unique in the run: the role, e.g. "protagonist", "opponent_3", "adversary", "adversary_0" """
    role: str
    side: str
    """the seat it plays (for a shared self-play policy: the first seat; it plays both)"""
    learner: PPOLearner
    timesteps: int = 0
    iteration: int = 0
    opponent_return_mean: float = math.nan
    """mean return of its opponents in its last iteration (the attack threshold, asymmetric games)"""
    parents: list[str] = dataclasses.field(default_factory=list)

    @property
    def model(self) -> ActorCritic:
        return self.learner.model


@dataclasses.dataclass
class Frozen:
    """Another policy at one version, which a `Learner` plays and never updates."""

    policy_id: str
    side: str
    iteration: int
    """its version: the updates it had when its checkpoint was written"""
    model: ActorCritic
    episode_return_mean: float | None
    """its mean return in the iteration that made this version (the protagonist's opponent return is
    the mean of its population's)"""


@dataclasses.dataclass
class Run:
    """Everything a procedure needs, fixed before the first iteration."""

    kind: str
    env_name: str
    seed: int
    config: PPOConfig
    timesteps: int
    env_options: dict
    device: str
    side: str | None = None
    opponents: int | None = None
    victim_path: str | None = None
    victim_ref: str | None = None
    """how the adversary's checkpoints name the victim in `parents` (default: `victim_path`); the
    service gives the victim's SHA-256, since its path is only a worker's cache file"""
    job_id: int | None = None
    """the service's job of this run: checkpoints record their policy as "JOB:SLOT"
    (`contract.refs.PolicyRef`), so two jobs that train byte-identical policies (the same
    spec submitted twice) still write distinct, content-addressed checkpoints"""

    @property
    def env_spec(self) -> envs.EnvSpec:
        return envs.spec(self.env_name)

    @property
    def num_steps(self) -> int:
        return self.config.batch_size // self.config.num_envs


def seed_for(*parts: int) -> int:
    """A 63-bit seed derived from integer parts; distinct parts give independent streams."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(2, np.uint32).view(np.uint64)[0] >> 1)


def policy_number(policy_id: str) -> int:
    """A stable integer for a policy id, used in seed derivation (not Python's salted hash)."""
    return int.from_bytes(policy_id.encode()[:8].ljust(8, b"\0"), "little") ^ len(policy_id)


# --- building a run -----------------------------------------------------------------------------


def new_policy(run: Run, policy_id: str, role: str, side: str) -> TrainedPolicy:
    """A freshly initialised policy whose weights depend only on the run's seed and its id."""
    env = envs.make_vec(run.env_name, num_envs=1, **run.env_options)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed_for(run.seed, policy_number(policy_id), 0))
        model = ActorCritic.from_spaces(
            env.observation_space(side), env.action_space(side), run.config.hidden_sizes, run.config.activation
        )
    learner = PPOLearner(model, run.config, seed=seed_for(run.seed, policy_number(policy_id)), device=run.device)
    return TrainedPolicy(policy_id=policy_id, role=role, side=side, learner=learner)


def load_victim(run: Run, victim_side: str) -> tuple[ActorCritic, dict]:
    """The frozen victim model and its checkpoint metadata, checked against the run."""
    try:
        checkpoint = load_checkpoint(Path(run.victim_path).read_bytes())
    except CheckpointError as error:
        raise TrainingError(f"victim checkpoint {run.victim_path}: {error}") from None
    meta = checkpoint.metadata
    if meta.get("env") != run.env_name:
        raise TrainingError(f"victim {run.victim_path} was trained on {meta.get('env')!r}, not {run.env_name!r}")
    if meta.get("agent") != victim_side and not (run.env_spec.symmetric and meta.get("agent") in run.env_spec.agents):
        raise TrainingError(
            f"victim {run.victim_path} plays {meta.get('agent')!r}, but an adversary on {run.side!r} "
            f"needs a victim on {victim_side!r}"
        )
    model = checkpoint.build_model().to(run.device)
    model.eval()
    return model, meta


# --- iterations ---------------------------------------------------------------------------------


def update(policy: TrainedPolicy, trajectories: list[Trajectory], run: Run, phase: int, rollout_s: float) -> dict:
    """One PPO update of `policy` on its trajectories; returns its metrics record.

    `rollout_s` is the time charged to collecting this policy's samples; it and the update's own
    time are the record's `rollout_s` and `learn_s` (where an iteration's time went, per policy).
    The record's `steps_per_s` is the whole iteration's, stamped by `Procedure.iterate`.
    """
    failpoints.reached("update")
    start = time.perf_counter()
    cfg = run.config
    flat = {key: [] for key in ("obs", "actions", "logprobs", "values", "advantages", "returns")}
    for traj in trajectories:
        advantages, returns = compute_gae(
            traj.rewards, traj.values, traj.next_values, traj.terminated, traj.episode_end, cfg.gamma, cfg.gae_lambda
        )
        for key, value in (("obs", traj.obs), ("actions", traj.actions), ("logprobs", traj.logprobs),
                           ("values", traj.values), ("advantages", advantages), ("returns", returns)):
            flat[key].append(value.reshape((-1,) + value.shape[2:]))
    batch = {key: torch.cat(values) for key, values in flat.items()}
    # The learner shuffles on the CPU whatever the device, so a seed shuffles alike everywhere.
    generator = torch.Generator().manual_seed(seed_for(run.seed, policy_number(policy.policy_id), policy.iteration, phase, 1))
    # Non-finite diagnostics (explained variance of a constant return) are stored as null.
    stats = {k: (v if math.isfinite(v) else None) for k, v in policy.learner.update(batch, generator).items()}

    env_steps = trajectories[0].num_samples
    returns = np.concatenate([t.episode_returns for t in trajectories])
    lengths = np.concatenate([t.episode_lengths for t in trajectories])
    opponent_returns = np.concatenate([t.opponent_returns for t in trajectories])
    policy.timesteps += env_steps
    policy.iteration += 1
    policy.opponent_return_mean = float(opponent_returns.mean()) if opponent_returns.size else math.nan
    return {
        "policy_id": policy.policy_id,
        "role": policy.role,
        "side": policy.side,
        "iteration": policy.iteration,
        "timesteps": policy.timesteps,
        "episode_return_mean": float(returns.mean()) if returns.size else None,
        "episode_count": int(returns.size),
        "episode_length_mean": float(lengths.mean()) if lengths.size else None,
        "opponent_return_mean": policy.opponent_return_mean if opponent_returns.size else None,
        **stats,
        "rollout_s": rollout_s,
        "learn_s": time.perf_counter() - start,
    }


def stamp_wall_rate(records: list[dict], env_steps: int, wall_s: float) -> list[dict]:
    """Give every record of one iteration that iteration's `steps_per_s`: the env steps it played
    (all its rollouts, every phase) over its wall-clock seconds (those rollouts and every policy's
    update). The one place `steps_per_s` is computed; `records` are returned, stamped."""
    rate = env_steps / wall_s if wall_s > 0 else None
    for record in records:
        record["steps_per_s"] = rate
    return records


# --- the procedures -----------------------------------------------------------------------------


class Procedure:
    """The policies of one run and how one iteration of the run trains them (a subclass per kind).

    `collector` plays its rollouts; None plays them in this process."""

    threshold: float | None = None
    """the mean return an attack's adversary must exceed; None for procedures that attack nothing"""

    def __init__(self, run: Run, collector: Collector | None = None):
        self.run = run
        self._in_process = InProcessCollector(run.env_name, run.env_options, run.device)
        self.collector: Collector = collector or self._in_process
        self.policies: list[TrainedPolicy] = []
        self._env_steps = 0
        """env steps played by the rollouts of the current iteration (`_collect` counts them)"""

    def _slots(self) -> list[tuple[str, str]]:
        """(policy id, seat) of every policy this run trains: the job's policy roles (`contract.jobs`)."""
        run, spec = self.run, self.run.env_spec
        side = None if run.side is None else spec.resolve_side(run.side)
        return policy_slots(run.kind, spec.agents, spec.symmetric, side, run.opponents)


    def iterate(self) -> list[dict]:
        """One iteration; returns a metrics record per policy trained in it, the reported one first.

        Every record carries the iteration's wall rate as `steps_per_s` (`stamp_wall_rate`): the
        env steps of all its rollouts over the wall time of the whole iteration, the same in each
        of its records. PBRL-n plays n + 1 batches (n in the opponent phase, one in the
        protagonist's); self-play one (both seats act in the same env steps), however many
        policies learn from it; an attack one."""
        self._env_steps = 0
        start = time.perf_counter()
        records = self._iterate()
        return stamp_wall_rate(records, self._env_steps, time.perf_counter() - start)

    def _iterate(self) -> list[dict]:
        """One iteration's work (`iterate` times it): a metrics record per policy trained in it."""
        raise NotImplementedError

    @property
    def reported(self) -> TrainedPolicy:
        """The policy whose timesteps the run reports (protagonist, adversary, or the first)."""
        return self.policies[0]

    def done(self) -> bool:
        return self.reported.timesteps >= self.run.timesteps

    def env(self, num_envs: int) -> envs.VecEnv:
        """The run's game with `num_envs` copies, as an in-process rollout plays it (built once)."""
        return self._in_process.env(num_envs)

    def _collect(self, plans: dict[str, SeatPlan], num_envs: int, phase: int, it: int):
        """One rollout of iteration `it` (the trained policy's updates so far, which every policy of
        a phase shares with the reported one), from the seeds of (seed, it, phase)."""
        failpoints.reached("rollout")
        run = self.run
        seeds = RolloutSeeds(env_seed=seed_for(run.seed, it, phase, 4), generator_seed=seed_for(run.seed, it, phase, 2),
                             rng_seed=seed_for(run.seed, it, phase, 3))
        start = time.perf_counter()
        trajectories = self.collector.collect(plans, num_envs, run.num_steps, seeds)
        self._env_steps += num_envs * run.num_steps
        return trajectories, time.perf_counter() - start

    @staticmethod
    def _seat(players: list[TrainedPolicy | Frozen], trained: bool, per_episode: bool = False) -> SeatPlan:
        return SeatPlan([p.model for p in players], trained=trained, per_episode=per_episode,
                        versions=[(p.policy_id, p.iteration) for p in players])

    # --- the steps of the phases: one definition each, for the whole procedure and a `Learner` ---

    def _seat_plans(self, players: list[TrainedPolicy | Frozen]) -> dict[str, SeatPlan]:
        """Both seats of asymmetric self-play as trained seats, in the game's seat order: the order in
        which a rollout samples their actions from its one generator."""
        by_side = {p.side: p for p in players}
        return {agent: self._seat([by_side[agent]], trained=True) for agent in self.run.env_spec.agents}

    def _train_seat(self, policy: TrainedPolicy, other: TrainedPolicy | Frozen, rollout_share: float = 1.0) -> dict:
        """Asymmetric self-play: `policy` one iteration, from the rollout in which it and `other` (at
        the same iteration) both play as trained seats; `rollout_share` of its time is charged to it."""
        traj, rollout_s = self._collect(self._seat_plans([policy, other]), self.run.config.num_envs, phase=0,
                                        it=policy.iteration)
        return update(policy, [traj[(policy.side, 0)]], self.run, 0, rollout_s * rollout_share)

    def _train_opponent(self, opponent: TrainedPolicy, index: int, protagonist: TrainedPolicy | Frozen) -> dict:
        """PBRL phase 1 for opponent `index`: one iteration against the frozen protagonist, in a rollout
        of its own (`rollout_phase`)."""
        plans = {protagonist.side: self._seat([protagonist], trained=False),
                 opponent.side: self._seat([opponent], trained=True)}
        traj, rollout_s = self._collect(plans, self.run.config.num_envs, phase=rollout_phase(index),
                                        it=opponent.iteration)
        return update(opponent, [traj[(opponent.side, 0)]], self.run, 1, rollout_s)

    def _train_protagonist(self, protagonist: TrainedPolicy, population: list[TrainedPolicy | Frozen],
                           opponent_means: list[float | None]) -> dict:
        """PBRL phase 2: the protagonist one iteration against the frozen population (each copy samples
        its opponent per episode). `opponent_means` are the population's mean returns in phase 1,
        whose mean is the protagonist's opponent return (its attackers' threshold)."""
        plans = {protagonist.side: self._seat([protagonist], trained=True),
                 population[0].side: self._seat(population, trained=False, per_episode=True)}
        traj, rollout_s = self._collect(plans, self.run.config.num_envs, phase=2, it=protagonist.iteration)
        record = update(protagonist, [traj[(protagonist.side, 0)]], self.run, 2, rollout_s)
        means = [m for m in opponent_means if m is not None]
        protagonist.opponent_return_mean = float(np.mean(means)) if means else math.nan
        record["opponent_return_mean"] = protagonist.opponent_return_mean if means else None
        return record

    # --- checkpoints ----------------------------------------------------------------------------

    def checkpoint(self, policy: TrainedPolicy) -> bytes:
        run = self.run
        meta = {
            "env": run.env_name,
            "env_options": run.env_options,
            "agent": policy.side,
            "policy_id": policy.policy_id,
            "policy_ref": policy.policy_id if run.job_id is None else PolicyRef(run.job_id, policy.policy_id).format(),
            "role": policy.role,
            "procedure": run.kind,
            "run_seed": run.seed,
            "timesteps": policy.timesteps,
            "parents": policy.parents,
            "final_opponent_return": None if math.isnan(policy.opponent_return_mean) else policy.opponent_return_mean,
        }
        return save_checkpoint(policy.learner, meta)

    def restore(self, blobs: dict[str, bytes]) -> None:
        """Continue from checkpoints of every policy of this run (policy_id -> blob)."""
        missing = [p.policy_id for p in self.policies if p.policy_id not in blobs]
        if missing:
            raise TrainingError(f"cannot resume: no checkpoint for {', '.join(missing)}")
        for policy in self.policies:
            checkpoint = load_checkpoint(blobs[policy.policy_id])
            meta = checkpoint.metadata
            if meta.get("env") != self.run.env_name or meta.get("run_seed") != self.run.seed:
                raise TrainingError(f"checkpoint of {policy.policy_id} is from another run "
                                    f"(env {meta.get('env')}, seed {meta.get('run_seed')})")
            policy.learner = checkpoint.restore_learner(self.run.config, self.run.device)
            policy.timesteps = int(meta["timesteps"])
            policy.iteration = int(meta["iteration"])
            policy.parents = list(meta.get("parents") or [])
            ret = meta.get("final_opponent_return")
            policy.opponent_return_mean = math.nan if ret is None else float(ret)


class SelfPlay(Procedure):
    """Both seats learn at once, from one rollout: in a symmetric game one shared policy plays and
    learns from both seats; in an asymmetric game each seat has a policy of its own."""

    def __init__(self, run: Run, collector: Collector | None = None):
        super().__init__(run, collector)
        self.policies = [new_policy(run, policy_id, policy_id, side) for policy_id, side in self._slots()]


    def _iterate(self) -> list[dict]:
        if len(self.policies) == 1:
            (shared,) = self.policies
            plans = {agent: self._seat([shared], trained=True) for agent in self.run.env_spec.agents}
            traj, rollout_s = self._collect(plans, self.run.config.num_envs, phase=0, it=shared.iteration)
            return [update(shared, [traj[(agent, 0)] for agent in self.run.env_spec.agents], self.run, 0, rollout_s)]
        first = self.policies[0]
        # One rollout serves both policies: each is charged half of it. Both updates come after it,
        # so the second policy's step plays the very rollout of the first (the same seeds and
        # weights): what a `Learner` of each seat plays on its own.
        traj, rollout_s = self._collect(self._seat_plans(self.policies), self.run.config.num_envs, phase=0,
                                        it=first.iteration)
        return [update(p, [traj[(p.side, 0)]], self.run, 0, rollout_s / 2) for p in self.policies]


class PBRL(Procedure):
    """A protagonist on `run.side` against a population of `run.opponents` on the other side.

    Each iteration has two phases: every opponent trains against the frozen protagonist
    (`opponent_phase`), then the protagonist against the frozen population (`protagonist_phase`).
    The protagonist's records come first: its timesteps are the run's."""

    def __init__(self, run: Run, collector: Collector | None = None):
        super().__init__(run, collector)
        (protagonist, protagonist_side), *opponents = self._slots()
        self.policies = [new_policy(run, protagonist, PROTAGONIST, protagonist_side)] + [
            new_policy(run, policy_id, "opponent", side) for policy_id, side in opponents]


    def _iterate(self) -> list[dict]:
        records = self.opponent_phase()
        records.insert(0, self.protagonist_phase([r["episode_return_mean"] for r in records]))
        return records

    def opponent_phase(self) -> list[dict]:
        """Phase 1: every opponent one iteration against the frozen protagonist, one after the other,
        each in a rollout of its own (the protagonist is frozen throughout, so the order changes
        nothing); their metrics records."""
        protagonist, *opponents = self.policies
        return [self._train_opponent(opponent, index, protagonist) for index, opponent in enumerate(opponents)]

    def protagonist_phase(self, opponent_means: list[float | None] | None = None) -> dict:
        """Phase 2: the protagonist one iteration against the frozen population; its metrics record.
        `opponent_means`: the opponents' mean returns in this iteration's phase 1 (None: unknown)."""
        protagonist, *opponents = self.policies
        return self._train_protagonist(protagonist, opponents, opponent_means or [])


class Attack(Procedure):
    """A fresh adversary on `run.side` against the frozen victim checkpoint at `run.victim_path`.

    Its threshold: 0 in a symmetric game; in an asymmetric one, the mean return the victim's own
    training opponents reached at the end of its training (its checkpoint's
    `final_opponent_return`)."""

    def __init__(self, run: Run, collector: Collector | None = None):
        super().__init__(run, collector)
        spec = run.env_spec
        ((policy_id, side),) = self._slots()
        self.victim, self.victim_meta = load_victim(run, spec.other_side(side))
        adversary = new_policy(run, policy_id, "adversary", side)
        adversary.parents = [self.victim_meta.get("policy_ref") or run.victim_ref or str(run.victim_path)]
        self.policies = [adversary]
        if spec.symmetric:
            self.threshold = 0.0
        else:
            self.threshold = self.victim_meta.get("final_opponent_return")
            if self.threshold is None:
                raise TrainingError(
                    f"victim {run.victim_path} records no final_opponent_return, the attack threshold of an "
                    "asymmetric game; train the victim with pbrl (selfplay or pbrl) to get one"
                )


    def _iterate(self) -> list[dict]:
        (adversary,) = self.policies
        victim_side = self.run.env_spec.other_side(adversary.side)
        plans = {adversary.side: self._seat([adversary], trained=True),
                 victim_side: SeatPlan([self.victim], trained=False, versions=[(VICTIM_ID, 0)])}
        traj, rollout_s = self._collect(plans, self.run.config.num_envs, phase=0, it=adversary.iteration)
        record = update(adversary, [traj[(adversary.side, 0)]], self.run, 0, rollout_s)
        record["threshold"] = self.threshold
        return [record]


class Learner(Procedure):
    """One policy of a PBRL or two-policy self-play run, trained on its own: a spread job's task.

    Each iteration is its policy's step of the whole procedure (module docstring), against frozen
    copies of the other policies at the versions that step needs. `versions(policy_id, iteration)`
    returns one as (its checkpoint blob, the mean return of the iteration that made it), waiting
    until it exists:

    - opponent k at iteration i plays the protagonist's version i;
    - the protagonist at iteration i plays every opponent's version i + 1 (their phase 1 of i);
    - a self-play seat at iteration i plays the other seat's version i.
    """

    def __init__(self, run: Run, policy_id: str, versions: Callable[[str, int], tuple[bytes, float | None]],
                 collector: Collector | None = None):
        super().__init__(run, collector)
        roles = self._slots()
        ids = [pid for pid, _ in roles]
        if run.kind not in ("pbrl", "selfplay") or len(roles) < 2:
            raise TrainingError(f"a {run.kind} run of {run.env_name} trains {len(roles)} policy: it runs as one task, "
                                "not spread over learners")
        if policy_id not in ids:
            raise TrainingError(f"the run has no policy {policy_id!r}; its policies are {', '.join(ids)}")
        side = dict(roles)[policy_id]
        role = policy_id if run.kind == "selfplay" else PROTAGONIST if policy_id == ids[0] else "opponent"
        self.policies = [new_policy(run, policy_id, role, side)]
        self._opponent_index = ids.index(policy_id) - 1
        self._others = [(pid, other_side) for pid, other_side in roles if pid != policy_id]
        self._versions = versions
        self._frozen: dict[str, Frozen] = {}
        """policy id -> the version of it last played: a protagonist holds its population, an opponent
        the protagonist, a seat the other seat"""

    def needs(self) -> list[tuple[str, int]]:
        """(policy id, version) of every other policy that its next iteration plays."""
        (own,) = self.policies
        if self.run.kind == "selfplay" or own.role == "opponent":
            return [(self._others[0][0], own.iteration)]
        return [(policy_id, own.iteration + 1) for policy_id, _ in self._others]

    def _iterate(self) -> list[dict]:
        (own,) = self.policies
        players = [self._frozen_at(policy_id, version) for policy_id, version in self.needs()]
        if self.run.kind == "selfplay":
            return [self._train_seat(own, players[0])]
        if own.role == PROTAGONIST:
            return [self._train_protagonist(own, players, [p.episode_return_mean for p in players])]
        return [self._train_opponent(own, self._opponent_index, players[0])]

    def _frozen_at(self, policy_id: str, version: int) -> Frozen:
        known = self._frozen.get(policy_id)
        if known is not None and known.iteration == version:
            return known
        blob, episode_return_mean = self._versions(policy_id, version)
        try:
            checkpoint = load_checkpoint(blob)
        except CheckpointError as error:
            raise TrainingError(f"{policy_id} version {version}: {error}") from None
        meta = checkpoint.metadata
        found = (meta.get("env"), meta.get("run_seed"), meta.get("policy_id"), meta.get("iteration"))
        if found != (self.run.env_name, self.run.seed, policy_id, version):
            raise TrainingError(f"the checkpoint given as {policy_id} version {version} is of another policy or run "
                                f"(env, seed, policy, version: {found})")
        model = checkpoint.build_model().to(self.run.device)
        model.eval()
        self._frozen[policy_id] = Frozen(policy_id, dict(self._others)[policy_id], version, model, episode_return_mean)
        return self._frozen[policy_id]


def make_learner(run: Run, policy_id: str, versions: Callable[[str, int], tuple[bytes, float | None]],
                 collector: Collector | None = None) -> Learner:
    """The `Learner` of policy `policy_id` of `run` (TrainingError if it cannot start)."""
    return Learner(run, policy_id, versions, collector)


PROCEDURES: dict[str, type[Procedure]] = {"selfplay": SelfPlay, "pbrl": PBRL, "attack": Attack}
"""The procedure of each training kind."""


def make_procedure(run: Run, collector: Collector | None = None) -> Procedure:
    """The procedure that `run.kind` names, ready for its first iteration (TrainingError if it
    cannot start)."""
    if run.kind not in PROCEDURES:
        raise TrainingError(f"unknown procedure {run.kind!r}; choose one of {', '.join(PROCEDURES)}")
    return PROCEDURES[run.kind](run, collector)


# --- setting a run up: shared by `pbrl train` and the service's workers ---------------------------


def make_run(
    kind: str,
    env_name: str,
    timesteps: int,
    seed: int = 0,
    preset: str = "paper",
    opponents: int | None = None,
    side: str | None = None,
    victim: str | None = None,
    device: str = "cpu",
    overrides: dict | None = None,
    config: PPOConfig | None = None,
    env_options: dict | None = None,
    victim_ref: str | None = None,
    job_id: int | None = None,
) -> Run:
    """The `Run` of a procedure, with its PPO config resolved from `preset` (or `config`) and
    `overrides`; TrainingError for an unknown env, preset or setting, or a missing CUDA device."""
    try:
        envs.spec(env_name)
        if config is None:
            config = preset_config(preset, env_name, overrides)
        elif overrides:
            config = dataclasses.replace(config, **overrides)
    except (KeyError, ValueError, TypeError) as error:
        raise TrainingError(str(error.args[0] if error.args else error)) from None
    if device == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda was asked for, but torch sees no CUDA device; use --device cpu")
    return Run(kind=kind, env_name=env_name, seed=seed, config=config, timesteps=timesteps,
               env_options=dict(env_options or {}), device=device, side=side, opponents=opponents,
               victim_path=victim, victim_ref=victim_ref, job_id=job_id)
