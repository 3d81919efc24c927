"""Minari: npz -> Minari -> arrays is lossless, the env and each episode's layout come back, a
training script reads --dataset minari:NAME, and what cannot be read or written is refused."""

import contextlib
import io
import json
import os

import gymnasium
import minari
import numpy as np
import pytest
from minari.data_collector import EpisodeBuffer

import common
import dataset_io
from conftest import main_exit, run_main

NAME = "horible/tiny-v0"


@pytest.fixture(scope="module")
def store(tiny_dataset, tmp_path_factory):
    """A Minari store in a temporary folder, with the tiny dataset exported by the CLI as NAME;
    MINARI_DATASETS_PATH points there for the module's tests."""
    path = str(tmp_path_factory.mktemp("minari"))
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", path)
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            run_main("export_minari.py", "--dataset", tiny_dataset, "--name", NAME)
        assert f"wrote Minari dataset {NAME}" in printed.getvalue()
        yield path


def test_round_trip_is_lossless(store, tiny_dataset):
    original = dataset_io.load_dataset(tiny_dataset)
    loaded = dataset_io.load_dataset(f"minari:{NAME}")
    assert set(loaded) == set(original)
    for key, value in original.items():
        if key == "meta":
            assert loaded["meta"] == value
        else:
            assert loaded[key].dtype == value.dtype, key
            assert loaded[key].shape == value.shape, key
            assert np.array_equal(loaded[key], value), key


def test_environment_and_each_episodes_layout_are_recoverable(store, tiny_dataset):
    data = dataset_io.load_dataset(tiny_dataset)
    dataset = minari.load_dataset(NAME)
    assert dataset.total_episodes == len(data["layout_ids"])
    assert dataset.total_steps == len(data["actions"])
    env = dataset.recover_environment()
    assert env.spec.id == "PointMazeNav-v0"
    episodes = [0, 137, len(data["layout_ids"]) - 1]
    starts = np.flatnonzero(np.append(True, data["episode_ids"][1:] != data["episode_ids"][:-1]))
    for k, metadata in zip(episodes, dataset.storage.get_episode_metadata(episodes)):
        assert metadata["layout_id"] == data["layout_ids"][k]
        assert np.array_equal(metadata["options"]["layout"],
                              common.layouts()[data["layout_ids"][k]])
        episode = dataset[k]
        assert set(episode.observations) == {"state", "goal"}  # the layout: once per episode
        obs, _ = env.reset(seed=k, options=metadata["options"])
        assert np.array_equal(obs["layout"], data["layouts"][k])
        assert tuple(obs["goal"]) == tuple(data["goals"][starts[k]])
        first_state = data["observations"][starts[k]]
        assert common.tile_of(obs["state"][:2]) == common.tile_of(first_state[:2])
        steps = data["episode_ids"] == k
        assert np.array_equal(episode.infos["expert_options"], data["expert_options"][steps])


def test_training_script_reads_a_minari_dataset(store, tmp_path, monkeypatch):
    out = tmp_path / "bc"
    monkeypatch.setenv("MINARI_DATASETS_PATH", store)
    run_main("bc.py", "--dataset", f"minari:{NAME}", "--iterations", "2", "--eval-every", "2",
             "--eval-episodes", "1", "--eval-layouts", "1", "--batch-size", "8", "--out", out)
    results = json.load(open(out / "results.json"))
    assert results["dataset"] == f"minari:{NAME}" and results["curve"][-1]["iteration"] == 2


def test_a_tampered_minari_dataset_goes_through_the_same_validation(store, tiny_dataset):
    dataset_io.save_minari("horible/tampered-v0", dataset_io.load_dataset(tiny_dataset))
    minari.load_dataset("horible/tampered-v0").storage.update_episode_metadata(
        [{"layout_id": 30}], [2])
    with pytest.raises(ValueError, match=r"^minari:horible/tampered-v0: layout_ids must lie in "
                                         r"0\.\.23 \(the world's layouts\), found 30$"):
        dataset_io.load_dataset("minari:horible/tampered-v0")


@pytest.mark.filterwarnings("ignore::UserWarning")  # minari asks the foreign one for an author
def test_missing_and_foreign_datasets_are_refused(store):
    with pytest.raises(ValueError, match=r"^minari:horible/absent-v0: no dataset "
                                         r"'horible/absent-v0' in the Minari store"):
        dataset_io.load_dataset("minari:horible/absent-v0")
    box = gymnasium.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    minari.create_dataset_from_buffers(
        "other/foreign-v0", [EpisodeBuffer(observations=np.zeros((2, 1), np.float32),
                                           actions=np.zeros((1, 1), np.float32), rewards=[0.0],
                                           terminations=[True], truncations=[False])],
        observation_space=box, action_space=box)
    with pytest.raises(ValueError, match=r"^minari:other/foreign-v0: neither a HORIBLe-VRN dataset "
                                         r"\(export_minari.py writes them\) nor one in "
                                         r"D4RL.s PointMaze format$"):
        dataset_io.load_dataset("minari:other/foreign-v0")


@pytest.mark.parametrize("name, message", [
    (NAME, f"--name {NAME}: already in the Minari store"),
    ("horible/tiny", "--name horible/tiny: a Minari dataset id is [NAMESPACE/]NAME-vVERSION"),
    ("two words-v0", "--name two words-v0: Malformed dataset ID"),
])
def test_a_name_that_cannot_be_written_is_refused(store, capsys, name, message):
    with pytest.raises(SystemExit) as exit_info:
        dataset_io.check_minari_name(name, "--name")
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.startswith(f"error: {message}") and error.count("\n") == 1, error


def test_collect_data_refuses_a_taken_name_before_collecting(store, tmp_path, capsys):
    code, stderr = main_exit(capsys, "collect_data.py", "--collector", "scripted", "--out",
                             tmp_path / "x.npz", "--minari", NAME)
    assert code == 2
    assert stderr == (f"error: --minari {NAME}: already in the Minari store {store} "
                      f"(remove it with `minari delete {NAME}`)\n")
    assert not os.path.exists(tmp_path / "x.npz")


def test_collect_data_writes_into_minari(tmp_path):
    store = str(tmp_path / "store")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", store)
        run_main("collect_data.py", "--collector", "scripted", "--rollouts-per-pair", "1",
                 "--pairs-per-layout", "1", "--eval-episodes", "0", "--out", tmp_path / "x.npz",
                 "--minari", "horible/fresh-v0")
        loaded = dataset_io.load_dataset("minari:horible/fresh-v0")
    original = dataset_io.load_dataset(str(tmp_path / "x.npz"))
    for key in dataset_io.DATASET_SCHEMA:
        assert np.array_equal(loaded[key], original[key]), key
