"""Drawing Laser Tag: one copy of a `LaserTagVecEnv` as an RGB frame, in numpy alone.

A frame (uint8, `(rows * CELL_PX + STRIP_PX, cols * CELL_PX, 3)`) shows the board, one cell of
`CELL_PX` pixels per grid cell (`row * CELL_PX`, `col * CELL_PX` its top left corner):

* floor `FLOOR`, obstacles `OBSTACLE`;
* each player a square of its colour (`PLAYER_COLOURS`), with a dark band (`FACING`) on the side
  it faces; the pixel at a player's cell centre is its colour;
* the beam of a player who fired in the step just played: a stripe of its colour's `BEAM` through
  the centre of every cell it crossed (the cells `core` tags on, up to the board edge or the first
  obstacle);
* a tag: the cell where the tagged player was hit, outlined in `TAG` (it has respawned elsewhere);
* below the board, a strip with one pip per tag each player made this episode (player_0 from
  the left, player_1 from the right, in their colours).

The beams and tags are those of the last step, so the renderer is told about every step
(`before_step`, then `after_step`); the board is read from the env's state when a frame is drawn.
The beam's path and a move's target are read from the game's own tables (`core`'s `_beam_hits`,
`_next_state`), so that what is drawn is what the rules did, never a second version of them.
"""

from __future__ import annotations

import numpy as np

from envs.laser_tag.core import FIRE, LaserTagVecEnv

CELL_PX = 24
"""pixels per side of one grid cell"""
STRIP_PX = 8
"""height of the tag strip below the board"""
FLOOR = np.array([236, 236, 236], dtype=np.uint8)
OBSTACLE = np.array([64, 64, 72], dtype=np.uint8)
PLAYER_COLOURS = np.array([[214, 39, 40], [31, 119, 180]], dtype=np.uint8)
"""player_0 red, player_1 blue"""
FACING = np.array([20, 20, 20], dtype=np.uint8)
BEAM = np.array([[255, 160, 160], [150, 200, 255]], dtype=np.uint8)
"""the beam of player_0 and of player_1: a light tint of its colour"""
TAG = np.array([255, 200, 0], dtype=np.uint8)
STRIP = np.array([250, 250, 250], dtype=np.uint8)
_PIP_PX = 5

# Where the facing band sits in a cell, per orientation (NORTH, SOUTH, EAST, WEST): (rows, cols).
_BAND = CELL_PX // 5
_MIDDLE = slice(CELL_PX // 3, CELL_PX - CELL_PX // 3)
_FACING_BAND = (
    (slice(0, _BAND), _MIDDLE),
    (slice(CELL_PX - _BAND, CELL_PX), _MIDDLE),
    (_MIDDLE, slice(CELL_PX - _BAND, CELL_PX)),
    (_MIDDLE, slice(0, _BAND)),
)
_STRIPE = slice(CELL_PX // 2 - CELL_PX // 8, CELL_PX // 2 + CELL_PX // 8)
_OUTLINE_PX = 2


class LaserTagRenderer:
    """Draws copy `copy` of `env`; `reset`, `before_step` and `after_step` follow the episode."""

    def __init__(self, env: LaserTagVecEnv, copy: int = 0):
        self.env = env
        self.copy = copy
        self.reset()

    def reset(self) -> None:
        """A new episode: no beam, no tag, no tags counted."""
        self.tags = [0, 0]
        self.beams: list[tuple[int, np.ndarray]] = []
        """(player, cells) of each beam fired in the last step"""
        self.tagged_cell: int | None = None
        self._before: np.ndarray | None = None
        self._actions: np.ndarray | None = None
        self._last_reward = np.zeros(2)

    def before_step(self, actions: dict[str, np.ndarray]) -> None:
        """Note the state and the actions of the step about to be played."""
        self._before = self.env._state[self.copy].copy()
        self._actions = np.array([actions[agent][self.copy] for agent in self.env.possible_agents])

    def after_step(self, rewards: dict[str, np.ndarray], infos: dict) -> None:
        """Work out the step's beams and tag from its rewards and chance outcomes."""
        env, copy = self.env, self.copy
        reward = np.array([rewards[agent][copy] for agent in env.possible_agents], dtype=np.float64)
        # The tagger is the one whose own reward of the step is +1 (either zero_sum setting).
        step_reward = reward - self._last_reward if env.reward_mode == "cumulative" else reward
        self._last_reward = reward
        tagger = int(np.argmax(step_reward)) if step_reward.max() > 0 else None
        first = int(infos["chance"]["initiative"][copy])
        before, actions = self._before, self._actions
        n_cells = env.grid.num_cells

        self.beams = []
        for player in (0, 1):
            # A player tagged by the one who moved first does not get to fire.
            skipped = tagger is not None and tagger != player and first == tagger
            if actions[player] == FIRE and not skipped:
                self.beams.append((player, np.flatnonzero(env._beam_hits[before[player], :n_cells])))
        self.tagged_cell = None
        if tagger is not None:
            tagger_cell, tagged = before[tagger] >> 2, 1 - tagger
            hit_state = before[tagged]
            if first == tagged:  # it moved before it was hit: hit where its move took it
                target = env._next_state[hit_state, actions[tagged]]
                hit_state = hit_state if target >> 2 == tagger_cell else target
            self.tagged_cell = int(hit_state >> 2)
            self.tags[tagger] += 1

    def frame(self) -> np.ndarray:
        """The board now, with the last step's beams and tag: uint8 (height, width, 3)."""
        env = self.env
        rows, cols = env.grid.rows, env.grid.cols
        image = np.empty((rows * CELL_PX + STRIP_PX, cols * CELL_PX, 3), dtype=np.uint8)
        board = image[: rows * CELL_PX]
        board[:] = FLOOR
        for cell in np.flatnonzero(env.grid.obstacle):
            _cell(board, cell, cols)[:] = OBSTACLE
        for player, cells in self.beams:
            for cell in cells:
                pixels = _cell(board, cell, cols)
                direction = self._before[player] & 3
                # NORTH/SOUTH beams run down a column, EAST/WEST ones along a row.
                if direction in (0, 1):
                    pixels[:, _STRIPE] = BEAM[player]
                else:
                    pixels[_STRIPE, :] = BEAM[player]
        if self.tagged_cell is not None:
            pixels = _cell(board, self.tagged_cell, cols)
            for edge in (np.s_[:_OUTLINE_PX, :], np.s_[-_OUTLINE_PX:, :], np.s_[:, :_OUTLINE_PX],
                         np.s_[:, -_OUTLINE_PX:]):
                pixels[edge] = TAG
        state = env._state[self.copy]
        for player in (0, 1):
            cell, orientation = state[player] >> 2, state[player] & 3
            if cell == env.grid.num_cells:  # absent: tagged on the episode's last step
                continue
            pixels = _cell(board, cell, cols)
            inset = CELL_PX // 8
            pixels[inset:-inset, inset:-inset] = PLAYER_COLOURS[player]
            pixels[_FACING_BAND[orientation]] = FACING
        strip = image[rows * CELL_PX:]
        strip[:] = STRIP
        width = strip.shape[1]
        for player in (0, 1):
            for k in range(min(self.tags[player], width // (2 * (_PIP_PX + 1)))):
                left = k * (_PIP_PX + 1) + 1
                columns = slice(left, left + _PIP_PX) if player == 0 else slice(width - left - _PIP_PX, width - left)
                strip[1:-1, columns] = PLAYER_COLOURS[player]
        return image


def _cell(board: np.ndarray, cell: int, cols: int) -> np.ndarray:
    """The pixels of grid cell `cell` (a view)."""
    row, col = divmod(int(cell), cols)
    return board[row * CELL_PX : (row + 1) * CELL_PX, col * CELL_PX : (col + 1) * CELL_PX]
