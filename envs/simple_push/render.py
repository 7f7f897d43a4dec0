"""Drawing Simple Push: one copy of a `SimplePushVecEnv` as an RGB frame, in numpy alone.

A frame (uint8) is a `WORLD_PX` x `WORLD_PX` view of the plane, and below it, for the cheap-talk
variants, a strip of the last tokens sent:

* The view is centred on the origin and spans `[-radius, radius]` on both axes, with
  `radius = VIEW_MARGIN * max(1, the largest |coordinate| of any entity)` (as mpe2's renderer
  zooms out to keep everyone in view). World (x, y) is at pixel column
  `(x / radius + 1) / 2 * (WORLD_PX - 1)` and row `(1 - y / radius) / 2 * (WORLD_PX - 1)` (y up).
* The landmarks are discs in the game's own colours (`core.LANDMARK_COLOURS`: landmark 0 green,
  landmark 1 blue); the goal landmark is ringed in `GOAL_RING`.
* The aggressor (`adversary_0`) is a disc of `AGGRESSOR_COLOUR`; the defender (`agent_0`) a disc of
  the colour the game gives it (`core.GOOD_COLOURS`: the goal's, lighter). Entities are drawn at
  their size (0.05), but never smaller than `MIN_RADIUS_PX`; the agents over the landmarks.
* The token strip (`comm_tokens = K > 0`): two rows of K cells, the aggressor's above the
  defender's, token t in columns `round(t * WORLD_PX / K)` up to `round((t + 1) * WORLD_PX / K)`;
  the cell of the token each last sent is filled in its colour. Before anyone has spoken the rows
  are empty.

The renderer's `before_step` and `after_step` do nothing: everything drawn is in the env's state.
"""

from __future__ import annotations

import numpy as np

from envs.simple_push.core import ADVERSARY, AGENT_SIZE, GOOD, GOOD_COLOURS, LANDMARK_COLOURS, SimplePushVecEnv

WORLD_PX = 256
"""width and height of the view of the plane"""
VIEW_MARGIN = 1.1
"""the view's half-width over the farthest coordinate (at least 1)"""
MIN_RADIUS_PX = 5
GOAL_RING_PX = 3
"""the ring's width; it lies just outside the goal landmark's disc"""
TOKEN_ROW_PX = 8
BACKGROUND = np.array([255, 255, 255], dtype=np.uint8)
GOAL_RING = np.array([255, 190, 0], dtype=np.uint8)
AGGRESSOR_COLOUR = np.array([191, 64, 64], dtype=np.uint8)
"""mpe2's adversary colour (0.75, 0.25, 0.25)"""
TOKEN_BACKGROUND = np.array([232, 232, 232], dtype=np.uint8)


def _rgb(colour: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(colour) * 255).astype(np.uint8)


LANDMARK_RGB = _rgb(LANDMARK_COLOURS)
DEFENDER_RGB = _rgb(GOOD_COLOURS)
"""the defender's colour when the goal is landmark 0, and landmark 1"""


class SimplePushRenderer:
    """Draws copy `copy` of `env`."""

    def __init__(self, env: SimplePushVecEnv, copy: int = 0):
        self.env = env
        self.copy = copy

    def reset(self) -> None:
        pass

    def before_step(self, actions: dict[str, np.ndarray]) -> None:
        pass

    def after_step(self, rewards: dict[str, np.ndarray], infos: dict) -> None:
        pass

    def frame(self) -> np.ndarray:
        """The plane now, and the token strip: uint8 (height, WORLD_PX, 3)."""
        env, copy = self.env, self.copy
        agents, landmarks = env._agent_pos[copy], env._landmark_pos[copy]
        goal = int(np.argmin(np.abs(landmarks - env._goal_pos[copy]).sum(axis=1)))
        radius = VIEW_MARGIN * max(1.0, float(np.abs(np.concatenate([agents, landmarks])).max()))
        size_px = max(MIN_RADIUS_PX, AGENT_SIZE / radius * (WORLD_PX - 1) / 2)

        strip_px = 2 * TOKEN_ROW_PX + 3 if env.comm_tokens else 0
        image = np.empty((WORLD_PX + strip_px, WORLD_PX, 3), dtype=np.uint8)
        world = image[:WORLD_PX]
        world[:] = BACKGROUND
        rows, cols = np.mgrid[:WORLD_PX, :WORLD_PX]

        def disc(position: np.ndarray, outer_px: float, colour: np.ndarray, inner_px: float = -1.0) -> None:
            col, row = _pixel(position, radius)
            distance = np.hypot(rows - row, cols - col)
            world[(distance <= outer_px) & (distance > inner_px)] = colour

        for index in (0, 1):
            disc(landmarks[index], size_px, LANDMARK_RGB[index])
        disc(landmarks[goal], size_px + GOAL_RING_PX, GOAL_RING, inner_px=size_px)
        disc(agents[ADVERSARY], size_px, AGGRESSOR_COLOUR)
        disc(agents[GOOD], size_px, DEFENDER_RGB[goal])

        if env.comm_tokens:
            strip = image[WORLD_PX:]
            strip[:] = BACKGROUND
            k = env.comm_tokens
            edges = np.linspace(0, WORLD_PX, k + 1).round().astype(int)
            for row, agent, colour in ((1, ADVERSARY, AGGRESSOR_COLOUR),
                                       (TOKEN_ROW_PX + 2, GOOD, DEFENDER_RGB[goal])):
                band = strip[row : row + TOKEN_ROW_PX]
                band[:] = TOKEN_BACKGROUND
                token = env._token[copy, agent]
                if token < k:  # k: nothing sent yet
                    # A pixel's gap between neighbouring cells, where they are wide enough for one.
                    band[:, edges[token] : max(edges[token + 1] - 1, edges[token] + 1)] = colour
        return image


def _pixel(position: np.ndarray, radius: float) -> tuple[float, float]:
    """(column, row) of world `position` in a view of half-width `radius` (module docstring)."""
    x, y = position
    return (x / radius + 1) / 2 * (WORLD_PX - 1), (1 - y / radius) / 2 * (WORLD_PX - 1)

