"""Rendering (`render_mode="rgb_array"`): each game's frame checked against the env's state.

The expected pixels are worked out here from the documented layouts (`envs/laser_tag/render.py`,
`envs/simple_push/render.py`) and the env's state, the beam's path by walking the map here.
"""

import numpy as np
import pytest

import envs
from envs.laser_tag import DEFAULT_GRID, Grid
from envs.laser_tag import render as lt
from envs.laser_tag.core import EAST, FIRE, NORTH, SOUTH, STAND, WEST
from envs.simple_push import render as sp
from envs.simple_push.core import AGENT_SIZE, GOOD_COLOURS, LANDMARK_COLOURS

GRID = Grid.parse(DEFAULT_GRID)
STEP = {NORTH: (-1, 0), SOUTH: (1, 0), EAST: (0, 1), WEST: (0, -1)}


def centre(frame, row, col):
    return frame[row * lt.CELL_PX + lt.CELL_PX // 2, col * lt.CELL_PX + lt.CELL_PX // 2]


def laser_tag(position, orientation):
    env = envs.make("laser_tag", render_mode="rgb_array")
    env.reset(seed=0, options={"state": {"position": np.array([position]), "orientation": np.array([orientation])}})
    return env


def beam_cells(row, col, orientation):
    """The cells a beam from (row, col) crosses: ahead until the board edge or an obstacle."""
    cells, (dr, dc) = [], STEP[orientation]
    row, col = row + dr, col + dc
    while 0 <= row < GRID.rows and 0 <= col < GRID.cols and not GRID.obstacle[row * GRID.cols + col]:
        cells.append((row, col))
        row, col = row + dr, col + dc
    return cells


def test_laser_tag_frame_shows_the_board_and_both_players_with_their_facing():
    env = laser_tag([[1, 0], [5, 6]], [EAST, NORTH])
    frame = env.render()
    assert frame.dtype == np.uint8
    assert frame.shape == (GRID.rows * lt.CELL_PX + lt.STRIP_PX, GRID.cols * lt.CELL_PX, 3)
    assert env.metadata["render_modes"] == ["rgb_array"]
    for row in range(GRID.rows):
        for col in range(GRID.cols):
            expected = {(1, 0): lt.PLAYER_COLOURS[0], (5, 6): lt.PLAYER_COLOURS[1]}.get(
                (row, col), lt.OBSTACLE if GRID.obstacle[row * GRID.cols + col] else lt.FLOOR)
            assert (centre(frame, row, col) == expected).all(), (row, col)
    half = lt.CELL_PX // 2
    # player_0 faces east: the band is on its cell's right edge; player_1 faces north: the top edge.
    assert (frame[1 * lt.CELL_PX + half, 1 * lt.CELL_PX - 1] == lt.FACING).all()
    assert (frame[1 * lt.CELL_PX + half, 0] != lt.FACING).any()
    assert (frame[5 * lt.CELL_PX, 6 * lt.CELL_PX + half] == lt.FACING).all()
    assert (frame[6 * lt.CELL_PX - 1, 6 * lt.CELL_PX + half] != lt.FACING).any()
    # No tags yet: the strip is empty.
    assert (frame[GRID.rows * lt.CELL_PX:] == lt.STRIP).all()


def test_laser_tag_beam_covers_its_cells_and_the_tag_is_marked():
    env = laser_tag([[1, 0], [1, 5]], [EAST, WEST])
    _, rewards, *_ = env.step({"player_0": FIRE, "player_1": STAND})
    assert rewards == {"player_0": 1.0, "player_1": -1.0}  # the beam along row 1 tags player_1
    frame = env.render()
    state = env.vec_env.get_state()
    assert state["position"][0, 0].tolist() == [1, 0]
    respawned = tuple(state["position"][0, 1])
    cells = beam_cells(1, 0, EAST)
    assert cells == [(1, c) for c in range(1, 7)]
    for row, col in cells:
        if (row, col) != respawned:
            assert (centre(frame, row, col) == lt.BEAM[0]).all(), (row, col)
    assert (centre(frame, *respawned) == lt.PLAYER_COLOURS[1]).all()
    # The tagged player's cell is outlined, the others on the beam are not.
    assert (frame[1 * lt.CELL_PX, 5 * lt.CELL_PX + 3] == lt.TAG).all()
    assert (frame[1 * lt.CELL_PX, 4 * lt.CELL_PX + 3] != lt.TAG).any()
    # One pip for player_0's tag, at the strip's left end; none for player_1.
    strip = frame[GRID.rows * lt.CELL_PX:]
    assert (strip[lt.STRIP_PX // 2, 2] == lt.PLAYER_COLOURS[0]).all()
    assert not (strip == lt.PLAYER_COLOURS[1]).all(axis=-1).any()

    # The next step has no beam: its cells are floor again.
    env.step({"player_0": STAND, "player_1": STAND})
    frame = env.render()
    assert all((centre(frame, r, c) == lt.FLOOR).all() for r, c in cells if (r, c) != respawned)


def test_laser_tag_beam_stops_at_the_first_obstacle():
    env = laser_tag([[0, 2], [6, 6]], [SOUTH, NORTH])
    env.step({"player_0": FIRE, "player_1": FIRE})
    frame = env.render()
    assert beam_cells(0, 2, SOUTH) == [(1, 2)]  # (2, 2) is an obstacle
    assert (centre(frame, 1, 2) == lt.BEAM[0]).all()
    assert (centre(frame, 5, 2) == lt.FLOOR).all()
    # player_1's beam runs up column 6 to the edge, a stripe down the column's middle.
    for row, col in beam_cells(6, 6, NORTH):
        assert (centre(frame, row, col) == lt.BEAM[1]).all()
        assert (frame[row * lt.CELL_PX + 2, col * lt.CELL_PX + 2] == lt.FLOOR).all()


def to_pixel(position, radius):
    x, y = position
    return (int(round((1 - y / radius) / 2 * (sp.WORLD_PX - 1))),
            int(round((x / radius + 1) / 2 * (sp.WORLD_PX - 1))))


def simple_push(name="simple_push_comm10", goal=1, adversary=(-0.5, 0.5), agent=(0.5, -0.5),
                landmarks=((-0.6, -0.6), (0.6, 0.6))):
    env = envs.make(name, render_mode="rgb_array")
    env.reset(options={"state": {"goal": np.array([goal]), "adversary_pos": np.array([adversary]),
                                 "agent_pos": np.array([agent]), "landmark_pos": np.array([landmarks])}})
    return env


@pytest.mark.parametrize("goal", [0, 1])
def test_simple_push_frame_shows_the_landmarks_the_goal_and_the_agents(goal):
    env = simple_push(goal=goal)
    frame = env.render()
    assert frame.shape == (sp.WORLD_PX + 2 * sp.TOKEN_ROW_PX + 3, sp.WORLD_PX, 3)
    radius = 1.1  # every coordinate within [-1, 1]
    landmark_rgb = np.round(LANDMARK_COLOURS * 255).astype(np.uint8)
    world = env.vec_env
    for index in (0, 1):
        row, col = to_pixel(world._landmark_pos[0, index], radius)
        assert (frame[row, col] == landmark_rgb[index]).all()
        # The ring lies just outside the disc: around the goal only.
        size = max(sp.MIN_RADIUS_PX, AGENT_SIZE / radius * (sp.WORLD_PX - 1) / 2)
        ring = frame[row, col + int(size) + 2]
        assert (ring == sp.GOAL_RING).all() == (index == goal), index
    row, col = to_pixel(world._agent_pos[0, 0], radius)
    assert (frame[row, col] == sp.AGGRESSOR_COLOUR).all()
    row, col = to_pixel(world._agent_pos[0, 1], radius)
    assert (frame[row, col] == np.round(GOOD_COLOURS[goal] * 255).astype(np.uint8)).all()
    # Nobody has spoken: both token rows are empty.
    strip = frame[sp.WORLD_PX:]
    assert not ((strip != sp.TOKEN_BACKGROUND) & (strip != sp.BACKGROUND)).any()


def test_simple_push_agents_are_drawn_where_they_move_and_the_view_zooms_out():
    env = simple_push(name="simple_push", adversary=(-0.9, 0.0), agent=(0.9, 0.0))
    frame = env.render()
    assert frame.shape == (sp.WORLD_PX, sp.WORLD_PX, 3)  # no channel, no strip
    for _ in range(12):  # both push outward until the view must zoom out
        env.step({"adversary_0": 1, "agent_0": 2})
    world = env.vec_env
    positions = np.concatenate([world._agent_pos[0], world._landmark_pos[0]])
    radius = 1.1 * np.abs(positions).max()
    assert radius > 1.1 * 1.2
    frame = env.render()
    row, col = to_pixel(world._agent_pos[0, 0], radius)
    assert (frame[row, col] == sp.AGGRESSOR_COLOUR).all()
    row, col = to_pixel(world._agent_pos[0, 1], radius)
    assert (frame[row, col] == np.round(GOOD_COLOURS[1] * 255).astype(np.uint8)).all()


def test_simple_push_token_strip_shows_the_last_tokens():
    env = simple_push()
    env.step({"adversary_0": np.array([0, 3]), "agent_0": np.array([0, 7])})
    frame = env.render()
    strip = frame[sp.WORLD_PX:]
    cell = sp.WORLD_PX / 10
    adversary_row, agent_row = 1 + sp.TOKEN_ROW_PX // 2, sp.TOKEN_ROW_PX + 2 + sp.TOKEN_ROW_PX // 2
    defender = np.round(GOOD_COLOURS[1] * 255).astype(np.uint8)
    for token in range(10):
        middle = int((token + 0.5) * cell)
        assert (strip[adversary_row, middle] == sp.AGGRESSOR_COLOUR).all() == (token == 3), token
        assert (strip[agent_row, middle] == defender).all() == (token == 7), token


def test_render_modes_and_the_end_of_an_episode():
    assert envs.make("laser_tag").render() is None  # no render mode: nothing drawn
    with pytest.raises(ValueError, match="opens no window"):
        envs.make("laser_tag", render_mode="human")
    env = envs.make("simple_push", render_mode="rgb_array", max_cycles=2)
    env.reset(seed=0)
    env.step({"adversary_0": 0, "agent_0": 0})
    env.render()
    env.step({"adversary_0": 0, "agent_0": 0})
    assert env.agents == []
    with pytest.raises(RuntimeError, match="call reset"):
        env.render()
    env.reset()
    assert env.render().shape == (sp.WORLD_PX, sp.WORLD_PX, 3)
