"""What several HORIBLe-VRN scripts must agree on.

The maze world (layouts, start/goal pairs, tiles f_Z / f_S, the shortest-path prior), the HL
segmentation of Algorithm 1, datasets, input features, the networks whose checkpoints pass between
scripts, the hierarchical policy of Sect. 3.2, and batched evaluation.

Tile convention, used everywhere: tile (i, j) is the unit square [i, i+1] x [j, j+1]; a layout is
indexed ``layout[i, j]`` (True = wall); HL action 0..3 = North (+y), East (+x), South (-y), West (-x).
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn

GRID = 25  # tiles per side
T_MAX = 500  # episode horizon T
H = 10  # sub-goal horizon H
NUM_OPTIONS = 4  # |O|: North, East, South, West
DIRECTIONS = np.array([[0, 1], [1, 0], [0, -1], [-1, 0]])  # (di, dj) of each HL action
OPTION_NAMES = ("North", "East", "South", "West")
NUM_DATA_LAYOUTS = 12  # ids 0-11: data layouts (settings 1, 2); ids 12-23: held-out (setting 3)
PAIR_DISTANCE = (10, 32)  # shortest-path length (moves) of every start/goal pair
CROP = 7  # k: side of the VRN input crops
PRIOR_CLIP = 10.0  # prior crops are centred on the agent's tile and clipped to [-10, 10]


# ----------------------------------------------------------------------------------------------
# The maze world (Sect. 5.1)
# ----------------------------------------------------------------------------------------------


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
    """Walls on the outer ring plus random wall segments, keeping the free space connected."""
    layout = np.zeros((GRID, GRID), dtype=bool)
    layout[[0, -1], :] = layout[:, [0, -1]] = True
    target = rng.uniform(0.24, 0.30) * (GRID - 2) ** 2
    while layout[1:-1, 1:-1].sum() < target:
        i, j = rng.integers(1, GRID - 1, size=2)
        length = int(rng.integers(2, 8))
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
    rng = np.random.default_rng(20230918)
    stack = np.stack([_random_layout(rng) for _ in range(2 * NUM_DATA_LAYOUTS)])
    stack.setflags(write=False)
    return stack


def layouts() -> np.ndarray:
    """The 24 layouts (24, 25, 25) bool, True = wall: ids 0-11 data layouts, 12-23 held out."""
    return _layouts()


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


def start_goal_pairs(setting: int) -> list[tuple[int, tuple[int, int], tuple[int, int]]]:
    """The fixed (layout_id, start_tile, goal_tile) pairs of an evaluation setting (Sect. 5.1).

    1: 25 pairs on each data layout (where the data is collected).
    2: the data layouts, pairs formed from all start and goal tiles of setting 1 (a start may now
       be a goal and vice versa), setting 1's own pairs left out.
    3: 50 pairs on each held-out layout.
    """
    if setting == 1:
        return [(lid, s, g) for lid in range(NUM_DATA_LAYOUTS) for s, g in _pairs(lid, 25)]
    if setting == 2:
        result = []
        for lid in range(NUM_DATA_LAYOUTS):
            own = set(_pairs(lid, 25))
            tiles = sorted({t for pair in own for t in pair})
            distances = {g: bfs_distances(layouts()[lid], g) for g in tiles}
            for s in tiles:
                for g in tiles:
                    d = distances[g][s]
                    if s != g and (s, g) not in own and PAIR_DISTANCE[0] <= d <= PAIR_DISTANCE[1]:
                        result.append((lid, s, g))
        return result
    if setting == 3:
        return [(lid, s, g) for lid in range(NUM_DATA_LAYOUTS, 2 * NUM_DATA_LAYOUTS)
                for s, g in _pairs(lid, 50)]
    raise ValueError(f"setting must be 1, 2 or 3, got {setting}")


def value_prior(layout, goal) -> np.ndarray:
    """The prior plan V_p^Z (Sect. 3.3): VI with always-successful moves = minus the BFS distance.

    Free tiles: -(moves to the goal), the goal 0. Walls and unreachable tiles: the floor value
    -GRID**2, below every reachable value.
    """
    dist = bfs_distances(layout_array(layout), tuple(int(v) for v in goal))
    return np.where(dist >= 0, -dist, -(GRID**2)).astype(np.float64)


@functools.lru_cache(maxsize=4096)
def _prior_cached(layout_bytes: bytes, goal: tuple[int, int]) -> np.ndarray:
    layout = np.frombuffer(layout_bytes, dtype=bool).reshape(GRID, GRID)
    prior = value_prior(layout, goal)
    prior.setflags(write=False)
    return prior


def cached_prior(layout: np.ndarray, goal) -> np.ndarray:
    """value_prior, computed once per (layout, goal)."""
    return _prior_cached(np.ascontiguousarray(layout, dtype=bool).tobytes(),
                         (int(goal[0]), int(goal[1])))


# ----------------------------------------------------------------------------------------------
# HL time stamps (Sect. 4.2, Algorithm 1)
# ----------------------------------------------------------------------------------------------


def hl_segments(tiles: np.ndarray, episode_ends: np.ndarray, horizon: int = H) -> np.ndarray:
    """Algorithm 1, the intended rule: the sorted start index h_i of every HL segment.

    A new segment starts at the first step whose tile differs from the tile of the segment's first
    state (Alg. 1, l. 3), after the last step of an episode (l. 4), and after `horizon` steps
    (l. 5). Printed Alg. 1 also advances t in the iteration that detects a tile change; here that
    step is the first of the new segment. Segment i spans [starts[i], starts[i+1]).
    """
    rows, cols = np.asarray(tiles)[:, 0].tolist(), np.asarray(tiles)[:, 1].tolist()
    ends = np.asarray(episode_ends, dtype=bool).tolist()
    starts, h = [0], 0
    for t in range(1, len(rows)):
        if ends[t - 1] or rows[t] != rows[h] or cols[t] != cols[h] or t - h == horizon:
            starts.append(t)
            h = t
    return np.array(starts if rows else [], dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# Inputs of the policies (Sect. 3.3, 5.1)
# ----------------------------------------------------------------------------------------------

PAD = CROP // 2
NEIGHBOURS_8 = np.array([[0, 1], [1, 1], [1, 0], [1, -1], [0, -1], [-1, -1], [-1, 0], [-1, 1]])
FEATURE_DIM = 17  # see ll_features


@dataclass
class EpisodeMaps:
    """Per-episode maps, padded by CROP // 2 tiles: walls (1 = wall, off-map = wall) and the prior.

    The prior never changes within an episode, so it is computed once per (layout, goal).
    """

    walls: np.ndarray  # (E, 31, 31) float32
    prior: np.ndarray  # (E, 31, 31) float32, off-map = the floor value

    @classmethod
    def build(cls, layouts_: np.ndarray, goals: np.ndarray) -> "EpisodeMaps":
        layouts_ = np.asarray(layouts_, dtype=bool)
        priors = np.stack([cached_prior(lay, g) for lay, g in zip(layouts_, goals)])
        walls = np.pad(layouts_, ((0, 0), (PAD, PAD), (PAD, PAD)), constant_values=True)
        prior = np.pad(priors, ((0, 0), (PAD, PAD), (PAD, PAD)), constant_values=-(GRID**2))
        return cls(walls.astype(np.float32), prior.astype(np.float32))

    def take(self, index: np.ndarray) -> "EpisodeMaps":
        return EpisodeMaps(self.walls[index], self.prior[index])


def _crops(maps: np.ndarray, tiles: np.ndarray, size: int) -> np.ndarray:
    """(B, size, size) windows of padded maps (B, 31, 31) centred on each tile."""
    offsets = np.arange(size) - size // 2 + PAD
    rows = tiles[:, 0, None, None] + offsets[None, :, None]
    cols = tiles[:, 1, None, None] + offsets[None, None, :]
    return maps[np.arange(len(tiles))[:, None, None], rows, cols]


def vrn_input(states: np.ndarray, maps: EpisodeMaps) -> np.ndarray:
    """z^I (B, 6, 7, 7): layout crop, prior crop, theta, xdot, ydot, thetadot broadcast (Sect. 5.1).

    The prior crop is relative to the agent's tile and clipped to [-PRIOR_CLIP, PRIOR_CLIP], so
    that a plan reads alike wherever the goal is; walls and off-map tiles get -PRIOR_CLIP.
    """
    states = np.asarray(states, dtype=np.float32)
    tiles = tiles_of(states[:, :2])
    centre = maps.prior[np.arange(len(tiles)), tiles[:, 0] + PAD, tiles[:, 1] + PAD]
    prior = np.clip(_crops(maps.prior, tiles, CROP) - centre[:, None, None], -PRIOR_CLIP, PRIOR_CLIP)
    broadcast = np.broadcast_to(states[:, 2:, None, None], (len(states), 4, CROP, CROP))
    return np.concatenate([_crops(maps.walls, tiles, CROP)[:, None], prior[:, None], broadcast],
                          axis=1).astype(np.float32)


def ll_features(states: np.ndarray, target_tiles: np.ndarray, maps: EpisodeMaps) -> np.ndarray:
    """The MLP input (B, 17) for a target tile: the LL sub-goal z_sg, or the goal for flat policies.

    [offset of the agent from its tile centre (2), cos theta, sin theta, xdot, ydot, thetadot,
    target tile centre minus position (2), occupancy of the 8 neighbour tiles N, NE, ..., NW (8)].
    Positions enter only relative to tiles, so the features do not depend on where the maze is.
    """
    states = np.asarray(states, dtype=np.float32)
    tiles = tiles_of(states[:, :2])
    offset = states[:, :2] - (tiles + 0.5)
    target = (np.asarray(target_tiles) + 0.5) - states[:, :2]
    rows = tiles[:, 0, None] + NEIGHBOURS_8[None, :, 0] + PAD
    cols = tiles[:, 1, None] + NEIGHBOURS_8[None, :, 1] + PAD
    occupancy = maps.walls[np.arange(len(tiles))[:, None], rows, cols]
    theta = states[:, 2:3]
    return np.concatenate([offset, np.cos(theta), np.sin(theta), states[:, 3:6], target, occupancy],
                          axis=1).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Policies and batched evaluation
# ----------------------------------------------------------------------------------------------


class Policy:
    """The interface `rollout` drives: `reset` with the first batched observation, then `act`.

    Observations are batched dicts: "state" (B, 6), "goal" (B, 2), "layout" (B, 25, 25).
    """

    def reset(self, obs: dict) -> None:
        self.maps = EpisodeMaps.build(obs["layout"], obs["goal"])

    def act(self, obs: dict) -> np.ndarray:
        raise NotImplementedError


class HierarchicalPolicy(Policy):
    """The two-level architecture of Sect. 3.2.

    A new HL action o is chosen from z^I when the agent's tile differs from the tile where the
    current HL action began, when H steps have passed, or at the episode start; the LL acts
    towards the sub-goal tile z_sg = that tile + the direction of o.
    `choose_options(z_input) -> (B,) int` and `low_level(ll_features) -> (B, 2)` act on arrays.
    """

    def __init__(self, choose_options, low_level, horizon: int = H):
        self.choose_options, self.low_level, self.horizon = choose_options, low_level, horizon

    def reset(self, obs: dict) -> None:
        super().reset(obs)
        n = len(obs["state"])
        self.options = np.zeros(n, dtype=np.int64)
        self.segment_tiles = np.full((n, 2), -1, dtype=np.int64)
        self.segment_steps = np.zeros(n, dtype=np.int64)

    def act(self, obs: dict) -> np.ndarray:
        states = obs["state"]
        tiles = tiles_of(states[:, :2])
        new = (tiles != self.segment_tiles).any(axis=1) | (self.segment_steps >= self.horizon)
        if new.any():
            self.options[new] = self.choose_options(vrn_input(states[new], self.maps.take(new)))
            self.segment_tiles[new] = tiles[new]
            self.segment_steps[new] = 0
        self.segment_steps += 1
        subgoals = self.segment_tiles + DIRECTIONS[self.options]
        return self.low_level(ll_features(states, subgoals, self.maps))


@dataclass
class Rollouts:
    """What `rollout` returns: per-episode outcomes and, when recorded, the transitions."""

    successes: np.ndarray  # (E,) bool
    lengths: np.ndarray  # (E,) int
    transitions: dict = field(default_factory=dict)  # per key a list of per-episode arrays

    @property
    def success_rate(self) -> float:
        return float(self.successes.mean())


def rollout(policy: Policy, episodes: list, seed: int, record: bool = False) -> Rollouts:
    """Run `episodes` [(layout id or 25 x 25 array, start_tile, goal_tile), ...] in lockstep.

    All envs step together with one batched `policy.act` per step; a finished env is not stepped
    again (its action is ignored). Episode k is reset with seed `seed + k`. With `record`, the
    transitions are kept, and the policy's `options` attribute, when it has one, as "options".
    """
    from env_pointmaze import PointMazeEnv

    envs = [PointMazeEnv() for _ in episodes]
    first = [env.reset(seed=seed + k, options={"layout": lay, "start": s, "goal": g})[0]
             for k, (env, (lay, s, g)) in enumerate(zip(envs, episodes))]
    obs = {key: np.stack([o[key] for o in first]) for key in ("state", "goal", "layout")}
    policy.reset(obs)
    n = len(envs)
    active = np.ones(n, dtype=bool)
    successes = np.zeros(n, dtype=bool)
    lengths = np.zeros(n, dtype=np.int64)
    steps = []
    for _ in range(T_MAX):
        actions = np.clip(np.asarray(policy.act(obs), dtype=np.float32), -1.0, 1.0)
        states = obs["state"].copy()
        step = {"observations": obs["state"], "actions": actions, "active": active.copy()}
        if record and hasattr(policy, "options"):
            step["options"] = policy.options.copy()
        for k in np.flatnonzero(active):
            next_obs, _, terminated, _, _ = envs[k].step(actions[k])
            states[k] = next_obs["state"]
            lengths[k] += 1
            if terminated:
                successes[k], active[k] = True, False
        step["next_observations"], step["terminals"] = states, successes & step["active"]
        obs["state"] = states
        if record:
            steps.append(step)
        if not active.any():
            break
    transitions = {}
    if record:
        for key in steps[0]:
            if key != "active":
                stacked = np.stack([s[key] for s in steps], axis=1)  # (E, T, ...)
                transitions[key] = [stacked[k, : lengths[k]] for k in range(n)]
    return Rollouts(successes, lengths, transitions)


def evaluation_episodes(setting: int, per_layout: int, seed: int) -> list:
    """Sect. 5.4: `per_layout` rollouts on each of the setting's 12 layouts, pairs sampled."""
    rng = np.random.default_rng([seed, setting])
    by_layout: dict = {}
    for lid, s, g in start_goal_pairs(setting):
        by_layout.setdefault(lid, []).append((lid, s, g))
    return [pairs[k] for pairs in by_layout.values()
            for k in rng.choice(len(pairs), size=per_layout, replace=per_layout > len(pairs))]


def evaluate(policy: Policy, episodes: list, seed: int) -> dict:
    """Success rate, mean episode length and per-episode outcomes of `episodes` (see rollout)."""
    result = rollout(policy, episodes, seed)
    return {"success_rate": result.success_rate, "mean_length": float(result.lengths.mean()),
            "successes": result.successes.tolist(), "lengths": result.lengths.tolist()}


def evaluate_settings(policy: Policy, per_layout: int, seed: int) -> dict:
    """{setting: evaluate(...)} for the three settings, `per_layout` episodes per layout."""
    return {s: evaluate(policy, evaluation_episodes(s, per_layout, seed), seed + 1000 * s)
            for s in (1, 2, 3)}


# ----------------------------------------------------------------------------------------------
# Datasets (schema: README.md)
# ----------------------------------------------------------------------------------------------

# key: (dtype kind, trailing shape, length given by "N" transitions or "E" episodes)
DATASET_SCHEMA = {
    "observations": ("f", (6,), "N"), "actions": ("f", (2,), "N"),
    "next_observations": ("f", (6,), "N"), "rewards": ("f", (), "N"),
    "terminals": ("b", (), "N"), "timeouts": ("b", (), "N"), "episode_ids": ("i", (), "N"),
    "goals": ("i", (2,), "N"), "layouts": ("b", (GRID, GRID), "E"), "layout_ids": ("i", (), "E"),
    "expert_options": ("i", (), "N"),
}


def dataset_meta(**fields) -> str:
    import gymnasium
    import mujoco
    versions = {"numpy": np.__version__, "torch": torch.__version__, "mujoco": mujoco.__version__,
                "gymnasium": gymnasium.__version__}
    return json.dumps({**fields, "T": T_MAX, "H": H, "versions": versions})


def save_dataset(path: str, data: dict) -> None:
    """Write an npz atomically: a temporary file beside `path`, then a rename."""
    tmp = f"{path}.tmp{os.getpid()}.npz"
    try:
        np.savez_compressed(tmp, **data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_dataset(path: str) -> dict:
    """Load and validate a dataset; any problem raises one ValueError naming the file."""
    def fail(problem: str):
        raise ValueError(f"{path}: {problem}")

    if not os.path.isfile(path):
        fail("no such file")
    try:
        with np.load(path, allow_pickle=False) as archive:
            data = {key: archive[key] for key in archive.files}
    except Exception as error:  # np.load raises many kinds for a file that is not an npz
        fail(f"not a readable .npz file ({type(error).__name__}: {error})")
    missing = [k for k in (*DATASET_SCHEMA, "meta") if k not in data]
    if missing:
        fail(f"missing keys {missing}")
    sizes = {"N": len(data["actions"]), "E": len(data["layout_ids"])}
    for key, (kind, shape, length) in DATASET_SCHEMA.items():
        array = data[key]
        if array.dtype.kind != kind and not (kind == "i" and array.dtype.kind == "u"):
            fail(f"'{key}' has dtype {array.dtype}, expected kind '{kind}'")
        if array.shape != (sizes[length], *shape):
            fail(f"'{key}' has shape {array.shape}, expected {(sizes[length], *shape)}")
        if kind == "f" and not np.isfinite(array).all():
            fail(f"'{key}' holds NaN or infinite values")
    try:
        data["meta"] = json.loads(str(data["meta"]))
    except json.JSONDecodeError:
        fail("'meta' is not a JSON string")
    n, e = sizes["N"], sizes["E"]
    ids = data["episode_ids"]
    if n == 0 or e == 0:
        fail("no transitions")
    if ids[0] != 0 or ids[-1] != e - 1 or not np.isin(np.diff(ids), (0, 1)).all():
        fail(f"episode_ids must run contiguously from 0 to {e - 1}")
    ends = np.append(ids[1:] != ids[:-1], True)
    flagged = data["terminals"] | data["timeouts"]
    if not np.array_equal(flagged, ends):
        fail("each episode must end with exactly one terminal or timeout flag, on its last step")
    inner = ~ends[:-1]
    if not np.allclose(data["next_observations"][:-1][inner], data["observations"][1:][inner]):
        fail("next_observations do not match the following observations within episodes")
    if not np.array_equal(data["rewards"], np.where(data["terminals"], 0.0, -1.0)):
        fail("rewards must be -1 per step and 0 on reaching the goal")
    if not (data["goals"] == data["goals"][np.flatnonzero(np.append(True, ends[:-1]))][ids]).all():
        fail("goals change within an episode")
    if not (0 <= data["expert_options"]).all() or not (data["expert_options"] < NUM_OPTIONS).all():
        fail(f"expert_options must lie in 0..{NUM_OPTIONS - 1}")
    return data
