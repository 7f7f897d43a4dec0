"""Laser Tag as a vectorized numpy game: the rules of OpenSpiel's `laser_tag`, step for step.

The whole game is turned into lookup tables once per grid, so that a step of `num_envs` copies is
a handful of gathers with no Python loop over copies. A player's *state* is one integer,
`cell * 4 + orientation`, where `cell = row * cols + col` in row-major order; the extra cell
`_absent = rows * cols` stands for "not on the board" (a player tagged on the last step of an
episode stays absent; OpenSpiel then places it at (-1, -1), and the tables treat the extra cell as
that position so that even the window view of an absent player matches OpenSpiel). Tables:

* `_next_state[state, action]`: the state after `action` on a board without the other player
  (a failed move, or a 7/8 whose move fails, leaves the state unchanged);
* `_beam_hits[state, cell]`: a beam fired from `state` tags a player standing on `cell`;
* `_view_base[state]`: the observation of a viewer in `state` with both players left out, and
  `_view_index[state, cell]`: where `cell` sits within one observation plane of that viewer
  (-1 where it is out of view), used to draw the two players into the base.

Two tables derived from those, so that a step is fewer numpy calls (each of which costs more than
its arithmetic at these sizes), built only while they stay small (`_MOVE_TABLE_MAX_BYTES`,
`_PAIR_VIEW_MAX_BYTES`; larger maps use the tables above, with the same results):

* `_move_table[key * (n_cells + 2) + column]`: a player's whole move, `new_state * 2 + tags`, for
  move key `state * NUM_ACTIONS + action` and the other player on cell `column` (or `_skip`: just
  tagged, the player keeps its state and does not fire);
* `_pair_view[cell_0 * (n_cells + 1) + cell_1]`: the full-map observation (both players see the
  same one) for the two players' cells, drawn once by the general code.

The rules themselves are in the package docstring (`envs.laser_tag`) and in
`docs/environments.md` (Laser Tag).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np
from gymnasium import spaces

from envs.vector import VecEnv

DEFAULT_GRID = "S.....S\n.......\n..*.*..\n.**.**.\n..*.*..\n.......\nS.....S"

# Orientations, with OpenSpiel's codes.
NORTH, SOUTH, EAST, WEST = 0, 1, 2, 3
# (drow, dcol) of a step forward, and of a step to the left, per orientation.
_FORWARD = np.array([(-1, 0), (1, 0), (0, 1), (0, -1)])
_LEFT = np.array([(0, -1), (0, 1), (-1, 0), (1, 0)])
_TURNED_LEFT = np.array([WEST, EAST, NORTH, SOUTH])
_TURNED_RIGHT = np.array([EAST, WEST, SOUTH, NORTH])

# Actions, with OpenSpiel's ids.
(TURN_LEFT, TURN_RIGHT, MOVE_FORWARD, MOVE_BACKWARD, STEP_LEFT, STEP_RIGHT, STAND,
 FORWARD_TURN_LEFT, FORWARD_TURN_RIGHT, FIRE) = range(10)
NUM_ACTIONS = 10
ACTION_NAMES = ("turn_left", "turn_right", "move_forward", "move_backward", "step_left", "step_right", "stand",
                "forward_turn_left", "forward_turn_right", "fire")

# Observation planes.
PLANE_PLAYER_0, PLANE_PLAYER_1, PLANE_EMPTY, PLANE_OBSTACLE = range(4)
NUM_PLANES = 4

REWARD_MODES = ("step", "cumulative")
# Largest table of precomputed full-map observations (see `_build_tables`); larger maps draw each step.
_PAIR_VIEW_MAX_BYTES = 16 * 2**20
# Largest table of precomputed moves (see `_build_tables`); larger maps compute them from smaller tables.
_MOVE_TABLE_MAX_BYTES = 16 * 2**20
GRID_CHARS = {"S": "spawn point", "*": "obstacle", ".": "empty"}
MAX_GRID_CELLS = 1024
"""The largest map (rows x columns, e.g. 32 x 32): a fully observed map is an observation of 4 planes
per cell, and a job's spec is checked against it before any env is built (the default map has 49)."""
MAX_HORIZON = 100_000
"""The longest episode (`horizon`) in steps (the default is 1000)."""
MAX_VIEW = 64
"""The largest view (`obs_front`, `obs_back`, `obs_side`) of a partially observed map, in cells."""


@dataclasses.dataclass(frozen=True)
class Grid:
    """A parsed map: its size, its obstacles and its spawn points."""

    rows: int
    cols: int
    obstacle: np.ndarray
    """bool (rows * cols,), by cell index `row * cols + col`"""
    spawn_cells: np.ndarray
    """int (n_spawn,): the cell of each spawn point, numbered in row-major reading order"""

    @classmethod
    def parse(cls, text: str) -> Grid:
        """Read OpenSpiel's grid format: rows separated by newlines (one trailing newline is allowed),
        'S' a spawn point (an empty cell too), '*' an obstacle, '.' an empty cell."""
        if not isinstance(text, str):
            raise TypeError(f"grid must be a string, got {type(text).__name__}")
        if len(text) > 2 * MAX_GRID_CELLS:  # before anything is split: a map's cells and its newlines
            raise ValueError(f"grid is {len(text):,} characters long; a map has at most {MAX_GRID_CELLS} cells")
        lines = text[:-1].split("\n") if text.endswith("\n") else text.split("\n")
        if not text or not lines[0]:
            raise ValueError("grid is empty; give rows of 'S' (spawn), '*' (obstacle) and '.' (empty)")
        widths = [len(line) for line in lines]
        if len(set(widths)) != 1:
            raise ValueError(f"grid rows must all have the same length, got row lengths {widths[:20]}")
        if len(lines) * widths[0] > MAX_GRID_CELLS:
            raise ValueError(f"grid has {len(lines)} x {widths[0]} cells; a map has at most {MAX_GRID_CELLS}")
        for row, line in enumerate(lines):
            for col, char in enumerate(line):
                if char not in GRID_CHARS:
                    raise ValueError(
                        f"grid has unknown character {char!r} at row {row}, column {col}; "
                        f"allowed: {', '.join(f'{c!r} ({m})' for c, m in GRID_CHARS.items())}"
                    )
        cells = np.array([list(line) for line in lines]).reshape(-1)
        spawn_cells = np.flatnonzero(cells == "S")
        if spawn_cells.size < 2:
            raise ValueError(f"grid needs at least 2 spawn points ('S') for the two players, got {spawn_cells.size}")
        return cls(rows=len(lines), cols=widths[0], obstacle=cells == "*", spawn_cells=spawn_cells)

    @property
    def num_cells(self) -> int:
        return self.rows * self.cols


class LaserTagVecEnv(VecEnv):
    """`num_envs` copies of Laser Tag; see the package docstring for the game card.

    Step options: `step(actions, chance={"initiative": (N,), "respawn": (N,)})` forces chance
    outcomes per copy (-1 = sample). Reset options: `{"spawn": (N, 2)}` forces the spawn points,
    `{"state": {"position": (N, 2, 2), "orientation": (N, 2)}}` sets the whole state.
    """

    name = "laser_tag"
    possible_agents = ("player_0", "player_1")
    reset_options = frozenset({"spawn", "state"})

    def __init__(
        self,
        num_envs: int,
        seed: int | None = None,
        *,
        grid: str = DEFAULT_GRID,
        horizon: int = 1000,
        zero_sum: bool = True,
        reward_mode: str = "step",
        fully_obs: bool = True,
        obs_front: int = 17,
        obs_back: int = 2,
        obs_side: int = 10,
        **unknown: Any,
    ):
        if unknown:
            raise TypeError(
                f"laser_tag has no option(s) {sorted(unknown)}; its options are grid, horizon, zero_sum, "
                f"reward_mode, fully_obs, obs_front, obs_back, obs_side"
            )
        self.grid = Grid.parse(grid)
        self.horizon = _check_int("horizon", horizon, minimum=1, maximum=MAX_HORIZON)
        self.zero_sum = _check_bool("zero_sum", zero_sum)
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {list(REWARD_MODES)}, got {reward_mode!r}")
        self.reward_mode = reward_mode
        self.fully_obs = _check_bool("fully_obs", fully_obs)
        self.obs_front = _check_int("obs_front", obs_front, minimum=0, maximum=MAX_VIEW)
        self.obs_back = _check_int("obs_back", obs_back, minimum=0, maximum=MAX_VIEW)
        self.obs_side = _check_int("obs_side", obs_side, minimum=0, maximum=MAX_VIEW)
        super().__init__(num_envs, seed)

        self._build_tables()
        self._obs_dim = self._view_base.shape[1]
        self._observation_spaces = {
            agent: spaces.Box(0.0, 1.0, (self._obs_dim,), np.float32) for agent in self.possible_agents
        }
        self._action_spaces = {agent: spaces.Discrete(NUM_ACTIONS) for agent in self.possible_agents}

        n = self.num_envs
        self._state: np.ndarray | None = None  # int64 (num_envs, 2): cell * 4 + orientation per player
        self._t = np.zeros(n, dtype=np.int64)
        self._returns = {agent: np.zeros(n, dtype=np.float32) for agent in self.possible_agents}
        # Reward of each agent by who was tagged this step: nobody, player 0, player 1.
        tagged_reward = -1.0 if self.zero_sum else 0.0
        self._reward_by_tagged = {
            "player_0": np.array([0.0, tagged_reward, 1.0], dtype=np.float32),
            "player_1": np.array([0.0, 1.0, tagged_reward], dtype=np.float32),
        }

    @property
    def spawn_points(self) -> list[tuple[int, int]]:
        """(row, col) of each spawn point, by spawn index."""
        return [divmod(int(cell), self.grid.cols) for cell in self.grid.spawn_cells]

    def get_state(self) -> dict[str, np.ndarray]:
        """The board state in the format of `reset(options={"state": ...})`; an absent player is at (-1, -1)."""
        self._check_started()
        cell, orientation = self._state >> 2, self._state & 3
        row, col = np.divmod(cell, self.grid.cols)
        absent = cell == self._absent
        position = np.stack([np.where(absent, -1, row), np.where(absent, -1, col)], axis=-1)
        return {"position": position, "orientation": orientation.copy()}

    # --- tables -----------------------------------------------------------------------------------

    def _build_tables(self) -> None:
        grid = self.grid
        n_cells = grid.num_cells
        self._absent = n_cells
        # Every state: cell (the absent cell last, at (-1, -1)) and orientation.
        state_cell, state_orientation = np.divmod(np.arange(4 * (n_cells + 1)), 4)
        row, col = np.divmod(state_cell, grid.cols)
        absent = state_cell == n_cells
        row[absent], col[absent] = -1, -1
        forward, left = _FORWARD[state_orientation], _LEFT[state_orientation]
        states = np.arange(state_cell.size)

        def free_cell(r: np.ndarray, c: np.ndarray) -> np.ndarray:
            """The cell index at (r, c), or -1 where that is off the board or an obstacle."""
            on_board = (r >= 0) & (r < grid.rows) & (c >= 0) & (c < grid.cols)
            cell = np.where(on_board, r * grid.cols + c, 0)
            return np.where(on_board & ~grid.obstacle[cell], cell, -1)

        def moved(delta: np.ndarray, orientation: np.ndarray) -> np.ndarray:
            target = free_cell(row + delta[:, 0], col + delta[:, 1])
            return np.where((target >= 0) & ~absent, target * 4 + orientation, states)

        next_state = np.empty((states.size, NUM_ACTIONS), dtype=np.int64)
        next_state[:, TURN_LEFT] = np.where(absent, states, state_cell * 4 + _TURNED_LEFT[state_orientation])
        next_state[:, TURN_RIGHT] = np.where(absent, states, state_cell * 4 + _TURNED_RIGHT[state_orientation])
        next_state[:, MOVE_FORWARD] = moved(forward, state_orientation)
        next_state[:, MOVE_BACKWARD] = moved(-forward, state_orientation)
        next_state[:, STEP_LEFT] = moved(left, state_orientation)
        next_state[:, STEP_RIGHT] = moved(-left, state_orientation)
        next_state[:, STAND] = states
        next_state[:, FORWARD_TURN_LEFT] = moved(forward, _TURNED_LEFT[state_orientation])
        next_state[:, FORWARD_TURN_RIGHT] = moved(forward, _TURNED_RIGHT[state_orientation])
        next_state[:, FIRE] = states
        self._next_state = next_state

        # The beam runs from the cell ahead until the board edge or the first obstacle.
        beam_hits = np.zeros((states.size, n_cells + 2), dtype=bool)  # the last column: `_skip` below
        beam = ~absent
        for distance in range(1, max(grid.rows, grid.cols)):
            cell = free_cell(row + distance * forward[:, 0], col + distance * forward[:, 1])
            beam &= cell >= 0
            beam_hits[states[beam], cell[beam]] = True
        self._beam_hits = beam_hits

        # A whole move as one gather: `_move_table[key * (n_cells + 2) + column]` for move key
        # state * NUM_ACTIONS + action is what `_moves` computes from the two tables above (several
        # gathers and temporaries per player and step). Column: the other player's cell (the absent
        # cell included), or `_skip` = n_cells + 1 for a second mover just tagged by the first one.
        # 208 kB on the default map; a map too large for the table keeps the two.
        self._skip = n_cells + 1
        self._move_table = None
        dtype = np.int16 if 2 * states.size <= np.iinfo(np.int16).max else np.int32
        if states.size * NUM_ACTIONS * (n_cells + 2) * np.dtype(dtype).itemsize <= _MOVE_TABLE_MAX_BYTES:
            column = np.arange(n_cells + 2)
            keys = np.arange(states.size * NUM_ACTIONS)
            self._move_table = self._moves(keys[:, None], column[None, :]).astype(dtype).reshape(-1)
        # The second mover's column, from the first mover's `_moves` value: its new cell, or `_skip` if it tagged.
        first_value = np.arange(2 * states.size)
        self._column_after = np.where(first_value & 1, self._skip, first_value >> 3).astype(dtype)

        # Board cell shown at each view cell (-1 = outside the board), one row per viewer state.
        if self.fully_obs:
            view_cell = np.arange(n_cells)[None, :]  # the same absolute map for every viewer
        else:
            # Window cell (i, j) shows pos + (obs_front - i) * forward + (obs_side - j) * left.
            i, j = np.divmod(np.arange((self.obs_front + self.obs_back + 1) * (2 * self.obs_side + 1)),
                             2 * self.obs_side + 1)
            ahead, to_left = self.obs_front - i, self.obs_side - j
            r = row[:, None] + ahead * forward[:, :1] + to_left * left[:, :1]
            c = col[:, None] + ahead * forward[:, 1:] + to_left * left[:, 1:]
            on_board = (r >= 0) & (r < grid.rows) & (c >= 0) & (c < grid.cols)
            view_cell = np.where(on_board, r * grid.cols + c, -1)
        plane_size = view_cell.shape[1]
        obstacle_or_outside = np.append(grid.obstacle, True)[view_cell]  # view cell -1 picks the appended True
        plane = np.where(obstacle_or_outside, PLANE_OBSTACLE, PLANE_EMPTY)
        base = (plane[:, None, :] == np.arange(NUM_PLANES)[None, :, None]).astype(np.float32)
        index = np.full((view_cell.shape[0], n_cells + 1), -1, dtype=np.int64)
        viewer, k = np.nonzero(view_cell >= 0)
        index[viewer, view_cell[viewer, k]] = k
        # Broadcast views: in the full-map mode one row serves every viewer state.
        self._plane_size = plane_size
        self._view_base = np.broadcast_to(base.reshape(view_cell.shape[0], -1), (states.size, NUM_PLANES * plane_size))
        self._view_index = np.broadcast_to(index, (states.size, n_cells + 1))

        # Respawn choices per cell of the other player: every spawn point not on that cell.
        other_cell = np.arange(n_cells)[:, None]
        free_spawn = grid.spawn_cells[None, :] != other_cell
        self._respawn_count = free_spawn.sum(axis=1)
        self._respawn_choices = np.argsort(~free_spawn, axis=1, kind="stable")  # free spawn indices first

        # The full map depends only on the two players' cells (both players see the same one): every
        # possible observation, drawn once by the general code, makes `_observe` a single row gather
        # (the general code costs several passes over the block and index temporaries per step).
        # 2 MB on the default map; a map too large for the table keeps the general code.
        self._pair_view = None
        if self.fully_obs and (n_cells + 1) ** 2 * self._view_base.shape[1] * 4 <= _PAIR_VIEW_MAX_BYTES:
            cells = np.arange(n_cells + 1)  # the absent cell included
            pairs = np.stack(np.meshgrid(cells, cells, indexing="ij"), axis=-1).reshape(-1, 2) * 4
            self._pair_view = self._draw_views(pairs)[0]  # row cell_0 * (n_cells + 1) + cell_1

    # --- the VecEnv hooks -------------------------------------------------------------------------

    def _reset_copies(self, idx: np.ndarray, options: dict[str, Any]) -> dict:
        unknown = set(options) - self.reset_options
        if unknown:
            raise ValueError(f"laser_tag reset has no option(s) {sorted(unknown)}; it takes 'spawn' or 'state'")
        if "spawn" in options and "state" in options:
            raise ValueError("laser_tag reset takes either 'spawn' or 'state', not both")
        spawn_report = np.full((self.num_envs, 2), -1, dtype=np.int64)
        if "state" in options:
            state = self._check_state(options["state"])
        else:
            if "spawn" in options:
                spawn = self._check_spawn(options["spawn"])
            else:
                # OpenSpiel spawns player 1 first, then player 0 on one of the other spawn points.
                n_spawn = self.grid.spawn_cells.size
                spawn_1 = self.np_random.integers(0, n_spawn, idx.size)
                spawn_0 = self.np_random.integers(0, n_spawn - 1, idx.size)
                spawn_0 += spawn_0 >= spawn_1
                spawn = np.stack([spawn_0, spawn_1], axis=1)
            spawn_report[idx] = spawn
            state = self.grid.spawn_cells[spawn] * 4 + SOUTH
        if self._state is None:
            self._state = np.empty((self.num_envs, 2), dtype=np.int64)
        self._state[idx] = state
        self._t[idx] = 0
        for returns in self._returns.values():
            returns[idx] = 0.0
        return {"chance": {"spawn": spawn_report}}

    def _step_copies(
        self, actions: dict[str, np.ndarray], chance: Mapping[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, dict]:
        self._check_started()
        forced_initiative, forced_respawn = self._check_chance(chance)
        # Chance node "initiative": who resolves first (0 = player 0).
        initiative = self.np_random.integers(0, 2, self.num_envs)
        if forced_initiative is not None:
            initiative = np.where(forced_initiative >= 0, forced_initiative, initiative)
        first_is_0 = initiative == 0
        # Each player's move key, state * NUM_ACTIONS + action, in play order.
        key = self._state * NUM_ACTIONS
        key[:, 0] += actions["player_0"]
        key[:, 1] += actions["player_1"]
        first_key, second_key = np.where(first_is_0, key[:, 0], key[:, 1]), np.where(first_is_0, key[:, 1], key[:, 0])

        # The first mover acts on the current board: a move into the other player's cell fails.
        # `_moves` gives new_state * 2 + tags.
        first = self._moves(first_key, second_key // (4 * NUM_ACTIONS))
        # The second mover acts on the updated board, unless it has just been tagged (then it keeps its
        # state and does not tag).
        second = self._moves(second_key, self._column_after.take(first))
        # At most one tag: by the first mover if it tagged (its tag skips the second mover), else by the second.
        first_tags = first & 1
        tag = (first | second) & 1
        tagged_player = initiative ^ first_tags
        tagged_code = tag * (1 + tagged_player)  # 0 = nobody, 1 = player 0, 2 = player 1 tagged
        rewards = {agent: table.take(tagged_code) for agent, table in self._reward_by_tagged.items()}
        # The new state is committed only at the end, so that a bad forced respawn changes nothing.
        new_state = np.empty_like(self._state)
        new_state[:, 0] = np.where(first_is_0, first, second)
        new_state[:, 1] = np.where(first_is_0, second, first)
        new_state >>= 1  # drop the tag bits

        t = self._t + 1
        truncated = t >= self.horizon
        respawn = np.full(self.num_envs, -1, dtype=np.int64)
        tagged_rows = np.flatnonzero(tag)
        if tagged_rows.size:
            # The tagged player leaves the board; it respawns, orientation kept, unless the episode is over.
            state = new_state.reshape(-1)
            tagged_at = 2 * tagged_rows + tagged_player[tagged_rows]  # index into the flat (num_envs, 2) state
            respawned = ~truncated[tagged_rows]
            if respawned.all():  # the usual case, in fewer operations
                spawn = self._draw_respawn(state[tagged_at ^ 1] >> 2, forced_respawn, tagged_rows)
                respawn[tagged_rows] = spawn
                state[tagged_at] = self.grid.spawn_cells.take(spawn) * 4 + (state[tagged_at] & 3)
            else:
                new_cell = np.full(tagged_rows.size, self._absent)
                if respawned.any():
                    tagger_cell = state[tagged_at[respawned] ^ 1] >> 2
                    spawn = self._draw_respawn(tagger_cell, forced_respawn, tagged_rows[respawned])
                    respawn[tagged_rows[respawned]] = spawn
                    new_cell[respawned] = self.grid.spawn_cells[spawn]
                state[tagged_at] = new_cell * 4 + (state[tagged_at] & 3)
        self._state, self._t = new_state, t

        if self.reward_mode == "cumulative":
            for agent, returns in self._returns.items():
                returns += rewards[agent]
                rewards[agent] = returns.copy()
        terminated = np.zeros(self.num_envs, dtype=bool)
        infos = {"chance": {"initiative": initiative, "respawn": respawn}}
        return rewards, terminated, truncated, infos

    def _moves(self, key: np.ndarray, column: np.ndarray) -> np.ndarray:
        """new_state * 2 + tags of the players whose move key (state * NUM_ACTIONS + action) is `key`,
        the other player standing on cell `column`: the move fails into that cell; a beam tags it.
        Column `_skip`: the player was just tagged, it keeps its state and does not tag."""
        if self._move_table is not None:
            return self._move_table.take(key * (self._skip + 1) + column)
        state = key // NUM_ACTIONS
        target = self._next_state.reshape(-1).take(key)
        moved = np.where((target >> 2 == column) | (column == self._skip), state, target)
        return moved * 2 + ((key % NUM_ACTIONS == FIRE) & self._beam_hits[state, column])

    def _draw_respawn(self, tagger_cell: np.ndarray, forced: np.ndarray | None, rows: np.ndarray) -> np.ndarray:
        """Spawn index per tagged copy `rows`: uniform over the spawn points the tagger is not on."""
        choice = self.np_random.integers(0, self._respawn_count.take(tagger_cell))
        spawn = self._respawn_choices.take(tagger_cell * self._respawn_choices.shape[1] + choice)
        if forced is not None:
            forced = forced[rows]
            use = forced >= 0
            occupied = use & (self.grid.spawn_cells[np.maximum(forced, 0)] == tagger_cell)
            if occupied.any():
                bad = rows[np.flatnonzero(occupied)]
                raise ValueError(
                    f"chance['respawn'] forces spawn points occupied by the tagger in copies {bad.tolist()[:10]} "
                    f"(spawn {forced[occupied].tolist()[:10]}); the tagged player respawns on a free spawn point"
                )
            spawn = np.where(use, forced, spawn)
        return spawn

    def _observe(self) -> dict[str, np.ndarray]:
        self._check_started()
        if self._pair_view is not None:
            n, cells = self.num_envs, self._state >> 2
            block = np.empty((2, n, self._obs_dim), dtype=np.float32)
            # mode="clip" lets `take` write straight into `out` ("raise" buffers it); indices are always in range.
            np.take(self._pair_view, cells[:, 0] * (self._absent + 1) + cells[:, 1], axis=0, out=block[0], mode="clip")
            block[1] = block[0]
        else:
            block = self._draw_views(self._state)
        return {"player_0": block[0], "player_1": block[1]}

    def _draw_views(self, state: np.ndarray) -> np.ndarray:
        """Both players' views, float32 (2, len(state), obs_dim), of player states `state` (len(state), 2)."""
        n, dim = state.shape[0], self._view_base.shape[1]
        # One block for both players' views: allocating it at once is several times faster than two
        # arrays (the allocator then reuses freed blocks instead of mapping fresh pages every step).
        block = np.empty((2, n, dim), dtype=np.float32)
        for player in range(2):
            # mode="clip" lets `take` write straight into `out` ("raise" buffers it); states are always in range.
            np.take(self._view_base, state[:, player], axis=0, out=block[player], mode="clip")
        # Draw both players into both views: each one's cell leaves the empty plane for its own plane.
        where = self._view_index[state[:, :, None], (state >> 2)[:, None, :]]  # [copy, viewer, target]
        copy, viewer, target = np.nonzero(where >= 0)
        at = (viewer * n + copy) * dim + where[copy, viewer, target]
        flat = block.reshape(-1)
        flat[at + PLANE_EMPTY * self._plane_size] = 0.0
        flat[at + target * self._plane_size] = 1.0  # player p is drawn in plane p (PLANE_PLAYER_0, PLANE_PLAYER_1)
        return block

    # --- argument checking ------------------------------------------------------------------------

    def _check_started(self) -> None:
        if self._state is None:
            raise RuntimeError("laser_tag: call reset() before step()")

    def _check_chance(self, chance: Mapping[str, Any] | None) -> tuple[np.ndarray | None, np.ndarray | None]:
        if chance is None:
            return None, None
        if not isinstance(chance, Mapping):
            raise TypeError(f"chance must be a dict with keys 'initiative' and/or 'respawn', got {type(chance).__name__}")
        unknown = set(chance) - {"initiative", "respawn"}
        if unknown:
            raise ValueError(f"chance has no key(s) {sorted(unknown)}; it takes 'initiative' and/or 'respawn'")
        n_spawn = self.grid.spawn_cells.size
        initiative = chance.get("initiative")
        if initiative is not None:
            initiative = _check_int_array("chance['initiative']", initiative, (self.num_envs,), -1, 1,
                                          "0 (player 0 first), 1 (player 1 first) or -1 (sample)")
        respawn = chance.get("respawn")
        if respawn is not None:
            respawn = _check_int_array("chance['respawn']", respawn, (self.num_envs,), -1, n_spawn - 1,
                                       f"a spawn index 0..{n_spawn - 1} or -1 (sample)")
        return initiative, respawn

    def _check_spawn(self, spawn: Any) -> np.ndarray:
        n_spawn = self.grid.spawn_cells.size
        spawn = _check_int_array("reset option 'spawn'", spawn, (self.num_envs, 2), 0, n_spawn - 1,
                                 f"spawn indices 0..{n_spawn - 1} for (player 0, player 1)")
        same = np.flatnonzero(spawn[:, 0] == spawn[:, 1])
        if same.size:
            raise ValueError(f"reset option 'spawn' puts both players on the same spawn point in copies {same.tolist()[:10]}")
        return spawn

    def _check_state(self, state: Any) -> np.ndarray:
        """Validate an explicit state and return it as player states (num_envs, 2)."""
        if not isinstance(state, Mapping) or set(state) != {"position", "orientation"}:
            keys = sorted(state) if isinstance(state, Mapping) else type(state).__name__
            raise ValueError(f"reset option 'state' must be a dict with keys 'position' and 'orientation', got {keys}")
        grid = self.grid
        n = self.num_envs
        position = _check_int_array("state['position']", state["position"], (n, 2, 2), None, None, "(row, col) per player")
        row, col = position[..., 0], position[..., 1]
        outside = np.flatnonzero(((row < 0) | (row >= grid.rows) | (col < 0) | (col >= grid.cols)).any(axis=1))
        if outside.size:
            raise ValueError(
                f"state['position'] is off the {grid.rows}x{grid.cols} board in copies {outside.tolist()[:10]}: "
                f"{position[outside[0]].tolist()}"
            )
        cell = row * grid.cols + col
        on_obstacle = np.flatnonzero(grid.obstacle[cell].any(axis=1))
        if on_obstacle.size:
            raise ValueError(
                f"state['position'] puts a player on an obstacle in copies {on_obstacle.tolist()[:10]}: "
                f"{position[on_obstacle[0]].tolist()}"
            )
        same = np.flatnonzero(cell[:, 0] == cell[:, 1])
        if same.size:
            raise ValueError(f"state['position'] puts both players on the same cell in copies {same.tolist()[:10]}")
        orientation = _check_int_array("state['orientation']", state["orientation"], (n, 2), 0, 3,
                                       "0 (north), 1 (south), 2 (east), 3 (west)")
        return cell * 4 + orientation


def _check_int(name: str, value: Any, minimum: int, maximum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if not minimum <= value <= maximum:
        raise ValueError(f"{name} must be from {minimum} to {maximum:,}, got {value}")
    return int(value)


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def _check_int_array(name: str, value: Any, shape: tuple[int, ...], low: int | None, high: int | None,
                     meaning: str) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in "iu":
        raise TypeError(f"{name} must be an integer array ({meaning}), got dtype {array.dtype}")
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape} ({meaning}), got {array.shape}")
    if (low is not None and np.any(array < low)) or (high is not None and np.any(array > high)):
        raise ValueError(f"{name} must hold {meaning}; got values {np.unique(array)[:10].tolist()}")
    return array.astype(np.int64)
