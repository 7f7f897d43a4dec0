"""Simple Push against its references: mpe2's `simple_push_v3` (bit for bit), a plain-Python
model of the original-MPE integrator (spec B.4), and the definition of the cheap-talk variant.

Each differential test runs a batch of our copies, copy i mirroring its own mpe2 env i, so the
vectorized code paths are what is compared. States are read from mpe2's world after its reset
and set in ours through `reset(options={"state": ...})`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("mpe2")

from gymnasium import spaces  # noqa: E402
from mpe2 import simple_push_v3  # noqa: E402
from mpe2._mpe_utils.simple_env import SimpleEnv, make_env  # noqa: E402
from mpe2.simple_push.simple_push import Scenario  # noqa: E402
from pettingzoo.utils.conversions import parallel_wrapper_fn  # noqa: E402

from envs import registry  # noqa: E402
from envs.simple_push import SimplePushVecEnv  # noqa: E402

AGENTS = ("adversary_0", "agent_0")
EPISODE = 25


# --- mpe2 next to our env -----------------------------------------------------------------------


class _CommScenario(Scenario):
    """mpe2's Simple Push made non-silent with K tokens, the other agent's token appended to each
    observation: the cheap-talk variant as the spec defines it (B.2, B.5), built from mpe2 itself."""

    def __init__(self, tokens: int):
        self.tokens = tokens

    def make_world(self):
        world = super().make_world()
        world.dim_c = self.tokens
        for agent in world.agents:
            agent.silent = False
        return world

    def observation(self, agent, world):
        (other,) = [a for a in world.agents if a is not agent]
        return np.concatenate([super().observation(agent, world), other.state.c])


class _CommRawEnv(SimpleEnv):
    def __init__(self, tokens: int, max_cycles: int = EPISODE):
        scenario = _CommScenario(tokens)
        super().__init__(scenario=scenario, world=scenario.make_world(), max_cycles=max_cycles)


comm_parallel_env = parallel_wrapper_fn(make_env(_CommRawEnv))


def world_state(refs) -> dict[str, np.ndarray]:
    """Our `state` reset option for the current states of mpe2 envs `refs` (one per copy)."""
    worlds = [ref.unwrapped.world for ref in refs]
    return {
        "goal": np.array([w.agents[0].goal_a.index for w in worlds]),
        "adversary_pos": np.array([w.agents[0].state.p_pos for w in worlds]),
        "agent_pos": np.array([w.agents[1].state.p_pos for w in worlds]),
        "landmark_pos": np.array([[lm.state.p_pos for lm in w.landmarks] for w in worlds]),
    }


class Mirror:
    """`n` copies of our env (general-sum, mpe2 integrator), copy i mirroring mpe2 env i."""

    def __init__(self, n: int, seed: int, comm_tokens: int = 0, place=None):
        self.ours = SimplePushVecEnv(n, zero_sum=False, integrator="mpe2", comm_tokens=comm_tokens)
        if comm_tokens:
            self.refs = [comm_parallel_env(tokens=comm_tokens, max_cycles=EPISODE) for _ in range(n)]
        else:
            self.refs = [simple_push_v3.parallel_env(max_cycles=EPISODE) for _ in range(n)]
        self.seeds = [seed + i for i in range(n)]
        self.place = place
        self.rng = np.random.default_rng(seed)
        self.comm_tokens = comm_tokens
        self.steps = 0

    def reset(self) -> None:
        """Reset mpe2 (seeded the first time), optionally move its entities, copy the state to ours."""
        for i, ref in enumerate(self.refs):
            ref.reset(seed=self.seeds[i] if self.steps == 0 else None)
            if self.place is not None:
                self.place(ref.unwrapped.world, self.rng)
        obs, _ = self.ours.reset(options={"state": world_state(self.refs)})
        # Read through `observe` so that moved entities are reflected.
        self.assert_obs(obs, [{a: ref.unwrapped.observe(a) for a in AGENTS} for ref in self.refs])
        self.returns = np.zeros((len(self.refs), 2))

    def step(self) -> np.ndarray:
        """One joint random step in both; assert every output equal; return our `infos`."""
        n = len(self.refs)
        moves = self.rng.integers(0, 5, size=(n, 2))
        if self.comm_tokens:
            tokens = self.rng.integers(0, self.comm_tokens, size=(n, 2))
            actions = {a: np.stack([moves[:, i], tokens[:, i]], axis=1) for i, a in enumerate(AGENTS)}
            flat = moves + 5 * tokens  # mpe2's encoding of (move, message) for a non-silent agent
        else:
            actions = {a: moves[:, i] for i, a in enumerate(AGENTS)}
            flat = moves
        ref_out = [ref.step({a: int(flat[j, i]) for i, a in enumerate(AGENTS)}) for j, ref in enumerate(self.refs)]
        obs, rewards, terminations, truncations, infos = self.ours.step(actions)
        self.steps += 1
        done = infos["done"]
        self.assert_obs(infos["final_observation"] if done.any() else obs, [out[0] for out in ref_out])
        for i, agent in enumerate(AGENTS):
            np.testing.assert_array_equal(rewards[agent], [out[1][agent] for out in ref_out])
            np.testing.assert_array_equal(terminations[agent], [out[2][agent] for out in ref_out])
            np.testing.assert_array_equal(truncations[agent], [out[3][agent] for out in ref_out])
            self.returns[:, i] += rewards[agent]
        np.testing.assert_array_equal(done, [not ref.agents for ref in self.refs])
        if done.any():
            for i, agent in enumerate(AGENTS):
                np.testing.assert_array_equal(infos["episode_return"][agent][done], self.returns[done, i])
        return infos

    def run_episodes(self, episodes: int) -> None:
        for _ in range(episodes):
            self.reset()
            for t in range(1, EPISODE + 1):
                done = self.step()["done"]
                assert done.all() == (t == EPISODE) and done.any() == done.all()

    def assert_obs(self, ours, refs) -> None:
        for agent in AGENTS:
            expected = np.stack([ref[agent] for ref in refs])
            assert ours[agent].dtype == expected.dtype == np.float32
            np.testing.assert_array_equal(ours[agent], expected)


# --- against mpe2 -------------------------------------------------------------------------------


def test_random_play_matches_mpe2_bit_for_bit():
    Mirror(32, seed=100).run_episodes(8)  # 6,400 steps, every one to the truncation step


def test_agents_starting_in_contact_match_mpe2():
    def in_contact(world, rng):
        adversary, good = world.agents
        angle, dist = rng.uniform(0, 2 * np.pi), rng.uniform(1e-3, 0.12)  # overlapping to just touching
        good.state.p_pos = adversary.state.p_pos + dist * np.array([np.cos(angle), np.sin(angle)])

    mirror = Mirror(32, seed=200, place=in_contact)
    mirror.reset()
    # With the mpe2 integrator the first step's velocity is dt * (action force + contact force):
    # check the contact force was strong, so that pushes are what is being compared.
    mirror.ours.step({a: np.zeros(32, dtype=np.int64) for a in AGENTS})
    assert np.abs(mirror.ours._agent_vel).max() > 0.5
    mirror.run_episodes(2)


def test_agents_far_away_match_mpe2():
    def far_away(world, rng):
        for agent in world.agents:
            agent.state.p_pos = rng.uniform(-1, 1, 2) * 10.0 ** rng.uniform(1, 4)

    Mirror(16, seed=300, place=far_away).run_episodes(2)


def test_one_seeded_copy_draws_mpe2_initial_states_across_auto_resets():
    ours = SimplePushVecEnv(1, zero_sum=False)
    ref = simple_push_v3.parallel_env(max_cycles=EPISODE)
    obs, _ = ours.reset(seed=7)
    ref_obs, _ = ref.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(3 * EPISODE):
        for agent in AGENTS:
            np.testing.assert_array_equal(obs[agent][0], ref_obs[agent])
        moves = rng.integers(0, 5, size=2)
        obs, *_ = ours.step({a: moves[i : i + 1] for i, a in enumerate(AGENTS)})
        ref_obs, *_ = ref.step({a: int(moves[i]) for i, a in enumerate(AGENTS)})
        if not ref.agents:  # ours has reset itself; obs is already the next episode's first
            ref_obs, _ = ref.reset()


def test_comm_variant_matches_non_silent_mpe2():
    Mirror(8, seed=400, comm_tokens=10).run_episodes(2)


# --- zero-sum and the other integrator ----------------------------------------------------------


def test_zero_sum_defender_gets_minus_aggressor_reward():
    zero_sum, general = SimplePushVecEnv(64, seed=1), SimplePushVecEnv(64, seed=1, zero_sum=False)
    zero_sum.reset(seed=1)
    general.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(60):
        actions = {a: rng.integers(0, 5, size=64) for a in AGENTS}
        _, rewards, *_ = zero_sum.step(actions)
        _, general_rewards, *_ = general.step(actions)
        np.testing.assert_array_equal(rewards["agent_0"], -rewards["adversary_0"])
        np.testing.assert_array_equal(rewards["adversary_0"], general_rewards["adversary_0"])
        assert not np.array_equal(rewards["agent_0"], general_rewards["agent_0"])


def _logaddexp0(x: float) -> float:
    """log(1 + e^x) without overflow."""
    return max(x, 0.0) + math.log1p(math.exp(-abs(x)))


class ReferencePush:
    """One copy of Simple Push in plain Python, written from spec B.3-B.6 (general-sum rewards)."""

    LANDMARK_COLOURS = [[0.1, 0.9, 0.1], [0.1, 0.1, 0.9]]

    def __init__(self, goal, adversary_pos, agent_pos, landmark_pos, integrator):
        self.goal = int(goal)
        self.pos = [list(map(float, adversary_pos)), list(map(float, agent_pos))]
        self.vel = [[0.0, 0.0], [0.0, 0.0]]
        self.landmarks = [list(map(float, p)) for p in landmark_pos]
        self.integrator = integrator

    def step(self, moves):
        directions = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]
        d = [self.pos[0][k] - self.pos[1][k] for k in range(2)]
        dist = math.sqrt(d[0] * d[0] + d[1] * d[1])
        penetration = _logaddexp0(-(dist - 0.1) / 1e-3) * 1e-3
        contact = [100.0 * d[k] / dist * penetration for k in range(2)]
        for i, sign in ((0, 1.0), (1, -1.0)):
            force = [5.0 * directions[moves[i]][k] + sign * contact[k] for k in range(2)]
            for k in range(2):
                if self.integrator == "mpe2":
                    self.pos[i][k] += self.vel[i][k] * 0.1
                    self.vel[i][k] = self.vel[i][k] * 0.75 + force[k] * 0.1
                else:
                    self.vel[i][k] = self.vel[i][k] * 0.75 + force[k] * 0.1
                    self.pos[i][k] += self.vel[i][k] * 0.1
        goal = self.landmarks[self.goal]
        to_goal = [math.dist(self.pos[i], goal) for i in range(2)]
        return to_goal[1] - to_goal[0], -to_goal[1]

    def observe(self):
        def rel(p, own):
            return [p[0] - own[0], p[1] - own[1]]

        adv, good = self.pos
        lm0, lm1 = self.landmarks
        own_colour = [0.25, 0.25, 0.25]
        own_colour[self.goal + 1] += 0.5
        adversary = self.vel[0] + rel(lm0, adv) + rel(lm1, adv) + rel(good, adv)
        defender = (
            self.vel[1] + rel(self.landmarks[self.goal], good) + own_colour + rel(lm0, good) + rel(lm1, good)
            + self.LANDMARK_COLOURS[0] + self.LANDMARK_COLOURS[1] + rel(adv, good)
        )
        return adversary, defender


@pytest.mark.parametrize("integrator", ["original", "mpe2"])
def test_integrators_match_plain_python_reference(integrator):
    # The reference keeps float64 observations and uses Python's libm, where numpy's ufuncs may use
    # other (SIMD) exp/log1p kernels: agreement is to float32 rounding, not to the bit.
    n = 8
    ours = SimplePushVecEnv(n, seed=5, zero_sum=False, integrator=integrator)
    rng = np.random.default_rng(5)
    for _ in range(3):
        state = {
            "goal": rng.integers(0, 2, n),
            "adversary_pos": rng.uniform(-1, 1, (n, 2)),
            "agent_pos": rng.uniform(-1, 1, (n, 2)),
            "landmark_pos": rng.uniform(-1, 1, (n, 2, 2)),
        }
        state["agent_pos"][: n // 2] = state["adversary_pos"][: n // 2] + rng.uniform(-0.07, 0.07, (n // 2, 2))
        refs = [ReferencePush(*(state[key][j] for key in state), integrator=integrator) for j in range(n)]
        ours.reset(options={"state": state})
        for _ in range(EPISODE):
            moves = rng.integers(0, 5, size=(n, 2))
            obs, rewards, _, _, infos = ours.step({a: moves[:, i] for i, a in enumerate(AGENTS)})
            expected_rewards = np.array([ref.step(moves[j]) for j, ref in enumerate(refs)])
            expected_obs = [ref.observe() for ref in refs]
            final = infos["final_observation"]
            for i, agent in enumerate(AGENTS):
                np.testing.assert_allclose(rewards[agent], expected_rewards[:, i], rtol=0, atol=1e-12)
                np.testing.assert_allclose(final[agent], [o[i] for o in expected_obs], rtol=1e-6, atol=1e-6)


def test_original_integrator_moves_a_step_earlier_than_mpe2():
    state = {
        "goal": np.array([0, 1]),
        "adversary_pos": np.array([[0.5, 0.5], [-0.5, 0.0]]),
        "agent_pos": np.array([[-0.5, -0.5], [0.5, 0.0]]),
        "landmark_pos": np.zeros((2, 2, 2)),
    }
    right = {a: np.full(2, 2) for a in AGENTS}
    explicit, semi_implicit = SimplePushVecEnv(2), SimplePushVecEnv(2, integrator="original")
    (start, _), _ = explicit.reset(options={"state": state}), semi_implicit.reset(options={"state": state})
    after_explicit, after_semi_implicit = explicit.step(right)[0], semi_implicit.step(right)[0]
    for agent in AGENTS:
        velocity = after_explicit[agent][:, 0:2]
        np.testing.assert_array_equal(velocity, after_semi_implicit[agent][:, 0:2])
        np.testing.assert_allclose(velocity, [[0.5, 0.0]] * 2)  # dt * 5
    # mpe2 order: the first step moves nobody (the old velocity was 0); the original order moves
    # both agents dt * 0.5 to the right, so the landmarks seem to move 0.05 to the left.
    np.testing.assert_array_equal(after_explicit["adversary_0"][:, 2:8], start["adversary_0"][:, 2:8])
    np.testing.assert_allclose(
        after_semi_implicit["adversary_0"][:, 2:6], start["adversary_0"][:, 2:6] - [0.05, 0, 0.05, 0], atol=1e-7
    )


# --- the cheap-talk variant ---------------------------------------------------------------------


@pytest.mark.parametrize("tokens", [10, 25, 50, 100])
def test_registered_comm_variants_have_the_token_channel(tokens):
    vec = registry.make_vec(f"simple_push_comm{tokens}", num_envs=2, seed=0)
    assert vec.comm_tokens == tokens
    for agent, base_dim in zip(AGENTS, (8, 19)):
        space = vec.action_space(agent)
        assert isinstance(space, spaces.MultiDiscrete) and space.nvec.tolist() == [5, tokens]
        assert vec.observation_space(agent).shape == (base_dim + tokens,)
    base = registry.make_vec("simple_push", num_envs=2)
    assert base.action_space("agent_0") == spaces.Discrete(5)
    assert base.observation_space("adversary_0").shape == (8,)
    spec = registry.spec("simple_push_comm50")
    assert spec.resolve_side("aggressor") == "adversary_0" and spec.resolve_side("defender") == "agent_0"
    assert not spec.symmetric


def test_comm_tokens_do_not_change_the_movement():
    n, tokens = 16, 7
    base, comm = SimplePushVecEnv(n), SimplePushVecEnv(n, comm_tokens=tokens)
    base_obs, _ = base.reset(seed=3)
    comm_obs, _ = comm.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(2 * EPISODE + 5):  # across an auto-reset
        for agent, dim in zip(AGENTS, (8, 19)):
            np.testing.assert_array_equal(comm_obs[agent][:, :dim], base_obs[agent])
        moves = rng.integers(0, 5, size=(n, 2))
        said = rng.integers(0, tokens, size=(n, 2))
        base_obs, base_rewards, *_ = base.step({a: moves[:, i] for i, a in enumerate(AGENTS)})
        comm_actions = {a: np.stack([moves[:, i], said[:, i]], 1) for i, a in enumerate(AGENTS)}
        comm_obs, comm_rewards, *_ = comm.step(comm_actions)
        for agent in AGENTS:
            np.testing.assert_array_equal(comm_rewards[agent], base_rewards[agent])


def test_each_agent_hears_the_others_last_token():
    n, tokens = 5, 4
    vec = SimplePushVecEnv(n, seed=0, comm_tokens=tokens, max_cycles=3)
    obs, _ = vec.reset()
    heard = {"adversary_0": obs["adversary_0"][:, 8:], "agent_0": obs["agent_0"][:, 19:]}
    for block in heard.values():
        np.testing.assert_array_equal(block, 0.0)  # nothing said yet
    rng = np.random.default_rng(0)
    eye = np.eye(tokens, dtype=np.float32)
    for t in range(1, 7):
        said = rng.integers(0, tokens, size=(n, 2))
        actions = {a: np.stack([rng.integers(0, 5, n), said[:, i]], 1) for i, a in enumerate(AGENTS)}
        obs, _, _, _, infos = vec.step(actions)
        # The one-hot of the token the other agent sent in this very step.
        final = infos["final_observation"]
        np.testing.assert_array_equal(final["adversary_0"][:, 8:], eye[said[:, 1]])
        np.testing.assert_array_equal(final["agent_0"][:, 19:], eye[said[:, 0]])
        if t % 3 == 0:  # truncated and reset: the next episode starts with nothing heard
            assert infos["done"].all()
            np.testing.assert_array_equal(obs["adversary_0"][:, 8:], 0.0)
            np.testing.assert_array_equal(obs["agent_0"][:, 19:], 0.0)
        else:
            np.testing.assert_array_equal(obs["adversary_0"], final["adversary_0"])


# --- episode end, coincident agents -------------------------------------------------------------


def test_episodes_truncate_at_max_cycles_and_never_terminate():
    vec = SimplePushVecEnv(3, seed=0, max_cycles=4)
    vec.reset()
    for t in range(1, 13):
        _, _, terminations, truncations, infos = vec.step({a: np.zeros(3, dtype=np.int64) for a in AGENTS})
        for agent in AGENTS:
            assert not terminations[agent].any()
            np.testing.assert_array_equal(truncations[agent], t % 4 == 0)
        if t % 4 == 0:
            np.testing.assert_array_equal(infos["episode_length"], 4)


def test_coincident_agents_feel_no_contact_force_instead_of_nan():
    # mpe2 divides 0 by 0 here (NaN, with a RuntimeWarning); ours documents a zero force.
    state = {
        "goal": np.array([0]),
        "adversary_pos": np.array([[0.3, 0.3]]),
        "agent_pos": np.array([[0.3, 0.3]]),
        "landmark_pos": np.zeros((1, 2, 2)),
    }
    vec = SimplePushVecEnv(1)
    vec.reset(options={"state": state})
    with np.errstate(all="raise"):
        obs, rewards, *_ = vec.step({a: np.zeros(1, dtype=np.int64) for a in AGENTS})
    np.testing.assert_array_equal(obs["adversary_0"][:, 0:2], 0.0)
    assert all(np.isfinite(r).all() for r in rewards.values())


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"integrator": "foo"}, r"integrator must be one of \['mpe2', 'original'\]"),
        ({"max_cycles": 0}, "max_cycles must be an integer from 1 to 10,000"),
        ({"max_cycles": 10_001}, "max_cycles must be an integer from 1 to 10,000, got 10001"),
        ({"max_cycles": 2.5}, "max_cycles"),
        ({"comm_tokens": -1}, "comm_tokens must be an integer from 0 to 1,000"),
        ({"comm_tokens": 45_000}, "comm_tokens must be an integer from 0 to 1,000, got 45000"),
        ({"comm_tokens": 2.0}, "comm_tokens"),
        ({"comm_tokens": True}, "comm_tokens"),
        ({"zero_sum": "yes"}, "zero_sum must be True or False"),
    ],
)
def test_bad_options_are_explained(options, match):
    with pytest.raises(ValueError, match=match):
        SimplePushVecEnv(2, **options)


def test_bad_actions_are_explained():
    base, comm = SimplePushVecEnv(3, seed=0), SimplePushVecEnv(3, seed=0, comm_tokens=4)
    with pytest.raises(RuntimeError, match="reset"):
        base.step({a: np.zeros(3, dtype=np.int64) for a in AGENTS})
    base.reset()
    comm.reset()
    ok = np.zeros(3, dtype=np.int64)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        base.step({"adversary_0": np.zeros((3, 2), dtype=np.int64), "agent_0": ok})
    with pytest.raises(ValueError, match="out of range"):
        base.step({"adversary_0": np.full(3, 5), "agent_0": ok})
    with pytest.raises(ValueError, match=r"shape \(3, 2\)"):
        comm.step({"adversary_0": ok, "agent_0": np.zeros((3, 2), dtype=np.int64)})
    with pytest.raises(ValueError, match="out of range"):  # token K does not exist
        comm.step({"adversary_0": np.array([[0, 4]] * 3), "agent_0": np.zeros((3, 2), dtype=np.int64)})


def _state(n=2, **changes):
    state = {
        "goal": np.zeros(n, dtype=np.int64),
        "adversary_pos": np.zeros((n, 2)),
        "agent_pos": np.ones((n, 2)),
        "landmark_pos": np.zeros((n, 2, 2)),
    }
    state.update(changes)
    return {key: value for key, value in state.items() if value is not None}


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"seed": 3}, r"unknown options \['seed'\]"),
        ({"state": [1, 2]}, "must be a dict with exactly the keys"),
        ({"state": _state(goal=None)}, "exactly the keys"),
        ({"state": {**_state(), "agent_vel": np.zeros((2, 2))}}, "exactly the keys"),
        ({"state": _state(agent_pos=np.zeros((3, 2)))}, r"\['agent_pos'\] must have shape \(2, 2\)"),
        ({"state": _state(landmark_pos=np.zeros((2, 4)))}, r"landmark_pos'\] must have shape \(2, 2, 2\)"),
        ({"state": _state(goal=np.array([0, 2]))}, "landmark indices 0 or 1"),
        ({"state": _state(goal=np.array([0.0, 1.0]))}, "landmark indices 0 or 1"),
        ({"state": _state(adversary_pos=np.array([[0.0, np.nan], [0.0, 0.0]]))}, "finite numbers"),
    ],
)
def test_bad_reset_options_are_explained(options, match):
    vec = SimplePushVecEnv(2)
    with pytest.raises(ValueError, match=match):
        vec.reset(options=options)


def test_explicit_state_is_the_start():
    state = _state(goal=np.array([1, 0]), agent_pos=np.array([[0.5, -0.25], [1.0, 2.0]]))
    obs, _ = SimplePushVecEnv(2).reset(options={"state": state})
    np.testing.assert_array_equal(obs["agent_0"][:, 4:7], [[0.25, 0.25, 0.75], [0.25, 0.75, 0.25]])
    np.testing.assert_array_equal(obs["adversary_0"][:, 6:8], state["agent_pos"].astype(np.float32))
    np.testing.assert_array_equal(obs["agent_0"][:, 0:2], 0.0)
