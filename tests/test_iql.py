"""iql.py: the expectile loss (IQL Eq. 5) and the advantage weights (Eq. 7) by hand, a tiny run
whose checkpoints reload as flat policies, --eval-only, and a bad option refused in one line."""

import json
import math
import os

import numpy as np
import pytest
import torch

import checkpoints
import common
import dataset_io
import evaluation
import iql
import networks
from conftest import main_exit, run_main

TINY = ["--iterations", "4", "--eval-every", "4", "--eval-episodes", "1", "--eval-layouts", "1"]


def test_expectile_loss_by_hand():
    diff = torch.tensor([-1.0, 2.0])  # Q - V: one below V, one above
    assert iql.expectile_loss(diff, 0.9).item() == pytest.approx((0.1 * 1 + 0.9 * 4) / 2)
    assert iql.expectile_loss(diff, 0.5).item() == pytest.approx(0.5 * (1 + 4) / 2)  # half MSE


def test_awr_weights_by_hand():
    advantages = torch.tensor([-1.0, 0.0, 0.1, 1.0])
    weights = iql.awr_weights(advantages, temperature=10.0, max_weight=100.0)
    assert weights.tolist() == pytest.approx([math.exp(-10), 1.0, math.e, 100.0])
    assert iql.awr_weights(advantages, 0.0, 100.0).tolist() == [1.0] * 4  # beta 0: plain BC


def test_transitions_bootstrap_through_timeouts(tiny_dataset):
    data = dataset_io.load_dataset(tiny_dataset)
    transitions = common.flat_transitions(data, "relative")
    assert np.array_equal(transitions["not_dones"] == 0, data["terminals"])
    assert transitions["not_dones"][data["timeouts"]].min() == 1.0  # a time limit bootstraps
    assert np.array_equal(transitions["rewards"], np.where(data["terminals"], 0.0, -1.0))
    assert transitions["features"].shape == transitions["next_features"].shape


@pytest.fixture(scope="module")
def iql_run(tiny_dataset, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("iql") / "run")
    run_main("iql.py", "--dataset", tiny_dataset, *TINY, "--out", out)
    return out


def test_tiny_run_saves_flat_policies_that_reload(iql_run):
    results = json.load(open(os.path.join(iql_run, "results.json")))
    assert results["algorithm"] == "iql" and [p["iteration"] for p in results["curve"]] == [4]
    for protocol in evaluation.PROTOCOLS:
        assert set(results[protocol]["last"]) == {"setting_1", "setting_2", "setting_3"}
        assert results[protocol]["best_iteration"] == 4
    episodes = evaluation.evaluation_episodes(3, 1, seed=0)[:2]
    for name in ("checkpoint.pt", "best_sampled.pt", "best_mean.pt"):
        policy = checkpoints.load_policy(os.path.join(iql_run, name))
        assert isinstance(policy, evaluation.FlatPolicy)
        assert isinstance(policy.net, networks.GaussianMLP)  # bc.py --arch mlp's policy
        for protocol in evaluation.PROTOCOLS:
            outcome = evaluation.evaluate(policy, episodes, seed=0, protocol=protocol)
            assert len(outcome["successes"]) == 2 and outcome["mean_length"] > 0


def test_eval_only_prints_both_protocols(iql_run, capsys):
    capsys.readouterr()
    run_main("iql.py", "--eval-only", "--checkpoint", f"{iql_run}/checkpoint.pt",
             "--eval-episodes", "1", "--eval-layouts", "1")
    rates = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["success_rate"]
    results = json.load(open(os.path.join(iql_run, "results.json")))
    assert rates == {protocol: results[protocol]["last"] for protocol in evaluation.PROTOCOLS}


@pytest.mark.parametrize("argv, message", [
    (["--expectile", "1.5"], "--expectile 1.5: must be in [0.5, 1]"),
    (["--temperature", "-1"], "--temperature -1.0: must be >= 0"),
    (["--max-weight", "0"], "--max-weight 0.0: must be > 0"),
])
def test_bad_option_is_a_one_line_error(capsys, argv, message):
    status, error = main_exit(capsys, "iql.py", *argv)
    assert status == 2 and error.strip() == f"error: {message}" and error.count("\n") == 1
