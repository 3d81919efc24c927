"""PointMazeNav-v0: a point mass with a heading navigating a 25 x 25 tile maze (Sect. 5.1).

State s = [x, y, theta, xdot, ydot, thetadot]; action a = (a_v, a_theta) in [-1, 1]^2: linear
acceleration along the heading and rotational acceleration. Thrust acts only along the heading
and sideways velocity persists while the agent turns (hovercraft-like), so a good controller must
plan its turns: shortest-path planning on tiles alone is not enough.

Reward -1 per step, 0 and terminated=True once the agent's tile is the goal tile; the 500-step
limit truncates (TimeLimit, registered on import).
"""

from __future__ import annotations

import functools

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

import common

TIMESTEP = 0.01  # MuJoCo step (s), Euler
FRAME_SKIP = 10  # MuJoCo steps per env step: one control step is 0.1 s
THRUST_GEAR = 3.0  # peak linear acceleration (tiles/s^2); unit mass, so gear = acceleration
ROTATION_GEAR = 25.0  # peak angular acceleration (rad/s^2)
DAMPING_XY = 1.5  # caps the speed near 2 tiles/s
DAMPING_THETA = 5.0  # caps the spin near 5 rad/s
AGENT_RADIUS = 0.15


def _wall_boxes(layout: np.ndarray) -> list[tuple[float, float, float, float]]:
    """Walls as (centre x, centre y, half x, half y) boxes, each run of wall tiles along j merged."""
    boxes = []
    for i in range(common.GRID):
        j = 0
        while j < common.GRID:
            if layout[i, j]:
                end = j
                while end + 1 < common.GRID and layout[i, end + 1]:
                    end += 1
                boxes.append((i + 0.5, (j + end + 1) / 2, 0.5, (end + 1 - j) / 2))
                j = end + 1
            else:
                j += 1
    return boxes


def maze_xml(layout: np.ndarray) -> str:
    """The MJCF model of one layout: frictionless walls, a unit-mass agent with x, y, theta joints."""
    walls = "\n".join(
        f'<geom type="box" pos="{cx} {cy} 0.5" size="{hx} {hy} 0.5" rgba=".3 .3 .35 1"/>'
        for cx, cy, hx, hy in _wall_boxes(layout))
    return f"""
<mujoco model="point_maze_nav">
  <option timestep="{TIMESTEP}" integrator="Euler" gravity="0 0 0"/>
  <default><geom condim="1" contype="1" conaffinity="1"/></default>
  <worldbody>
    {walls}
    <body name="agent" pos="0 0 0.5">
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
      <joint name="x" type="slide" axis="1 0 0" damping="{DAMPING_XY}"/>
      <joint name="y" type="slide" axis="0 1 0" damping="{DAMPING_XY}"/>
      <joint name="theta" type="hinge" axis="0 0 1" damping="{DAMPING_THETA}"/>
      <geom name="agent" type="sphere" size="{AGENT_RADIUS}" mass="0" rgba=".8 .2 .2 1"/>
      <site name="thruster" pos="0 0 0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="thrust" site="thruster" gear="{THRUST_GEAR} 0 0 0 0 0" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="rotate" joint="theta" gear="{ROTATION_GEAR}" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>"""


@functools.lru_cache(maxsize=64)
def _compiled_model(layout_bytes: bytes) -> mujoco.MjModel:
    layout = np.frombuffer(layout_bytes, dtype=bool).reshape(common.GRID, common.GRID)
    return mujoco.MjModel.from_xml_string(maze_xml(layout))


def wrap_angle(theta):
    """Wrap to (-pi, pi]."""
    return np.pi - np.mod(np.pi - theta, 2 * np.pi)


class PointMazeEnv(gym.Env):
    """A Gymnasium env over MuJoCo; each layout's model is compiled once and cached.

    reset options: "layout" (id 0..23 or a 25 x 25 0/1 array), "start" and "goal" tiles, or
    "setting" (1, 2, 3) to sample a pair of that setting. No options: a setting-1 pair.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / (TIMESTEP * FRAME_SKIP))}

    def __init__(self, render_mode: str | None = None, tile_pixels: int = 20):
        assert render_mode is None or render_mode in self.metadata["render_modes"]
        self.render_mode = render_mode
        self.tile_pixels = tile_pixels
        self.frame_skip = FRAME_SKIP
        self.observation_space = spaces.Dict({
            "state": spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float64),
            "goal": spaces.Box(0, common.GRID - 1, shape=(2,), dtype=np.int64),
            "layout": spaces.MultiBinary([common.GRID, common.GRID]),
        })
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._set_layout(common.layouts()[0])
        self.goal = np.zeros(2, dtype=np.int64)

    @property
    def dt(self) -> float:
        return self.model.opt.timestep * self.frame_skip

    def _set_layout(self, layout: np.ndarray) -> None:
        layout = np.ascontiguousarray(layout, dtype=bool)
        if getattr(self, "layout", None) is not None and np.array_equal(layout, self.layout):
            return
        self.layout = layout
        self._layout_obs = layout.astype(np.int8)
        self.model = _compiled_model(layout.tobytes())
        self.data = mujoco.MjData(self.model)

    def _sample_free_tile(self, exclude=None) -> tuple[int, int]:
        free = [tuple(int(v) for v in t) for t in np.argwhere(~self.layout) if tuple(t) != exclude]
        return free[int(self.np_random.integers(len(free)))]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "layout" in options or "start" in options or "goal" in options:
            self._set_layout(common.layout_array(options.get("layout", 0)))
            goal = tuple(options["goal"]) if "goal" in options else self._sample_free_tile()
            start = tuple(options["start"]) if "start" in options else self._sample_free_tile(goal)
        else:
            pairs = common.start_goal_pairs(int(options.get("setting", 1)))
            layout_id, start, goal = pairs[int(self.np_random.integers(len(pairs)))]
            self._set_layout(common.layouts()[layout_id])
        for tile, name in ((start, "start"), (goal, "goal")):
            if not (0 <= tile[0] < common.GRID and 0 <= tile[1] < common.GRID) or self.layout[tile]:
                raise ValueError(f"{name} tile {tile} is not a free tile of the layout")
        self.goal = np.array(goal, dtype=np.int64)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:2] = np.asarray(start) + self.np_random.uniform(
            AGENT_RADIUS, 1 - AGENT_RADIUS, size=2)
        self.data.qpos[2] = self.np_random.uniform(-np.pi, np.pi)
        mujoco.mj_forward(self.model, self.data)
        return self._obs(), self._info()

    def state(self) -> np.ndarray:
        qpos, qvel = self.data.qpos, self.data.qvel
        return np.array([qpos[0], qpos[1], wrap_angle(qpos[2]), qvel[0], qvel[1], qvel[2]])

    def _obs(self) -> dict:
        return {"state": self.state(), "goal": self.goal.copy(), "layout": self._layout_obs.copy()}

    def _tile(self) -> tuple[int, int]:
        return common.tile_of(self.data.qpos[:2])

    def _info(self) -> dict:
        tile = self._tile()
        return {"tile": tile, "is_success": tile == (self.goal[0], self.goal[1])}

    def step(self, action):
        self.data.ctrl[:] = np.clip(action, -1.0, 1.0)
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        info = self._info()
        terminated = bool(info["is_success"])
        return self._obs(), 0.0 if terminated else -1.0, terminated, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return render_topdown(self.layout, self.goal, self.state()[None], self.tile_pixels)


def render_topdown(layout: np.ndarray, goal, states: np.ndarray, tile_pixels: int = 20) -> np.ndarray:
    """A top-down RGB image (north up): walls dark, goal green, agents red with a heading line."""
    px = tile_pixels
    size = common.GRID * px
    image = np.full((size, size, 3), 235, dtype=np.uint8)
    wall_rows, wall_cols = np.nonzero(np.flipud(layout.T))  # row 0 = top = largest j
    for r, c in zip(wall_rows, wall_cols):
        image[r * px:(r + 1) * px, c * px:(c + 1) * px] = (70, 70, 80)
    gr = common.GRID - 1 - int(goal[1])
    image[gr * px:(gr + 1) * px, int(goal[0]) * px:(int(goal[0]) + 1) * px] = (60, 180, 75)
    rows, cols = np.mgrid[0:size, 0:size]
    for x, y, theta, *_ in states:
        cx, cy = x * px, (common.GRID - y) * px
        image[(cols - cx) ** 2 + (rows - cy) ** 2 <= (AGENT_RADIUS * px * 1.6) ** 2] = (200, 40, 40)
        for s in np.linspace(0, 0.45 * px, 2 * px):
            r, c = int(cy - s * np.sin(theta)), int(cx + s * np.cos(theta))
            if 0 <= r < size and 0 <= c < size:
                image[r, c] = (255, 255, 255)
    return image


if "PointMazeNav-v0" not in gym.registry:
    gym.register(id="PointMazeNav-v0", entry_point=PointMazeEnv, max_episode_steps=common.T_MAX)
