"""Datasets: the save/load round trip, validation of every bad input, CLI errors, atomic writes."""

import json
import os
import re

import numpy as np
import pytest

import common
import dataset_io
import env_pointmaze
from conftest import run_script


def _two_episodes() -> dict:
    """A valid in-memory dataset: episode 0 reaches its goal in 3 steps, episode 1 times out
    after 4 (a time limit shortened for the test; the loader checks consistency, not T)."""
    rng = np.random.default_rng(0)
    lengths, n = (3, 4), 7
    observations = np.empty((n, 6), dtype=np.float32)
    next_observations = np.empty((n, 6), dtype=np.float32)
    t = 0
    for length in lengths:  # each episode a continuous chain of states
        chain = rng.uniform(1.2, 3.8, size=(length + 1, 6)).astype(np.float32)
        observations[t:t + length], next_observations[t:t + length] = chain[:-1], chain[1:]
        t += length
    terminals = np.array([0, 0, 1, 0, 0, 0, 0], dtype=bool)
    timeouts = np.array([0, 0, 0, 0, 0, 0, 1], dtype=bool)
    return {
        "observations": observations,
        "actions": rng.uniform(-1, 1, size=(n, 2)).astype(np.float32),
        "next_observations": next_observations,
        "rewards": np.where(terminals, 0.0, -1.0).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
        "episode_ids": np.array([0, 0, 0, 1, 1, 1, 1], dtype=np.int64),
        "goals": np.array([[3, 2]] * 3 + [[5, 7]] * 4, dtype=np.int64),
        "layouts": common.layouts()[[0, 4]],
        "layout_ids": np.array([0, 4], dtype=np.int64),
        "expert_options": np.array([0, 1, 1, 3, 2, 2, 0], dtype=np.int64),
        "meta": dataset_io.dataset_meta(quality="optimal", seed=0, dt=0.1),
    }


def _assert_same(loaded: dict, original: dict) -> None:
    assert set(loaded) == set(original)
    for key, value in original.items():
        if key == "meta":
            assert loaded["meta"] == json.loads(value)
        else:
            assert loaded[key].dtype == value.dtype, key
            assert np.array_equal(loaded[key], value), key


def test_round_trip_in_memory(tmp_path):
    data = _two_episodes()
    path = str(tmp_path / "small.npz")
    dataset_io.save_dataset(path, data)
    assert os.listdir(tmp_path) == ["small.npz"]  # no temporary file left behind
    loaded = dataset_io.load_dataset(path)
    _assert_same(loaded, data)
    assert loaded["meta"]["quality"] == "optimal" and loaded["meta"]["H"] == common.H
    assert loaded["meta"]["T"] == common.T_MAX and "numpy" in loaded["meta"]["versions"]


def test_round_trip_of_a_collected_dataset(tiny_dataset, tmp_path):
    data = dataset_io.load_dataset(tiny_dataset)
    raw = dict(data, meta=json.dumps(data["meta"]))
    path = str(tmp_path / "copy.npz")
    dataset_io.save_dataset(path, raw)
    _assert_same(dataset_io.load_dataset(path), raw)


def _replace(data, key, value):
    return {**data, key: value}


def _without(data, key):
    return {k: v for k, v in data.items() if k != key}


def _set(data, key, index, value):
    array = data[key].copy()
    array[index] = value
    return {**data, key: array}


def _bad_cases():
    d = _two_episodes()
    moved = {**d, "terminals": np.array([0, 1, 0, 0, 0, 0, 0], dtype=bool)}
    both_missing = {**d, "timeouts": np.zeros(7, dtype=bool)}
    extra_flag = _set(d, "timeouts", 4, True)
    return {
        "missing key": (_without(d, "rewards"), r"missing keys \['rewards'\]"),
        "missing meta": (_without(d, "meta"), r"missing keys \['meta'\]"),
        "dtype of observations": (_replace(d, "observations", d["observations"].astype(np.int32)),
                                  r"'observations' has dtype int32"),
        "dtype of terminals": (_replace(d, "terminals", d["terminals"].astype(np.int8)),
                               r"'terminals' has dtype int8"),
        "dtype of episode_ids": (_replace(d, "episode_ids", d["episode_ids"].astype(np.float32)),
                                 r"'episode_ids' has dtype float32"),
        "shape of observations": (_replace(d, "observations", d["observations"][:, :5]),
                                  r"'observations' has shape \(7, 5\)"),
        "length of rewards": (_replace(d, "rewards", d["rewards"][:-1]),
                              r"'rewards' has shape \(6,\)"),
        "shape of layouts": (_replace(d, "layouts", d["layouts"][:, :24]),
                             r"'layouts' has shape \(2, 24, 25\)"),
        "layouts per episode": (_replace(d, "layouts", d["layouts"][:1]),
                                r"'layouts' has shape \(1, 25, 25\)"),
        "NaN in observations": (_set(d, "observations", (2, 3), np.nan),
                                r"'observations' holds NaN"),
        "inf in actions": (_set(d, "actions", (0, 1), np.inf), r"'actions' holds NaN or infinite"),
        "meta not JSON": (_replace(d, "meta", "{not json"), r"'meta' is not a JSON string"),
        "other physics": (_replace(d, "meta", json.dumps({**json.loads(d["meta"]), "physics": {
            **common.physics(), "ROTATION_GEAR": 4.0}})),
            r"made under other physics: ROTATION_GEAR 4\.0 \(now 6\.0\): collect it again"),
        "episode ids skip": (_replace(d, "episode_ids", np.array([0, 0, 0, 2, 2, 2, 2])),
                             r"episode_ids must run contiguously"),
        "episode ids from 1": (_replace(d, "episode_ids", np.array([1, 1, 1, 1, 1, 1, 1])),
                               r"episode_ids must run contiguously"),
        "episode ids go back": (_replace(d, "episode_ids", np.array([0, 0, 1, 0, 1, 1, 1])),
                                r"episode_ids must run contiguously"),
        "more episodes than ids": (
            {**d, "layout_ids": np.array([0, 4, 5]), "layouts": common.layouts()[[0, 4, 5]]},
            r"episode_ids must run contiguously from 0 to 2"),
        "end flag inside an episode": (moved, r"end with exactly one terminal or timeout"),
        "no end flag": (both_missing, r"end with exactly one terminal or timeout"),
        "extra end flag": (extra_flag, r"end with exactly one terminal or timeout"),
        "next_observations jump": (_set(d, "next_observations", (0, 0), 9.0),
                                   r"next_observations do not match"),
        "reward 0 before the goal": (_set(d, "rewards", 1, 0.0), r"rewards must be -1"),
        "reward -1 at the goal": (_set(d, "rewards", 2, -1.0), r"rewards must be -1"),
        "reward 1": (_set(d, "rewards", 4, 1.0), r"rewards must be -1"),
        "goal changes": (_set(d, "goals", (5, 1), 8), r"goals change within an episode"),
        "expert option 4": (_set(d, "expert_options", 3, 4), r"expert_options must lie in 0\.\.3"),
        "expert option -1": (_set(d, "expert_options", 0, -1), r"expert_options must lie in 0\.\.3"),
    }


BAD_CASES = _bad_cases()


def _load_error(path) -> str:
    with pytest.raises(ValueError) as error:
        dataset_io.load_dataset(str(path))
    message = str(error.value)
    assert str(path) in message, message
    assert "\n" not in message
    return message


def test_the_valid_base_case_loads(tmp_path):
    path = tmp_path / "ok.npz"
    np.savez_compressed(path, **_two_episodes())
    dataset_io.load_dataset(str(path))


def test_a_dataset_without_physics_was_made_in_world_v2(tmp_path, monkeypatch):
    d = _two_episodes()
    path = tmp_path / "v2.npz"
    np.savez_compressed(path, **_replace(d, "meta", json.dumps(_without(json.loads(d["meta"]),
                                                                        "physics"))))
    assert re.search(r"other physics: REVERSE_THRUST 0\.15 \(now 0\.08\)", _load_error(path))
    monkeypatch.setattr(env_pointmaze, "REVERSE_THRUST", 0.15)
    assert dataset_io.load_dataset(str(path))["meta"].get("physics") is None


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_dataset_raises_value_error_naming_file_and_problem(tmp_path, case):
    data, pattern = BAD_CASES[case]
    path = tmp_path / "bad.npz"
    np.savez_compressed(path, **data)
    message = _load_error(path)
    assert re.search(pattern, message), message


def test_a_missing_file_names_the_command_that_makes_it(tmp_path):
    path = tmp_path / "nowhere.npz"
    assert _load_error(path).endswith(
        f"no such file; python collect_data.py --quality optimal --out {path} makes one")
    path = tmp_path / "my-mediocre.npz"
    assert f"collect_data.py --quality mediocre --out {path}" in _load_error(path)


def test_directory_is_not_a_dataset(tmp_path):
    assert "no such file" in _load_error(tmp_path)


def test_text_file_is_not_an_npz(tmp_path):
    path = tmp_path / "notes.npz"
    path.write_text("observations, actions\n1, 2\n")
    assert "not a readable .npz" in _load_error(path)


def test_npy_file_is_not_an_npz(tmp_path):
    path = tmp_path / "array.npy"
    np.save(path, np.zeros((7, 6), dtype=np.float32))
    assert "not a readable .npz" in _load_error(path)


def test_truncated_npz(tmp_path):
    whole = tmp_path / "whole.npz"
    np.savez_compressed(whole, **_two_episodes())
    path = tmp_path / "half.npz"
    path.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    assert "not a readable .npz" in _load_error(path)


def test_pickled_object_array_is_refused(tmp_path):
    path = tmp_path / "pickled.npz"
    np.savez(path, **_replace(_two_episodes(), "goals", np.array([{"goal": 1}], dtype=object)))
    assert "not a readable .npz" in _load_error(path)


@pytest.mark.parametrize("kind", ["missing", "text", "corrupt"])
def test_cli_reading_a_bad_dataset_exits_2_with_one_line(tmp_path, kind):
    path = tmp_path / "bad.npz"
    if kind == "text":
        path.write_text("not a dataset\n")
    elif kind == "corrupt":
        np.savez_compressed(path, **_set(_two_episodes(), "observations", (0, 0), np.nan))
    result = run_script("bc.py", "--dataset", str(path), "--iterations", "1",
                        "--out", str(tmp_path / "run"), timeout=120)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    assert str(path) in lines[0]
    assert "Traceback" not in result.stderr + result.stdout
    assert not (tmp_path / "run").exists()


def _failing_savez(exception):
    def savez(file, *args, **kwargs):
        with open(file, "wb") as f:  # a half-written archive, then the failure
            f.write(b"PK\x03\x04 half an archive")
        raise exception
    return savez


@pytest.mark.parametrize("exception", [OSError("disk full"), KeyboardInterrupt()])
def test_save_dataset_is_atomic_without_target(tmp_path, monkeypatch, exception):
    monkeypatch.setattr(dataset_io.np, "savez_compressed", _failing_savez(exception))
    with pytest.raises(type(exception)):
        dataset_io.save_dataset(str(tmp_path / "data.npz"), _two_episodes())
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("exception", [OSError("disk full"), KeyboardInterrupt()])
def test_save_dataset_is_atomic_over_an_existing_target(tmp_path, monkeypatch, exception):
    path = tmp_path / "data.npz"
    dataset_io.save_dataset(str(path), _two_episodes())
    before = path.read_bytes()
    monkeypatch.setattr(dataset_io.np, "savez_compressed", _failing_savez(exception))
    changed = _set(_two_episodes(), "actions", (0, 0), 0.5)
    with pytest.raises(type(exception)):
        dataset_io.save_dataset(str(path), changed)
    assert os.listdir(tmp_path) == ["data.npz"]
    assert path.read_bytes() == before
    _assert_same(dataset_io.load_dataset(str(path)), _two_episodes())


def _episode_goal(data, episode, goal):
    """`data` with every goal of `episode` set to the tile `goal` (goals stay constant per
    episode, so only the goal check can object)."""
    return _set(data, "goals", data["episode_ids"] == episode, goal)


# what load_dataset refuses in a collected dataset: case -> (make the bad data, the problem named)
COLLECTED_CASES = {
    "float64 observations": (
        lambda d: _replace(d, "observations", d["observations"].astype(np.float64)),
        r"'observations' has dtype float64, expected float32"),
    "float64 actions": (lambda d: _replace(d, "actions", d["actions"].astype(np.float64)),
                        r"'actions' has dtype float64, expected float32"),
    "float16 next_observations": (
        lambda d: _replace(d, "next_observations", d["next_observations"].astype(np.float16)),
        r"'next_observations' has dtype float16, expected float32"),
    "layout id 24": (lambda d: _set(d, "layout_ids", 5, 24),
                     r"layout_ids must lie in 0\.\.23 \(the world's layouts\), found 24"),
    "layout id -1": (lambda d: _set(d, "layout_ids", 0, -1), r"layout_ids must lie in 0\.\.23.*-1"),
    "layout of another id": (
        lambda d: _set(d, "layouts", 7, common.layouts()[(d["layout_ids"][7] + 1) % 24]),
        r"layouts\[7\] is not the built-in layout \d+ that layout_ids\[7\] names"),
    "one tile of a layout changed": (lambda d: _set(d, "layouts", (3, 0, 0), False),
                                     r"layouts\[3\] is not the built-in layout"),
    "goal off the grid": (lambda d: _episode_goal(d, 4, (25, 3)),
                          r"goal \(25, 3\) of episode 4 is off the 25 x 25 grid"),
    "negative goal": (lambda d: _episode_goal(d, 0, (-1, 3)),
                      r"goal \(-1, 3\) of episode 0 is off"),
    "goal on a wall": (lambda d: _episode_goal(d, 2, (0, 0)),
                       r"goal \(0, 0\) of episode 2 is a wall of its layout"),
}


@pytest.fixture(scope="module")
def collected(tiny_dataset):
    data = dataset_io.load_dataset(tiny_dataset)
    return dict(data, meta=json.dumps(data["meta"]))


@pytest.mark.parametrize("case", list(COLLECTED_CASES))
def test_bad_variant_of_a_collected_dataset_is_refused(collected, tmp_path, case):
    make, pattern = COLLECTED_CASES[case]
    path = tmp_path / "bad.npz"
    np.savez(path, **make(collected))
    message = _load_error(path)
    assert re.search(pattern, message), message


def test_collected_dataset_has_the_exact_dtypes(tiny_dataset):
    """What collect_data.py writes passes the float32 rule, and goals are free tiles."""
    data = dataset_io.load_dataset(tiny_dataset)
    for key in ("observations", "actions", "next_observations", "rewards"):
        assert data[key].dtype == np.float32, key
    goals = data["goals"]
    assert not data["layouts"][data["episode_ids"], goals[:, 0], goals[:, 1]].any()
