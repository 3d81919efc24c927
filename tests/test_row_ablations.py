"""benchmarks/row_ablations.py: the empty maze keeps the episodes' tiles, the map-only HL sees
only the map channels, and the paired evaluation is Table 1's setting-1 evaluation."""

import json
import os
import sys

import numpy as np
import pytest

import checkpoints
import collect_data
import common
import evaluation
import harness
import hhim
import networks
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import row_ablations  # noqa: E402


def test_empty_maze_keeps_start_and_goal_and_only_the_outer_ring():
    episodes = [(0, (3, 4), (20, 21)), (5, (1, 1), (23, 23))]
    empty = row_ablations.empty_maze_episodes(episodes)
    assert [(s, g) for _, s, g in empty] == [(s, g) for _, s, g in episodes]
    layout = empty[0][0]
    assert layout.shape == (common.GRID, common.GRID) and layout.sum() == 4 * (common.GRID - 1)
    assert layout[0].all() and layout[-1].all() and layout[:, 0].all() and layout[:, -1].all()


def test_map_only_hl_zeroes_the_broadcast_channels_and_keeps_the_maps():
    seen = []
    policy = evaluation.HierarchicalPolicy(lambda z: seen.append(z) or np.zeros(len(z), int), None)
    z = np.random.default_rng(0).normal(size=(3, 6, common.CROP, common.CROP)).astype(np.float32)
    original = z.copy()
    row_ablations.map_only_hl(policy).choose_options(z)
    assert np.array_equal(seen[0][:, :2], original[:, :2]) and not seen[0][:, 2:].any()
    assert np.array_equal(z, original)  # the caller's input is not changed


def test_map_only_hl_refuses_a_flat_policy(capsys):
    with pytest.raises(SystemExit) as exit_info:
        row_ablations.map_only_hl(evaluation.FlatPolicy(networks.GaussianMLP()))
    assert exit_info.value.code == 2 and "hierarchical" in capsys.readouterr().err


def test_an_hl_that_reads_only_the_map_is_unchanged_and_the_empty_maze_is_driveable():
    expert = collect_data.expert("optimal", seed=0)  # HL: the prior crop only (channel 1)
    episodes, reset_seed = evaluation.setting_episodes(1, 1, evaluation.eval_seed(0))
    as_in_table = evaluation.rollout(expert, episodes, reset_seed)
    map_only = evaluation.rollout(row_ablations.map_only_hl(expert), episodes, reset_seed)
    assert as_in_table.success_rate > 0.5
    assert np.array_equal(as_in_table.lengths, map_only.lengths)
    empty = evaluation.rollout(expert, row_ablations.empty_maze_episodes(episodes), reset_seed)
    assert empty.success_rate > 0.5  # the expert's staircase paths there are slow, some time out
    assert not np.array_equal(empty.lengths, as_in_table.lengths)


def test_the_script_pairs_table_1s_setting_1_evaluation(tmp_path, capsys):
    path, out = str(tmp_path / "checkpoint.pt"), str(tmp_path / "ablation.json")
    harness.seed_everything(3)
    entry = checkpoints.hierarchical_entry(networks.VRN(), networks.GaussianMLP())
    checkpoints.save_checkpoint(path, "hhim", hhim.Args(seed=2), entry)
    row_ablations.main(row_ablations.Args(test="map-only-hl", checkpoints=(path,),
                                          eval_episodes=1, seed=2, out=out))
    with open(out) as f:
        figures = json.load(f)["results"][0]
    episodes, reset_seed = evaluation.setting_episodes(1, 1, evaluation.eval_seed(2))
    as_in_table = evaluation.evaluate(checkpoints.load_policy(path), episodes, reset_seed,
                                      "sampled")  # the default protocol
    assert figures["setting_1"] == as_in_table["success_rate"]
    assert 0.0 <= figures["map-only-hl"] <= 1.0
    assert "map-only-hl" in capsys.readouterr().out
