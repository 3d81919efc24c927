"""The worlds a policy is trained and evaluated in, and what each one provides (`World`).

`pointmazenav` is the project's own PointMazeNav-v0 (env_pointmaze) and the default everywhere.
`pointmaze-large`, `pointmaze-medium` and `pointmaze-umaze` are the community's Gymnasium-Robotics
PointMaze mazes (`pip install -e ".[pointmaze]"`), seen through `PointMazeAdapter` as our tile
world: the maze map becomes a 25 x 25 layout (tile (i, j) = map column i, map row R - 1 - j,
everything beyond the map wall), the observation (x, y, vx, vy) becomes the state
[x + W/2, y + R/2, 0, vx, vy, 0] in cell units (PointMaze has no heading), the actions are its x/y
forces, and an episode ends at PointMaze's success rule (within 0.45 of the goal point, which
lies up to 0.25 from its cell's centre). The goal point, in cell units, comes with each
observation: in the goal cell the LL is handed the goal point instead of a sub-goal tile.

A world's layouts are indexed by id; ids below `num_data_layouts` are where its data is
collected. For PointMaze, layout 0 is the world's own maze (settings 1 and 2: its start/goal cell
pairs, split in two fixed halves) and the other ids are the other PointMaze mazes (setting 3).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, Literal, get_args

import numpy as np

import env_pointmaze
from env_pointmaze import GRID, bfs_distances, check_free_tiles


@dataclass(frozen=True)
class World:
    """What the rest of the project takes from a world."""

    name: str  # --world
    episode_steps: int  # T: an episode is truncated after this many steps
    subgoal_horizon: int  # H of Alg. 1 and Sect. 3.2: the longest HL segment
    gamma: float  # the per-step discount of the offline RL rows
    num_data_layouts: int  # layout ids below this are the data layouts (settings 1, 2)
    layouts: Callable[[], np.ndarray]  # () -> (L, 25, 25) bool, the layout of each id
    pairs: Callable[[int], list]  # setting 1..3 -> [(layout id, start tile, goal tile), ...]
    make_envs: Callable[[int], list]  # n -> n envs that take reset options {layout, start, goal}
    physics: Callable[[], dict]  # what checkpoints and datasets record, and loading compares
    evaluation_episodes: Callable  # (setting, per_layout, seed) -> the episodes of one evaluation

    def layout(self, layout) -> np.ndarray:
        """A layout id of this world, or a 25 x 25 0/1 array -> the validated bool array."""
        if np.ndim(layout) == 0:
            count = len(self.layouts())
            if not 0 <= int(layout) < count:
                raise ValueError(f"layout id {layout} is not in 0..{count - 1}")
            return self.layouts()[int(layout)]
        return env_pointmaze.layout_array(layout)


# ----------------------------------------------------------------------------------------------
# PointMazeNav-v0, the project's own world (env_pointmaze)
# ----------------------------------------------------------------------------------------------


def pairs_by_layout(pairs: list) -> dict:
    """{layout id: its (layout id, start, goal) pairs}, in the order of `pairs`."""
    by_layout: dict = {}
    for pair in pairs:
        by_layout.setdefault(pair[0], []).append(pair)
    return by_layout


def _own_evaluation_episodes(setting: int, per_layout: int, seed: int) -> list:
    """Sect. 5.4: `per_layout` rollouts on each of the setting's 12 layouts, pairs sampled."""
    rng = np.random.default_rng([seed, setting])
    by_layout = pairs_by_layout(env_pointmaze.start_goal_pairs(setting))
    return [pairs[k] for pairs in by_layout.values()
            for k in rng.choice(len(pairs), size=per_layout, replace=per_layout > len(pairs))]


POINTMAZENAV = World(
    name="pointmazenav", episode_steps=env_pointmaze.T_MAX, subgoal_horizon=10, gamma=0.99,
    num_data_layouts=env_pointmaze.NUM_DATA_LAYOUTS, layouts=env_pointmaze.layouts,
    pairs=env_pointmaze.start_goal_pairs,
    make_envs=lambda n: [env_pointmaze.PointMazeEnv() for _ in range(n)],
    physics=env_pointmaze.physics, evaluation_episodes=_own_evaluation_episodes)


# ----------------------------------------------------------------------------------------------
# Gymnasium-Robotics PointMaze, through an adapter
# ----------------------------------------------------------------------------------------------

MAZES = ("large", "medium", "umaze")  # the community's mazes, gymnasium_robotics maps
MAZE_MAPS = {"large": "LARGE_MAZE", "medium": "MEDIUM_MAZE", "umaze": "U_MAZE"}
ENV_IDS = {"large": "PointMaze_Large-v3", "medium": "PointMaze_Medium-v3",
           "umaze": "PointMaze_UMaze-v3"}  # the registered envs; "...Dense-v3" differ in reward
EPISODE_STEPS = {"large": 800, "medium": 600, "umaze": 300}  # the registered PointMaze limits
# H and gamma for PointMaze's 0.01 s step, calibrated on how long a cell crossing takes
# (docs/pointmaze.md): PointMazeNav-v0's H = 10 is 1.5 tile crossings of its optimal data (6.5
# steps each), with gamma 0.99 per step; the data of collect_data.py's waypoint controller in
# pointmaze-large changes cell every 20.8 steps, so H = 30 (1.4 crossings) and gamma =
# 0.99 ** (6.5 / 20.8) per step, the same discount per crossing.
POINTMAZE_H = 30
POINTMAZE_GAMMA = 0.9969
SUCCESS_DISTANCE = 0.45  # PointMaze's success rule (gymnasium_robotics.envs.maze.maze_v4)
MIN_PAIR_DISTANCE = 2  # start/goal cell pairs at least this many moves apart


def _robotics():
    try:
        import gymnasium_robotics
        from gymnasium_robotics.envs.maze import maps
        from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv
    except ImportError:
        raise ImportError('the PointMaze worlds need gymnasium-robotics: pip install -e '
                          '".[pointmaze]"') from None
    return gymnasium_robotics, maps, PointMazeEnv


def maze_map(maze: str) -> list:
    """The community maze's map: a list of rows, 1 = wall, row 0 at the top (+y)."""
    return [[int(cell) for cell in row] for row in getattr(_robotics()[1], MAZE_MAPS[maze])]


def maze_of_env_id(env_id: str) -> str | None:
    """The maze of a registered PointMaze env id (its Dense variant too), else None."""
    for maze, registered in ENV_IDS.items():
        if env_id in (registered, registered.replace("-v3", "Dense-v3")):
            return maze
    return None


def to_cells(xy: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """PointMaze's (x, y) in metres (origin at the centre of a map of `rows` x `cols` cells) ->
    our cell units."""
    return np.asarray(xy) + np.array([cols / 2, rows / 2])


def pointmaze_states(observation: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """PointMaze observations (..., 4) = (x, y, vx, vy) -> our states (..., 6) =
    [x, y (cell units), 0, vx, vy, 0]: PointMaze has no heading."""
    observation = np.asarray(observation)
    states = np.zeros((*observation.shape[:-1], 6), dtype=observation.dtype)
    states[..., :2] = to_cells(observation[..., :2], rows, cols)
    states[..., 3:5] = observation[..., 2:]
    return states


def layout_from_map(rows: list) -> np.ndarray:
    """A PointMaze map (R rows of W cells, row 0 at the top) -> our 25 x 25 layout: tile (i, j) =
    column i, row R - 1 - j; tiles beyond the map are wall."""
    grid = np.asarray(rows, dtype=bool)
    r, w = grid.shape
    if r > GRID or w > GRID:
        raise ValueError(f"a PointMaze map of {r} x {w} does not fit the {GRID} x {GRID} grid")
    layout = np.ones((GRID, GRID), dtype=bool)
    layout[:w, :r] = grid[::-1].T
    return layout


def map_from_layout(layout: np.ndarray) -> tuple[list, int, int]:
    """Our layout -> (PointMaze map, R, W): the smallest map that holds every free tile and the
    wall ring around them, the inverse of layout_from_map."""
    free = np.argwhere(~layout)
    w, r = free.max(axis=0) + 2
    grid = layout[:w, :r].T[::-1]
    return grid.astype(int).tolist(), int(r), int(w)


class PointMazeAdapter:
    """A Gymnasium-Robotics PointMaze env seen as our world: reset options {"layout": a layout id
    of the world or a 25 x 25 array, "start", "goal": tiles}; observation {"state" (6,), "goal"
    tile, "layout" (25, 25), "goal_point" (2,) in cell units}; reward -1 per step and 0 on
    success; terminated once within SUCCESS_DISTANCE of the goal point.

    One PointMaze env per layout is built on first use and kept (a build takes ~0.1 s)."""

    def __init__(self, world: World):
        self.world = world
        self.envs: dict = {}

    def reset(self, *, seed: int | None = None, options: dict):
        self.layout = self.world.layout(options["layout"])
        self.layout_obs = self.layout.astype(np.int8)
        key = self.layout.tobytes()
        if key not in self.envs:
            rows, r, w = map_from_layout(self.layout)
            self.envs[key] = (_robotics()[2](maze_map=rows, continuing_task=False), r, w)
        self.env, self.rows, self.cols = self.envs[key]
        check_free_tiles(self.layout, start=options["start"], goal=options["goal"])
        self.goal = np.array(options["goal"], dtype=np.int64)
        raw, _ = self.env.reset(seed=seed, options={"goal_cell": self.cell(options["goal"]),
                                                    "reset_cell": self.cell(options["start"])})
        return self._obs(raw), {}

    def cell(self, tile) -> np.ndarray:
        """Our tile (i, j) -> PointMaze's (row, column)."""
        return np.array([self.rows - 1 - int(tile[1]), int(tile[0])])

    def _obs(self, raw: dict) -> dict:
        return {"state": pointmaze_states(raw["observation"], self.rows, self.cols),
                "goal": self.goal.copy(),
                "layout": self.layout_obs.copy(),
                "goal_point": to_cells(raw["desired_goal"], self.rows, self.cols)}

    def step(self, action):
        raw, _, _, _, info = self.env.step(np.clip(action, -1.0, 1.0))
        success = bool(info["success"])
        return self._obs(raw), 0.0 if success else -1.0, success, False, info


@functools.cache
def _maze_layouts(world_maze: str) -> np.ndarray:
    """Layout 0: the world's maze; then the other community mazes, in MAZES order."""
    order = [world_maze] + [m for m in MAZES if m != world_maze]
    stack = np.stack([layout_from_map(maze_map(m)) for m in order])
    stack.setflags(write=False)
    return stack


@functools.cache
def _maze_pairs(world_maze: str, setting: int) -> tuple:
    """Setting 1 / 2: the two halves of the world maze's cell pairs (at least MIN_PAIR_DISTANCE
    moves apart), shuffled by a fixed seed; setting 3: every such pair of the other mazes."""
    if setting not in (1, 2, 3):
        raise ValueError(f"setting must be 1, 2 or 3, got {setting}")
    layouts = _maze_layouts(world_maze)

    def pairs_of(lid):
        free = [tuple(int(v) for v in t) for t in np.argwhere(~layouts[lid])]
        distances = {g: bfs_distances(layouts[lid], g) for g in free}
        return [(lid, s, g) for s in free for g in free
                if distances[g][s] >= MIN_PAIR_DISTANCE]
    if setting == 3:
        return tuple(p for lid in range(1, len(layouts)) for p in pairs_of(lid))
    own = pairs_of(0)
    order = np.random.default_rng(2024).permutation(len(own))
    half = order[: len(own) // 2] if setting == 1 else order[len(own) // 2:]
    return tuple(own[k] for k in sorted(half))


def _maze_evaluation_episodes(world_maze: str, setting: int, per_layout: int, seed: int) -> list:
    """12 * per_layout pairs of the setting drawn without replacement (as many episodes as one
    setting of PointMazeNav-v0 runs)."""
    pairs = _maze_pairs(world_maze, setting)
    rng = np.random.default_rng([seed, setting])
    count = env_pointmaze.NUM_DATA_LAYOUTS * per_layout
    return [pairs[k] for k in rng.choice(len(pairs), size=count, replace=count > len(pairs))]


_ADAPTERS: dict = {}  # world name -> the adapters made so far, reused by later rollouts


def _adapters(world: World, n: int) -> list:
    pool = _ADAPTERS.setdefault(world.name, [])
    pool.extend(PointMazeAdapter(world) for _ in range(n - len(pool)))
    return pool[:n]


def _maze_physics(maze: str) -> dict:
    return {"WORLD": f"pointmaze-{maze}", "TIMESTEP": 0.01, "FRAME_SKIP": 1.0,
            "gymnasium_robotics": _robotics()[0].__version__}


def _maze_world(maze: str) -> World:
    name = f"pointmaze-{maze}"
    world = World(
        name=name, episode_steps=EPISODE_STEPS[maze], subgoal_horizon=POINTMAZE_H,
        gamma=POINTMAZE_GAMMA, num_data_layouts=1,
        layouts=functools.partial(_maze_layouts, maze),
        pairs=lambda setting: list(_maze_pairs(maze, int(setting))),
        make_envs=lambda n: _adapters(world, n),
        physics=functools.partial(_maze_physics, maze),
        evaluation_episodes=functools.partial(_maze_evaluation_episodes, maze))
    return world


WorldName = Literal["pointmazenav", "pointmaze-large", "pointmaze-medium", "pointmaze-umaze"]
WORLD_NAMES = get_args(WorldName)  # PointMazeNav-v0, then one world per maze of MAZES
DEFAULT_WORLD = "pointmazenav"


@functools.cache
def get_world(name: str = DEFAULT_WORLD) -> World:
    """The world of `name` (WORLD_NAMES); a PointMaze world needs gymnasium-robotics."""
    if name == POINTMAZENAV.name:
        return POINTMAZENAV
    if name not in WORLD_NAMES:
        raise ValueError(f"world {name!r}, expected one of {WORLD_NAMES}")
    _robotics()
    return _maze_world(name.removeprefix("pointmaze-"))
