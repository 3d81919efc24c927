"""Shared networks, checkpoints and the flat baselines bc.py (MLP, VRN) and td3_bc.py."""

import json
import os
import re

import numpy as np
import pytest
import torch

import checkpoints
import common
import dataset_io
import evaluation
import harness
import networks
from conftest import run_main, run_script

TINY = ["--iterations", "30", "--eval-every", "15", "--eval-episodes", "1", "--eval-layouts", "1",
        "--batch-size", "32"]


def test_gaussian_log_prob_matches_torch_distributions():
    generator = torch.Generator().manual_seed(0)
    mean, log_std = torch.randn(50, 2, generator=generator), torch.randn(50, 2, generator=generator)
    actions = torch.rand(50, 2, generator=generator) * 2 - 1
    expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(actions).sum(-1)
    assert torch.allclose(networks.gaussian_log_prob(mean, log_std, actions), expected, atol=1e-5)
    net = networks.GaussianMLP()
    features = torch.randn(7, common.FEATURE_DIM)
    m, s = net(features)
    expected = torch.distributions.Normal(m, s.exp()).log_prob(actions[:7]).sum(-1)
    assert torch.allclose(net.log_prob(actions[:7], features), expected, atol=1e-5)


@pytest.mark.parametrize("direction", range(4))
def test_vrn_readout_picks_the_neighbour_of_each_direction(direction):
    """A hand-made prior crop whose best neighbour lies in `direction`; with a zero correction
    the refined map is the prior and the argmax of the 4 scores is that direction."""
    vrn = networks.VRN(residual=True)
    torch.nn.init.zeros_(vrn.correction.weight)
    torch.nn.init.zeros_(vrn.correction.bias)
    z = torch.randn(1, 6, common.CROP, common.CROP)
    z[0, 0] = 0.0  # no walls
    z[0, 1] = -5.0
    c = common.CROP // 2
    di, dj = common.DIRECTIONS[direction]
    z[0, 1, c + di, c + dj] = 1.0
    z[0, 1, c - di, c - dj] = 0.5  # the opposite cell, a distractor
    scores = vrn.scores(z)
    assert scores.argmax().item() == direction
    assert scores[0, direction].item() == 1.0


def test_vrn_sees_the_prior_relative_to_the_agent_but_keeps_its_values():
    """The residual form: the trunk sees the prior relative to the centre (a goal farther away
    reads alike), the refined map keeps the prior's values."""
    vrn = networks.VRN(residual=True, mask_walls=False)
    z = torch.randn(3, 6, common.CROP, common.CROP)
    shifted = z.clone()
    shifted[:, 1] -= 17.0
    assert torch.allclose(vrn.features(z), vrn.features(shifted), atol=1e-5)
    assert torch.allclose(vrn.scores(z) - 17.0, vrn.scores(shifted), atol=1e-4)
    assert torch.allclose(torch.softmax(vrn.scores(z), -1), torch.softmax(vrn.scores(shifted), -1),
                          atol=1e-5)


def test_readout_cells_follow_the_tile_convention():
    """North = +j, East = +i, on a map indexed [i, j] like the layouts."""
    value_map = torch.arange(49.0).reshape(1, 7, 7)
    assert networks.readout(value_map).tolist() == [[3 * 7 + 4, 4 * 7 + 3, 3 * 7 + 2, 2 * 7 + 3]]


def test_vrn_input_matches_the_prior_around_the_agent():
    lid = 3
    goal = tuple(int(v) for v in np.argwhere(~common.layouts()[lid])[-1])
    maps = common.EpisodeMaps.build(common.layouts()[[lid]], np.array([goal]))
    tile = tuple(int(v) for v in np.argwhere(~common.layouts()[lid])[len(np.argwhere(~common.layouts()[lid])) // 2])
    state = np.array([[tile[0] + 0.3, tile[1] + 0.6, 0.5, 0.1, -0.2, 0.3]])
    z = common.vrn_input(state, maps)
    prior = common.value_prior(lid, goal)
    c = common.CROP // 2
    for di in range(-c, c + 1):
        for dj in range(-c, c + 1):
            i, j = tile[0] + di, tile[1] + dj
            inside = 0 <= i < 25 and 0 <= j < 25
            assert z[0, 0, c + di, c + dj] == (common.layouts()[lid][i, j] if inside else 1)
            if inside and not common.layouts()[lid][i, j]:
                expected = np.clip(prior[i, j], prior[tile] - 10, prior[tile] + 10)
                assert z[0, 1, c + di, c + dj] == pytest.approx(expected)
            else:
                assert z[0, 1, c + di, c + dj] == prior[tile] - 10
    assert np.allclose(z[0, 2:, 0, 0], state[0, 2:])


def _check_run(out, algorithm, evaluations):
    results = json.load(open(os.path.join(out, "results.json")))
    assert results["algorithm"] == algorithm
    assert [p["iteration"] for p in results["curve"]] == evaluations
    for protocol in evaluation.PROTOCOLS:
        for key in ("best", "last"):
            assert set(results[protocol][key]) == {"setting_1", "setting_2", "setting_3"}
            assert all(0.0 <= v <= 1.0 for v in results[protocol][key].values())
        best = checkpoints.load_checkpoint(os.path.join(out, f"best_{protocol}.pt"))
        assert best["iteration"] == results[protocol]["best_iteration"] in evaluations
    policy = checkpoints.load_policy(os.path.join(out, "checkpoint.pt"))
    episodes = evaluation.evaluation_episodes(3, 1, seed=0)[:2]
    outcome = evaluation.evaluate(policy, episodes, seed=0)
    assert len(outcome["successes"]) == 2 and outcome["mean_length"] > 0
    return policy


@pytest.mark.parametrize("script, extra, algorithm", [
    ("bc.py", ["--arch", "mlp"], "bc"),  # two evaluations: the best may be either
    ("bc.py", ["--arch", "vrn", "--eval-every", "30"], "bc_vrn"),
    ("td3_bc.py", ["--iterations", "200", "--eval-every", "200"], "td3_bc"),  # logs at 100, 200
])
def test_script_trains_saves_and_reloads(tiny_dataset, tmp_path, script, extra, algorithm,
                                        capsys):
    out = str(tmp_path / algorithm)
    run_main(script, "--dataset", tiny_dataset, *TINY, *extra, "--out", out)
    policy = _check_run(out, algorithm, {"bc": [15, 30], "bc_vrn": [30], "td3_bc": [200]}[algorithm])
    if algorithm == "td3_bc":  # normalisation statistics travel in the checkpoint
        data = dataset_io.load_dataset(tiny_dataset)
        features = common.ll_features(data["observations"], data["goals"],
                                      common.dataset_maps(data), data["episode_ids"])
        assert np.allclose(policy.net.feature_mean.numpy(), features.mean(axis=0), atol=1e-4)
    if algorithm == "bc_vrn":
        return  # bc.py's --eval-only is checked on its MLP form
    capsys.readouterr()
    run_main(script, "--eval-only", "--checkpoint", f"{out}/checkpoint.pt", "--eval-episodes", "1",
             "--eval-layouts", "1")
    rates = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["success_rate"]
    results = json.load(open(os.path.join(out, "results.json")))
    assert rates == {protocol: results[protocol]["last"] for protocol in evaluation.PROTOCOLS}
    if algorithm == "bc":  # the best checkpoint is the policy of the best evaluation
        capsys.readouterr()
        run_main(script, "--eval-only", "--checkpoint", f"{out}/best_sampled.pt",
                 "--eval-episodes", "1", "--eval-layouts", "1")
        rates = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["success_rate"]
        assert rates["sampled"] == results["sampled"]["best"]
    if algorithm == "td3_bc":  # a deterministic actor acts alike under both protocols
        assert results["curve"] and all(point["sampled"] == point["mean"]
                                        for point in results["curve"])
        # the last logged scalars (iteration 200), the critic's mean Q among them
        assert set(results["last_logged"]) == {"losses/critic", "losses/actor", "charts/q_mean"}
        assert all(np.isfinite(v) for v in results["last_logged"].values())


def test_wrong_or_corrupted_checkpoint_is_a_one_line_error(tmp_path):
    out = str(tmp_path / "bc")
    os.makedirs(out)
    checkpoints.save_checkpoint(f"{out}/checkpoint.pt", "bc", harness.TrainArgs(),
                                checkpoints.flat_entry(networks.GaussianMLP()))
    corrupted = tmp_path / "corrupted.pt"
    corrupted.write_bytes(open(f"{out}/checkpoint.pt", "rb").read()[:1000])
    for script, path, message in [("td3_bc.py", f"{out}/checkpoint.pt", "a 'bc' checkpoint"),
                                  ("bc.py", str(corrupted), "not a readable checkpoint"),
                                  ("bc.py", str(tmp_path / "missing.pt"), "no such file")]:
        result = run_script(script, "--eval-only", "--checkpoint", path)
        assert result.returncode == 2
        assert result.stderr.strip().count("\n") == 0 and message in result.stderr
        assert "Traceback" not in result.stderr
    with pytest.raises(ValueError, match="not a horible-vrn"):
        torch.save({"weights": 1}, tmp_path / "other.pt")
        checkpoints.load_checkpoint(str(tmp_path / "other.pt"))
    # a checkpoint made under other physics is refused, and one that records none (world v2) too
    checkpoint = torch.load(f"{out}/checkpoint.pt", weights_only=True)
    assert checkpoint["physics"] == common.physics()
    torch.save({**checkpoint, "physics": {**common.physics(), "DAMPING_XY": 1.5}},
               tmp_path / "world.pt")
    with pytest.raises(ValueError, match=re.escape("other physics: DAMPING_XY 1.5 (now 0.3)")):
        checkpoints.load_checkpoint(str(tmp_path / "world.pt"))
    torch.save({k: v for k, v in checkpoint.items() if k != "physics"}, tmp_path / "v2.pt")
    with pytest.raises(ValueError,
                       match=re.escape("other physics: REVERSE_THRUST 0.15 (now 0.08)")):
        checkpoints.load_checkpoint(str(tmp_path / "v2.pt"))


def test_refined_vrn_sees_how_far_the_goal_is():
    """The default VRN reads the prior relative to the agent's tile, plus v / GRID: a crop shifted
    by a constant only differs in that distance channel, so its refined values (Q on the scale of
    discounted returns) can depend on the distance while its features ignore the offset alone."""
    torch.manual_seed(0)
    vrn = networks.VRN(mask_walls=False)
    z = torch.randn(3, 6, common.CROP, common.CROP)
    shifted = z.clone()
    shifted[:, 1] -= 17.0
    assert not torch.allclose(vrn.scores(z), vrn.scores(shifted), atol=1e-3)
    c = common.CROP // 2
    inputs = []
    vrn.trunk[0].register_forward_hook(lambda module, args, out: inputs.append(args[0]))
    vrn(z), vrn(shifted)
    difference = (inputs[0] - inputs[1]).abs().amax(dim=(0, 2, 3))  # per input channel
    assert difference[2] == pytest.approx(17.0 / common.GRID, abs=1e-5)  # v / GRID
    assert torch.all(torch.cat([difference[:2], difference[3:]]) < 1e-5)
    assert inputs[0][0, 1, c, c] == 0.0  # the prior channel, relative to the centre
