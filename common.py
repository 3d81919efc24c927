"""What several HORIBLe-VRN scripts must agree on.

The maze world (owned by `env_pointmaze`: tiles f_Z / f_S, layouts, start/goal pairs; its names
are re-exported here) and the shortest-path prior, the HL segmentation of Algorithm 1, datasets,
input features, the networks whose checkpoints pass between scripts, the hierarchical policy of
Sect. 3.2, and batched evaluation.

Tile convention, used everywhere: tile (i, j) is the unit square [i, i+1] x [j, j+1]; a layout is
indexed ``layout[i, j]`` (True = wall); HL action 0..3 = North (+y), East (+x), South (-y), West (-x).
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch
import torch.nn as nn

from env_pointmaze import (  # noqa: F401  the world, re-exported: common.X keeps working
    DIRECTIONS,
    GRID,
    NUM_DATA_LAYOUTS,
    PAIR_DISTANCE,
    T_MAX,
    PointMazeEnv,
    bfs_distances,
    greedy_navigator_success,
    is_connected,
    layout_array,
    layouts,
    navigator_fractions,
    physics,
    start_goal_pairs,
    tile_center,
    tile_of,
    tiles_of,
)

H = 10  # sub-goal horizon H
NUM_OPTIONS = 4  # |O|: North, East, South, West
OPTION_NAMES = ("North", "East", "South", "West")
CROP = 7  # k: side of the VRN input crops
PRIOR_CLIP = 10.0  # prior crops are clipped to the agent's tile value +- 10


# ----------------------------------------------------------------------------------------------
# The maze world (Sect. 5.1): env_pointmaze owns it; the prior plan
# ----------------------------------------------------------------------------------------------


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
TARGET_COLUMNS = slice(7, 9)  # the columns of ll_features that hold the target minus the position
# ll_features towards the sub-goal of option o = those towards the start tile + SUBGOAL_SHIFTS[o]
SUBGOAL_SHIFTS = np.zeros((NUM_OPTIONS, FEATURE_DIM), dtype=np.float32)
SUBGOAL_SHIFTS[:, TARGET_COLUMNS] = DIRECTIONS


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


def _rows(maps: EpisodeMaps, episodes) -> np.ndarray:
    """Episode index of each batch row: `episodes`, or one episode per row when None."""
    return np.arange(len(maps.walls)) if episodes is None else np.asarray(episodes)


def _crops(padded: np.ndarray, tiles: np.ndarray, size: int, episodes: np.ndarray) -> np.ndarray:
    """(B, size, size) windows of padded maps (E, 31, 31) centred on each tile."""
    offsets = np.arange(size) - size // 2 + PAD
    rows = tiles[:, 0, None, None] + offsets[None, :, None]
    cols = tiles[:, 1, None, None] + offsets[None, None, :]
    return padded[episodes[:, None, None], rows, cols]


def _neighbours(padded: np.ndarray, tiles: np.ndarray, offsets: np.ndarray,
                episodes: np.ndarray) -> np.ndarray:
    """(B, K) entries of padded maps (E, 31, 31) at each tile plus each of the K offsets (di, dj)."""
    cells = tiles[:, None, :] + offsets[None] + PAD
    return padded[episodes[:, None], cells[..., 0], cells[..., 1]]


def vrn_input(states: np.ndarray, maps: EpisodeMaps, episodes=None) -> np.ndarray:
    """z^I (B, 6, 7, 7): layout crop, prior crop, theta, xdot, ydot, thetadot broadcast (Sect. 5.1).

    Row b uses the maps of episode `episodes[b]` (default: episode b). The prior crop holds the
    prior's values (minus the moves to the goal), clipped to [v - PRIOR_CLIP, v + PRIOR_CLIP]
    around the value v of the agent's tile; walls and off-map tiles get v - PRIOR_CLIP.
    """
    states = np.asarray(states, dtype=np.float32)
    episodes = _rows(maps, episodes)
    tiles = tiles_of(states[:, :2])
    centre = maps.prior[episodes, tiles[:, 0] + PAD, tiles[:, 1] + PAD][:, None, None]
    prior = np.clip(_crops(maps.prior, tiles, CROP, episodes), centre - PRIOR_CLIP,
                    centre + PRIOR_CLIP)
    broadcast = np.broadcast_to(states[:, 2:, None, None], (len(states), 4, CROP, CROP))
    walls = _crops(maps.walls, tiles, CROP, episodes)
    return np.concatenate([walls[:, None], prior[:, None], broadcast], axis=1).astype(np.float32)


def ll_features(states: np.ndarray, target_tiles: np.ndarray, maps: EpisodeMaps,
                episodes=None) -> np.ndarray:
    """The MLP input (B, 17) for a target tile: the LL sub-goal z_sg, or the goal for flat policies.

    [offset of the agent from its tile centre (2), cos theta, sin theta, xdot, ydot, thetadot,
    target tile centre minus position (2), occupancy of the 8 neighbour tiles N, NE, ..., NW (8)].
    Positions enter only relative to tiles, so the features do not depend on where the maze is.
    """
    states = np.asarray(states, dtype=np.float32)
    episodes = _rows(maps, episodes)
    tiles = tiles_of(states[:, :2])
    offset = states[:, :2] - (tiles + 0.5)
    target = (np.asarray(target_tiles) + 0.5) - states[:, :2]
    occupancy = _neighbours(maps.walls, tiles, NEIGHBOURS_8, episodes)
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
            rows = np.flatnonzero(new)
            self.options[rows] = self.choose_options(vrn_input(states[rows], self.maps, rows))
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
    envs = [PointMazeEnv() for _ in episodes]
    first = [env.reset(seed=seed + k, options={"layout": lay, "start": s, "goal": g})[0]
             for k, (env, (lay, s, g)) in enumerate(zip(envs, episodes))]
    obs = {key: np.stack([o[key] for o in first]) for key in ("state", "goal", "layout")}
    obs["state"] = obs["state"].astype(np.float32)  # policies see the states a dataset stores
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


def setting_episodes(setting: int, per_layout: int, seed: int) -> tuple[list, int]:
    """What `evaluate_settings(..., seed)` runs for one setting: its episodes and the reset seed."""
    return evaluation_episodes(setting, per_layout, seed), seed + 1000 * setting


def evaluate_settings(policy: Policy, per_layout: int, seed: int) -> dict:
    """{setting: evaluate(...)} for the three settings, `per_layout` episodes per layout."""
    return {s: evaluate(policy, *setting_episodes(s, per_layout, seed)) for s in (1, 2, 3)}


# ----------------------------------------------------------------------------------------------
# Command lines: one-line errors, numeric ranges, outputs that can be written
# ----------------------------------------------------------------------------------------------


def exit_with_error(message: str) -> None:
    """End a CLI with a one-line error on stderr and exit status 2 (bad input), no traceback."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


@dataclass(frozen=True)
class Range:
    """The valid values of a numeric argument: low <= value <= high (low < value when
    `open_low`), None = unbounded; a float must also be finite."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False

    def holds(self, value) -> bool:
        above = self.low is None or (value > self.low if self.open_low else value >= self.low)
        return math.isfinite(value) and above and (self.high is None or value <= self.high)

    def __str__(self) -> str:
        if self.high is None:
            return f"{'>' if self.open_low else '>='} {self.low}"
        if self.low is None:
            return f"<= {self.high}"
        return f"in {'(' if self.open_low else '['}{self.low}, {self.high}]"


AT_LEAST_1, NON_NEGATIVE, POSITIVE = Range(1), Range(0), Range(0, open_low=True)
UNIT, UNIT_OPEN_LOW = Range(0, 1), Range(0, 1, open_low=True)  # [0, 1], (0, 1]


def check_ranges(args) -> None:
    """Refuse the first argument outside its range in `type(args).RANGES` {field: Range}, when
    the dataclass has one (a None value, an option left unset, passes)."""
    for name, valid in getattr(type(args), "RANGES", {}).items():
        value = getattr(args, name)
        if value is not None and not valid.holds(value):
            exit_with_error(f"--{name.replace('_', '-')} {value}: must be {valid}")


def cli(args_type, argv: list | None = None):
    """Parse the command line (`argv`, default sys.argv) into the dataclass `args_type` and
    refuse out-of-range numbers (its RANGES) with one line and exit status 2."""
    import tyro
    args = tyro.cli(args_type, args=argv)
    check_ranges(args)
    return args


def check_writable(path: str, flag: str, folder: bool = False) -> None:
    """Refuse, before any work, an output that cannot be written: the file `path` (its directory
    must exist), or with `folder` the folder `path` (created when missing, inside its nearest
    existing ancestor). A file is created and removed there to make sure."""
    import tempfile
    if folder:
        where = os.path.abspath(path)
        while not os.path.exists(where):
            where = os.path.dirname(where)
        if not os.path.isdir(where):
            exit_with_error(f"{flag} {path}: {where} is not a directory")
    else:
        where = os.path.dirname(os.path.abspath(path))
        if os.path.isdir(path):
            exit_with_error(f"{flag} {path}: is a directory")
        if not os.path.isdir(where):
            exit_with_error(f"{flag} {path}: no such directory {where}")
    try:
        with tempfile.TemporaryFile(dir=where):
            pass
    except OSError as error:
        exit_with_error(f"{flag} {path}: cannot write in {where} ({error.strerror})")


# ----------------------------------------------------------------------------------------------
# Datasets (schema: README.md)
# ----------------------------------------------------------------------------------------------

# key: (dtype: "float32" exactly, or any "bool" / "integer" dtype, trailing shape, length given by
# "N" transitions or "E" episodes)
DATASET_SCHEMA = {
    "observations": ("float32", (6,), "N"), "actions": ("float32", (2,), "N"),
    "next_observations": ("float32", (6,), "N"), "rewards": ("float32", (), "N"),
    "terminals": ("bool", (), "N"), "timeouts": ("bool", (), "N"),
    "episode_ids": ("integer", (), "N"), "goals": ("integer", (2,), "N"),
    "layouts": ("bool", (GRID, GRID), "E"), "layout_ids": ("integer", (), "E"),
    "expert_options": ("integer", (), "N"),
}
DTYPE_KINDS = {"float32": "f", "bool": "b", "integer": "iu"}
MINARI_PREFIX = "minari:"  # --dataset minari:NAME reads NAME from the local Minari store


def dataset_meta(**fields) -> str:
    import gymnasium
    import mujoco
    versions = {"numpy": np.__version__, "torch": torch.__version__, "mujoco": mujoco.__version__,
                "gymnasium": gymnasium.__version__}
    return json.dumps({**fields, "T": T_MAX, "H": H, "physics": physics(), "versions": versions})


# world v2's physics: those of every checkpoint and dataset made before they recorded their own
UNRECORDED_PHYSICS = {"TIMESTEP": 0.01, "FRAME_SKIP": 10.0, "THRUST_GEAR": 3.0,
                      "REVERSE_THRUST": 0.15, "ROTATION_GEAR": 6.0, "DAMPING_XY": 0.3,
                      "DAMPING_THETA": 5.0, "AGENT_RADIUS": 0.15}


def physics_mismatch(recorded: dict | None) -> str | None:
    """Why a checkpoint's or dataset's recorded physics are not the world's now (None: they are);
    a file that records none was made in world v2 (UNRECORDED_PHYSICS)."""
    recorded = UNRECORDED_PHYSICS if recorded is None else recorded
    differs = [f"{name} {recorded.get(name)} (now {value})" for name, value in physics().items()
               if recorded.get(name) != value]
    return "it was made under other physics: " + ", ".join(differs) if differs else None


def save_dataset(path: str, data: dict) -> None:
    """Write an npz atomically: a temporary file beside `path`, then a rename."""
    tmp = f"{path}.tmp{os.getpid()}.npz"
    try:
        np.savez_compressed(tmp, **data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _read_npz(path: str) -> dict:
    """The arrays of an .npz dataset, unvalidated; a problem raises ValueError (without path)."""
    if not os.path.isfile(path):
        raise ValueError("no such file")
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}
    except Exception as error:  # np.load raises many kinds for a file that is not an npz
        raise ValueError(f"not a readable .npz file ({type(error).__name__}: {error})") from None


def load_dataset(path: str) -> dict:
    """Load and validate a dataset: an .npz file, or `minari:NAME` from the local Minari store
    (see read_minari); any problem raises one ValueError naming the file and the problem."""
    def fail(problem: str):
        raise ValueError(f"{path}: {problem}")

    try:
        data = (read_minari(path[len(MINARI_PREFIX):]) if path.startswith(MINARI_PREFIX)
                else _read_npz(path))
    except ValueError as error:
        fail(str(error))
    missing = [k for k in (*DATASET_SCHEMA, "meta") if k not in data]
    if missing:
        fail(f"missing keys {missing}")
    sizes = {"N": len(data["actions"]), "E": len(data["layout_ids"])}
    for key, (dtype, shape, length) in DATASET_SCHEMA.items():
        array = data[key]
        if (array.dtype != np.float32 if dtype == "float32"
                else array.dtype.kind not in DTYPE_KINDS[dtype]):
            fail(f"'{key}' has dtype {array.dtype}, expected {dtype}")
        if array.shape != (sizes[length], *shape):
            fail(f"'{key}' has shape {array.shape}, expected {(sizes[length], *shape)}")
        if dtype == "float32" and not np.isfinite(array).all():
            fail(f"'{key}' holds NaN or infinite values")
    try:
        data["meta"] = json.loads(str(data["meta"]))
    except json.JSONDecodeError:
        fail("'meta' is not a JSON string")
    mismatch = physics_mismatch(data["meta"].get("physics"))
    if mismatch:
        fail(f"{mismatch}: collect it again")
    n, e = sizes["N"], sizes["E"]
    ids = data["episode_ids"]
    if n == 0 or e == 0:
        fail("no transitions")
    if ids[0] != 0 or ids[-1] != e - 1 or not np.isin(np.diff(ids), (0, 1)).all():
        fail(f"episode_ids must run contiguously from 0 to {e - 1}")
    ends = np.append(ids[1:] != ids[:-1], True)
    flagged = data["terminals"] | data["timeouts"]
    if not np.array_equal(flagged, ends) or (data["terminals"] & data["timeouts"]).any():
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
    layout_ids = data["layout_ids"]
    if not ((0 <= layout_ids) & (layout_ids < 2 * NUM_DATA_LAYOUTS)).all():
        fail(f"layout_ids must lie in 0..{2 * NUM_DATA_LAYOUTS - 1} (the built-in layouts), "
             f"found {layout_ids[(layout_ids < 0) | (layout_ids >= 2 * NUM_DATA_LAYOUTS)][0]}")
    differs = np.flatnonzero((data["layouts"] != layouts()[layout_ids]).any(axis=(1, 2)))
    if len(differs):
        fail(f"layouts[{differs[0]}] is not the built-in layout {layout_ids[differs[0]]} that "
             f"layout_ids[{differs[0]}] names")
    goals = data["goals"]
    off_grid = np.flatnonzero(((goals < 0) | (goals >= GRID)).any(axis=1))
    if len(off_grid):
        fail(f"goal {tuple(goals[off_grid[0]].tolist())} of episode {ids[off_grid[0]]} is off the "
             f"{GRID} x {GRID} grid")
    on_wall = np.flatnonzero(data["layouts"][ids, goals[:, 0], goals[:, 1]])
    if len(on_wall):
        fail(f"goal {tuple(goals[on_wall[0]].tolist())} of episode {ids[on_wall[0]]} is a wall "
             "of its layout")
    return data


def load_dataset_or_exit(path: str) -> dict:
    """load_dataset for a CLI: any problem is one line on stderr and exit status 2."""
    try:
        return load_dataset(path)
    except ValueError as error:
        exit_with_error(str(error))


def episode_goals(data: dict) -> np.ndarray:
    """The goal tile of each episode (E, 2) of a loaded dataset."""
    first = np.flatnonzero(np.append(True, data["episode_ids"][1:] != data["episode_ids"][:-1]))
    return data["goals"][first]


def dataset_maps(data: dict) -> EpisodeMaps:
    """The padded wall and prior maps of every episode of a loaded dataset."""
    return EpisodeMaps.build(data["layouts"], episode_goals(data))


# Datasets in Minari (pip install -e ".[minari]"; README: Minari). One Minari episode per dataset
# episode, in order: observations Dict(state (T+1, 6) float32 = s_0..s_T, goal (T+1, 2) int64),
# actions, rewards, terminations (= terminals), truncations (= timeouts) and
# infos["expert_options"], T each; once per episode its reset options {"layout": the 25 x 25
# layout, "start", "goal": tiles} and the episode metadata "layout_id"; the dataset's `meta` JSON
# in the dataset metadata under MINARI_META.

MINARI_META = "horible_meta"


def _minari():
    try:
        import minari
    except ImportError:
        raise ValueError('minari is not installed (pip install -e ".[minari]")') from None
    return minari


def minari_store() -> str:
    """The local Minari store: $MINARI_DATASETS_PATH, else ~/.minari/datasets (the folder that
    minari's get_dataset_path uses, without creating it)."""
    return os.environ.get("MINARI_DATASETS_PATH",
                          os.path.join(os.path.expanduser("~"), ".minari", "datasets"))


def check_minari_name(name: str, flag: str) -> None:
    """Refuse, before any work, a Minari dataset id that is malformed or already in the store."""
    try:
        _minari()
        from minari.dataset.minari_dataset import parse_dataset_id
        parse_dataset_id(name)
    except ValueError as error:
        exit_with_error(f"{flag} {name}: {str(error).splitlines()[0]}")
    except TypeError:  # an id without its version
        exit_with_error(f"{flag} {name}: a Minari dataset id is [NAMESPACE/]NAME-vVERSION, "
                        "e.g. horible/optimal-v0")
    if os.path.exists(os.path.join(minari_store(), name)):
        exit_with_error(f"{flag} {name}: already in the Minari store {minari_store()} "
                        f"(remove it with `minari delete {name}`)")
    check_writable(minari_store(), f"{flag} {name}: the Minari store", folder=True)


def save_minari(name: str, data: dict):
    """Write a loaded dataset (load_dataset) into the local Minari store as dataset `name`, with
    the env spec of PointMazeNav-v0; returns the MinariDataset. Raises ValueError when the
    dataset's next_observations are not exactly the following observations within episodes
    (Minari keeps one chain of observations per episode)."""
    minari = _minari()
    import gymnasium
    from minari.data_collector import EpisodeBuffer
    ends = np.append(data["episode_ids"][1:] != data["episode_ids"][:-1], True)
    if not np.array_equal(data["next_observations"][:-1][~ends[:-1]],
                          data["observations"][1:][~ends[:-1]]):
        raise ValueError("next_observations differ from the following observations within an "
                         "episode: Minari keeps one chain of observations per episode")
    bounds = np.append(0, np.flatnonzero(ends) + 1)
    buffers = []
    for episode, (first, end) in enumerate(zip(bounds[:-1], bounds[1:])):
        states = np.concatenate([data["observations"][first:end],
                                 data["next_observations"][end - 1:end]])
        goal = data["goals"][first]
        buffers.append(EpisodeBuffer(
            id=episode,
            options={"layout": data["layouts"][episode], "start": tiles_of(states[:1, :2])[0],
                     "goal": goal},
            observations={"state": states, "goal": np.repeat(goal[None], len(states), axis=0)},
            actions=data["actions"][first:end], rewards=data["rewards"][first:end],
            terminations=data["terminals"][first:end], truncations=data["timeouts"][first:end],
            infos={"expert_options": data["expert_options"][first:end]}))
    observation_space = gymnasium.spaces.Dict({
        "state": gymnasium.spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32),
        "goal": gymnasium.spaces.Box(0, GRID - 1, shape=(2,), dtype=np.int64)})
    with warnings.catch_warnings():  # minari's advice to name an author, e-mail and code link
        warnings.simplefilter("ignore", UserWarning)
        dataset = minari.create_dataset_from_buffers(
            name, buffers, env="PointMazeNav-v0", eval_env="PointMazeNav-v0",
            observation_space=observation_space,
            algorithm_name=f"HORIBLe-VRN collect_data.py ({data['meta'].get('collector')})",
            description="HORIBLe-VRN demonstrations (README: Datasets, Minari); per episode the "
                        "reset options hold its layout, start and goal tiles",
            requirements=["horible-vrn"])
    dataset.storage.update_episode_metadata([{"layout_id": int(i)} for i in data["layout_ids"]])
    dataset.storage.update_metadata({MINARI_META: json.dumps(data["meta"])})
    return dataset


def export_minari(name: str, data: dict, source: str) -> None:
    """save_minari for a CLI: a problem is one line and exit status 2; prints what it wrote."""
    start = time.time()
    try:
        dataset = save_minari(name, data)
    except ValueError as error:
        exit_with_error(f"{source}: {error}")
    print(f"wrote Minari dataset {name} to {os.path.join(minari_store(), name)}: "
          f"{dataset.total_episodes} episodes, {dataset.total_steps} steps, "
          f"{dataset.storage.metadata['dataset_size']} MB, {time.time() - start:.1f} s")


def read_minari(name: str) -> dict:
    """The arrays of Minari dataset `name` as save_minari wrote them, unvalidated (load_dataset
    validates them like an npz); a problem raises ValueError."""
    minari = _minari()
    try:
        dataset = minari.load_dataset(name)
    except Exception as error:  # minari raises FileNotFoundError, ValueError, ... for a bad id
        raise ValueError(f"no dataset {name!r} in the Minari store {minari_store()} "
                         f"({type(error).__name__})") from None
    storage = dataset.storage
    if MINARI_META not in storage.metadata:
        raise ValueError("not a HORIBLe-VRN dataset (export_minari.py writes them)")
    indices = range(storage.total_episodes)
    episodes = list(storage.get_episodes(indices))
    metadata = list(storage.get_episode_metadata(indices))
    if not episodes:
        raise ValueError("no transitions")

    def joined(part) -> np.ndarray:
        return np.concatenate([part(episode) for episode in episodes])

    try:
        return {
            "observations": joined(lambda ep: ep["observations"]["state"][:-1]),
            "actions": joined(lambda ep: ep["actions"]),
            "next_observations": joined(lambda ep: ep["observations"]["state"][1:]),
            "rewards": joined(lambda ep: ep["rewards"]),
            "terminals": joined(lambda ep: ep["terminations"]),
            "timeouts": joined(lambda ep: ep["truncations"]),
            "episode_ids": np.repeat(np.arange(len(episodes)),
                                     [len(episode["actions"]) for episode in episodes]),
            "goals": joined(lambda ep: ep["observations"]["goal"][:-1]),
            "layouts": np.stack([m["options"]["layout"] for m in metadata]),
            "layout_ids": np.array([m["layout_id"] for m in metadata]),
            "expert_options": joined(lambda ep: ep["infos"]["expert_options"]),
            "meta": storage.metadata[MINARI_META],
        }
    except (KeyError, TypeError) as error:
        raise ValueError(f"an episode lacks {error} (not written by export_minari.py)") from None


# ----------------------------------------------------------------------------------------------
# Networks whose checkpoints pass between scripts (Sect. 3.3, 5.1, 5.3; README: Architecture)
# ----------------------------------------------------------------------------------------------

HIDDEN = 256  # width of the two hidden layers of every MLP
VRN_CHANNELS = 32  # hidden channels of the VRN's 3x3 convolutions
VRN_LAYERS = 3  # 3x3 convolution layers of the VRN trunk (receptive field = the 7 x 7 crop)
LOG_STD_RANGE = (-5.0, 2.0)
VALUE_SCALE = 10.0  # output scale of the non-residual VRN: discounted HL returns lie in [-100, 0]
WALL_SCORE = -1e4  # a masking VRN's value at wall tiles: below any return, finite for a softmax
CENTRE = CROP // 2
READOUT = [(CENTRE + di, CENTRE + dj) for di, dj in DIRECTIONS]  # N, E, S, W neighbour cells


def mlp(in_dim: int, out_dim: int, hidden: int = HIDDEN) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, out_dim))


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor):
    """log N(a; mean, diag(exp(log_std))^2), summed over the action dimensions."""
    z = (actions - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)


class Network(nn.Module):
    """A module that remembers its constructor arguments, so that a checkpoint can rebuild it."""

    def __init__(self, **spec):
        super().__init__()
        self.spec = {"type": type(self).__name__, **spec}

    def entry(self) -> dict:
        """What a checkpoint stores of this network."""
        return {"spec": self.spec, "state_dict": {k: v.cpu() for k, v in self.state_dict().items()}}


class GaussianMLP(Network):
    """The LL policy pi(a | s, z_sg) and the flat BC policy: a plain Gaussian over the actions.

    Mean and log standard deviation from an MLP over `ll_features`; the dataset's actions are
    clipped to [-1, 1] and modelled without squashing; acting takes the clipped mean.
    """

    uses_vrn_input = False

    def __init__(self, in_dim: int = FEATURE_DIM, hidden: int = HIDDEN):
        super().__init__(in_dim=in_dim, hidden=hidden)
        self.body = mlp(in_dim, 4, hidden)

    def forward(self, features, z=None):
        mean, log_std = self.body(features).chunk(2, dim=-1)
        return mean, log_std.clamp(*LOG_STD_RANGE)

    def log_prob(self, actions, features, z=None):
        return gaussian_log_prob(*self(features, z), actions)

    def mean_action(self, features, z=None):
        return self(features, z)[0]


class SquashedGaussianMLP(GaussianMLP):
    """The collector's SAC LL (train_collector.py): a = tanh(u), u ~ N(mean, std) from the same
    MLP as GaussianMLP. Acting takes tanh(mean), so the actions it records lie in (-1, 1), where
    the learners' plain Gaussian models them."""

    def sample(self, features):
        """A reparameterised action and its log density (tanh change of variables)."""
        mean, log_std = self(features)
        u = mean + log_std.exp() * torch.randn_like(mean)
        log_prob = gaussian_log_prob(mean, log_std, u)
        # log |d tanh(u) / du| = 2 (log 2 - u - softplus(-2u)), numerically stable
        log_prob = log_prob - (2 * (np.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), log_prob

    def mean_action(self, features, z=None):
        return torch.tanh(self(features)[0])

    def log_prob(self, actions, features, z=None):
        raise NotImplementedError("the learners model recorded actions with GaussianMLP")


class VRN(Network):
    """The Value Refinement Network (Sect. 3.3): z^I (B, 6, 7, 7) -> a refined 7 x 7 value map.

    The values at the centre's N/E/S/W neighbours are the 4 HL action scores: softmax = the
    Soft-VRN policy omega(o | z^I), the scores themselves = Q(z^I, o) (stage 2, HBCQ, the
    collector's DQN). 3x3 convolutions (same padding) see the prior channel relative to the
    agent's tile value v (a plan reads alike wherever the goal is). Two forms:

    - `residual=False`, the default (Sect. 3.3 as printed): the prior crop is an input channel
      (relative, in units of PRIOR_CLIP) beside v / GRID broadcast (how far the goal is), and the
      refined map is the network's output times `value_scale`, on the scale of discounted
      per-step returns. Nothing wires the untrained network's argmax to the prior's.
    - `residual=True` (`--vrn-residual`, an ablation): a learned correction added to the prior
      crop. Its untrained argmax is already the prior's best neighbour, and Q only sees the
      prior's 1-per-tile scale.

    With `mask_walls` (the default), wall tiles (z^I channel 0) get WALL_SCORE, so that no HL
    action points into a wall: the collector's data has no such action, and the residual form
    gets the same from the prior's low wall values.
    """

    def __init__(self, channels: int = VRN_CHANNELS, layers: int = VRN_LAYERS,
                 residual: bool = False, value_scale: float = VALUE_SCALE,
                 mask_walls: bool = True):
        super().__init__(channels=channels, layers=layers, residual=residual,
                         value_scale=value_scale, mask_walls=mask_walls)
        self.residual, self.value_scale, self.mask_walls = residual, value_scale, mask_walls
        convs = [nn.Conv2d(6 if residual else 7, channels, 3, padding=1), nn.ReLU()]
        for _ in range(layers - 1):
            convs += [nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU()]
        self.trunk = nn.Sequential(*convs)
        self.correction = nn.Conv2d(channels, 1, 1)

    def features(self, z):
        """The trunk's (B, channels, 7, 7) features of z^I, its prior relative to the centre."""
        centre = z[:, 1:2, CENTRE:CENTRE + 1, CENTRE:CENTRE + 1]
        relative = z[:, 1:2] - centre
        if self.residual:
            x = torch.cat([z[:, :1], relative, z[:, 2:]], dim=1)
        else:
            distance = (centre / GRID).expand_as(relative)
            x = torch.cat([z[:, :1], relative / PRIOR_CLIP, distance, z[:, 2:]], dim=1)
        # channels-last: the layout in which oneDNN's CPU convolutions are fastest (same values)
        return self.trunk(x.contiguous(memory_format=torch.channels_last))

    def forward(self, z):
        out = self.correction(self.features(z))[:, 0]
        values = z[:, 1] + out if self.residual else self.value_scale * out
        return values.masked_fill(walls_of(z), WALL_SCORE) if self.mask_walls else values

    def scores(self, z):
        return readout(self(z))


def walls_of(z_input):
    """(B, 7, 7) True where z^I (tensor or array) has a wall: the cells a masking VRN gives
    WALL_SCORE."""
    return z_input[:, 0] > 0.5


def readout(value_map):
    """(B, 7, 7) value maps, tensors or arrays -> (B, 4) values of the centre's N, E, S, W
    neighbours."""
    rows, cols = zip(*READOUT)
    return value_map[:, list(rows), list(cols)]


class BCVRN(Network):
    """BC-VRN (Sect. 5.3): the VRN trunk, its features flattened into a fully-connected head as
    wide as the LL MLP, a linear output of the Gaussian's means and log standard deviations.

    The head also receives `ll_features` (towards the goal tile): z^I has no position within the
    tile, which the controller needs near walls (a deviation, README: Architecture).
    """

    uses_vrn_input = True

    def __init__(self, channels: int = VRN_CHANNELS, layers: int = VRN_LAYERS,
                 hidden: int = HIDDEN, residual: bool = False):
        super().__init__(channels=channels, layers=layers, hidden=hidden, residual=residual)
        self.vrn = VRN(channels, layers, residual=residual)
        self.head = mlp(channels * CROP * CROP + FEATURE_DIM, 4, hidden)

    def forward(self, features, z):
        trunk = self.vrn.features(z).flatten(1)
        mean, log_std = self.head(torch.cat([trunk, features], dim=1)).chunk(2, dim=-1)
        return mean, log_std.clamp(*LOG_STD_RANGE)

    log_prob = GaussianMLP.log_prob
    mean_action = GaussianMLP.mean_action


class DeterministicMLP(Network):
    """The TD3+BC actor: tanh(MLP(normalised features)); the normalisation statistics are
    buffers, so they travel in the checkpoint."""

    uses_vrn_input = False

    def __init__(self, in_dim: int = FEATURE_DIM, hidden: int = HIDDEN):
        super().__init__(in_dim=in_dim, hidden=hidden)
        self.body = mlp(in_dim, 2, hidden)
        self.register_buffer("feature_mean", torch.zeros(in_dim))
        self.register_buffer("feature_std", torch.ones(in_dim))

    def forward(self, features, z=None):
        return torch.tanh(self.body((features - self.feature_mean) / self.feature_std))

    mean_action = forward


NETWORKS = {cls.__name__: cls for cls in (GaussianMLP, SquashedGaussianMLP, VRN, BCVRN,
                                          DeterministicMLP)}


def build_network(entry: dict) -> Network:
    """Rebuild a network from its checkpoint entry (`Network.entry()`)."""
    spec = dict(entry["spec"])
    net = NETWORKS[spec.pop("type")](**spec)
    net.load_state_dict(entry["state_dict"])
    return net.eval()


# ----------------------------------------------------------------------------------------------
# Batch-constrained action selection (Sect. 4.4, Eq. 10-11, 14)
# ----------------------------------------------------------------------------------------------

BCQ_THRESHOLD = 0.3  # tau_BCQ


def bcq_allowed(imitation_logits: torch.Tensor, threshold: float = BCQ_THRESHOLD) -> torch.Tensor:
    """Eq. (11): o is allowed where omega(o | z) / max_o' omega(o' | z) >= tau_BCQ."""
    log_probs = torch.log_softmax(imitation_logits, dim=-1)
    return log_probs - log_probs.max(dim=-1, keepdim=True).values >= np.log(threshold)


def constrained_argmax(q_values: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Eq. (10), (14): the allowed action with the largest Q."""
    return q_values.masked_fill(~allowed, -1e9).argmax(dim=-1)


def bcq_target(q_next_online: torch.Tensor, q_next_target: torch.Tensor,
               imitation_logits_next: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor,
               dones: torch.Tensor, threshold: float = BCQ_THRESHOLD) -> torch.Tensor:
    """The TD target of Eq. (13): r^Z + (1 - d) gamma^Z Q_target(z', o') (B,), where o' is the
    online Q's argmax at z' among the options the imitation model allows there (Eq. 11, 14).

    q_next_online, q_next_target, imitation_logits_next: (B, O) at z^I_{h_{i+1}}; the rest (B,).
    """
    next_options = constrained_argmax(q_next_online, bcq_allowed(imitation_logits_next, threshold))
    next_values = q_next_target.gather(1, next_options[:, None])[:, 0]
    return rewards + (1.0 - dones) * discounts * next_values


def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Alg. 2, l. 17: phi_target <- tau phi + (1 - tau) phi_target."""
    with torch.no_grad():
        for target_param, param in zip(target.parameters(), online.parameters()):
            target_param.lerp_(param, tau)


# ----------------------------------------------------------------------------------------------
# Policies from networks, checkpoints
# ----------------------------------------------------------------------------------------------


def device_of(net: nn.Module) -> torch.device:
    """The device that holds `net`'s parameters."""
    return next(net.parameters()).device


class FlatPolicy(Policy):
    """A flat policy a = net(ll_features towards the goal[, z^I]), deterministic (the mean)."""

    def __init__(self, net: Network):
        self.net = net

    def act(self, obs: dict) -> np.ndarray:
        device = device_of(self.net)
        features = torch.as_tensor(ll_features(obs["state"], obs["goal"], self.maps), device=device)
        z = (torch.as_tensor(vrn_input(obs["state"], self.maps), device=device)
             if self.net.uses_vrn_input else None)
        with torch.no_grad():
            return self.net.mean_action(features, z).cpu().numpy()


def hierarchical_policy(hl: VRN, ll: GaussianMLP, imitation: VRN | None = None,
                        threshold: float = BCQ_THRESHOLD) -> HierarchicalPolicy:
    """The Sect. 3.2 policy: HL = argmax of the VRN scores (constrained by an imitation model's
    Eq. (11) mask when given), LL = the mean of pi(a | s, z_sg)."""
    def choose_options(z: np.ndarray) -> np.ndarray:
        z = torch.as_tensor(z, device=device_of(hl))
        with torch.no_grad():
            scores = hl.scores(z)
            if imitation is None:
                return scores.argmax(dim=-1).cpu().numpy()
            return constrained_argmax(scores, bcq_allowed(imitation.scores(z), threshold)).cpu().numpy()

    def low_level(features: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return ll.mean_action(torch.as_tensor(features, device=device_of(ll))).cpu().numpy()

    return HierarchicalPolicy(choose_options, low_level)


CHECKPOINT_FORMAT = "horible-vrn/1"


def flat_entry(net: Network) -> dict:
    return {"kind": "flat", "net": net.entry()}


def hierarchical_entry(hl: VRN, ll: GaussianMLP, imitation: VRN | None = None,
                       threshold: float = BCQ_THRESHOLD) -> dict:
    return {"kind": "hierarchical", "hl": hl.entry(), "ll": ll.entry(),
            "imitation": None if imitation is None else imitation.entry(), "threshold": threshold}


def policy_from_entry(entry: dict) -> Policy:
    if entry["kind"] == "flat":
        return FlatPolicy(build_network(entry["net"]))
    imitation = entry["imitation"] and build_network(entry["imitation"])
    return hierarchical_policy(build_network(entry["hl"]), build_network(entry["ll"]), imitation,
                               entry["threshold"])


def save_checkpoint(path: str, algorithm: str, args, policy_entry: dict, **extra) -> None:
    """Write a checkpoint atomically: weights, Args and what is needed to act."""
    from dataclasses import asdict
    checkpoint = {"format": CHECKPOINT_FORMAT, "algorithm": algorithm, "args": asdict(args),
                  "physics": physics(), "policy": policy_entry, **extra}
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(checkpoint, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str, algorithms=None) -> dict:
    """Load a checkpoint; a missing, corrupted or wrong-kind file raises one ValueError."""
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many kinds for a file that is not a checkpoint
        raise ValueError(f"{path}: not a readable checkpoint ({type(error).__name__})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    mismatch = physics_mismatch(checkpoint.get("physics"))
    if mismatch:
        raise ValueError(f"{path}: {mismatch}")
    if algorithms is not None and checkpoint["algorithm"] not in algorithms:
        raise ValueError(f"{path}: a '{checkpoint['algorithm']}' checkpoint, expected one of "
                         f"{sorted(algorithms)}")
    try:
        policy_from_entry(checkpoint["policy"])
    except (KeyError, TypeError, RuntimeError) as error:
        raise ValueError(f"{path}: corrupted policy ({type(error).__name__}: {error})") from None
    return checkpoint


def load_policy(path: str) -> Policy:
    """Any script's checkpoint -> a policy that `evaluate` runs."""
    return policy_from_entry(load_checkpoint(path)["policy"])


def hierarchical_entry_or_exit(path: str, algorithms, args, flag: str) -> dict:
    """The policy entry of a hierarchical checkpoint that a run builds on (`flag`); its HL VRN must
    have the form that --vrn-residual asks for (a chain of runs uses one form)."""
    entry = load_checkpoint_or_exit(path, algorithms)["policy"]
    residual = entry["hl"]["spec"].get("residual")
    if residual != args.vrn_residual:
        exit_with_error(f"{flag} {path}: its HL VRN has residual={residual}, this run has "
                        f"--vrn-residual {args.vrn_residual}: give every run of a chain the same")
    return entry


def stage1_entry_or_exit(args, uses_hl: bool = True) -> dict:
    """The policy entry of the horible_stage1.py checkpoint `--stage1` (of stage 2 and HBCQ); a
    run that takes only its LL (`uses_hl=False`) may have the other VRN form, or be an hhim.py one."""
    if args.stage1 is None:
        exit_with_error("--stage1 PATH (a horible_stage1.py checkpoint) is required")
    if not uses_hl:
        return load_checkpoint_or_exit(args.stage1, {"stage1", "stage1_init", "hhim"})["policy"]
    return hierarchical_entry_or_exit(args.stage1, {"stage1", "stage1_init"}, args, "--stage1")


def load_checkpoint_or_exit(path: str, algorithms=None) -> dict:
    try:
        return load_checkpoint(path, algorithms)
    except ValueError as error:
        exit_with_error(str(error))


# ----------------------------------------------------------------------------------------------
# HL dataset pre-processing (Sect. 4.2, Eq. 5-6) and the option posterior (Eq. 4)
# ----------------------------------------------------------------------------------------------


@dataclass
class HLData:
    """Stage 0 of Alg. 2: the dataset as S HL segments (tuples D_{h_i}).

    Segment i covers transitions [h_i, h_{i+1}); its next HL input z^I_{h_{i+1}} is built from the
    `next_observation` of its last step, which is the next segment's first observation within an
    episode and the episode's final state for its last segment. The LL terms of a batch of
    segments are packed: only their real steps are evaluated, with no padding to H.
    """

    starts: np.ndarray  # (S,) index h_i of the segment's first transition
    lengths: np.ndarray  # (S,) its number of transitions h_{i+1} - h_i, 1..H
    episodes: np.ndarray  # (S,) episode of each segment
    start_states: np.ndarray  # (S, 6) s_{h_i}
    end_states: np.ndarray  # (S, 6) s_{h_{i+1}}
    start_tiles: np.ndarray  # (S, 2) z_{h_i}
    rewards: np.ndarray  # (S,) r^Z, Eq. (5)
    discounts: np.ndarray  # (S,) gamma^Z = gamma^(h_{i+1} - h_i), Eq. (5)
    dones: np.ndarray  # (S,) 1 only where the segment ends at the goal (a time limit bootstraps)
    labels: np.ndarray  # (S,) heuristic HL labels o-bar (Sect. 5.3), see heuristic_labels
    expert_options: np.ndarray  # (S,) the expert's HL action: diagnostics only, never trained on
    maps: EpisodeMaps
    observations: np.ndarray  # (N, 6) and actions (N, 2) of the dataset, indexed by `steps`
    actions: np.ndarray

    def __len__(self) -> int:
        return len(self.episodes)

    def z_start(self, index: np.ndarray) -> np.ndarray:
        return vrn_input(self.start_states[index], self.maps, self.episodes[index])

    def z_end(self, index: np.ndarray) -> np.ndarray:
        return vrn_input(self.end_states[index], self.maps, self.episodes[index])

    def start_priors(self) -> np.ndarray:
        """(S, 4) prior values of each segment's start-tile N, E, S, W neighbours."""
        return _neighbours(self.maps.prior, self.start_tiles, DIRECTIONS, self.episodes)

    def ll_inputs(self, index: np.ndarray, options: np.ndarray | None = None):
        """The LL terms of segments `index`, packed over their R real steps (no padding).

        Returns the MLP inputs towards the sub-goal z_sg = start tile + direction of o, (R, O, 17)
        under every option o, or (R, 17) under `options` (B,) alone; the actions (R, 2); and the
        batch row of each step (R,), for summing the steps of each segment.
        """
        lengths = self.lengths[index]
        rows = np.repeat(np.arange(len(index)), lengths)
        first_row = np.repeat(np.cumsum(lengths) - lengths, lengths)
        steps = self.starts[index][rows] + np.arange(len(rows)) - first_row
        towards_start = ll_features(self.observations[steps], self.start_tiles[index][rows],
                                    self.maps, self.episodes[index][rows])
        if options is None:  # the features are built once; each option moves the target
            features = towards_start[:, None] + SUBGOAL_SHIFTS[None]
        else:
            features = towards_start + SUBGOAL_SHIFTS[np.asarray(options)[rows]]
        return features, self.actions[steps], rows


def heuristic_labels(start_tiles, end_tiles, episodes, start_priors) -> np.ndarray:
    """o-bar of Sect. 5.3: the direction of the tile change from z_{h_i} to z_{h_{i+1}}.

    A segment without a tile change (H ran out, or the episode ended in the same tile) gets the
    direction of the next tile change in its episode (the expert was still turning towards it);
    with none left, the best neighbour of the prior. `start_priors` (S, 4): prior values of the
    start tile's N, E, S, W neighbours.
    """
    change = end_tiles - start_tiles
    changed = (change != 0).any(axis=1)
    labels = np.where(changed, (change @ DIRECTIONS.T).argmax(axis=1), -1)
    following = -1
    for i in range(len(labels) - 1, -1, -1):  # carry the next change back within each episode
        if i + 1 < len(labels) and episodes[i + 1] != episodes[i]:
            following = -1
        if labels[i] >= 0:
            following = labels[i]
        else:
            labels[i] = following
    return np.where(labels >= 0, labels, start_priors.argmax(axis=1))


def hl_dataset(data: dict, gamma: float = 0.99, horizon: int = H) -> HLData:
    """Alg. 2, stage 0 (Sect. 4.2): segments (Alg. 1), z^I at both ends, r^Z, gamma^Z, d."""
    observations, next_observations = data["observations"], data["next_observations"]
    ends = data["terminals"] | data["timeouts"]
    starts = hl_segments(tiles_of(observations[:, :2]), ends, horizon)
    bounds = np.append(starts, len(observations))
    lengths = np.diff(bounds)
    offsets = np.arange(horizon)
    mask = offsets[None] < lengths[:, None]  # (S, H) the real steps of each segment
    steps = starts[:, None] + np.minimum(offsets[None], lengths[:, None] - 1)
    last = bounds[1:] - 1
    discount_powers = np.where(mask, gamma ** offsets[None], 0.0)
    episodes = data["episode_ids"][starts]
    maps = dataset_maps(data)
    start_tiles = tiles_of(observations[starts, :2])
    end_states = next_observations[last]
    start_priors = _neighbours(maps.prior, start_tiles, DIRECTIONS, episodes)
    return HLData(
        starts=starts, lengths=lengths, episodes=episodes, start_states=observations[starts],
        end_states=end_states, start_tiles=start_tiles,
        rewards=(discount_powers * data["rewards"][steps]).sum(axis=1).astype(np.float32),
        discounts=(gamma ** lengths).astype(np.float32),
        dones=data["terminals"][last].astype(np.float32),
        labels=heuristic_labels(start_tiles, tiles_of(end_states[:, :2]), episodes,
                                start_priors),
        expert_options=data["expert_options"][starts], maps=maps, observations=observations,
        actions=data["actions"])


def option_posterior(log_omega: torch.Tensor, log_likelihood: torch.Tensor) -> torch.Tensor:
    """Eq. (4) in log space: p(o | D_{h_i}) proportional to omega(o | z) prod_t pi(a_t | s_t, o).

    log_omega (B, O); log_likelihood (B, O): sum_t log pi(a_t | s_t, o) over the segment's steps
    (0 for a segment without steps, which then gets exp(log_omega)).
    """
    # the shift cancels in Eq. (4); without it float32 rounds log_omega + (-1e5) to ~0.004
    log_likelihood = log_likelihood - log_likelihood.max(dim=-1, keepdim=True).values
    return torch.softmax(log_omega + log_likelihood, dim=-1)


def segment_log_likelihoods(hl: VRN, ll: GaussianMLP, data: HLData, index: np.ndarray):
    """The terms of Eq. (4), (8), (9) for segments `index`, on the networks' device:
    log omega(o | z^I_{h_i}) (B, O) and sum_t log pi(a_t | s_t, o) over each segment (B, O)."""
    device = device_of(hl)
    features, actions, rows = data.ll_inputs(index)
    z = torch.as_tensor(data.z_start(index), device=device)
    log_omega = torch.log_softmax(hl.scores(z), dim=-1)
    log_pi = ll.log_prob(torch.as_tensor(actions, device=device)[:, None],
                         torch.as_tensor(features, device=device))  # (R, O), real steps only
    log_likelihood = torch.zeros_like(log_omega).index_add(
        0, torch.as_tensor(rows, device=device), log_pi)
    return log_omega, log_likelihood


def segment_posteriors(hl: VRN, ll: GaussianMLP, data: HLData, index: np.ndarray,
                       batch_size: int = 2048, desc: str | None = None) -> np.ndarray:
    """Eq. (4) under fixed parameters for segments `index` -> (len(index), O), in batches without
    gradients; `desc` shows a progress bar."""
    from tqdm import tqdm
    chunks = []
    with torch.no_grad():
        for start in tqdm(range(0, len(index), batch_size), desc=desc, disable=desc is None,
                          mininterval=2):
            chunk = index[start:start + batch_size]
            chunks.append(option_posterior(*segment_log_likelihoods(hl, ll, data, chunk)).cpu())
    return torch.cat(chunks).numpy()


def hl_transitions(data: HLData, index: np.ndarray, device: torch.device):
    """The HL transitions of segments `index` as tensors: z^I_{h_i}, z^I_{h_{i+1}}, r^Z, gamma^Z, d
    (the inputs of Eq. 13)."""
    return tuple(torch.as_tensor(a, device=device) for a in (
        data.z_start(index), data.z_end(index), data.rewards[index], data.discounts[index],
        data.dones[index]))


def best_permutation_accuracy(predicted: np.ndarray, target: np.ndarray) -> tuple[float, tuple]:
    """Accuracy of predicted options against targets, maximised over permutations of the options
    (stage 1 without init may assign behaviours to options in any order, Fig. 3b)."""
    import itertools
    best = (-1.0, ())
    for perm in itertools.permutations(range(NUM_OPTIONS)):
        best = max(best, (float((np.array(perm)[predicted] == target).mean()), perm))
    return best


# ----------------------------------------------------------------------------------------------
# What every training script shares: arguments, seeding, evaluation bookkeeping, outputs
# ----------------------------------------------------------------------------------------------

EVAL_SEED = 10**6  # evaluation episodes are seeded apart from training: see eval_seed


def eval_seed(seed: int) -> int:
    """The evaluation seed of a run with --seed `seed` (evaluate_settings' `seed`)."""
    return EVAL_SEED + 1000 * seed


@dataclass
class TrainArgs:
    RANGES: ClassVar[dict] = {"iterations": AT_LEAST_1, "batch_size": AT_LEAST_1,
                              "seed": NON_NEGATIVE, "eval_every": AT_LEAST_1,
                              "eval_episodes": AT_LEAST_1}
    dataset: str = "optimal.npz"
    """the dataset to learn from: an .npz (collect_data.py writes one), or minari:NAME from the
    local Minari store (export_minari.py)"""
    iterations: int = 10000
    """gradient steps"""
    batch_size: int = 256
    """samples per gradient step"""
    seed: int = 0
    """seed of the network initialisation and of the batches"""
    cuda: bool = False
    """train on the GPU (evaluation rollouts run on the CPU either way)"""
    eval_every: int = 2500
    """evaluate in the three settings every this many iterations (and at the end)"""
    eval_episodes: int = 10
    """evaluation episodes per layout in each setting (12 layouts: 120 per setting)"""
    out: str | None = None
    """run folder for checkpoint.pt and results.json (default: runs/ALGORITHM-DATASET-sSEED)"""
    overwrite: bool = False
    """replace the finished run (checkpoint.pt, results.json) that --out may hold"""
    eval_only: bool = False
    """only evaluate --checkpoint in the three settings and print the success rates"""
    checkpoint: str | None = None
    """the checkpoint that --eval-only evaluates"""


@dataclass
class VRNArgs(TrainArgs):
    """The arguments of a script whose policy has a VRN."""

    vrn_residual: bool = False
    """the residual VRN (the prior crop plus a learned correction), an ablation; default: the
    refined-value VRN of Sect. 3.3 (common.VRN)"""


@dataclass
class BCQArgs(VRNArgs):
    """The HL offline RL of horible_stage2.py and hbcq.py; defaults of discrete BCQ (sfujim/BCQ)."""

    RANGES: ClassVar[dict] = {**TrainArgs.RANGES, "learning_rate": POSITIVE, "gamma": UNIT,
                              "tau": UNIT_OPEN_LOW, "threshold": UNIT, "kappa": POSITIVE}

    stage1: str | None = None
    """a horible_stage1.py checkpoint (stage1/stage1_init): its LL pi; stage 2 also uses its HL
    (hbcq.py without --init-from-stage1 also takes an hhim.py checkpoint's LL, an ablation)"""
    batch_size: int = 64
    """HL segments per gradient step"""
    learning_rate: float = 3e-4
    """Adam learning rate alpha_BCQ"""
    gamma: float = 0.99
    """discount gamma of r^Z and gamma^Z (Eq. 5)"""
    tau: float = 0.005
    """Polyak rate of the target network, every step (Alg. 2, l. 17)"""
    threshold: float = BCQ_THRESHOLD
    """tau_BCQ of Eq. (11): o is allowed where omega(o | z) / max omega >= this"""
    kappa: float = VALUE_SCALE
    """kappa of the Huber loss l_kappa of Eq. (13): quadratic for TD errors below it, linear
    above; the VRN's value unit (returns are -1 per step), calibrated on the held-out fit of Q
    (README)"""


def seed_everything(seed: int) -> None:
    import random
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def train_device(args: TrainArgs) -> torch.device:
    if args.cuda and not torch.cuda.is_available():
        exit_with_error("--cuda given but no CUDA device is available")
    return torch.device("cuda" if args.cuda else "cpu")


def eval_policy_settings(policy: Policy, args: TrainArgs) -> dict:
    """{setting: success rate} of deterministic `policy` in settings 1-3 (Sect. 5.4)."""
    results = evaluate_settings(policy, args.eval_episodes, eval_seed(args.seed))
    return {s: r["success_rate"] for s, r in results.items()}


def eval_only(args: TrainArgs, algorithms) -> None:
    """--eval-only: evaluate a checkpoint of one of `algorithms` and print its success rates."""
    if args.checkpoint is None:
        exit_with_error("--eval-only needs --checkpoint PATH")
    checkpoint = load_checkpoint_or_exit(args.checkpoint, algorithms)
    rates = eval_policy_settings(policy_from_entry(checkpoint["policy"]), args)
    print(json.dumps({"checkpoint": args.checkpoint, "success_rate": rates}))


def tensorboard_writer(folder: str):
    """A TensorBoard SummaryWriter logging into `folder`, or None when tensorboard is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(folder)


RUN_FILES = ("checkpoint.pt", "results.json")  # what a finished run folder holds


def best_evaluation(curve: list) -> dict:
    """A run's best policy: the evaluation with the highest setting-1 success (the layouts of the
    data), ties to the later one; its three settings are reported together."""
    return max(reversed(curve), key=lambda point: point["setting_1"])


class Run:
    """Bookkeeping of one training run: run folder, TensorBoard when installed, evaluations
    (the best and the last), `checkpoint.pt` and `results.json`.

    Made before any work (its wall time counts from then): it refuses a folder that cannot be
    written, and one that holds a finished run unless --overwrite. The folder itself is made at
    the first log, so that a run refused later (a bad dataset) leaves nothing behind."""

    def __init__(self, algorithm: str, args: TrainArgs):
        self.algorithm, self.args, self.start = algorithm, args, time.time()
        stem = os.path.splitext(os.path.basename(args.dataset.removeprefix(MINARI_PREFIX)))[0]
        self.out = args.out or os.path.join("runs", f"{algorithm}-{stem}-s{args.seed}")
        finished = [name for name in RUN_FILES if os.path.exists(os.path.join(self.out, name))]
        if finished and not args.overwrite:
            exit_with_error(f"{self.out} holds a finished run ({', '.join(finished)}): pass "
                            "--overwrite to replace it, or another --out")
        check_writable(self.out, "--out", folder=True)
        self.opened, self.writer = False, None
        self.curve: list = []

    def _open(self) -> None:
        """Make the run folder and its TensorBoard writer, once; the event files of a run that
        --overwrite replaces go first, so that TensorBoard shows this run alone."""
        if self.opened:
            return
        self.opened = True
        os.makedirs(self.out, exist_ok=True)
        for name in os.listdir(self.out) if self.args.overwrite else ():
            if name.startswith("events.out.tfevents."):
                os.remove(os.path.join(self.out, name))
        self.writer = tensorboard_writer(self.out)

    def log(self, iteration: int, scalars: dict) -> None:
        self._open()
        if self.writer is not None:
            for tag, value in scalars.items():
                self.writer.add_scalar(tag, value, iteration)

    def evaluate(self, iteration: int, policy: Policy) -> dict:
        rates = eval_policy_settings(policy, self.args)
        self.curve.append({"iteration": iteration, **{f"setting_{s}": r for s, r in rates.items()}})
        self.log(iteration, {f"eval/success_setting_{s}": r for s, r in rates.items()})
        from tqdm import tqdm
        tqdm.write(f"[{self.algorithm}] iteration {iteration}: success " +
                   " ".join(f"s{s}={r:.3f}" for s, r in rates.items()))
        return rates

    def finish(self, policy_entry: dict, **extra) -> dict:
        """Save the checkpoint and results.json: the best evaluation (best_evaluation) and the
        last, each with its three settings."""
        if not self.curve:
            raise RuntimeError("finish() before any evaluation")
        save_checkpoint(os.path.join(self.out, "checkpoint.pt"), self.algorithm, self.args,
                        policy_entry)
        keys = [f"setting_{s}" for s in (1, 2, 3)]
        best = best_evaluation(self.curve)
        results = {"algorithm": self.algorithm, "dataset": self.args.dataset, "seed": self.args.seed,
                   "best": {k: best[k] for k in keys}, "best_iteration": best["iteration"],
                   "last": {k: self.curve[-1][k] for k in keys}, "curve": self.curve,
                   "wall_time_s": round(time.time() - self.start, 1), **extra}
        tmp = os.path.join(self.out, "results.json.tmp")
        with open(tmp, "w") as f:
            json.dump(results, f, indent=2)
        os.replace(tmp, os.path.join(self.out, "results.json"))
        if self.writer is not None:
            self.writer.close()
        print(f"[{self.algorithm}] wrote {self.out}/checkpoint.pt and results.json "
              f"(best {results['best']}, last {results['last']}, {results['wall_time_s']} s)")
        return results
