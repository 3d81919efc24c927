"""The datasets' files: the schema, writing, loading with validation, and Minari.

A dataset is an .npz of the arrays of DATASET_SCHEMA (and those of OPTIONAL_SCHEMA that it has:
the expert's HL actions, the goal points) and a `meta` JSON string (dataset_meta) that names its
world; load_dataset refuses one of another world, or that breaks the schema, its episode
structure, the world's layouts or its physics. The same arrays go into and come back from the
local Minari store (save_minari, read_minari; `--dataset minari:NAME`), which also reads D4RL's
PointMaze datasets (read_d4rl_pointmaze). Schema, validation and Minari: docs/datasets.md.
"""

from __future__ import annotations

import json
import os
import time
import warnings

import numpy as np
import torch

from cli import check_writable, exit_with_error
from common import GRID, NUM_OPTIONS, physics_mismatch, tiles_of
import worlds
from worlds import ENV_IDS, POINTMAZENAV, World


# key: (dtype: "float32" exactly, or any "bool" / "integer" dtype, trailing shape, length given by
# "N" transitions or "E" episodes)
DATASET_SCHEMA = {
    "observations": ("float32", (6,), "N"), "actions": ("float32", (2,), "N"),
    "next_observations": ("float32", (6,), "N"), "rewards": ("float32", (), "N"),
    "terminals": ("bool", (), "N"), "timeouts": ("bool", (), "N"),
    "episode_ids": ("integer", (), "N"), "goals": ("integer", (2,), "N"),
    "layouts": ("bool", (GRID, GRID), "E"), "layout_ids": ("integer", (), "E"),
}
# keys that a dataset may hold, as DATASET_SCHEMA: "expert_options", the collector's HL action at
# each step (diagnostics only: stage 1's option recovery; a dataset of D4RL's lacks them), and
# "goal_points", the goal point of each transition in cell units, in a world whose goal is a point
# (PointMaze)
OPTIONAL_SCHEMA = {"expert_options": ("integer", (), "N"), "goal_points": ("float32", (2,), "N")}
DTYPE_KINDS = {"float32": "f", "bool": "b", "integer": "iu"}
MINARI_PREFIX = "minari:"  # --dataset minari:NAME reads NAME from the local Minari store


def dataset_meta(world: World = POINTMAZENAV, **fields) -> str:
    import gymnasium
    import mujoco
    versions = {"numpy": np.__version__, "torch": torch.__version__, "mujoco": mujoco.__version__,
                "gymnasium": gymnasium.__version__}
    return json.dumps({**fields, "world": world.name, "T": world.episode_steps,
                       "H": world.subgoal_horizon, "physics": world.physics(),
                       "versions": versions})


def save_dataset(path: str, data: dict) -> None:
    """Write an npz atomically: a temporary file beside `path`, then a rename."""
    tmp = f"{path}.tmp{os.getpid()}.npz"
    try:
        np.savez_compressed(tmp, **data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _read_npz(path: str, world: World) -> dict:
    """The arrays of an .npz dataset of `world`, unvalidated; a problem raises ValueError (without
    path); a missing file's names the command that makes one."""
    if not os.path.isfile(path):
        quality = "mediocre" if "mediocre" in os.path.basename(path) else "optimal"
        world_option = "" if world.name == POINTMAZENAV.name else f" --world {world.name}"
        raise ValueError("no such file" + ("" if os.path.exists(path) else
                                           f"; python collect_data.py{world_option} --quality "
                                           f"{quality} --out {path} makes one"))
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}
    except Exception as error:  # np.load raises many kinds for a file that is not an npz
        raise ValueError(f"not a readable .npz file ({type(error).__name__}: {error})") from None


def load_dataset(path: str, world: World = POINTMAZENAV) -> dict:
    """Load and validate a dataset of `world`: an .npz file, or `minari:NAME` from the local
    Minari store (see read_minari); any problem raises one ValueError naming the file and the
    problem. A dataset that names no world is one of PointMazeNav-v0."""
    def fail(problem: str):
        raise ValueError(f"{path}: {problem}")

    try:
        data = (read_minari(path[len(MINARI_PREFIX):]) if path.startswith(MINARI_PREFIX)
                else _read_npz(path, world))
    except ValueError as error:
        fail(str(error))
    missing = [k for k in (*DATASET_SCHEMA, "meta") if k not in data]
    if missing:
        fail(f"missing keys {missing}")
    sizes = {"N": len(data["actions"]), "E": len(data["layout_ids"])}
    schema = {**DATASET_SCHEMA, **{k: v for k, v in OPTIONAL_SCHEMA.items() if k in data}}
    for key, (dtype, shape, length) in schema.items():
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
    recorded = data["meta"].get("world", POINTMAZENAV.name)
    if recorded != world.name:
        fail(f"a dataset of the world {recorded}, this run is in {world.name} (--world)")
    mismatch = physics_mismatch(data["meta"].get("physics"), world.physics())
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
    options = data.get("expert_options")
    if options is not None and not ((0 <= options) & (options < NUM_OPTIONS)).all():
        fail(f"expert_options must lie in 0..{NUM_OPTIONS - 1}")
    layout_ids, count = data["layout_ids"], len(world.layouts())
    if not ((0 <= layout_ids) & (layout_ids < count)).all():
        fail(f"layout_ids must lie in 0..{count - 1} (the world's layouts), "
             f"found {layout_ids[(layout_ids < 0) | (layout_ids >= count)][0]}")
    differs = np.flatnonzero((data["layouts"] != world.layouts()[layout_ids]).any(axis=(1, 2)))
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
    if "goal_points" in data:
        outside = np.flatnonzero((tiles_of(data["goal_points"]) != goals).any(axis=1))
        if len(outside):
            fail(f"goal point {tuple(data['goal_points'][outside[0]].tolist())} of episode "
                 f"{ids[outside[0]]} is not in its goal tile {tuple(goals[outside[0]].tolist())}")
    return data


def load_dataset_or_exit(path: str, world: World = POINTMAZENAV) -> dict:
    """load_dataset for a CLI: any problem is one line on stderr and exit status 2."""
    try:
        return load_dataset(path, world)
    except ValueError as error:
        exit_with_error(str(error))


# Datasets in Minari (pip install -e ".[minari]"; docs/datasets.md). One Minari episode per dataset
# episode, in order: observations Dict(state (T+1, 6) float32 = s_0..s_T, goal (T+1, 2) int64,
# and goal_point (T+1, 2) float32 where the dataset has goal points), actions, rewards,
# terminations (= terminals), truncations (= timeouts) and, where the dataset has them,
# infos["expert_options"], T each; once per episode its reset options {"layout": the 25 x 25
# layout, "start", "goal": tiles} and the episode metadata "layout_id"; the dataset's `meta` JSON
# in the dataset metadata under MINARI_META. `--dataset minari:NAME` also reads a dataset in
# D4RL's PointMaze format (read_d4rl_pointmaze).

MINARI_META = "horible_meta"
D4RL_KEYS = {"observation", "achieved_goal", "desired_goal"}  # a PointMaze observation Dict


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
    the env spec of its world (PointMazeNav-v0, or the PointMaze maze's registered env); returns
    the MinariDataset. Raises ValueError when the dataset's next_observations are not exactly the
    following observations within episodes (Minari keeps one chain of observations per episode)."""
    minari = _minari()
    import gymnasium
    from minari.data_collector import EpisodeBuffer
    ends = np.append(data["episode_ids"][1:] != data["episode_ids"][:-1], True)
    if not np.array_equal(data["next_observations"][:-1][~ends[:-1]],
                          data["observations"][1:][~ends[:-1]]):
        raise ValueError("next_observations differ from the following observations within an "
                         "episode: Minari keeps one chain of observations per episode")
    world = data["meta"].get("world", POINTMAZENAV.name)
    if world == POINTMAZENAV.name:
        env_id = "PointMazeNav-v0"
    else:
        import gymnasium_robotics  # noqa: F401  (registers the PointMaze envs)
        env_id = ENV_IDS[world.removeprefix("pointmaze-")]
    bounds = np.append(0, np.flatnonzero(ends) + 1)
    buffers = []
    for episode, (first, end) in enumerate(zip(bounds[:-1], bounds[1:])):
        states = np.concatenate([data["observations"][first:end],
                                 data["next_observations"][end - 1:end]])
        goal = data["goals"][first]
        observations = {"state": states, "goal": np.repeat(goal[None], len(states), axis=0)}
        if "goal_points" in data:
            points = data["goal_points"][first:end]
            observations["goal_point"] = np.concatenate([points, points[-1:]])
        buffers.append(EpisodeBuffer(
            id=episode,
            options={"layout": data["layouts"][episode], "start": tiles_of(states[:1, :2])[0],
                     "goal": goal},
            observations=observations,
            actions=data["actions"][first:end], rewards=data["rewards"][first:end],
            terminations=data["terminals"][first:end], truncations=data["timeouts"][first:end],
            infos=({"expert_options": data["expert_options"][first:end]}
                   if "expert_options" in data else {})))
    spaces = {"state": gymnasium.spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32),
              "goal": gymnasium.spaces.Box(0, GRID - 1, shape=(2,), dtype=np.int64)}
    if "goal_points" in data:
        spaces["goal_point"] = gymnasium.spaces.Box(0, GRID, shape=(2,), dtype=np.float32)
    with warnings.catch_warnings():  # minari's advice to name an author, e-mail and code link
        warnings.simplefilter("ignore", UserWarning)
        dataset = minari.create_dataset_from_buffers(
            name, buffers, env=env_id, eval_env=env_id,
            observation_space=gymnasium.spaces.Dict(spaces),
            algorithm_name=f"HORIBLe-VRN collect_data.py ({data['meta'].get('collector')})",
            description="HORIBLe-VRN demonstrations (docs/datasets.md); per episode the "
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
    """The arrays of Minari dataset `name`, unvalidated (load_dataset validates them like an
    npz): one that save_minari wrote, or one in D4RL's PointMaze format (read_d4rl_pointmaze); a
    problem raises ValueError."""
    minari = _minari()
    try:
        dataset = minari.load_dataset(name)
    except Exception as error:  # minari raises FileNotFoundError, ValueError, ... for a bad id
        raise ValueError(f"no dataset {name!r} in the Minari store {minari_store()} "
                         f"({type(error).__name__})") from None
    storage = dataset.storage
    if MINARI_META not in storage.metadata:
        spaces = getattr(storage.observation_space, "spaces", {})
        env_id = getattr(dataset.spec.env_spec, "id", None)
        if set(spaces) == D4RL_KEYS and env_id:
            return read_d4rl_pointmaze(dataset, name)
        raise ValueError("neither a HORIBLe-VRN dataset (export_minari.py writes them) nor one "
                         "in D4RL's PointMaze format")
    indices = range(storage.total_episodes)
    episodes = list(storage.get_episodes(indices))
    metadata = list(storage.get_episode_metadata(indices))
    if not episodes:
        raise ValueError("no transitions")

    def joined(part) -> np.ndarray:
        return np.concatenate([part(episode) for episode in episodes])

    try:
        data = {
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
            "meta": storage.metadata[MINARI_META],
        }
        if "expert_options" in episodes[0]["infos"]:
            data["expert_options"] = joined(lambda ep: ep["infos"]["expert_options"])
        if "goal_point" in episodes[0]["observations"]:
            data["goal_points"] = joined(lambda ep: ep["observations"]["goal_point"][:-1])
        return data
    except (KeyError, TypeError) as error:
        raise ValueError(f"an episode lacks {error} (not written by export_minari.py)") from None


def read_d4rl_pointmaze(dataset, name: str) -> dict:
    """A Minari dataset in D4RL's PointMaze format (D4RL/pointmaze/{umaze,medium,large}-v2): the
    env spec of a registered PointMaze maze, observations Dict(observation (x, y, vx, vy),
    achieved_goal, desired_goal), and episodes that go on past a success, PointMaze resampling
    the goal (continuing_task, reset_target). Returns our arrays, unvalidated, in the maze's world:

    - the goal of step t is the desired_goal of the observation it returns (PointMaze resamples
      the goal after forming that observation), and step t reaches it when that observation's
      achieved_goal is within 0.45 of it; our episodes are cut after each such step (a terminal,
      reward 0) and wherever the goal changes otherwise, and a Minari episode's last piece ends
      in a timeout; steps that begin within 0.45 of their goal (a goal held after success) are
      left out;
    - states, goal points and layout as PointMazeAdapter sees the maze; rewards -1 per step and 0
      on reaching the goal (D4RL's own rewards are not used);
    - no expert_options: D4RL records no HL decisions, so stage 1 reports no option recovery;
    - the physics: the step time implied by the data (x_{t+1} - x_t = dt v_{t+1} under MuJoCo's
      Euler integrator) must be the world's, else the dataset is refused."""
    env_spec = dataset.spec.env_spec
    maze = worlds.maze_of_env_id(env_spec.id)
    if maze is None:
        raise ValueError(f"D4RL format, but env {env_spec.id!r} is not a PointMaze maze of "
                         f"{[worlds.ENV_IDS[m] for m in worlds.MAZES]}")
    rows = worlds.maze_map(maze)
    recorded_map = (env_spec.kwargs or {}).get("maze_map")
    if recorded_map is not None and [[1 if cell == 1 else 0 for cell in row]
                                     for row in recorded_map] != rows:
        raise ValueError(f"D4RL format, but its {env_spec.id} has a maze map other than the "
                         f"registered {worlds.MAZE_MAPS[maze]}")
    world = worlds.get_world(f"pointmaze-{maze}")
    parts = {key: [] for key in ("observations", "next_observations", "actions", "terminals",
                                 "goal_points", "minari_ends")}
    dropped, step_times = 0, []
    storage = dataset.storage
    for episode in storage.get_episodes(range(storage.total_episodes)):
        raw = episode["observations"]
        states = worlds.pointmaze_states(raw["observation"], len(rows),
                                         len(rows[0])).astype(np.float32)
        goal_points = worlds.to_cells(raw["desired_goal"][1:], len(rows), len(rows[0]))
        reached = (np.linalg.norm(raw["achieved_goal"][1:] - raw["desired_goal"][1:], axis=1)
                   <= worlds.SUCCESS_DISTANCE)
        held = np.linalg.norm(raw["achieved_goal"][:-1] - raw["desired_goal"][1:], axis=1) \
            <= worlds.SUCCESS_DISTANCE
        moving = np.abs(raw["observation"][1:, 2:]) > 0.1
        step_times.append((np.diff(raw["observation"][:, :2], axis=0)[moving]
                           / raw["observation"][1:, 2:][moving]))
        keep = ~held
        dropped += int(held.sum())
        parts["observations"].append(states[:-1][keep])
        parts["next_observations"].append(states[1:][keep])
        parts["actions"].append(np.asarray(episode["actions"], dtype=np.float32)[keep])
        parts["terminals"].append(reached[keep])
        parts["goal_points"].append(goal_points[keep].astype(np.float32))
        parts["minari_ends"].append(np.arange(keep.sum()) == keep.sum() - 1)
    if not parts["actions"] or not sum(len(a) for a in parts["actions"]):
        raise ValueError("no transitions")
    dt = float(np.median(np.concatenate(step_times))) if step_times else float("nan")
    expected = world.physics()["TIMESTEP"] * world.physics()["FRAME_SKIP"]
    if not abs(dt - expected) <= 1e-3 * expected:
        raise ValueError(f"D4RL format, but its steps take {dt:.3g} s (x_{{t+1}} - x_t = dt "
                         f"v_{{t+1}}), the world {world.name} steps {expected:g} s")
    data = {key: np.concatenate(value) for key, value in parts.items()}
    # episode ends: after a step that reaches its goal, where the goal changes, where a Minari
    # episode ends, and where steps were left out (a chain of observations breaks)
    chain_breaks = np.any(data["next_observations"][:-1] != data["observations"][1:], axis=1)
    goal_changes = np.any(data["goal_points"][:-1] != data["goal_points"][1:], axis=1)
    ends = data.pop("minari_ends")
    ends[:-1] |= data["terminals"][:-1] | chain_breaks | goal_changes
    data["timeouts"] = ends & ~data["terminals"]
    data["terminals"] = data["terminals"].astype(bool)
    data["episode_ids"] = np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64)
    episodes = int(data["episode_ids"][-1]) + 1
    data["rewards"] = np.where(data["terminals"], 0.0, -1.0).astype(np.float32)
    data["goals"] = tiles_of(data["goal_points"])
    data["layout_ids"] = np.zeros(episodes, dtype=np.int64)
    data["layouts"] = np.repeat(world.layouts()[:1], episodes, axis=0)
    data["meta"] = dataset_meta(
        world, collector=f"D4RL PointMaze format (minari:{name}, {env_spec.id})",
        expert_options="absent: D4RL records no HL decisions", steps_left_out=dropped,
        step_time_s=dt)
    return data
