"""Laser Tag against OpenSpiel: differential runs against pyspiel with the same actions and chance
outcomes, one test per rule on a constructed state, and the errors for bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.laser_tag import DEFAULT_GRID, Grid, LaserTagVecEnv
import envs.laser_tag.core as core
from envs.laser_tag.core import (EAST, FIRE, FORWARD_TURN_LEFT, FORWARD_TURN_RIGHT, MOVE_FORWARD, NORTH, SOUTH,
                                 MAX_GRID_CELLS, STAND, STEP_LEFT, TURN_LEFT, WEST)

AGENTS = ("player_0", "player_1")
# 4x9, four spawn points, obstacles inside the board and on its edge.
WIDE_GRID = "S..*....S\n.*....*..\n...S*....\n*.......S"
# 2 spawn points only: a respawn has 1 or 2 choices depending on where the tagger stands.
SMALL_GRID = "S.*\n..S\n.*.\n"
SMALL_WINDOW = {"obs_front": 3, "obs_back": 1, "obs_side": 2}
DEFAULT_WINDOW = {"obs_front": 17, "obs_back": 2, "obs_side": 10}


# --- differential tests against pyspiel ------------------------------------------------------------

@pytest.fixture(scope="module")
def pyspiel():
    """OpenSpiel, the reference; only the differential tests need it."""
    return pytest.importorskip("pyspiel")


def without_tables(monkeypatch) -> None:
    """Both byte caps at 0: an env built while this holds builds neither lookup table (`_move_table`,
    `_pair_view`) and steps with the code those tables replace (the general `_moves` and `_draw_views`)."""
    monkeypatch.setattr(core, "_MOVE_TABLE_MAX_BYTES", 0)
    monkeypatch.setattr(core, "_PAIR_VIEW_MAX_BYTES", 0)


def assert_tables(env: LaserTagVecEnv, built: bool) -> None:
    """The move table is built in both observation modes while it fits; the pair-view table only for the full map."""
    assert (env._move_table is not None) == built
    assert (env._pair_view is not None) == (built and env.fully_obs)


@pytest.fixture(params=[True, False], ids=["tables", "no_tables"])
def tables(request, monkeypatch) -> bool:
    """Runs a test with the lookup tables (the default) and once more without them (both byte caps at 0)."""
    if not request.param:
        without_tables(monkeypatch)
    return request.param


class Mirror:
    """One pyspiel state per copy of our env, driven with the same actions and chance outcomes."""

    def __init__(self, game, spawn: np.ndarray):
        self.game = game
        self.states = [None] * len(spawn)
        for i, pair in enumerate(spawn):
            self.restart(i, pair)

    def restart(self, i: int, spawn_pair) -> None:
        state = self.game.new_initial_state()
        state.apply_action(2 + int(spawn_pair[1]))  # OpenSpiel spawns player 1 first
        state.apply_action(2 + int(spawn_pair[0]))
        self.states[i] = state

    def observations(self, player: int, rows=None) -> np.ndarray:
        rows = range(len(self.states)) if rows is None else rows
        return np.array([self.states[i].observation_tensor(player) for i in rows], dtype=np.float32)


def sample_chance(state, rng) -> int:
    outcomes = [action for action, _ in state.chance_outcomes()]
    return outcomes[rng.integers(len(outcomes))]


def assert_same_obs(ours: dict, mirror: Mirror, rows=None, context="") -> None:
    for player, agent in enumerate(AGENTS):
        expected = mirror.observations(player, rows)
        got = ours[agent] if rows is None else ours[agent][rows]
        bad = np.flatnonzero((got != expected).any(axis=1))
        assert bad.size == 0, f"{context}: observation of {agent} differs in copies {bad.tolist()}"


def run_against_pyspiel(pyspiel, n_copies, n_steps, seed, *, grid=DEFAULT_GRID, horizon=50, zero_sum=True,
                        reward_mode="step", fully_obs=True, window=DEFAULT_WINDOW, fire_p=0.2, tables=None):
    """Step our env and `n_copies` pyspiel states in lockstep and compare everything after each step;
    return the number of tags, and of tags on the last step of an episode.

    Even steps sample the chance outcomes in pyspiel and force them on our env; odd steps let our env
    sample (initiative partly forced) and replay what it reports in pyspiel. `tables` (the `tables`
    fixture) checks that the env did, or did not, build its lookup tables.
    """
    options = dict(grid=grid, horizon=horizon, zero_sum=zero_sum, fully_obs=fully_obs)
    if not fully_obs:
        options.update(window)
    game = pyspiel.load_game("laser_tag", options)
    env = LaserTagVecEnv(n_copies, seed=seed, reward_mode=reward_mode, **options)
    if tables is not None:
        assert_tables(env, tables)
    rng = np.random.default_rng(seed)
    n_spawn = env.grid.spawn_cells.size
    # Alternate forced and sampled initial spawn points.
    if seed % 2:
        spawn = np.array([rng.choice(n_spawn, 2, replace=False) for _ in range(n_copies)])
        obs, infos = env.reset(options={"spawn": spawn})
    else:
        obs, infos = env.reset()
        spawn = infos["chance"]["spawn"]
    np.testing.assert_array_equal(infos["chance"]["spawn"], spawn)
    mirror = Mirror(game, spawn)
    assert_same_obs(obs, mirror, context="reset")
    # Fire more often than uniform, so that tags (and respawns) are frequent.
    action_p = np.full(10, (1 - fire_p) / 9)
    action_p[FIRE] = fire_p
    tags = final_tags = 0
    for step in range(n_steps):
        actions = rng.choice(10, size=(n_copies, 2), p=action_p)
        for i, state in enumerate(mirror.states):
            state.apply_actions(actions[i].tolist())
        joint = {agent: actions[:, p] for p, agent in enumerate(AGENTS)}
        if step % 2 == 0:
            initiative = np.empty(n_copies, dtype=np.int64)
            respawn = rng.integers(-1, n_spawn, n_copies)  # ignored where nobody respawns
            respawned = np.zeros(n_copies, dtype=bool)
            for i, state in enumerate(mirror.states):
                initiative[i] = sample_chance(state, rng)
                state.apply_action(int(initiative[i]))
                if state.is_chance_node():
                    respawn[i] = sample_chance(state, rng) - 2
                    respawned[i] = True
                    state.apply_action(int(respawn[i]) + 2)
            obs, rewards, terminations, truncations, infos = env.step(
                joint, chance={"initiative": initiative, "respawn": respawn})
            np.testing.assert_array_equal(infos["chance"]["initiative"], initiative)
            np.testing.assert_array_equal(infos["chance"]["respawn"], np.where(respawned, respawn, -1))
        else:
            obs, rewards, terminations, truncations, infos = env.step(
                joint, chance={"initiative": rng.integers(-1, 2, n_copies)})
            for i, state in enumerate(mirror.states):
                state.apply_action(int(infos["chance"]["initiative"][i]))
                reported = int(infos["chance"]["respawn"][i])
                if state.is_chance_node():
                    assert reported + 2 in [a for a, _ in state.chance_outcomes()], f"step {step} copy {i}"
                    state.apply_action(reported + 2)
                else:
                    assert reported == -1, f"step {step} copy {i}: respawn reported without a chance node"

        context = f"step {step}"
        for player, agent in enumerate(AGENTS):
            expected = [s.rewards()[player] if reward_mode == "step" else s.returns()[player] for s in mirror.states]
            np.testing.assert_array_equal(rewards[agent], np.array(expected, dtype=np.float32), err_msg=context)
            np.testing.assert_array_equal(terminations[agent], False)
            np.testing.assert_array_equal(truncations[agent], [s.is_terminal() for s in mirror.states],
                                          err_msg=context)
        tagged = np.array([any(s.rewards()) for s in mirror.states])
        tags += tagged.sum()
        done = np.flatnonzero(infos["done"])
        final_tags += tagged[done].sum()
        if done.size:
            assert_same_obs(infos["final_observation"], mirror, done, context=f"{context} (final)")
            for i in done:
                mirror.restart(i, infos["reset"]["chance"]["spawn"][i])
        assert_same_obs(obs, mirror, context=context)
    return tags, final_tags


@pytest.mark.parametrize("zero_sum", [True, False])
@pytest.mark.parametrize("reward_mode", ["step", "cumulative"])
def test_full_map_matches_pyspiel(pyspiel, zero_sum, reward_mode):
    tags, _ = run_against_pyspiel(pyspiel, 16, 400, seed=1 + zero_sum + 2 * (reward_mode == "step"),
                                  zero_sum=zero_sum, reward_mode=reward_mode)
    assert tags > 50


@pytest.mark.parametrize("zero_sum", [True, False])
def test_window_matches_pyspiel(pyspiel, zero_sum):
    tags, _ = run_against_pyspiel(pyspiel, 16, 250, seed=5 + zero_sum, zero_sum=zero_sum, fully_obs=False)
    assert tags > 30


@pytest.mark.parametrize("grid", [WIDE_GRID, SMALL_GRID])
@pytest.mark.parametrize("fully_obs", [True, False])
def test_custom_grids_match_pyspiel(pyspiel, grid, fully_obs, tables):
    tags, _ = run_against_pyspiel(pyspiel, 16, 200, seed=7 + fully_obs, grid=grid, horizon=30, fully_obs=fully_obs,
                                  window=SMALL_WINDOW, reward_mode="cumulative" if fully_obs else "step",
                                  tables=tables)
    assert tags > 10


@pytest.mark.parametrize("fully_obs", [True, False])
def test_tags_on_the_last_step_match_pyspiel(pyspiel, fully_obs, tables):
    """Two-step episodes with many shots: the tagged player stays absent at the end, in both views."""
    _, final_tags = run_against_pyspiel(pyspiel, 256, 6, seed=11, horizon=2, fully_obs=fully_obs, fire_p=0.6,
                                        tables=tables)
    assert final_tags > 20


def test_default_horizon_matches_pyspiel(pyspiel):
    run_against_pyspiel(pyspiel, 2, 1001, seed=9, horizon=1000)


# --- the lookup tables against the code they replace ----------------------------------------------

def record_run(env: LaserTagVecEnv, n_steps: int, seed: int, fire_p: float = 0.3) -> list:
    """Everything `env` returns over `n_steps` steps from a seeded reset, with seeded actions and
    initiative partly forced (-1 = sampled by the env); respawns are always sampled by the env."""
    rng = np.random.default_rng(seed)
    n = env.num_envs
    action_p = np.full(10, (1 - fire_p) / 9)
    action_p[FIRE] = fire_p
    obs, infos = env.reset(seed=seed)
    run = [("reset", obs, infos["chance"]["spawn"])]
    for _ in range(n_steps):
        actions = rng.choice(10, size=(n, 2), p=action_p)
        obs, rewards, terminations, truncations, infos = env.step(
            {agent: actions[:, p] for p, agent in enumerate(AGENTS)},
            chance={"initiative": rng.integers(-1, 2, n)})
        done = infos["done"]
        run.append((obs, rewards, terminations, truncations, done, infos["chance"],
                    {a: o[done] for a, o in infos["final_observation"].items()},
                    infos["reset"]["chance"]["spawn"][done] if done.any() else None))
    return run


@pytest.mark.parametrize(("grid", "fully_obs"), [
    (DEFAULT_GRID, True), (DEFAULT_GRID, False), (WIDE_GRID, True), (WIDE_GRID, False)])
def test_without_tables_steps_match_the_tables(monkeypatch, grid, fully_obs):
    """Both byte caps at 0, so neither lookup table is built: the same seed and actions give the same
    observations (both players, final ones included), rewards, terminations, truncations and chance
    outcomes as with the tables, over episodes that end with and without a tag on their last step."""
    options = dict(grid=grid, horizon=20, fully_obs=fully_obs, **(SMALL_WINDOW if grid != DEFAULT_GRID else {}))
    runs = []
    for built in (True, False):
        with monkeypatch.context() as patch:
            if not built:
                without_tables(patch)
            env = LaserTagVecEnv(16, seed=0, **options)
        assert_tables(env, built)
        runs.append(record_run(env, 300, seed=4))
    with_tables, without = runs
    for step, (expected, got) in enumerate(zip(with_tables, without)):
        for part, (a, b) in enumerate(zip(expected, got)):
            if isinstance(a, dict):
                assert a.keys() == b.keys()
                for key in a:
                    np.testing.assert_array_equal(b[key], a[key], err_msg=f"step {step}, part {part}, {key}")
            elif not isinstance(a, str):
                np.testing.assert_array_equal(b, a, err_msg=f"step {step}, part {part}")
    # The runs exercised tags, respawns, resets and tags on an episode's last step (an absent player).
    rewards = np.array([r[1]["player_0"] for r in with_tables[1:]])
    truncated = np.array([r[3]["player_0"] for r in with_tables[1:]])
    assert (rewards != 0).sum() > 50 and truncated.sum() == 16 * 15
    assert ((rewards != 0) & truncated).sum() > 0


# --- the rules, one by one, on constructed states --------------------------------------------------

def start(positions, orientations, **options) -> LaserTagVecEnv:
    """An env with one copy per entry of `positions` ((row, col) of player 0, of player 1)."""
    env = LaserTagVecEnv(len(positions), seed=0, **options)
    env.reset(options={"state": {"position": np.array(positions), "orientation": np.array(orientations)}})
    return env


def step(env, action_0, action_1, initiative, respawn=-1):
    n = env.num_envs
    actions = {"player_0": np.broadcast_to(action_0, n), "player_1": np.broadcast_to(action_1, n)}
    chance = {"initiative": np.broadcast_to(initiative, n), "respawn": np.broadcast_to(respawn, n)}
    return env.step(actions, chance=chance)


def positions(env) -> list:
    return env.get_state()["position"].tolist()


def test_beam_tags_through_empty_cells_to_the_board_edge():
    # Column 3 of the default map is free from row 0 to row 6; spawn point 3 is (6, 6).
    env = start([[(0, 3), (6, 3)]], [[SOUTH, NORTH]])
    _, rewards, _, _, infos = step(env, FIRE, STAND, initiative=0, respawn=3)
    assert rewards["player_0"].tolist() == [1.0] and rewards["player_1"].tolist() == [-1.0]
    assert infos["chance"]["respawn"].tolist() == [3]
    assert positions(env) == [[[0, 3], [6, 6]]]


def test_beam_is_blocked_by_an_obstacle():
    # (2, 2) is an obstacle between (1, 2) and (5, 2).
    env = start([[(1, 2), (5, 2)]], [[SOUTH, NORTH]])
    _, rewards, _, _, infos = step(env, FIRE, STAND, initiative=0)
    assert rewards["player_0"].tolist() == [0.0] and infos["chance"]["respawn"].tolist() == [-1]
    assert positions(env) == [[[1, 2], [5, 2]]]


def test_initiative_decides_who_enters_a_contested_cell():
    env = start([[(1, 0), (1, 2)]] * 2, [[EAST, WEST]] * 2)
    step(env, MOVE_FORWARD, MOVE_FORWARD, initiative=np.array([0, 1]))
    assert positions(env) == [[[1, 1], [1, 2]], [[1, 0], [1, 1]]]


def test_second_mover_acts_on_the_updated_board():
    # Player 0 walks on from (1, 1) to (1, 2); player 1 follows into (1, 1) only if player 0 went first.
    env = start([[(1, 1), (1, 0)]] * 2, [[EAST, EAST]] * 2)
    step(env, MOVE_FORWARD, MOVE_FORWARD, initiative=np.array([0, 1]))
    assert positions(env) == [[[1, 2], [1, 1]], [[1, 2], [1, 0]]]
    # Player 0 steps out of player 1's beam: a miss if player 0 moves first, a tag otherwise.
    env = start([[(0, 3), (5, 3)]] * 2, [[SOUTH, NORTH]] * 2)
    _, rewards, _, _, _ = step(env, STEP_LEFT, FIRE, initiative=np.array([0, 1]), respawn=0)
    assert rewards["player_1"].tolist() == [0.0, 1.0]


def test_a_tag_skips_the_second_movers_action():
    # Facing each other, both fire: only the first mover tags. The tagged one's turn is skipped too.
    env = start([[(0, 3), (6, 3)]] * 2, [[SOUTH, NORTH]] * 2)
    _, rewards, _, _, _ = step(env, FIRE, FIRE, initiative=np.array([0, 1]), respawn=np.array([1, 0]))
    assert rewards["player_0"].tolist() == [1.0, -1.0] and rewards["player_1"].tolist() == [-1.0, 1.0]
    env = start([[(0, 3), (6, 3)]], [[SOUTH, NORTH]])
    step(env, FIRE, TURN_LEFT, initiative=0, respawn=2)
    assert positions(env) == [[[0, 3], [6, 0]]] and env.get_state()["orientation"].tolist() == [[SOUTH, NORTH]]


@pytest.mark.parametrize(("action", "turned"), [(FORWARD_TURN_LEFT, EAST), (FORWARD_TURN_RIGHT, WEST)])
def test_forward_turn_turns_only_if_the_move_succeeds(action, turned):
    # Player 0's move forward: off the board; into the obstacle (3, 1); into player 1; free, to (2, 0).
    env = start([[(0, 0), (6, 6)], [(4, 1), (6, 6)], [(0, 0), (1, 0)], [(1, 0), (6, 6)]],
                [[NORTH, SOUTH], [NORTH, SOUTH], [SOUTH, SOUTH], [SOUTH, SOUTH]])
    step(env, action, STAND, initiative=0)
    assert [p[0] for p in positions(env)] == [[0, 0], [4, 1], [0, 0], [2, 0]]
    assert env.get_state()["orientation"][:, 0].tolist() == [NORTH, NORTH, SOUTH, turned]


def test_respawn_excludes_the_taggers_spawn_point_and_keeps_orientation():
    # Player 0 stands on spawn point 1 (0, 6) and tags player 1 (facing west) below it.
    n = 600
    env = start([[(0, 6), (5, 6)]] * n, [[SOUTH, WEST]] * n)
    _, _, _, _, infos = env.step({"player_0": np.full(n, FIRE), "player_1": np.full(n, STAND)},
                                 chance={"initiative": np.zeros(n, dtype=int)})
    respawn = infos["chance"]["respawn"]
    assert set(respawn.tolist()) == {0, 2, 3}
    assert np.bincount(respawn, minlength=4)[[0, 2, 3]].min() > 150
    spawn_points = np.array(env.spawn_points)
    np.testing.assert_array_equal(env.get_state()["position"][:, 1], spawn_points[respawn])
    assert (env.get_state()["orientation"][:, 1] == WEST).all()
    # A tagger off the spawn points leaves all of them free.
    env = start([[(1, 6), (5, 6)]] * n, [[SOUTH, WEST]] * n)
    _, _, _, _, infos = env.step({"player_0": np.full(n, FIRE), "player_1": np.full(n, STAND)},
                                 chance={"initiative": np.zeros(n, dtype=int)})
    assert set(infos["chance"]["respawn"].tolist()) == {0, 1, 2, 3}


def test_forcing_a_respawn_onto_the_tagger_is_an_error_and_changes_nothing():
    # Player 1 turns first, then player 0 (on spawn point 1) tags it: spawn point 1 is not free.
    env = start([[(0, 6), (5, 6)]], [[SOUTH, WEST]], horizon=2)
    with pytest.raises(ValueError, match="occupied by the tagger"):
        step(env, FIRE, TURN_LEFT, initiative=1, respawn=1)
    assert positions(env) == [[[0, 6], [5, 6]]] and env.get_state()["orientation"].tolist() == [[SOUTH, WEST]]
    _, _, _, truncations, _ = step(env, STAND, STAND, initiative=0)
    assert truncations["player_0"].tolist() == [False]  # the failed step did not count


@pytest.mark.parametrize("fully_obs", [True, False])
def test_tag_on_the_last_step_leaves_the_tagged_player_absent(fully_obs):
    env = start([[(0, 3), (6, 3)], [(0, 0), (6, 6)]], [[SOUTH, NORTH]] * 2, horizon=1, fully_obs=fully_obs)
    obs, rewards, terminations, truncations, infos = step(env, FIRE, STAND, initiative=0, respawn=1)
    assert truncations["player_0"].tolist() == [True, True] and not terminations["player_0"].any()
    assert rewards["player_0"].tolist() == [1.0, 0.0]
    assert infos["chance"]["respawn"].tolist() == [-1, -1]
    plane = env.observation_space("player_0").shape[0] // 4
    final = infos["final_observation"]["player_0"].reshape(2, 4, plane)
    assert final[0, 1].sum() == 0 and final[0, 0].sum() == 1  # player 1 is gone, player 0 is there
    assert final[1, 1].sum() == 1
    # The copies were reset: both players are back on distinct spawn points, facing south.
    state = env.get_state()
    assert (state["orientation"] == SOUTH).all()
    assert all(tuple(p) in env.spawn_points for p in state["position"].reshape(-1, 2).tolist())
    assert obs["player_0"].reshape(2, 4, plane)[:, :2].sum() == 4
    np.testing.assert_array_equal(infos["episode_length"], [1, 1])


def test_explicit_spawn_and_reported_spawn():
    env = LaserTagVecEnv(3, seed=0)
    spawn = np.array([[0, 1], [3, 2], [1, 0]])
    _, infos = env.reset(options={"spawn": spawn})
    np.testing.assert_array_equal(infos["chance"]["spawn"], spawn)
    np.testing.assert_array_equal(env.get_state()["position"], np.array(env.spawn_points)[spawn])
    _, infos = env.reset(seed=1)
    spawn = infos["chance"]["spawn"]
    assert (spawn[:, 0] != spawn[:, 1]).all() and ((spawn >= 0) & (spawn < 4)).all()
    assert env.spawn_points == [(0, 0), (0, 6), (6, 0), (6, 6)]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_swapping_the_players_swaps_everything(seed):
    """The game is symmetric: swapped seats, actions and initiative give swapped results."""
    rng = np.random.default_rng(seed)
    grid = Grid.parse(DEFAULT_GRID)
    free = np.flatnonzero(~grid.obstacle)
    n = 8
    cells = np.array([rng.choice(free, 2, replace=False) for _ in range(n)])
    position = np.stack(np.divmod(cells, grid.cols), axis=-1)
    orientation = rng.integers(0, 4, (n, 2))
    actions = rng.integers(0, 10, (n, 2))
    initiative = rng.integers(0, 2, n)
    results = []
    for order, first in (([0, 1], initiative), ([1, 0], 1 - initiative)):
        # The same seed in both orders: both draw the same respawn points.
        env = LaserTagVecEnv(n, seed=seed)
        env.reset(options={"state": {"position": position[:, order], "orientation": orientation[:, order]}})
        obs, rewards, *_ = env.step({"player_0": actions[:, order[0]], "player_1": actions[:, order[1]]},
                                    chance={"initiative": first})
        results.append((env.get_state(), obs, rewards))
    (state, obs, rewards), (swapped_state, swapped_obs, swapped_rewards) = results
    np.testing.assert_array_equal(state["position"], swapped_state["position"][:, [1, 0]])
    np.testing.assert_array_equal(state["orientation"], swapped_state["orientation"][:, [1, 0]])
    np.testing.assert_array_equal(rewards["player_0"], swapped_rewards["player_1"])
    planes = obs["player_0"].reshape(n, 4, -1)
    np.testing.assert_array_equal(planes, swapped_obs["player_1"].reshape(n, 4, -1)[:, [1, 0, 2, 3]])
    # Every cell is in exactly one plane, and each player in one cell.
    assert (planes.sum(axis=1) == 1).all() and (planes[:, :2].sum(axis=2) == 1).all()


# --- bad input -------------------------------------------------------------------------------------

@pytest.mark.parametrize(("grid", "message"), [
    ("", "empty"),
    ("S.x\nS..", r"unknown character 'x' at row 0, column 2"),
    ("S..\n..\n..S", r"same length.*\[3, 2, 3\]"),
    ("S..\n...", "at least 2 spawn points"),
    ("*..\n...", "at least 2 spawn points"),
])
def test_bad_grids_are_explained(grid, message):
    with pytest.raises(ValueError, match=message):
        LaserTagVecEnv(1, grid=grid)


def test_a_map_larger_than_the_limit_is_refused_before_anything_is_built():
    square = "\n".join(["S" + "." * 30 + "S"] + ["." * 32] * 31)  # 32 x 32, the largest
    assert LaserTagVecEnv(1, grid=square).grid.num_cells == MAX_GRID_CELLS
    with pytest.raises(ValueError, match="grid has 33 x 32 cells; a map has at most 1024"):
        LaserTagVecEnv(1, grid=square + "\n" + "." * 32)
    huge = "\n".join(["S" + "." * 148 + "S"] + ["." * 150] * 149)  # 150 x 150, 22 KB
    with pytest.raises(ValueError, match="grid is 22,649 characters long; a map has at most 1024 cells"):
        LaserTagVecEnv(1, grid=huge)


def test_bad_options_are_explained():
    with pytest.raises(TypeError, match="grid must be a string"):
        LaserTagVecEnv(1, grid=["S.S"])
    with pytest.raises(ValueError, match=r"reward_mode must be one of \['step', 'cumulative'\].*'foo'"):
        LaserTagVecEnv(1, reward_mode="foo")
    with pytest.raises(ValueError, match="horizon must be from 1 to 100,000"):
        LaserTagVecEnv(1, horizon=0)
    with pytest.raises(ValueError, match="horizon must be from 1 to 100,000, got 100001"):
        LaserTagVecEnv(1, horizon=100_001)
    with pytest.raises(TypeError, match="horizon must be an integer"):
        LaserTagVecEnv(1, horizon=1.5)
    with pytest.raises(ValueError, match="obs_side must be from 0 to 64"):
        LaserTagVecEnv(1, obs_side=-1)
    with pytest.raises(ValueError, match="obs_front must be from 0 to 64, got 65"):
        LaserTagVecEnv(1, obs_front=65)
    with pytest.raises(TypeError, match="zero_sum must be True or False"):
        LaserTagVecEnv(1, zero_sum="yes")
    with pytest.raises(TypeError, match=r"no option\(s\) \['fully_observable'\].*fully_obs"):
        LaserTagVecEnv(1, fully_observable=False)


def test_step_before_reset_is_explained():
    env = LaserTagVecEnv(1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"player_0": [0], "player_1": [0]})


def test_bad_forced_chance_is_explained():
    env = LaserTagVecEnv(2, seed=0)
    env.reset()
    actions = {"player_0": np.zeros(2, dtype=int), "player_1": np.zeros(2, dtype=int)}
    with pytest.raises(ValueError, match=r"chance\['initiative'\].*0 \(player 0 first\)"):
        env.step(actions, chance={"initiative": np.array([0, 2])})
    with pytest.raises(ValueError, match=r"chance\['respawn'\].*spawn index 0..3"):
        env.step(actions, chance={"respawn": np.array([4, 0])})
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(actions, chance={"initiative": np.array([0])})
    with pytest.raises(TypeError, match="integer array"):
        env.step(actions, chance={"initiative": np.array([0.5, 0.0])})
    with pytest.raises(ValueError, match=r"no key\(s\) \['spawn'\]"):
        env.step(actions, chance={"spawn": np.array([0, 0])})
    with pytest.raises(TypeError, match="chance must be a dict"):
        env.step(actions, chance=[0, 1])


@pytest.mark.parametrize(("options", "error", "message"), [
    ({"seed": 3}, ValueError, r"no option\(s\) \['seed'\]"),
    ({"spawn": np.array([[0, 1]]), "state": {}}, ValueError, "not both"),
    ({"spawn": np.array([[0, 4]])}, ValueError, "spawn indices 0..3"),
    ({"spawn": np.array([[2, 2]])}, ValueError, "same spawn point"),
    ({"spawn": np.array([0, 1])}, ValueError, r"shape \(1, 2\)"),
    ({"state": {"position": np.zeros((1, 2, 2), dtype=int)}}, ValueError, "keys 'position' and 'orientation'"),
    ({"state": {"position": np.zeros((1, 2), dtype=int), "orientation": np.zeros((1, 2), dtype=int)}},
     ValueError, r"shape \(1, 2, 2\)"),
    ({"state": {"position": np.array([[[0, 0], [7, 0]]]), "orientation": np.zeros((1, 2), dtype=int)}},
     ValueError, "off the 7x7 board"),
    ({"state": {"position": np.array([[[0, 0], [2, 2]]]), "orientation": np.zeros((1, 2), dtype=int)}},
     ValueError, "on an obstacle"),
    ({"state": {"position": np.array([[[1, 1], [1, 1]]]), "orientation": np.zeros((1, 2), dtype=int)}},
     ValueError, "same cell"),
    ({"state": {"position": np.array([[[0, 0], [1, 1]]]), "orientation": np.array([[0, 4]])}},
     ValueError, r"0 \(north\)"),
])
def test_bad_reset_options_are_explained(options, error, message):
    env = LaserTagVecEnv(1, seed=0)
    with pytest.raises(error, match=message):
        env.reset(options=options)
