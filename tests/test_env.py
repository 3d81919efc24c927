"""The Gymnasium env: API conformance, determinism, options, rewards, rendering."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import common
import env_pointmaze


def test_check_env():
    check_env(env_pointmaze.PointMazeEnv(render_mode="rgb_array"), skip_render_check=False)


def test_registered_with_time_limit():
    env = gym.make("PointMazeNav-v0")
    assert env.spec.max_episode_steps == 500
    env.reset(seed=0, options={"layout": 0, "start": (1, 1), "goal": (23, 23)})
    for t in range(500):
        _, reward, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        assert reward == -1.0 and not terminated
    assert truncated and t == 499


def test_unwrapped_exposes_mujoco():
    env = gym.make("PointMazeNav-v0").unwrapped
    assert env.frame_skip == 10 and env.dt == pytest.approx(0.1)
    assert env.model.nu == 2 and env.data.qpos.shape == (3,)


def test_seeded_envs_roll_out_identically():
    a, b = env_pointmaze.PointMazeEnv(), env_pointmaze.PointMazeEnv()
    oa, _ = a.reset(seed=7, options={"setting": 3})
    ob, _ = b.reset(seed=7, options={"setting": 3})
    actions = np.random.default_rng(0).uniform(-1, 1, size=(200, 2))
    for action in actions:
        assert np.array_equal(oa["state"], ob["state"]) and np.array_equal(oa["layout"], ob["layout"])
        oa, *_ = a.step(action)
        ob, *_ = b.step(action)
    assert not np.array_equal(oa["state"], a.reset(seed=8, options={"setting": 3})[0]["state"])


def test_reset_options_and_observation():
    env = env_pointmaze.PointMazeEnv()
    start, goal = (tuple(int(v) for v in t) for t in np.argwhere(~common.layouts()[5])[[0, -1]])
    obs, info = env.reset(seed=0, options={"layout": 5, "start": start, "goal": goal})
    assert common.tile_of(obs["state"][:2]) == start == info["tile"]
    assert tuple(obs["goal"].tolist()) == goal
    assert np.array_equal(obs["layout"], common.layouts()[5])
    assert -np.pi < obs["state"][2] <= np.pi
    pairs = set(common.start_goal_pairs(2))
    for seed in range(5):
        obs, _ = env.reset(seed=seed, options={"setting": 2})
        lid = next(i for i, lay in enumerate(common.layouts()) if np.array_equal(lay, obs["layout"]))
        assert (lid, common.tile_of(obs["state"][:2]), tuple(obs["goal"].tolist())) in pairs
    own = np.ones((25, 25), dtype=int)
    own[1:-1, 1:-1] = 0
    obs, _ = env.reset(seed=0, options={"layout": own, "start": (12, 12), "goal": (12, 14)})
    assert obs["layout"].sum() == 96
    with pytest.raises(ValueError, match="start tile"):
        env.reset(seed=0, options={"layout": 0, "start": (0, 0), "goal": (3, 1)})
    with pytest.raises(ValueError, match="outer ring"):
        env.reset(seed=0, options={"layout": np.zeros((25, 25)), "start": (1, 1), "goal": (3, 1)})


def test_heading_thrust_and_goal_reward():
    env = env_pointmaze.PointMazeEnv()
    empty = np.ones((25, 25), dtype=int)
    empty[1:-1, 1:-1] = 0
    obs, _ = env.reset(seed=0, options={"layout": empty, "start": (12, 12), "goal": (15, 12)})
    env.data.qpos[:] = [12.5, 12.5, 0.0]  # face East (+x)
    for _ in range(30):
        obs, reward, terminated, _, info = env.step(np.array([1.0, 0.0]))
        if terminated:
            break
    assert terminated and reward == 0.0 and info["is_success"] and info["tile"] == (15, 12)
    assert abs(obs["state"][1] - 12.5) < 1e-6  # thrust acts along the heading only


def test_momentum_weak_braking_and_slow_spin():
    # thrust action a >= 0 -> a, a < 0 -> REVERSE_THRUST * a: the whole axis is used, 0 coasts
    assert env_pointmaze.thrust_control(np.array([-1.0, -0.5, 0.0, 0.5, 1.0])) == pytest.approx(
        [-0.08, -0.04, 0.0, 0.5, 1.0])
    env = env_pointmaze.PointMazeEnv()
    empty = np.ones((25, 25), dtype=int)
    empty[1:-1, 1:-1] = 0

    def fly(action, steps, speed=0.0):
        env.reset(seed=0, options={"layout": empty, "start": (3, 12), "goal": (23, 12)})
        env.data.qpos[:], env.data.qvel[:] = [3.5, 12.5, 0.0], [speed, 0.0, 0.0]  # facing East
        for _ in range(steps):
            obs, *_ = env.step(np.array(action, dtype=np.float32))
        return obs["state"]

    fly([-0.5, 0.0], 1)
    assert env.data.ctrl[0] == pytest.approx(-0.08 * 0.5)
    k, forward, reverse = env_pointmaze.DAMPING_XY, env_pointmaze.THRUST_GEAR, 0.08 * 3.0
    # 1 s of full thrust from rest; 1 s coasting and 1 s full reverse from 3 tiles/s (x' = -k x + a)
    assert fly([1.0, 0.0], 10)[3] == pytest.approx(forward / k * (1 - np.exp(-k)), rel=0.01)
    coast = fly([0.0, 0.0], 10, speed=3.0)[3]
    brake = fly([-1.0, 0.0], 10, speed=3.0)[3]
    assert coast == pytest.approx(3.0 * np.exp(-k), rel=0.01)
    assert brake == pytest.approx((3.0 + reverse / k) * np.exp(-k) - reverse / k, rel=0.01)
    assert brake > 2.0  # braking hard for a second still leaves two thirds of the speed
    # the rotation motor caps the spin at ROTATION_GEAR / DAMPING_THETA = 1.2 rad/s
    assert fly([0.0, 1.0], 50)[5] == pytest.approx(1.2, rel=0.01)


def test_theta_is_wrapped():
    env = env_pointmaze.PointMazeEnv()
    env.reset(seed=0)
    for _ in range(100):
        obs, *_ = env.step(np.array([0.0, 1.0]))
        assert -np.pi < obs["state"][2] <= np.pi
    assert abs(env.data.qpos[2]) > np.pi  # the hinge itself is unbounded


def test_render_top_down():
    env = env_pointmaze.PointMazeEnv(render_mode="rgb_array")
    env.reset(seed=0, options={"layout": 0, "start": (1, 1), "goal": (23, 23)})
    image = env.render()
    assert image.shape == (500, 500, 3) and image.dtype == np.uint8
    assert tuple(image[30, 470]) == (60, 180, 75)  # goal (23, 23): 2nd tile row from the top
    assert tuple(image[10, 470]) == (70, 70, 80)  # top wall ring
    assert tuple(image[490, 250]) == (70, 70, 80)  # bottom wall ring
    assert (image[460:500, 20:40] == (200, 40, 40)).all(axis=-1).any()  # the agent in (1, 1)
