"""Laser Tag: OpenSpiel's `laser_tag`, reimplemented as a vectorized numpy game.

    from envs.laser_tag import LaserTagVecEnv
    vec = LaserTagVecEnv(num_envs=1024, seed=0)          # or envs.make_vec("laser_tag", ...)
    obs, infos = vec.reset()
    obs, rewards, terminations, truncations, infos = vec.step({"player_0": a0, "player_1": a1})

It reproduces OpenSpiel 2.0.2 (`pyspiel.load_game("laser_tag", ...)`) exactly: observations,
rewards, returns and episode ends, given the same actions and chance outcomes
(`tests/envs/test_laser_tag.py` checks this against pyspiel). The rules are in
`docs/environments.md` (Laser Tag).

Agents
------
| agent      | OpenSpiel | alias | observation plane |
|------------|-----------|-------|-------------------|
| `player_0` | player 0  | "A"   | 0                 |
| `player_1` | player 1  | "B"   | 1                 |

Symmetric: both seats play the same game, so one policy can play either.

Actions (`Discrete(10)` per agent, OpenSpiel's ids)
---------------------------------------------------
| id | action              | effect                                                            |
|----|---------------------|-------------------------------------------------------------------|
| 0  | turn left           | N -> W -> S -> E -> N                                             |
| 1  | turn right          | N -> E -> S -> W -> N                                             |
| 2  | move forward        | move one cell ahead                                               |
| 3  | move backward       | move one cell back, facing kept                                   |
| 4  | step left           | strafe one cell to the left                                       |
| 5  | step right          | strafe one cell to the right                                      |
| 6  | stand               | nothing                                                           |
| 7  | forward, turn left  | move ahead; only if the move succeeds, turn left                  |
| 8  | forward, turn right | move ahead; only if the move succeeds, turn right                 |
| 9  | fire                | beam straight ahead to the board edge; the first obstacle stops   |
|    |                     | it; the other player, if hit first, is tagged                     |

A move succeeds iff the target cell is on the board, not an obstacle and not the other player;
otherwise nothing happens. The board has no walls around it: leaving it is just a failed move.

One step: a chance node ("initiative") picks who acts first, each with probability 1/2. The first
mover acts on the current board; if it tags the other player, the second mover's action is skipped
(not even a turn); otherwise the second mover acts on the updated board. So there is at most one
tag per step. The tagged player leaves the board and respawns, orientation kept, on a spawn point
drawn uniformly among those the tagger is not standing on. There is no other effect of a tag.

Observations (`Box(0, 1, (obs_dim,), float32)`)
-----------------------------------------------
Four one-hot planes per cell, flattened in C order `[plane, row, col]`, exactly like
`pyspiel`'s `observation_tensor(player)`: plane 0 player_0 is there, plane 1 player_1 is there,
plane 2 empty (spawn points included), plane 3 obstacle (or outside the board). Orientations are
not observed.

* `fully_obs=True` (default, what the research used): the whole map, absolute frame, the same for
  both players: `obs_dim = 4 * rows * cols` (196 on the default 7x7 map).
* `fully_obs=False`: an egocentric window `(obs_front + obs_back + 1) x (2 * obs_side + 1)`; window
  cell (i, j) shows `pos + (obs_front - i) * forward + (obs_side - j) * left`, so row 0 is the
  farthest ahead and the viewer sits at (obs_front, obs_side); off-board cells are obstacles.
  `obs_dim = 4 * 20 * 21 = 1680` with the defaults.

Rewards
-------
* `zero_sum=True` (default): +1 to the tagger, -1 to the tagged (OpenSpiel's `zero_sum=True`; the same
  as the research wrapper's `r0 - r1`). `zero_sum=False`: OpenSpiel's default, +1 tagger, 0 otherwise.
* `reward_mode="step"` (default): the step's rewards (`state.rewards()`). `reward_mode="cumulative"`:
  the running returns after the step (`state.returns()`), which is what RLlib's OpenSpiel wrapper, and
  so the research, fed to PPO.
Rewards are float32.

Episode end
-----------
Only the time limit: after `horizon` (default 1000) joint steps. It is reported as
`truncations=True`, `terminations=False` (OpenSpiel calls it terminal; it is a time limit, so a
learner should bootstrap there). A tag on the last step gets no respawn: the tagged player is in
no plane of the final observation (`infos["final_observation"]`), and its own window view is the
one OpenSpiel computes from position (-1, -1).

Options (`LaserTagVecEnv(num_envs, seed, **options)`)
-----------------------------------------------------
| option      | default       | meaning                                                         |
|-------------|---------------|-----------------------------------------------------------------|
| grid        | `DEFAULT_GRID`| OpenSpiel's grid string: rows joined by "\\n", 'S' spawn point, |
|             |               | '*' obstacle, '.' empty; at least 2 spawn points                |
| horizon     | 1000          | episode length in joint steps (>= 1)                            |
| zero_sum    | True          | see Rewards                                                     |
| reward_mode | "step"        | "step" or "cumulative", see Rewards                             |
| fully_obs   | True          | see Observations                                                |
| obs_front, obs_back, obs_side | 17, 2, 10 | window size, used only with `fully_obs=False`     |

Default grid (7x7, row 0 first)::

    S.....S
    .......
    ..*.*..
    .**.**.
    ..*.*..
    .......
    S.....S

Chance outcomes
---------------
Sampled from the env's `np_random` by default, always reported, and forceable for replaying traces.
Spawn points are numbered in row-major reading order (default grid: 0 = (0,0), 1 = (0,6),
2 = (6,0), 3 = (6,6)); OpenSpiel's chance action for spawn point k is `2 + k`, and its initiative
chance actions are 0 (player 0 first) and 1 (player 1 first).

* Reset: both players face south on distinct spawn points. OpenSpiel draws player 1's spawn point
  first (uniform), then player 0's among the others; so do we. Reported as
  `infos["chance"]["spawn"]`, int (num_envs, 2) = (player 0, player 1) spawn indices (-1 for copies
  not reset, or set by an explicit state). Force them with `reset(options={"spawn": (N, 2)})`, or
  set any state with `reset(options={"state": {"position": int (N, 2, 2) [player, (row, col)],
  "orientation": int (N, 2)}})` (0 N, 1 S, 2 E, 3 W). Automatic resets after the horizon sample
  fresh spawn points and report them in `infos["reset"]["chance"]["spawn"]`.
* Step: `step(actions, chance={"initiative": int (N,), "respawn": int (N,)})`, -1 = sample; a forced
  respawn applies only where someone is tagged (and must be a free spawn point). Reported as
  `infos["chance"] = {"initiative": (N,), "respawn": (N,)}`, respawn = the spawn index drawn, or -1
  where nobody respawned.

`vec.get_state()` returns the board in the `state` format (an absent player at (-1, -1)), and
`vec.spawn_points` the (row, col) of each spawn index.
"""

from envs.laser_tag.core import ACTION_NAMES, DEFAULT_GRID, Grid, LaserTagVecEnv
from envs.laser_tag.render import LaserTagRenderer
from envs.registry import EnvSpec, register

__all__ = ["ACTION_NAMES", "DEFAULT_GRID", "Grid", "LaserTagVecEnv"]

register(
    EnvSpec(
        name="laser_tag",
        factory=LaserTagVecEnv,
        fixed_options={},
        agents=LaserTagVecEnv.possible_agents,
        symmetric=True,
        side_aliases={"A": "player_0", "B": "player_1"},
        description="OpenSpiel laser_tag on a 7x7 map, 2 players, Discrete(10), 1000-step episodes, zero-sum tags",
        renderer=LaserTagRenderer,
    )
)
