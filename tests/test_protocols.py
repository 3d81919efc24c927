"""The two evaluation protocols (sampled, mean) and the two forms of the MLP input (relative,
paper): the sampled actions against a hand-made Gaussian, repeatable under a seed; the paper form
against a hand computation, its normalisation stored and restored; a chain of runs kept to one
form."""

import os
import sys

import numpy as np
import pytest
import torch

import checkpoints
import common
import dataset_io
import evaluation
import harness
import networks
import reproduce
from conftest import ROOT, main_exit, run_main

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

TINY = ["--iterations", "4", "--eval-every", "4", "--eval-episodes", "1", "--eval-layouts", "1",
        "--batch-size", "16"]
MEAN, STD = np.array([0.3, -0.2], dtype=np.float32), np.array([0.1, 0.05], dtype=np.float32)


def _hand_made_gaussian(mlp_input: str = "relative") -> networks.GaussianMLP:
    """A GaussianMLP whose output is N(MEAN, diag(STD)^2) whatever its input."""
    net = networks.GaussianMLP(mlp_input=mlp_input)
    last = net.body[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.as_tensor(np.concatenate([MEAN, np.log(STD)])))
    return net.eval()


def _observations(rows: int) -> dict:
    layout = common.layout_array(0)
    free = np.argwhere(~layout)
    state = np.array([*(free[0] + 0.5), 0.0, 0.0, 0.0, 0.0], dtype=np.float32)
    return {"state": np.tile(state, (rows, 1)), "goal": np.tile(free[-1], (rows, 1)),
            "layout": np.stack([layout] * rows)}


@pytest.mark.parametrize("kind", ["flat", "hierarchical"])
def test_sampled_actions_have_the_gaussians_mean_and_spread(kind):
    net = _hand_made_gaussian()
    policy = (evaluation.FlatPolicy(net) if kind == "flat"
              else evaluation.hierarchical_policy(networks.VRN().eval(), net))
    obs, rows = _observations(4000), 4000
    policy.reset(obs, "sampled", seed=11)
    actions = policy.act(obs)
    # 4000 draws: the mean is within 4 standard errors, the spread within 5 %
    assert np.all(np.abs(actions.mean(axis=0) - MEAN) < 4 * STD / np.sqrt(rows))
    assert actions.std(axis=0) == pytest.approx(STD, rel=0.05)
    policy.reset(obs, "sampled", seed=11)
    assert np.array_equal(policy.act(obs), actions)  # the same seed: the same actions
    policy.reset(obs, "sampled", seed=12)
    assert not np.allclose(policy.act(obs), actions)
    policy.reset(obs, "mean", seed=11)
    assert np.allclose(policy.act(obs), MEAN, atol=1e-6)


def test_a_deterministic_actor_acts_alike_under_both_protocols():
    policy = evaluation.FlatPolicy(networks.DeterministicMLP().eval())
    obs = _observations(8)
    actions = {}
    for protocol in evaluation.PROTOCOLS:
        policy.reset(obs, protocol, seed=3)
        actions[protocol] = policy.act(obs)
    assert np.array_equal(actions["sampled"], actions["mean"])


def test_a_sampled_evaluation_repeats_exactly():
    torch.manual_seed(0)
    policy = evaluation.FlatPolicy(networks.GaussianMLP().eval())
    episodes = evaluation.evaluation_episodes(1, 1, seed=4)[:3]
    first, again = (evaluation.evaluate(policy, episodes, 5, "sampled") for _ in range(2))
    assert first == again
    mean = evaluation.evaluate(policy, episodes, 5, "mean")
    assert mean["lengths"] != first["lengths"]  # the noise changed what happened
    with pytest.raises(ValueError, match="protocol 'greedy'"):
        evaluation.evaluate(policy, episodes, 5, "greedy")


def test_paper_features_against_a_hand_computation():
    layout = common.layout_array(3)
    maps = common.EpisodeMaps.build(layout[None], np.array([[20, 20]]))
    free = np.argwhere(~layout)
    tile = free[len(free) // 2]
    state = np.array([[tile[0] + 0.25, tile[1] + 0.75, 1.0, 0.5, -0.5, 0.1]], dtype=np.float32)
    target = tile + [0, 1]
    features = common.paper_ll_features(state, target[None], maps)
    occupancy = [layout[tile[0] + di, tile[1] + dj] for di, dj in common.NEIGHBOURS_8]
    assert features.shape == (1, common.FEATURE_DIMS["paper"])
    assert np.array_equal(features[0], np.concatenate([state[0], target, occupancy]))
    assert np.array_equal(common.mlp_input("relative", state, target[None], maps),
                          common.ll_features(state, target[None], maps))


def test_packed_ll_inputs_of_the_paper_form_point_at_each_options_subgoal(tiny_dataset):
    segments = common.hl_dataset(dataset_io.load_dataset(tiny_dataset))
    index = np.array([0, 5, 9])
    features, _, rows = segments.ll_inputs(index, form="paper")
    steps = np.concatenate([segments.starts[i] + np.arange(segments.lengths[i]) for i in index])
    for option, direction in enumerate(common.DIRECTIONS):
        expected = common.paper_ll_features(
            segments.observations[steps], segments.start_tiles[index][rows] + direction,
            segments.maps, segments.episodes[index][rows])
        assert np.array_equal(features[:, option], expected)


@pytest.mark.parametrize("script, extra", [("bc.py", ["--arch", "mlp"]), ("hhim.py", [])])
def test_the_paper_forms_normalisation_is_stored_and_restored(tiny_dataset, tmp_path, script,
                                                              extra):
    out = tmp_path / "run"
    run_main(script, "--dataset", tiny_dataset, *extra, *TINY, "--mlp-input", "paper",
             "--out", out)
    checkpoint = checkpoints.load_checkpoint(str(out / "checkpoint.pt"))
    entry = checkpoint["policy"]["net" if script == "bc.py" else "ll"]
    assert entry["spec"]["mlp_input"] == "paper"
    data = dataset_io.load_dataset(tiny_dataset)
    if script == "bc.py":
        inputs = common.paper_ll_features(data["observations"], data["goals"],
                                          common.dataset_maps(data), data["episode_ids"])
    else:
        inputs = common.hl_dataset(data).ll_statistics_inputs("paper")
    mean, std = networks.input_statistics(inputs)
    assert torch.allclose(entry["state_dict"]["normalise.mean"], mean)
    assert torch.allclose(entry["state_dict"]["normalise.std"], std)
    assert std.min() >= 1e-3 and not torch.allclose(std, torch.ones_like(std))


@pytest.mark.parametrize("kind", ["GaussianMLP", "BCVRN"])
def test_a_reloaded_paper_form_network_acts_the_same(tmp_path, kind, rng):
    inputs = (rng.normal(size=(500, 16)) * 5 + 10).astype(np.float32)
    net = getattr(networks, kind)(mlp_input="paper")
    net.fit_input(inputs)
    path = str(tmp_path / "checkpoint.pt")
    checkpoints.save_checkpoint(path, "bc", harness.TrainArgs(mlp_input="paper"),
                                checkpoints.flat_entry(net))
    reloaded = checkpoints.load_policy(path).net
    features = torch.as_tensor(inputs[:64])
    z = torch.as_tensor(rng.normal(size=(64, 6, common.CROP, common.CROP)).astype(np.float32))
    z = z if net.uses_vrn_input else None
    assert torch.equal(reloaded.action(features, z), net.eval().action(features, z))
    assert torch.allclose(reloaded.normalise.mean, torch.as_tensor(inputs.mean(axis=0)))
    unfitted = getattr(networks, kind)(mlp_input="paper")  # the same weights, no statistics
    unfitted.load_state_dict({k: v for k, v in net.state_dict().items()
                              if not k.startswith("normalise.")}, strict=False)
    assert not torch.allclose(unfitted.eval().action(features, z), net.action(features, z))


def test_a_chain_of_runs_keeps_one_mlp_input(tiny_dataset, tmp_path, capsys):
    hhim = tmp_path / "hhim"
    run_main("hhim.py", "--dataset", tiny_dataset, *TINY, "--mlp-input", "paper", "--out", hhim)
    capsys.readouterr()  # hhim's progress bars
    code, stderr = main_exit(capsys, "horible_stage1.py", "--dataset", tiny_dataset, *TINY,
                             "--init", hhim / "checkpoint.pt", "--out", tmp_path / "x")
    assert code == 2 and stderr.count("\n") == 1
    assert (f"--init {hhim / 'checkpoint.pt'}: its LL takes the paper MLP input, this run has "
            "--mlp-input relative: give every run of a chain the same") in stderr
    code, stderr = main_exit(capsys, "hbcq.py", "--dataset", tiny_dataset, *TINY,
                             "--stage1", hhim / "checkpoint.pt", "--out", tmp_path / "y")
    assert code == 2 and "its LL takes the paper MLP input" in stderr
    hhim_args = checkpoints.load_checkpoint(str(hhim / "checkpoint.pt"))["args"]
    assert hhim_args["mlp_input"] == "paper"


def test_compare_inputs_applies_the_default_form_rule(tmp_path, capsys):
    import compare_inputs
    from test_reproduce import _fake_run
    for form, bc in (("relative", 0.8), ("paper", 0.75)):
        for name, _, _, _ in (reproduce.ROWS[row] for row in reproduce.PAPER_ROWS):
            for dataset in reproduce.DATASETS:  # the paper's rows alone are a complete pilot
                value = bc if name == "bc" and dataset == "optimal" else 0.5
                _fake_run(tmp_path / form / "runs", name, dataset, 0, [value] * 3, [value] * 3)
    args = compare_inputs.Args(relative=str(tmp_path / "relative"), paper=str(tmp_path / "paper"),
                               out=str(tmp_path / "pilot.md"))
    compare_inputs.main(args)
    report = (tmp_path / "pilot.md").read_text()
    assert "| BC | optimal | 0.800 / 0.800 / 0.800 | 0.750 / 0.750 / 0.750 | -0.050 |" in report
    assert report.count("| BC | optimal |") == 2  # once per protocol
    assert "largest setting-1 loss of the paper form is -0.050 (BC, optimal)" in report
    assert report.rstrip().endswith("no row loses more than 0.10: it does.")
    (tmp_path / "paper" / "runs" / "hbcq-mediocre-s0" / "results.json").unlink()
    _fake_run(tmp_path / "paper" / "runs", "hbcq", "mediocre", 1, [0.3] * 3, [0.3] * 3)
    compare_inputs.main(args)
    assert "is -0.200 (HBCQ, mediocre)" in capsys.readouterr().out
    assert (tmp_path / "pilot.md").read_text().rstrip().endswith("the relative form stays.")
