"""`SimplePushVecEnv`: mpe2's `simple_push_v3` and its cheap-talk variant, vectorized in numpy.

The rules are those of `docs/environments.md` (Simple Push); the env card is the docstring of the package
(`envs.simple_push`). All physics is float64 and follows mpe2's arithmetic operation by
operation, so that observations (cast to float32 last) and rewards equal mpe2's bit for bit.

State, per copy (world order: index 0 = adversary, 1 = good agent):

    _agent_pos, _agent_vel   float64 (N, 2 agents, 2)
    _landmark_pos            float64 (N, 2 landmarks, 2)   fixed during an episode
    _goal_pos                float64 (N, 2)                the goal landmark's position
    _token                   int64 (N, 2 agents)           last token sent; K = none yet
    _steps                   int64 (N,)                    steps into the episode
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from envs.vector import VecEnv

ADVERSARY, GOOD = 0, 1
"""Indices of the two agents in the world (and in every per-agent state axis)."""

NUM_MOVES = 5
INTEGRATORS = ("mpe2", "original")

# World constants of mpe2 (spec B.1); every entity has mass 1.0, so force / mass is the force.
DT = 0.1
VELOCITY_KEEP = 1 - 0.25  # 1 - damping
CONTACT_FORCE = 100.0
CONTACT_MARGIN = 1e-3
AGENT_SIZE = 0.05
CONTACT_DISTANCE = AGENT_SIZE + AGENT_SIZE
DISTANCE_FLOOR = np.finfo(np.float64).tiny
"""Coincident agents (distance 0) would divide 0 by 0, and mpe2 returns NaN there; flooring the
distance at the smallest normal float64 makes their contact force 0 instead and changes nothing
else (every other distance met in practice is far above it)."""

MOVE_FORCE = 5.0 * np.array([[0, 0], [-1, 0], [+1, 0], [0, -1], [0, +1]], dtype=np.float64)
"""Action force per movement index: no-op, left, right, down, up; mpe2's sensitivity is 5."""

LANDMARK_COLOURS = np.array([[0.1, 0.9, 0.1], [0.1, 0.1, 0.9]])
GOOD_COLOURS = np.array([[0.25, 0.75, 0.25], [0.25, 0.25, 0.75]])
"""The good agent's colour for goal landmark 0 and 1: how it is told the goal (spec B.1)."""

ADVERSARY_OBS_DIM = 8
GOOD_OBS_DIM = 19
MAX_COMM_TOKENS = 1000
"""The largest cheap-talk vocabulary (`comm_tokens`): each token is a one-hot observation input and
an action, and a job's spec is checked against it before any env is built (the paper's is 50)."""
MAX_CYCLES = 10_000
"""The longest episode (`max_cycles`) in steps (mpe2's default is 25)."""

STATE_KEYS = {"goal": (), "adversary_pos": (2,), "agent_pos": (2,), "landmark_pos": (2, 2)}
"""The arrays of `reset(options={"state": ...})` and the shape of one copy's entry in each."""


class SimplePushVecEnv(VecEnv):
    """`num_envs` copies of Simple Push; `comm_tokens=K > 0` adds the K-token cheap-talk channel."""

    possible_agents = ("adversary_0", "agent_0")
    reset_options = frozenset({"state"})

    def __init__(
        self,
        num_envs: int,
        seed: int | None = None,
        *,
        max_cycles: int = 25,
        zero_sum: bool = True,
        integrator: str = "mpe2",
        comm_tokens: int = 0,
    ):
        _check_int_option("max_cycles", max_cycles, minimum=1, maximum=MAX_CYCLES)
        _check_int_option("comm_tokens", comm_tokens, minimum=0, maximum=MAX_COMM_TOKENS)
        if not isinstance(zero_sum, (bool, np.bool_)):
            raise ValueError(f"zero_sum must be True or False, got {zero_sum!r}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {list(INTEGRATORS)}, got {integrator!r}")
        self.max_cycles = int(max_cycles)
        self.zero_sum = bool(zero_sum)
        self.integrator = integrator
        self.comm_tokens = k = int(comm_tokens)
        self.name = f"simple_push_comm{k}" if k else "simple_push"
        super().__init__(num_envs, seed)
        n = self.num_envs

        if k:
            move_space: spaces.Space = spaces.MultiDiscrete([NUM_MOVES, k])
        else:
            move_space = spaces.Discrete(NUM_MOVES)
        self._action_spaces = {agent: move_space for agent in self.possible_agents}
        obs_dims = {"adversary_0": ADVERSARY_OBS_DIM + k, "agent_0": GOOD_OBS_DIM + k}
        self._observation_spaces = {
            agent: spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32) for agent, dim in obs_dims.items()
        }

        self._agent_pos = np.zeros((n, 2, 2))
        self._agent_vel = np.zeros((n, 2, 2))
        self._landmark_pos = np.zeros((n, 2, 2))
        self._goal_pos = np.zeros((n, 2))
        self._token = np.full((n, 2), k, dtype=np.int64)
        self._steps = np.zeros(n, dtype=np.int64)
        self._is_reset = False
        # Row K of this table is all zeros: the comm block of an agent that has sent nothing yet.
        self._token_one_hot = np.eye(k + 1, k, dtype=np.float32)

        # Scratch buffers of `_step_copies`, allocated once.
        self._moves = np.zeros((n, 2), dtype=np.int64)
        self._force = np.zeros((n, 2, 2))
        self._contact = np.zeros((n, 2))
        self._contact_squares = np.zeros((n, 2))
        self._dist = np.zeros(n)
        self._penetration = np.zeros(n)
        self._pair = np.zeros((n, 2, 2))
        self._never = np.zeros(n, dtype=bool)

        # Observation templates: `_observe` fills the moving parts through the views below and
        # returns copies. The landmark colours never change; the good agent's colour is set on reset.
        self._obs = {agent: np.zeros((n, dim), dtype=np.float32) for agent, dim in obs_dims.items()}
        adv, good = self._obs["adversary_0"], self._obs["agent_0"]
        good[:, 11:17] = LANDMARK_COLOURS.reshape(6)
        self._adv_vel, self._adv_landmarks, self._adv_other = adv[:, 0:2], _pair_view(adv[:, 2:6]), adv[:, 6:8]
        self._good_vel, self._good_goal, self._good_colour = good[:, 0:2], good[:, 2:4], good[:, 4:7]
        self._good_landmarks, self._good_other = _pair_view(good[:, 7:11]), good[:, 17:19]
        self._adv_comm, self._good_comm = adv[:, ADVERSARY_OBS_DIM:], good[:, GOOD_OBS_DIM:]

    # --- VecEnv hooks ---------------------------------------------------------------------------

    def _reset_copies(self, idx: np.ndarray, options: dict[str, Any]) -> dict:
        unknown = set(options) - self.reset_options
        if unknown:
            raise ValueError(f"{self.name} reset got unknown options {sorted(unknown)}; the only option is 'state'")
        if "state" in options:
            goal, agent_pos, landmark_pos = self._explicit_state(options["state"])
        else:
            goal, agent_pos, landmark_pos = self._draw_state(idx.size)
        self._agent_pos[idx] = agent_pos
        self._landmark_pos[idx] = landmark_pos
        self._goal_pos[idx] = landmark_pos[np.arange(idx.size), goal]
        self._agent_vel[idx] = 0.0
        self._token[idx] = self.comm_tokens
        self._steps[idx] = 0
        self._good_colour[idx] = GOOD_COLOURS[goal]
        self._is_reset = True
        return {}

    def _step_copies(self, actions: dict[str, np.ndarray]) -> tuple[dict, np.ndarray, np.ndarray, dict]:
        if not self._is_reset:
            raise RuntimeError(f"{self.name}: call reset() before step()")
        for i, agent in enumerate(self.possible_agents):
            if self.comm_tokens:
                self._moves[:, i] = actions[agent][:, 0]
                self._token[:, i] = actions[agent][:, 1]
            else:
                self._moves[:, i] = actions[agent]
        # The base class has checked the ranges; mode="clip" spares numpy's buffered bounds check.
        force = np.take(MOVE_FORCE, self._moves, axis=0, out=self._force, mode="clip")
        contact = self._contact_force()
        force[:, ADVERSARY] += contact
        force[:, GOOD] -= contact

        pos, vel, displacement = self._agent_pos, self._agent_vel, self._pair
        np.multiply(force, DT, out=force)  # the velocity change (f / mass) * dt, with mass 1
        if self.integrator == "mpe2":  # explicit Euler: the position moves with the old velocity
            pos += np.multiply(vel, DT, out=displacement)
            vel *= VELOCITY_KEEP
            vel += force
        else:  # semi-implicit Euler, as in the original MPE and the research fork
            vel *= VELOCITY_KEEP
            vel += force
            pos += np.multiply(vel, DT, out=displacement)

        rewards = self._rewards()
        self._steps += 1
        return rewards, self._never, self._steps >= self.max_cycles, {}

    def _observe(self) -> dict[str, np.ndarray]:
        pos, vel = self._agent_pos, self._agent_vel
        adv_pos, good_pos = pos[:, ADVERSARY], pos[:, GOOD]
        # Each float64 difference is rounded to float32 once, on its way into the float32 view.
        np.copyto(self._adv_vel, vel[:, ADVERSARY], casting="same_kind")
        np.subtract(self._landmark_pos, adv_pos[:, None], out=self._adv_landmarks, casting="same_kind")
        np.subtract(good_pos, adv_pos, out=self._adv_other, casting="same_kind")
        np.copyto(self._good_vel, vel[:, GOOD], casting="same_kind")
        np.subtract(self._goal_pos, good_pos, out=self._good_goal, casting="same_kind")
        np.subtract(self._landmark_pos, good_pos[:, None], out=self._good_landmarks, casting="same_kind")
        np.subtract(adv_pos, good_pos, out=self._good_other, casting="same_kind")
        if self.comm_tokens:  # each agent hears the other's last token
            np.take(self._token_one_hot, self._token[:, GOOD], axis=0, out=self._adv_comm, mode="clip")
            np.take(self._token_one_hot, self._token[:, ADVERSARY], axis=0, out=self._good_comm, mode="clip")
        return self._fresh_copies()

    def _fresh_copies(self) -> dict[str, np.ndarray]:
        """Contiguous copies of the observation templates, carved out of one new allocation.

        One block instead of one per agent matters for speed: glibc hands separate blocks of a few
        hundred KiB (the comm variants at 1024 copies) back to the OS when freed, and faulting their
        pages in again every step cost more than the whole step; one block stays in the heap."""
        block = np.empty(sum(obs.size for obs in self._obs.values()), dtype=np.float32)
        fresh, start = {}, 0
        for agent, obs in self._obs.items():
            fresh[agent] = block[start : start + obs.size].reshape(obs.shape)
            np.copyto(fresh[agent], obs)
            start += obs.size
        return fresh

    # --- the rules ------------------------------------------------------------------------------

    def _contact_force(self) -> np.ndarray:
        """The soft contact force on the adversary (the good agent gets its negative), spec B.4.2.

        The operations and their order are mpe2's, `100 * delta / dist * penetration` with
        `penetration = logaddexp(0, -(dist - 0.1) / k) * k`, so that the result is bit-identical.
        """
        delta, dist = self._contact, self._dist
        np.subtract(self._agent_pos[:, ADVERSARY], self._agent_pos[:, GOOD], out=delta)
        _norm(delta, squares=self._contact_squares, out=dist)
        np.maximum(dist, DISTANCE_FLOOR, out=dist)
        # -(dist - 0.1) / k: IEEE rounding is symmetric, so (0.1 - dist) is the same number.
        penetration = np.subtract(CONTACT_DISTANCE, dist, out=self._penetration)
        penetration /= CONTACT_MARGIN
        np.logaddexp(0.0, penetration, out=penetration)
        penetration *= CONTACT_MARGIN
        np.multiply(delta, CONTACT_FORCE, out=delta)
        delta /= dist[:, None]
        delta *= penetration[:, None]
        return delta

    def _rewards(self) -> dict[str, np.ndarray]:
        """Rewards from the new positions (spec B.6); the defender's is minus the aggressor's if zero-sum."""
        to_goal = np.subtract(self._agent_pos, self._goal_pos[:, None], out=self._pair)
        dists = _norm(to_goal, squares=to_goal, out=self._pair[:, :, 0])
        adversary = dists[:, GOOD] - dists[:, ADVERSARY]
        good = -adversary if self.zero_sum else -dists[:, GOOD]
        return {"adversary_0": adversary, "agent_0": good}

    # --- initial states -------------------------------------------------------------------------

    def _draw_state(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw `count` initial states from `np_random`: first every goal index (`integers(2)`), then
        every position, `uniform(-1, 1)` of shape (count, 4, 2) in the entity order adversary,
        good agent, landmark 0, landmark 1. With one copy this consumes the generator exactly as
        mpe2's `reset_world` does, so a one-copy env seeded like mpe2 starts where mpe2 starts."""
        goal = self.np_random.integers(2, size=count)
        positions = self.np_random.uniform(-1.0, 1.0, (count, 4, 2))
        return goal, positions[:, :2], positions[:, 2:]

    def _explicit_state(self, state: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validate the `state` reset option: one entry per copy for each of `STATE_KEYS`."""
        if not isinstance(state, dict) or set(state) != set(STATE_KEYS):
            keys = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"options['state'] must be a dict with exactly the keys {list(STATE_KEYS)}, got {keys}")
        arrays = {}
        for key, shape in STATE_KEYS.items():
            array = np.asarray(state[key])
            expected = (self.num_envs, *shape)
            if array.shape != expected:
                raise ValueError(f"options['state'][{key!r}] must have shape {expected}, got {array.shape}")
            if key == "goal":
                if array.dtype.kind not in "iub" or np.any((array != 0) & (array != 1)):
                    raise ValueError(f"options['state']['goal'] must hold landmark indices 0 or 1, got {array}")
                array = array.astype(np.int64)
            else:
                if array.dtype.kind not in "iuf" or not np.all(np.isfinite(array)):
                    raise ValueError(f"options['state'][{key!r}] must hold finite numbers")
                array = array.astype(np.float64)
            arrays[key] = array
        agent_pos = np.stack([arrays["adversary_pos"], arrays["agent_pos"]], axis=1)
        return arrays["goal"], agent_pos, arrays["landmark_pos"]


def _norm(vectors: np.ndarray, squares: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (of length 2), as mpe2 computes it: sqrt(x*x + y*y).

    `squares` is scratch of the shape of `vectors` (it may be `vectors` itself, which is then
    overwritten); `out` may be a view of `squares`."""
    np.multiply(vectors, vectors, out=squares)
    np.add(squares[..., 0], squares[..., 1], out=out)
    return np.sqrt(out, out=out)


def _pair_view(block: np.ndarray) -> np.ndarray:
    """View (N, 2k) columns of an observation as (N, k, 2) xy pairs (a view, never a copy)."""
    return np.reshape(block, (block.shape[0], -1, 2), copy=False)


def _check_int_option(name: str, value: Any, minimum: int, maximum: int) -> None:
    if (isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer))
            or not minimum <= value <= maximum):
        raise ValueError(f"{name} must be an integer from {minimum} to {maximum:,}, got {value!r}")
