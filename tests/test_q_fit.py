"""benchmarks/q_fit.py: the Monte-Carlo HL returns on a hand-made episode pair, the training
dataset without the held-out episodes (exactly the other episodes' segments, in order, so that
stage 2 trains on them as on the full dataset with those episodes left out), and a tiny run end
to end."""

import json
import os
import sys

import numpy as np
import pytest
import torch

import checkpoints
import cli
import common
import dataset_io
import harness
import networks
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import q_fit  # noqa: E402


class _Segments:
    """A stand-in for HLData: the arrays monte_carlo_returns reads, and len()."""

    def __init__(self, **arrays):
        self.__dict__.update({k: np.array(v) for k, v in arrays.items()})

    def __len__(self):
        return len(self.episodes)


def test_monte_carlo_returns_against_a_hand_made_episode_pair():
    """Two episodes: one reaches the goal (3 segments), one hits the time limit (2 segments)."""
    segments = _Segments(episodes=[0, 0, 0, 1, 1], rewards=[-5.0, -4.0, -2.0, -6.0, -7.0],
                         discounts=[0.9, 0.8, 0.5, 0.7, 0.6], dones=[0.0, 0.0, 1.0, 0.0, 0.0])
    returns, complete = q_fit.monte_carlo_returns(segments)
    g2 = -2.0
    g1 = -4.0 + 0.8 * g2
    g0 = -5.0 + 0.9 * g1
    assert returns == pytest.approx([g0, g1, g2, -6.0 + 0.7 * -7.0, -7.0])
    assert complete.tolist() == [True, True, True, False, False]


def test_the_training_dataset_holds_exactly_the_other_episodes_segments(tiny_dataset, tmp_path):
    data = dataset_io.load_dataset(tiny_dataset)
    segments = common.hl_dataset(data)
    train, held_out = q_fit.holdout_split(segments, 4)
    episodes_out = np.unique(segments.episodes[held_out])
    assert len(episodes_out) == 4 and not np.isin(segments.episodes[train], episodes_out).any()
    path = str(tmp_path / "train.npz")
    dataset_io.save_dataset(path, q_fit.without_episodes(data, episodes_out, tiny_dataset))
    reloaded = dataset_io.load_dataset(path)  # a valid dataset
    assert len(reloaded["layout_ids"]) == len(data["layout_ids"]) - 4
    assert reloaded["meta"]["held_out_episodes"] == 4
    subset = common.hl_dataset(reloaded)
    assert len(subset) == len(train)
    for key in ("lengths", "start_states", "end_states", "rewards", "discounts", "dones", "labels",
                "expert_options"):
        np.testing.assert_array_equal(getattr(subset, key), getattr(segments, key)[train], key)
    np.testing.assert_array_equal(subset.z_start(np.arange(len(train))), segments.z_start(train))
    np.testing.assert_array_equal(subset.z_end(np.arange(len(train))), segments.z_end(train))


def test_a_tiny_run_trains_stage2_without_the_held_out_episodes_and_fits_q(tiny_dataset,
                                                                           tmp_path):
    stage1 = str(tmp_path / "stage1.pt")
    torch.manual_seed(0)
    checkpoints.save_checkpoint(stage1, "stage1", harness.VRNArgs(),
                                checkpoints.hierarchical_entry(networks.VRN(),
                                                               networks.GaussianMLP()))
    out = tmp_path / "run"
    record = q_fit.main(cli.parse(q_fit.Args, [
        "--dataset", tiny_dataset, "--stage1", stage1, "--holdout-episodes", "4",
        "--iterations", "20", "--eval-every", "20", "--eval-episodes", "1", "--eval-layouts", "1",
        "--batch-size", "16",
        "--out", str(out)]))
    with open(out / "q_fit.json") as f:
        assert json.load(f) == record
    assert record["q_fit_segments"] > 0 and record["q_fit_r2"] <= 1.0
    assert os.path.isfile(out / "q_fit.png") and os.path.isfile(out / "checkpoint.pt")
    with open(out / "results.json") as f:
        assert json.load(f)["dataset"] == str(out / "train.npz")
