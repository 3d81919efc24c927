"""PointMazeNav-v0: a point mass with a heading navigating a 25 x 25 tile maze (Sect. 5.1).

This module owns the world: tiles (f_Z, f_S), the 24 fixed layouts, the start/goal pairs of the
three evaluation settings, the MuJoCo physics and the Gymnasium env. It imports nothing of the
project; `common` re-exports the world's names.

State s = [x, y, theta, xdot, ydot, thetadot]; action a = (a_v, a_theta) in [-1, 1]^2: thrust
along the heading and rotational acceleration. Thrust acts only along the heading and sideways
velocity persists while the agent turns (hovercraft-like), so a good controller must plan its
turns.

World v3 physics: little linear damping (the agent keeps its momentum), a weak rotation motor (about
1.2 rad/s of spin at most) and weak braking: reverse thrust is only REVERSE_THRUST = 8 % of forward
thrust (the thrust action maps piecewise-linearly, a >= 0 -> a, a < 0 -> 0.08 a, so the whole action
axis is used and 0 still coasts; with stronger braking, the prior-following HL over the collector's
trained LL succeeds too often: docs/environment.md). An HL that follows the shortest-path prior with
a fixed tie-break makes L-shaped paths; the agent reaches the corner fast, cannot brake or turn in
time, overshoots, and the prior sends it back: it can orbit the turn until the time limit.
Shortest-path planning on tiles alone is therefore not enough; an HL that takes the state (velocity,
heading) into account does much better.

Layouts: an outer wall ring plus short random interior wall segments, open enough that a greedy
local navigator solves most pairs (`navigator_fractions`), as the paper's flat baselines suggest.

Reward -1 per step, 0 and terminated=True once the agent's tile is the goal tile; the 500-step
limit truncates (TimeLimit, registered on import).
"""

from __future__ import annotations

import functools
from collections import deque

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

# ----------------------------------------------------------------------------------------------
# Tiles and layouts
# ----------------------------------------------------------------------------------------------

GRID = 25  # tiles per side
T_MAX = 500  # episode horizon T
DIRECTIONS = np.array([[0, 1], [1, 0], [0, -1], [-1, 0]])  # (di, dj) of N (+y), E (+x), S, W
NUM_DATA_LAYOUTS = 12  # ids 0-11: data layouts (settings 1, 2); ids 12-23: held-out (setting 3)
# which start/goal pairs the settings hold, recorded in every results.json: 2 since setting 2 is
# the paper's (setting 1's pairs and their swaps); before, it held every pair of setting 1's tiles
# but setting 1's own
SETTINGS_REVISION = 2
PAIR_DISTANCE = (10, 32)  # shortest-path length (moves) of every start/goal pair
LAYOUT_SEED = 20230918  # the generator's seed: the 24 layouts are fixed
WALL_FRACTION = (0.10, 0.12)  # share of interior tiles that are wall, drawn uniformly per layout
SEGMENT_LENGTHS = (1, 3)  # interior wall segments are 1..3 tiles long, horizontal or vertical
NAVIGATOR_MOVES = 60  # move budget of the greedy navigator probe


def tile_of(xy) -> tuple[int, int]:
    """f_Z: the tile (i, j) holding a continuous position (x, y)."""
    return int(np.floor(xy[0])), int(np.floor(xy[1]))


def tiles_of(xy: np.ndarray) -> np.ndarray:
    """f_Z for a batch of positions (..., 2) -> (..., 2) int."""
    return np.floor(xy).astype(np.int64)


def tile_center(tile) -> np.ndarray:
    """f_S: the continuous centre of a tile."""
    return np.asarray(tile, dtype=np.float64) + 0.5


def bfs_distances(layout: np.ndarray, source) -> np.ndarray:
    """Moves from `source` to every tile over free 4-neighbours; -1 where unreachable or wall."""
    walls = np.asarray(layout, dtype=bool).ravel().tolist()
    dist = [-1] * (GRID * GRID)
    start = int(source[0]) * GRID + int(source[1])
    if not walls[start]:
        dist[start] = 0
        queue = deque([start])
        steps = (GRID, 1, -GRID, -1)  # flat offsets; the outer ring is wall, so no wrap-around
        while queue:
            cell = queue.popleft()
            for step in steps:
                nxt = cell + step
                if 0 <= nxt < GRID * GRID and not walls[nxt] and dist[nxt] < 0:
                    dist[nxt] = dist[cell] + 1
                    queue.append(nxt)
    return np.array(dist, dtype=np.int64).reshape(GRID, GRID)


def is_connected(layout: np.ndarray) -> bool:
    """True when every free tile is reachable from every other."""
    free = np.argwhere(~layout)
    return len(free) > 0 and int((bfs_distances(layout, tuple(free[0])) >= 0).sum()) == len(free)


def _random_layout(rng: np.random.Generator) -> np.ndarray:
    """The outer ring plus random 1-3-tile wall segments (10-12 % of the interior), connected.

    A segment is kept only when all free tiles stay connected.
    """
    layout = np.zeros((GRID, GRID), dtype=bool)
    layout[[0, -1], :] = layout[:, [0, -1]] = True
    target = rng.uniform(*WALL_FRACTION) * (GRID - 2) ** 2
    while layout[1:-1, 1:-1].sum() < target:
        i, j = rng.integers(1, GRID - 1, size=2)
        length = int(rng.integers(SEGMENT_LENGTHS[0], SEGMENT_LENGTHS[1] + 1))
        candidate = layout.copy()
        if rng.random() < 0.5:
            candidate[i : min(i + length, GRID - 1), j] = True
        else:
            candidate[i, j : min(j + length, GRID - 1)] = True
        if is_connected(candidate):
            layout = candidate
    return layout


@functools.cache
def _layouts() -> np.ndarray:
    rng = np.random.default_rng(LAYOUT_SEED)
    stack = np.stack([_random_layout(rng) for _ in range(2 * NUM_DATA_LAYOUTS)])
    stack.setflags(write=False)
    return stack


def layouts() -> np.ndarray:
    """The 24 layouts (24, 25, 25) bool, True = wall: ids 0-11 data layouts, 12-23 held out."""
    return _layouts()


def check_free_tiles(layout: np.ndarray, **tiles) -> None:
    """Raise ValueError naming the first of `tiles` (name=tile) that is off the grid or a wall."""
    for name, tile in tiles.items():
        if not (0 <= tile[0] < GRID and 0 <= tile[1] < GRID) or layout[tuple(tile)]:
            raise ValueError(f"{name} tile {tuple(tile)} is not a free tile of the layout")


def layout_array(layout) -> np.ndarray:
    """A layout id or a 25 x 25 0/1 array -> a validated bool array."""
    if np.ndim(layout) == 0:
        if not 0 <= int(layout) < 2 * NUM_DATA_LAYOUTS:
            raise ValueError(f"layout id {layout} is not in 0..{2 * NUM_DATA_LAYOUTS - 1}")
        return layouts()[int(layout)]
    grid = np.asarray(layout)
    if grid.shape != (GRID, GRID) or not np.isin(grid, (0, 1)).all():
        raise ValueError(f"a layout must be a {GRID} x {GRID} array of 0/1, got shape {grid.shape}")
    grid = grid.astype(bool)
    if not (grid[[0, -1], :].all() and grid[:, [0, -1]].all()) or grid.all():
        raise ValueError("a layout needs walls on its whole outer ring and a free interior")
    return grid


@functools.cache
def _pairs(layout_id: int, count: int) -> tuple:
    """`count` distinct long-horizon (start, goal) pairs of one layout, fixed by its id."""
    layout = layouts()[layout_id]
    rng = np.random.default_rng(1000 + layout_id)
    free = [tuple(int(v) for v in t) for t in np.argwhere(~layout)]
    pairs: list = []
    while len(pairs) < count:
        start, goal = (free[k] for k in rng.choice(len(free), size=2, replace=False))
        d = bfs_distances(layout, goal)[start]
        if PAIR_DISTANCE[0] <= d <= PAIR_DISTANCE[1] and (start, goal) not in pairs:
            pairs.append((start, goal))
    return tuple(pairs)


@functools.cache
def _setting_pairs(setting: int) -> tuple:
    if setting == 1:
        return tuple((lid, s, g) for lid in range(NUM_DATA_LAYOUTS) for s, g in _pairs(lid, 25))
    if setting == 2:  # setting 1's pairs and each of them swapped, goal tile to start tile
        return tuple(dict.fromkeys((lid, *pair) for lid in range(NUM_DATA_LAYOUTS)
                                   for s, g in _pairs(lid, 25) for pair in ((s, g), (g, s))))
    if setting == 3:
        return tuple((lid, s, g) for lid in range(NUM_DATA_LAYOUTS, 2 * NUM_DATA_LAYOUTS)
                     for s, g in _pairs(lid, 50))
    raise ValueError(f"setting must be 1, 2 or 3, got {setting}")


def start_goal_pairs(setting: int) -> list[tuple[int, tuple[int, int], tuple[int, int]]]:
    """The fixed (layout_id, start_tile, goal_tile) pairs of an evaluation setting (Sect. 5.1).

    1: 25 pairs on each data layout (where the data is collected).
    2: setting 1's pairs and the same pairs swapped (a start tile is now a goal and vice versa:
       "we additionally allow start tiles being goal tiles and vice versa", Sect. 5.1).
    3: 50 pairs on each held-out layout.
    Every pair is PAIR_DISTANCE (10-32) moves apart.
    """
    return list(_setting_pairs(int(setting)))


def greedy_navigator_success(layout, start, goal, rng: np.random.Generator,
                             max_moves: int = NAVIGATOR_MOVES) -> bool:
    """A local tile navigator reaches `goal` from `start` within `max_moves` moves.

    It sees only the walls of its 4 neighbours and the goal tile; each move goes to the free
    N/E/S/W neighbour whose centre is nearest the goal's (Euclidean), ties broken at random with
    `rng`. It has no memory, so a dead end or a U-shaped wall facing the goal traps it. A probe
    of how open the layouts are: how much of the task local information alone solves.
    """
    walls = np.asarray(layout, dtype=bool).tolist()
    (i, j), (gi, gj) = (int(v) for v in start), (int(v) for v in goal)
    for _ in range(max_moves):
        if (i, j) == (gi, gj):
            return True
        best, choices = None, []
        for di, dj in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            ni, nj = i + di, j + dj
            if 0 <= ni < GRID and 0 <= nj < GRID and not walls[ni][nj]:
                d = (ni - gi) ** 2 + (nj - gj) ** 2  # squared: exact ties on the integer grid
                if best is None or d < best:
                    best, choices = d, [(ni, nj)]
                elif d == best:
                    choices.append((ni, nj))
        if not choices:
            return False
        i, j = choices[0] if len(choices) == 1 else choices[int(rng.integers(len(choices)))]
    return (i, j) == (gi, gj)


def navigator_fractions(seed: int = 0, max_moves: int = NAVIGATOR_MOVES) -> dict[int, float]:
    """{setting: fraction of its pairs the greedy navigator solves}, each pair once (openness)."""
    result = {}
    for setting in (1, 2, 3):
        rng = np.random.default_rng([seed, setting])
        pairs = start_goal_pairs(setting)
        solved = sum(greedy_navigator_success(layouts()[lid], s, g, rng, max_moves)
                     for lid, s, g in pairs)
        result[setting] = solved / len(pairs)
    return result


# ----------------------------------------------------------------------------------------------
# Physics and the Gymnasium env
# ----------------------------------------------------------------------------------------------

TIMESTEP = 0.01  # MuJoCo step (s), Euler
FRAME_SKIP = 10  # MuJoCo steps per env step: one control step is 0.1 s
THRUST_GEAR = 3.0  # peak forward acceleration (tiles/s^2); unit mass, so gear = acceleration
REVERSE_THRUST = 0.08  # reverse thrust as a share of forward thrust: weak braking (v2: 0.15)
ROTATION_GEAR = 6.0  # peak angular acceleration (rad/s^2): a weak rotation motor
DAMPING_XY = 0.3  # little drag: the agent keeps its momentum (terminal speed 10 tiles/s)
DAMPING_THETA = 5.0  # with ROTATION_GEAR, caps the spin at 1.2 rad/s
AGENT_RADIUS = 0.15
PHYSICS = ("TIMESTEP", "FRAME_SKIP", "THRUST_GEAR", "REVERSE_THRUST", "ROTATION_GEAR", "DAMPING_XY",
           "DAMPING_THETA", "AGENT_RADIUS")  # the constants above: the world a policy acts in


def physics() -> dict:
    """The physics constants now in force, by name: checkpoints and datasets record them, and
    loading refuses those made under other physics."""
    return {name: float(globals()[name]) for name in PHYSICS}


def thrust_control(a_v):
    """The thrust action in [-1, 1] -> the motor control: a >= 0 -> a, a < 0 -> REVERSE_THRUST a.

    Piecewise linear, so the whole action axis is used and 0 still means coast.
    """
    return np.where(a_v >= 0, a_v, REVERSE_THRUST * a_v)


def _wall_boxes(layout: np.ndarray) -> list[tuple[float, float, float, float]]:
    """Walls as (centre x, centre y, half x, half y) boxes, each run of wall tiles along j merged."""
    boxes = []
    for i in range(GRID):
        j = 0
        while j < GRID:
            if layout[i, j]:
                end = j
                while end + 1 < GRID and layout[i, end + 1]:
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
    <motor name="thrust" site="thruster" gear="{THRUST_GEAR} 0 0 0 0 0" ctrlrange="{-REVERSE_THRUST} 1" ctrllimited="true"/>
    <motor name="rotate" joint="theta" gear="{ROTATION_GEAR}" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>"""


@functools.lru_cache(maxsize=64)
def _compiled_model(layout_bytes: bytes) -> mujoco.MjModel:
    layout = np.frombuffer(layout_bytes, dtype=bool).reshape(GRID, GRID)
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
            "goal": spaces.Box(0, GRID - 1, shape=(2,), dtype=np.int64),
            "layout": spaces.MultiBinary([GRID, GRID]),
        })
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._set_layout(layouts()[0])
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
            self._set_layout(layout_array(options.get("layout", 0)))
            goal = tuple(options["goal"]) if "goal" in options else self._sample_free_tile()
            start = tuple(options["start"]) if "start" in options else self._sample_free_tile(goal)
        else:
            pairs = start_goal_pairs(int(options.get("setting", 1)))
            layout_id, start, goal = pairs[int(self.np_random.integers(len(pairs)))]
            self._set_layout(layouts()[layout_id])
        check_free_tiles(self.layout, start=start, goal=goal)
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
        return tile_of(self.data.qpos[:2])

    def _info(self) -> dict:
        tile = self._tile()
        return {"tile": tile, "is_success": tile == (self.goal[0], self.goal[1])}

    def step(self, action):
        a_v, a_theta = np.clip(action, -1.0, 1.0)
        self.data.ctrl[:] = a_v if a_v >= 0 else REVERSE_THRUST * a_v, a_theta  # thrust_control()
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
    size = GRID * px
    image = np.full((size, size, 3), 235, dtype=np.uint8)
    wall_rows, wall_cols = np.nonzero(np.flipud(layout.T))  # row 0 = top = largest j
    for r, c in zip(wall_rows, wall_cols):
        image[r * px:(r + 1) * px, c * px:(c + 1) * px] = (70, 70, 80)
    gr = GRID - 1 - int(goal[1])
    image[gr * px:(gr + 1) * px, int(goal[0]) * px:(int(goal[0]) + 1) * px] = (60, 180, 75)
    rows, cols = np.mgrid[0:size, 0:size]
    for x, y, theta, *_ in states:
        cx, cy = x * px, (GRID - y) * px
        image[(cols - cx) ** 2 + (rows - cy) ** 2 <= (AGENT_RADIUS * px * 1.6) ** 2] = (200, 40, 40)
        for s in np.linspace(0, 0.45 * px, 2 * px):
            r, c = int(cy - s * np.sin(theta)), int(cx + s * np.cos(theta))
            if 0 <= r < size and 0 <= c < size:
                image[r, c] = (255, 255, 255)
    return image


if "PointMazeNav-v0" not in gym.registry:
    # a string entry point, so that the spec serialises (Minari stores it with each dataset)
    gym.register(id="PointMazeNav-v0", entry_point="env_pointmaze:PointMazeEnv",
                 max_episode_steps=T_MAX)
