"""The Gymnasium-Robotics PointMaze worlds (worlds.py): the adapter, the goal-point rule, a dataset
of their own and a tiny training run on it. Skipped without gymnasium-robotics (the [pointmaze]
extra)."""

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

import common  # noqa: E402
import dataset_io  # noqa: E402
import evaluation  # noqa: E402
import worlds  # noqa: E402
from conftest import main_exit, run_main  # noqa: E402


@pytest.mark.parametrize("maze", worlds.MAZES)
def test_the_adapter_maps_every_free_cell_both_ways(maze):
    rows = worlds.maze_map(maze)
    world = worlds.get_world(f"pointmaze-{maze}")
    layout = world.layouts()[0]
    assert worlds.map_from_layout(layout)[0] == rows
    free = np.argwhere(~layout)
    assert len(free) == sum(cell == 0 for row in rows for cell in row)
    adapter = world.make_envs(1)[0]
    for k, tile in enumerate(free):
        i, j = (int(v) for v in tile)
        goal = tuple(int(v) for v in free[0 if k else 1])
        assert rows[len(rows) - 1 - j][i] == 0  # tile (i, j) is map row R - 1 - j, column i
        obs, _ = adapter.reset(seed=k, options={"layout": 0, "start": (i, j), "goal": goal})
        assert tuple(common.tile_of(obs["state"][:2])) == (i, j)
        assert np.abs(obs["state"][:2] - (tile + 0.5)).max() <= 0.25 + 1e-9  # PointMaze's noise
        assert obs["state"][[2, 5]].tolist() == [0.0, 0.0]  # no heading
        assert tuple(common.tile_of(obs["goal_point"])) == goal
        assert obs["goal"].tolist() == list(goal) and obs["layout"].shape == (25, 25)


def test_an_episode_ends_at_pointmazes_success_rule():
    world = worlds.get_world("pointmaze-umaze")
    adapter = world.make_envs(1)[0]
    obs, _ = adapter.reset(seed=0, options={"layout": 0, "start": (3, 1), "goal": (1, 1)})
    for _ in range(world.episode_steps):
        to_goal = obs["goal_point"] - obs["state"][:2]
        obs, reward, terminated, _, _ = adapter.step(np.clip(10 * to_goal - obs["state"][3:5],
                                                             -1, 1))
        if terminated:
            break
    assert terminated and reward == 0.0
    assert np.linalg.norm(obs["state"][:2] - obs["goal_point"]) <= worlds.SUCCESS_DISTANCE


def test_settings_split_the_mazes_pairs():
    world = worlds.get_world("pointmaze-large")
    s1, s2, s3 = (set(world.pairs(s)) for s in (1, 2, 3))
    assert not s1 & s2 and {p[0] for p in s1 | s2} == {0} and {p[0] for p in s3} == {1, 2}
    layouts = world.layouts()
    for lid, start, goal in list(s1)[:50] + list(s3)[:50]:
        assert common.bfs_distances(layouts[lid], goal)[start] >= worlds.MIN_PAIR_DISTANCE
    assert len(world.evaluation_episodes(1, 2, seed=0)) == 24


def test_the_ll_aims_at_the_goal_point_in_the_goal_tile():
    """The hierarchical policy in the goal tile and HLData.ll_inputs of a step in it: the MLP input
    is the one towards the goal point, whatever the option."""
    world = worlds.get_world("pointmaze-umaze")
    layout = world.layouts()[0]
    maps = common.EpisodeMaps.build(layout[None], np.array([[1, 1]]))
    state = np.array([[1.3, 1.6, 0.0, 0.2, -0.1, 0.0]], dtype=np.float32)
    goal_point = np.array([[1.7, 1.4]], dtype=np.float32)
    expected = common.ll_features(state, goal_point - 0.5, maps)
    assert np.allclose(expected[0, 7:9], goal_point[0] - state[0, :2])  # towards the point
    seen = []
    policy = evaluation.HierarchicalPolicy(lambda z: np.array([2]),
                                           lambda f, noise: seen.append(f) or np.zeros((1, 2)))
    obs = {"state": state, "goal": np.array([[1, 1]]), "layout": layout[None],
           "goal_point": goal_point}
    policy.reset(obs)
    policy.act(obs)
    assert np.allclose(seen[0], expected)
    beside = state + np.float32([[1.0, 0, 0, 0, 0, 0]])  # in tile (2, 1), next to the goal
    data = {"observations": np.concatenate([beside, state]),
            "next_observations": np.concatenate([state, state]),
            "actions": np.zeros((2, 2), np.float32), "rewards": np.array([-1, 0], np.float32),
            "terminals": np.array([False, True]), "timeouts": np.array([False, False]),
            "episode_ids": np.zeros(2, np.int64), "goals": np.array([[1, 1], [1, 1]]),
            "goal_points": np.concatenate([goal_point, goal_point]),
            "layouts": layout[None], "expert_options": np.zeros(2, np.int64)}
    segments = common.hl_dataset(data, horizon=world.subgoal_horizon)
    features, _, rows = segments.ll_inputs(np.arange(len(segments)))
    in_goal = np.flatnonzero((common.tiles_of(data["observations"][:, :2]) == [1, 1]).all(1))
    assert len(in_goal) == 1 and features.shape[1] == common.NUM_OPTIONS
    for option in range(common.NUM_OPTIONS):
        assert np.allclose(features[in_goal[0], option], expected[0])
    outside = 1 - in_goal[0]  # the other step aims at its sub-goal tile, which moves with o
    assert not np.allclose(features[outside, 0], features[outside, 1])


@pytest.fixture(scope="module")
def umaze_dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("pointmaze") / "pm-umaze.npz"
    run_main("collect_data.py", "--world", "pointmaze-umaze", "--pairs-per-layout", "12",
             "--rollouts-per-pair", "1", "--out", path, "--eval-episodes", "0")
    return str(path)


def test_a_pointmaze_dataset_is_of_its_world(umaze_dataset):
    world = worlds.get_world("pointmaze-umaze")
    data = dataset_io.load_dataset(umaze_dataset, world)
    assert data["meta"]["world"] == "pointmaze-umaze" and data["meta"]["H"] == worlds.POINTMAZE_H
    assert (data["layout_ids"] == 0).all() and data["terminals"].sum() > 6
    assert (common.tiles_of(data["goal_points"]) == data["goals"]).all()
    with pytest.raises(ValueError, match="a dataset of the world pointmaze-umaze, this run is in "
                                         "pointmazenav"):
        dataset_io.load_dataset(umaze_dataset)


def test_a_pointmaze_dataset_goes_through_minari_with_its_goal_points(umaze_dataset, tmp_path,
                                                                     monkeypatch):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    world = worlds.get_world("pointmaze-umaze")
    original = dataset_io.load_dataset(umaze_dataset, world)
    run_main("export_minari.py", "--world", "pointmaze-umaze", "--dataset", umaze_dataset,
             "--name", "horible/pm-umaze-v0")
    assert minari.load_dataset("horible/pm-umaze-v0").spec.env_spec.id == "PointMaze_UMaze-v3"
    loaded = dataset_io.load_dataset("minari:horible/pm-umaze-v0", world)
    assert set(loaded) == set(original) >= {"goal_points", "expert_options"}
    for key in set(original) - {"meta"}:
        assert np.array_equal(loaded[key], original[key]), key
    assert loaded["meta"] == original["meta"]


def test_training_in_a_pointmaze_world_writes_a_checkpoint_that_reloads(umaze_dataset, tmp_path,
                                                                       capsys):
    shared = ["--world", "pointmaze-umaze", "--dataset", umaze_dataset, "--iterations", "4",
              "--eval-every", "4", "--eval-episodes", "1", "--eval-layouts", "1",
              "--batch-size", "8"]
    run_main("hhim.py", *shared, "--out", tmp_path / "hhim")
    run_main("horible_stage1.py", *shared, "--init", tmp_path / "hhim" / "checkpoint.pt",
             "--out", tmp_path / "stage1")
    results = json.loads((tmp_path / "stage1" / "results.json").read_text())
    assert results["world"] == "pointmaze-umaze"
    capsys.readouterr()
    run_main("horible_stage1.py", *shared, "--eval-only", "--checkpoint",
             tmp_path / "stage1" / "checkpoint.pt")
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["success_rate"]
    assert again == {p: results[p]["last"] for p in evaluation.PROTOCOLS}
    code, err = main_exit(capsys, "horible_stage1.py", "--dataset", umaze_dataset, "--init",
                          tmp_path / "hhim" / "checkpoint.pt", "--out", tmp_path / "x")
    assert code == 2 and "world" in err
