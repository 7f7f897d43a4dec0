"""Simple Push: mpe2's `simple_push_v3`, and the cheap-talk variant of the research, vectorized.

Registered names

| name | options it fixes |
|---|---|
| `simple_push` | none (no communication) |
| `simple_push_comm10`, `_comm25`, `_comm50`, `_comm100` | `comm_tokens` = 10, 25, 50, 100 |

Agents, in world order

| agent | side alias | role |
|---|---|---|
| `adversary_0` | `aggressor` | keeps the defender away from the goal landmark; does not know which landmark it is |
| `agent_0` | `defender` | wants to reach the goal landmark; knows it (its own colour encodes it) |

Two point agents (size 0.05, mass 1) and two fixed landmarks on an unbounded plane; one landmark,
drawn at reset, is the goal. Episodes last `max_cycles` steps and end by truncation only
(`truncations` True, `terminations` always False); copies reset automatically (`envs.vector`).

Spaces (per copy; K = `comm_tokens`)

| | K = 0 | K > 0 |
|---|---|---|
| action, each agent | `Discrete(5)`: the move | `MultiDiscrete([5, K])`: (move, token) |
| observation, `adversary_0` | `Box(-inf, inf, (8,), float32)` | `(8 + K,)` |
| observation, `agent_0` | `Box(-inf, inf, (19,), float32)` | `(19 + K,)` |

Moves: 0 no-op, 1 left (-x), 2 right (+x), 3 down (-y), 4 up (+y).

Observation of `adversary_0` ("X - own" is X's position minus the agent's own, world axes)

| idx | content |
|---|---|
| 0:2 | own velocity |
| 2:4 | landmark 0 - own |
| 4:6 | landmark 1 - own |
| 6:8 | `agent_0` - own |
| 8:8+K | one-hot of `agent_0`'s last token (comm only) |

Observation of `agent_0`

| idx | content |
|---|---|
| 0:2 | own velocity |
| 2:4 | goal landmark - own |
| 4:7 | own colour: (0.25, 0.75, 0.25) if the goal is landmark 0, (0.25, 0.25, 0.75) if landmark 1 |
| 7:9 | landmark 0 - own |
| 9:11 | landmark 1 - own |
| 11:14 | landmark 0 colour (0.1, 0.9, 0.1), constant |
| 14:17 | landmark 1 colour (0.1, 0.1, 0.9), constant |
| 17:19 | `adversary_0` - own |
| 19:19+K | one-hot of `adversary_0`'s last token (comm only) |

Rewards (from the positions after the step; g = goal landmark position)

* aggressor: `|p_defender - g| - |p_aggressor - g|`
* defender: minus the aggressor's reward with `zero_sum=True` (the default, the research's
  convention); `-|p_defender - g|` with `zero_sum=False` (mpe2's original, general-sum).

Physics per step: action force 5 * direction, plus a soft contact force between the agents
(`100 * logaddexp(0, -(d - 0.1) / 1e-3) * 1e-3` along the line between them), damping 0.25,
dt 0.1. Coincident agents (d = 0, where mpe2 gives NaN) feel no contact force. `integrator`:

* `"mpe2"` (default): position then velocity (explicit Euler); an action moves the agent one
  step later. Matches mpe2 `simple_push_v3` bit for bit (float64 physics, float32 observations).
* `"original"`: velocity then position (semi-implicit Euler), as in the original MPE and the
  research fork.

Cheap talk (`comm_tokens=K > 0`, the research's `simple_push_comm_K`): every step each agent sends
one token in 0..K-1 (there is no silence); each agent observes the one-hot of the other's token
sent in the latest step (zeros after a reset). Tokens do not affect the physics or rewards.

Options of `SimplePushVecEnv(num_envs, seed=None, *, max_cycles=25, zero_sum=True,
integrator="mpe2", comm_tokens=0)`; reset options:

* none: each copy's initial state is drawn from the env's `np_random`: all goal indices
  (`integers(2)`), then all positions (`uniform(-1, 1)`, shape (copies, 4, 2): aggressor,
  defender, landmark 0, landmark 1). With one copy this is mpe2's own draw, so
  `reset(seed=s)` starts where mpe2's `reset(seed=s)` does.
* `{"state": {"goal": (N,) ints in {0, 1}, "adversary_pos": (N, 2), "agent_pos": (N, 2),
  "landmark_pos": (N, 2, 2)}}`: an explicit initial state for every copy (velocities and
  tokens cleared), e.g. to mirror a recorded mpe2 episode.
"""

from envs.registry import EnvSpec, register
from envs.simple_push.core import SimplePushVecEnv
from envs.simple_push.render import SimplePushRenderer

__all__ = ["SimplePushVecEnv"]

COMM_VARIANTS = (10, 25, 50, 100)

_COMMON = dict(
    factory=SimplePushVecEnv,
    agents=SimplePushVecEnv.possible_agents,
    symmetric=False,
    side_aliases={"aggressor": "adversary_0", "defender": "agent_0"},
    renderer=SimplePushRenderer,
)

register(
    EnvSpec(
        name="simple_push",
        fixed_options={},
        description="mpe2 simple_push_v3: an aggressor keeps a defender from a goal landmark it does not know",
        **_COMMON,
    )
)
for _tokens in COMM_VARIANTS:
    register(
        EnvSpec(
            name=f"simple_push_comm{_tokens}",
            fixed_options={"comm_tokens": _tokens},
            description=f"simple_push with cheap talk: each agent sends one of {_tokens} tokens a step",
            **_COMMON,
        )
    )
