"""The environments in-process: spaces, the paper's PyBullet reward checked against the
simulator's own state, termination rules on real transitions (falls included), truncation,
determinism, and the ServedEnv state machine."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autombpo_env_server.envs import PAPER_ENVS, EnvError, make_env

SPACES = {
    "Hopper": (11, 3, 1.0),
    "Ant": (27, 8, 1.0),
    "Humanoid": (45, 17, 0.4),
    "HopperBullet": (15, 3, 1.0),
    "Walker2dBullet": (22, 6, 1.0),
    "HalfCheetahBullet": (26, 6, 1.0),
}

BULLET = ["HopperBullet", "Walker2dBullet", "HalfCheetahBullet"]
BULLET_WALKERS = ["HopperBullet", "Walker2dBullet"]


@pytest.fixture
def envs():
    """Collects envs made by a test and closes them afterwards."""
    made = []

    def make(name, seed=None):
        e = make_env(name, seed)
        made.append(e)
        return e

    yield make
    for e in made:
        e.close()


def test_paper_env_table_is_complete():
    assert set(PAPER_ENVS) == set(SPACES)


@pytest.mark.parametrize("name", list(SPACES))
def test_spaces(envs, name):
    obs_dim, act_dim, bound = SPACES[name]
    e = envs(name, seed=0)
    assert (e.obs_dim, e.act_dim) == (obs_dim, act_dim)
    assert e.max_episode_steps == 1000
    np.testing.assert_array_equal(e.act_low, -bound * np.ones(act_dim, np.float32))
    np.testing.assert_array_equal(e.act_high, bound * np.ones(act_dim, np.float32))
    obs = e.reset()
    assert obs.shape == (obs_dim,) and obs.dtype == np.dtype("<f4")
    obs, reward, terminated, truncated = e.step(np.zeros(act_dim, np.float32))
    assert obs.shape == (obs_dim,) and obs.dtype == np.dtype("<f4")
    assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)


def bullet_expected_reward(robot, action, walker: bool) -> tuple[float, bool]:
    """The paper's reward from the simulator state: torso z and pitch from PyBullet's pose, and
    the forward velocity from the torso's world velocity rotated into the heading frame."""
    _, pitch, yaw = robot.body_rpy
    z = robot.body_xyz[2]
    sx, sy, _ = robot.robot_body.speed()
    vx = math.cos(yaw) * sx + math.sin(yaw) * sy
    ctrl = 0.001 * float(np.sum(np.square(np.asarray(action, np.float64))))
    reward = 5.0 * 0.3 * vx - ctrl
    healthy = z > 0.8 and abs(pitch) < 1.0
    if walker:
        reward += 1.0 if healthy else -1.0
    return reward, healthy


@pytest.mark.parametrize("name", BULLET)
def test_bullet_reward_is_the_paper_formula_from_simulator_state(envs, name):
    e = envs(name, seed=1)
    robot = e.env.unwrapped.robot
    rng = np.random.default_rng(2)
    walker = name in BULLET_WALKERS
    e.reset()
    alive_signs = set()
    for _ in range(300):
        a = rng.uniform(-1, 1, e.act_dim).astype(np.float32)
        obs, reward, terminated, truncated = e.step(a)
        expected, healthy = bullet_expected_reward(robot, a, walker)
        # obs[3] is float32: the reward matches up to its rounding.
        assert reward == pytest.approx(expected, abs=1e-5)
        if walker:
            assert terminated == (not healthy)
            alive_signs.add(healthy)
        else:
            assert not terminated
        if terminated or truncated:
            e.reset()
    if walker:
        assert alive_signs == {True, False}, "random actions should give both healthy and falling steps"


def rust_bullet_walker_terminated(next_obs: np.ndarray) -> bool:
    """The worker's termination function for the PyBullet walkers (docs/ARCHITECTURE.md §3), in float32 as
    the Rust side computes it."""
    height = np.float32(next_obs[0]) + np.float32(1.25)
    return not (height > np.float32(0.8) and abs(np.float32(next_obs[7])) < np.float32(1.0))


@pytest.mark.parametrize("name", BULLET_WALKERS)
def test_bullet_walker_termination_agrees_with_the_rust_rule(envs, name):
    e = envs(name, seed=3)
    robot = e.env.unwrapped.robot
    rng = np.random.default_rng(4)
    terminations = 0
    for episode in range(8):
        e.reset()
        # A constant bias per episode, so that some episodes fall forwards and some backwards.
        bias = rng.uniform(-1, 1, e.act_dim)
        for _ in range(1000):
            a = np.clip(bias + rng.normal(0, 0.3, e.act_dim), -1, 1).astype(np.float32)
            obs, _, terminated, truncated = e.step(a)
            assert robot.initial_z == 1.25
            assert terminated == rust_bullet_walker_terminated(obs)
            assert terminated == (not (robot.body_xyz[2] > 0.8 and abs(robot.body_rpy[1]) < 1.0))
            if terminated:
                terminations += 1
                break
            assert not truncated
    assert terminations == 8, "every biased episode should end in a fall"


def hopper_healthy(env) -> bool:
    data = env.env.unwrapped.data
    z, angle = data.qpos[1:3]
    state = np.concatenate([data.qpos[2:], data.qvel])
    return bool(np.all(np.abs(state) < 100) and z > 0.7 and abs(angle) < 0.2)


def mbpo_hopper_terminated(next_obs: np.ndarray) -> bool:
    """MBPO's static Hopper termination from the observation (what the worker uses)."""
    height, angle = next_obs[0], next_obs[1]
    healthy = np.isfinite(next_obs).all() and np.all(np.abs(next_obs[1:]) < 100) and height > 0.7 and abs(angle) < 0.2
    return not healthy


def test_hopper_termination_on_random_steps_and_a_forced_fall(envs):
    e = envs("Hopper", seed=5)
    rng = np.random.default_rng(6)
    e.reset()
    terminations = 0
    for _ in range(400):
        obs, _, terminated, truncated = e.step(rng.uniform(-1, 1, 3).astype(np.float32))
        assert terminated == (not hopper_healthy(e))
        assert terminated == mbpo_hopper_terminated(obs)
        if terminated or truncated:
            terminations += terminated
            e.reset()
    assert terminations > 0
    # Forced fall: full torque on every joint tips the hopper over within a few dozen steps.
    e.reset()
    for t in range(200):
        obs, _, terminated, _ = e.step(np.array([1.0, 1.0, -1.0], np.float32))
        if terminated:
            break
    assert terminated and t < 200
    assert not hopper_healthy(e) and mbpo_hopper_terminated(obs)


def ant_terminated_rule(obs: np.ndarray) -> bool:
    return not (np.isfinite(obs).all() and 0.2 <= obs[0] <= 1.0)


def ant_pumping_action(t: int) -> np.ndarray:
    """Hips and ankles pushed together, switching every 3 steps: the ant bounces off the floor
    and leaves its healthy z range from above within a few dozen steps."""
    sign = 1.0 if (t // 3) % 2 == 0 else -1.0
    return (sign * np.array([1, 1, -1, -1, 1, 1, -1, -1])).astype(np.float32)


def test_ant_termination_on_random_steps_and_a_forced_exit(envs):
    e = envs("Ant", seed=7)
    sim = e.env.unwrapped
    rng = np.random.default_rng(8)
    e.reset()
    for _ in range(300):
        obs, _, terminated, truncated = e.step(rng.uniform(-1, 1, 8).astype(np.float32))
        assert terminated == (not 0.2 <= sim.data.qpos[2] <= 1.0)
        assert terminated == ant_terminated_rule(obs)
        if terminated or truncated:
            e.reset()
    # Forced exit: a bouncing gait.  (Only the upper bound: a torso placed at z = 0.1 is back
    # above 0.2 after one step, the floor contact pushes it out.)
    e.reset()
    for t in range(200):
        obs, _, terminated, _ = e.step(ant_pumping_action(t))
        assert terminated == ant_terminated_rule(obs)
        if terminated:
            break
    assert terminated and obs[0] > 1.0


def test_humanoid_termination_on_random_steps_and_a_fall(envs):
    e = envs("Humanoid", seed=9)
    rng = np.random.default_rng(10)
    terminations = 0
    for _ in range(3):
        e.reset()
        for _ in range(300):
            obs, _, terminated, _ = e.step(rng.uniform(-0.4, 0.4, 17).astype(np.float32))
            z = e.env.unwrapped.data.qpos[2]
            assert terminated == (not 1.0 < z < 2.0)
            assert terminated == (not 1.0 < obs[0] < 2.0)
            if terminated:
                terminations += 1
                break
    assert terminations == 3, "an uncontrolled humanoid falls"


def test_half_cheetah_bullet_truncates_at_1000_and_never_terminates(envs):
    e = envs("HalfCheetahBullet", seed=11)
    rng = np.random.default_rng(12)
    e.reset()
    for t in range(1, 1001):
        _, _, terminated, truncated = e.step(rng.uniform(-1, 1, 6).astype(np.float32))
        assert not terminated
        assert truncated == (t == 1000)
    assert e.needs_reset


def test_inverted_pendulum_truncates_apart_from_termination(envs):
    e = envs("InvertedPendulum-v5", seed=13)
    assert e.max_episode_steps == 1000
    obs = e.reset()
    for t in range(1, 1001):
        x, th, xd, thd = obs
        obs, _, terminated, truncated = e.step(np.clip([x + 10 * th + xd + thd], -3, 3).astype(np.float32))
        assert not terminated, f"the PD controller should balance the pole (fell at step {t})"
        assert truncated == (t == 1000)
    with pytest.raises(EnvError) as info:
        e.step(np.zeros(1, np.float32))
    assert info.value.code == "NeedsReset"


def test_plain_ids_keep_their_registered_limit(envs):
    assert envs("Pendulum-v1").max_episode_steps == 200
    assert envs("HalfCheetah-v5").max_episode_steps == 1000


def rollout(env, seed, actions) -> bytes:
    out = [env.reset(seed).tobytes()]
    for a in actions:
        obs, reward, terminated, truncated = env.step(a)
        out.append(obs.tobytes() + np.float64(reward).tobytes() + bytes([terminated, truncated]))
        if terminated or truncated:
            out.append(env.reset().tobytes())
    return b"".join(out)


@pytest.mark.parametrize("name", list(SPACES))
def test_same_seed_and_actions_give_identical_bytes(envs, name):
    _, act_dim, bound = SPACES[name]
    actions = np.random.default_rng(14).uniform(-bound, bound, (120, act_dim)).astype(np.float32)
    a, b = envs(name), envs(name)
    first = rollout(a, 21, actions)
    assert rollout(b, 21, actions) == first, "two envs, same seed"
    assert rollout(a, 21, actions) == first, "the same env reset with the same seed"
    assert rollout(b, 22, actions) != first, "another seed"


def test_make_time_seed_is_used_by_the_first_reset_only(envs):
    a = envs("Hopper", seed=5)
    b = envs("Hopper")
    first = a.reset()
    np.testing.assert_array_equal(first, b.reset(seed=5))
    assert not np.array_equal(a.reset(), first)


def test_state_machine_errors(envs):
    e = envs("InvertedPendulum-v5", seed=0)

    def code(fn) -> str:
        with pytest.raises(EnvError) as info:
            fn()
        return info.value.code

    assert code(lambda: e.step(np.zeros(1, np.float32))) == "NeedsReset"
    e.reset()
    assert code(lambda: e.step(np.zeros(2, np.float32))) == "BadAction"
    assert code(lambda: e.step(np.zeros(0, np.float32))) == "BadAction"
    assert code(lambda: e.step(np.array([np.nan], np.float32))) == "BadAction"
    assert code(lambda: e.step(np.array([-np.inf], np.float32))) == "BadAction"
    for _ in range(50):
        _, _, terminated, _ = e.step(np.array([3.0], np.float32))
        if terminated:
            break
    assert terminated
    assert code(lambda: e.step(np.zeros(1, np.float32))) == "NeedsReset"
    e.reset()
    e.step(np.zeros(1, np.float32))
    e.close()
    assert code(lambda: e.step(np.zeros(1, np.float32))) == "Closed"
    assert code(lambda: e.reset()) == "Closed"


@pytest.mark.parametrize("name", ["NoSuchEnv-v0", "hopper", "", "os:system-v0", "gymnasium.envs.mujoco:Hopper-v5"])
def test_unknown_env_names(name):
    with pytest.raises(EnvError) as info:
        make_env(name)
    assert info.value.code == "UnknownEnv"


def test_discrete_action_env_is_refused():
    with pytest.raises(EnvError) as info:
        make_env("CartPole-v1")
    assert info.value.code == "InvalidArgument"
