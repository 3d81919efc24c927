"""`--dataset minari:NAME` on a dataset in D4RL's PointMaze format, made here the way D4RL's are
(continuing_task and reset_target, a noisy waypoint PD controller, the keys and infos of Minari's
DataCollector with D4RL's qpos / qvel / goal): our episodes are cut at each success, the states and goal points are
the adapter's, the expert options are absent, and stage 1 trains on it. Skipped without
gymnasium-robotics and minari."""

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")
minari = pytest.importorskip("minari")

import gymnasium  # noqa: E402
import gymnasium_robotics  # noqa: E402, F401  (registers PointMaze_*-v3)

import common  # noqa: E402
import dataset_io  # noqa: E402
import worlds  # noqa: E402
from conftest import run_main  # noqa: E402

STEPS = 1200  # per Minari episode
EPISODES = 2


def waypoint_action(obs, rows, rng):
    """D4RL's controller in spirit: PD (gains 10, -1) towards the next cell of a shortest path to
    the goal's cell (the goal point itself in that cell), plus Gaussian noise."""
    layout = worlds.layout_from_map(rows)
    here = common.tile_of(worlds.to_cells(obs["achieved_goal"], len(rows), len(rows[0])))
    goal_point = worlds.to_cells(obs["desired_goal"], len(rows), len(rows[0]))
    goal = common.tile_of(goal_point)
    if here == goal:
        target = goal_point
    else:
        distance = common.bfs_distances(layout, goal)
        steps = [(here[0] + di, here[1] + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        target = np.array(min(steps, key=lambda t: np.inf if layout[t] else distance[t])) + 0.5
    position = worlds.to_cells(obs["observation"][:2], len(rows), len(rows[0]))
    action = 10 * (target - position) - obs["observation"][2:] + rng.normal(0, 0.3, 2)
    return np.clip(action, -1, 1).astype(np.float32)


def make_d4rl_dataset(name: str, split: bool, env_id: str = "PointMaze_UMaze-v3",
                      frame_skip: int = 1, episodes: int = EPISODES, reset_target: bool = True):
    """EPISODES rollouts of STEPS steps in the continuing task, stored as Minari's DataCollector
    stores D4RL's: Dict observations (T+1), infos with success, qpos, qvel and goal (T+1, the
    reset's first); `split` also ends a Minari episode at each success, the next one going on
    from the same observation (what D4RL's generation script asks for)."""
    from minari.data_collector import EpisodeBuffer
    env = gymnasium.make(env_id, continuing_task=True, reset_target=reset_target,
                         max_episode_steps=STEPS)
    env.unwrapped.point_env.frame_skip = frame_skip
    rows = worlds.maze_map(worlds.maze_of_env_id(env_id))
    rng = np.random.default_rng(0)
    buffers = []

    def record(obs, info):
        return {**info, "success": bool(info.get("success", False)),
                "qpos": obs["observation"][:2], "qvel": obs["observation"][2:],
                "goal": obs["desired_goal"]}

    for episode in range(episodes):
        obs, info = env.reset(seed=episode)
        steps = [(obs, None, 0.0, False, False, record(obs, info))]
        for t in range(STEPS):
            action = waypoint_action(obs, rows, rng)
            obs, reward, terminated, truncated, info = env.step(action)
            steps.append((obs, action, reward, terminated,
                          truncated or (split and info["success"]), record(obs, info)))
            if steps[-1][4] or t == STEPS - 1:
                buffers.append(EpisodeBuffer(
                    id=len(buffers),
                    observations={k: np.array([s[0][k] for s in steps]) for k in obs},
                    actions=np.array([s[1] for s in steps[1:]]),
                    rewards=np.array([s[2] for s in steps[1:]]),
                    terminations=np.array([s[3] for s in steps[1:]]),
                    truncations=np.array([s[4] for s in steps[1:]]),
                    infos={k: np.array([s[5][k] for s in steps]) for k in steps[0][5]}))
                steps = [(obs, None, 0.0, False, False, steps[-1][5])]
    with pytest.warns(UserWarning):  # minari asks for an author, e-mail and code link
        return minari.create_dataset_from_buffers(name, buffers, env=env,
                                                  algorithm_name="waypoint PD")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("minari"))
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", path)
        make_d4rl_dataset("D4RL/pointmaze/umaze-v2", split=False)
        make_d4rl_dataset("D4RL/pointmaze/umaze-split-v2", split=True)
        make_d4rl_dataset("D4RL/pointmaze/umaze-skip2-v2", split=False, frame_skip=2, episodes=1)
        make_d4rl_dataset("D4RL/pointmaze/umaze-held-v2", split=False, reset_target=False)
        yield path


@pytest.mark.parametrize("name", ["D4RL/pointmaze/umaze-v2", "D4RL/pointmaze/umaze-split-v2"])
def test_a_d4rl_dataset_is_cut_into_episodes_at_each_success(store, monkeypatch, name):
    monkeypatch.setenv("MINARI_DATASETS_PATH", store)
    world = worlds.get_world("pointmaze-umaze")
    data = dataset_io.load_dataset(f"minari:{name}", world)
    source = minari.load_dataset(name)
    episodes = list(source.iterate_episodes())
    assert set(episodes[0].infos) >= {"success", "qpos", "qvel", "goal"}
    successes = sum(int(np.sum(ep.infos["success"][1:])) for ep in episodes)
    assert successes >= 5  # the controller reaches goals, PointMaze resamples them
    assert int(data["terminals"].sum()) == successes
    assert len(data["actions"]) + data["meta"]["steps_left_out"] == source.total_steps == \
        EPISODES * STEPS
    assert data["meta"]["steps_left_out"] == 0  # reset_target: no goal is held after success
    assert "expert_options" not in data and data["meta"]["expert_options"].startswith("absent")
    assert data["meta"]["world"] == "pointmaze-umaze"
    assert data["meta"]["step_time_s"] == pytest.approx(0.01, rel=1e-6)
    # the first Minari episode, step by step: our state is the adapter's, the goal the one in
    # force (the desired goal of the observation the step returns)
    first = episodes[0]
    n = len(first.actions)
    xy = worlds.to_cells(first.observations["observation"][:, :2], 5, 5)
    assert np.allclose(data["observations"][:n, :2], xy[:-1], atol=1e-6)
    assert np.allclose(data["next_observations"][:n, 3:5], first.observations["observation"][1:, 2:])
    assert np.allclose(data["goal_points"][:n],
                       worlds.to_cells(first.observations["desired_goal"][1:], 5, 5))
    assert np.array_equal(data["actions"][:n], first.actions)
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    reached = np.linalg.norm(data["next_observations"][ends, :2] - data["goal_points"][ends],
                             axis=1) <= worlds.SUCCESS_DISTANCE
    assert np.array_equal(reached, data["terminals"][ends])
    assert (data["goals"] == common.tiles_of(data["goal_points"])).all()


def test_a_d4rl_dataset_of_another_maze_is_refused(store, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", store)
    with pytest.raises(ValueError, match=r"^minari:D4RL/pointmaze/umaze-v2: a dataset of the "
                                         r"world pointmaze-umaze, this run is in pointmaze-large"):
        dataset_io.load_dataset("minari:D4RL/pointmaze/umaze-v2",
                                worlds.get_world("pointmaze-large"))


def test_steps_at_a_goal_held_after_success_are_left_out(store, monkeypatch):
    """Without reset_target the goal stays after a success; the steps that begin within 0.45 of
    it are left out, so each Minari episode gives at most one terminal episode of ours."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", store)
    data = dataset_io.load_dataset("minari:D4RL/pointmaze/umaze-held-v2",
                                   worlds.get_world("pointmaze-umaze"))
    starts = np.append(True, data["episode_ids"][1:] != data["episode_ids"][:-1])
    begins_at_goal = np.linalg.norm(data["observations"][:, :2] - data["goal_points"], axis=1) \
        <= worlds.SUCCESS_DISTANCE
    assert data["meta"]["steps_left_out"] > 0 and not begins_at_goal.any()
    assert len(data["actions"]) + data["meta"]["steps_left_out"] == EPISODES * STEPS
    assert data["terminals"].sum() >= 1 and starts.sum() >= data["terminals"].sum()


def test_a_d4rl_dataset_of_other_step_times_is_refused(store, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", store)
    with pytest.raises(ValueError, match=r"^minari:D4RL/pointmaze/umaze-skip2-v2: D4RL format, "
                                         r"but its steps take 0\.0196 s .* the world "
                                         r"pointmaze-umaze steps 0\.01 s$"):
        dataset_io.load_dataset("minari:D4RL/pointmaze/umaze-skip2-v2",
                                worlds.get_world("pointmaze-umaze"))


def test_stage1_trains_on_a_d4rl_dataset_without_expert_options(store, monkeypatch, tmp_path,
                                                                capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", store)
    out = tmp_path / "stage1"
    run_main("horible_stage1.py", "--world", "pointmaze-umaze", "--dataset",
             "minari:D4RL/pointmaze/umaze-v2", "--iterations", "2", "--eval-every", "2",
             "--eval-episodes", "1", "--eval-layouts", "1", "--batch-size", "8", "--out", out)
    assert "the dataset has no expert options: no option recovery" in capsys.readouterr().out
    results = json.load(open(out / "results.json"))
    assert results["world"] == "pointmaze-umaze" and results["curve"][-1]["iteration"] == 2
    assert "option_accuracy" not in results
