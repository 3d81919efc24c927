"""The hierarchical learners: Eq. (4), the HL pre-processing, BCQ's rule and target, the four
scripts (hhim, stage 1, stage 2, hbcq) end to end, and the Fig. 3 plot."""

import json
import os

import numpy as np
import pytest
import torch

import checkpoints
import collect_data
import common
import dataset_io
import evaluation
import harness
import hhim
import horible_stage1
import networks
import plot_options
from conftest import main_exit, run_main

TINY = ["--iterations", "20", "--eval-every", "20", "--eval-episodes", "1", "--eval-layouts", "1",
        "--batch-size", "16"]


# ----------------------------------------------------------------------------------------------
# Eq. (4)
# ----------------------------------------------------------------------------------------------


def _brute_force_posterior(log_omega, log_pi, mask):
    """Product of the probabilities over the real steps, then normalise, in float64."""
    omega = np.exp(log_omega.astype(np.float64))
    steps = np.where(mask[:, None, :], np.exp(log_pi.astype(np.float64)), 1.0)
    joint = omega * steps.prod(axis=-1)
    return joint / joint.sum(axis=1, keepdims=True)


def test_option_posterior_matches_brute_force(rng):
    b, length = 64, common.H
    log_omega = np.log(rng.dirichlet(np.ones(common.NUM_OPTIONS), size=b)).astype(np.float32)
    log_pi = rng.uniform(-3.0, 1.5, size=(b, common.NUM_OPTIONS, length)).astype(np.float32)
    mask = np.arange(length)[None] < rng.integers(0, length + 1, size=b)[:, None]
    log_likelihood = np.where(mask[:, None], log_pi, 0.0).sum(-1)
    posterior = common.option_posterior(*map(torch.as_tensor, (log_omega, log_likelihood)))
    assert posterior.shape == (b, common.NUM_OPTIONS)
    np.testing.assert_allclose(posterior.numpy(), _brute_force_posterior(log_omega, log_pi, mask),
                               rtol=1e-4, atol=1e-6)


def test_option_posterior_extreme_log_likelihoods_and_empty_rows():
    log_omega = torch.log(torch.tensor([[0.1, 0.2, 0.3, 0.4]] * 3))
    log_likelihood = torch.full((3, common.NUM_OPTIONS), -1e5)  # 10 steps of -1e4
    log_likelihood[0, 2] += 5.0  # row 0: option 2 is e^5 times likelier over its 10 steps
    log_likelihood[2] = 0.0  # row 2: a segment without steps sums to 0
    posterior = common.option_posterior(log_omega, log_likelihood)
    assert torch.isfinite(posterior).all()
    assert torch.allclose(posterior.sum(-1), torch.ones(3))
    expected = np.array([0.1, 0.2, 0.3 * np.exp(5.0), 0.4])
    np.testing.assert_allclose(posterior[0].numpy(), expected / expected.sum(), rtol=1e-5)
    assert torch.allclose(posterior[1], log_omega[1].exp())  # equal likelihoods: the prior
    assert torch.allclose(posterior[2], log_omega[2].exp())  # no steps: exp(log_omega)


# ----------------------------------------------------------------------------------------------
# HL pre-processing (Sect. 4.2, Eq. 5-6)
# ----------------------------------------------------------------------------------------------

GAMMA = 0.9


def _states(tiles) -> np.ndarray:
    """States at rest inside the given tiles, each a little further along than the last."""
    offsets = 0.2 + 0.05 * np.arange(len(tiles))[:, None]
    states = np.zeros((len(tiles), 6), dtype=np.float32)
    states[:, :2] = np.asarray(tiles) + offsets
    return states


def _hand_made_dataset() -> dict:
    """Empty maze. Episode 0 (goal (5, 3)): 3 steps in (3, 3), 2 in (4, 3), then it enters the
    goal. Episode 1 (goal (1, 6)): 12 steps in (3, 5), 2 in (3, 6), then the time limit."""
    tiles0 = [(3, 3)] * 3 + [(4, 3)] * 2 + [(5, 3)]
    tiles1 = [(3, 5)] * 12 + [(3, 6)] * 3
    chains = [_states(tiles0), _states(tiles1)]
    n0, n1 = len(tiles0) - 1, len(tiles1) - 1
    terminals = np.zeros(n0 + n1, dtype=bool)
    terminals[n0 - 1] = True
    timeouts = np.zeros(n0 + n1, dtype=bool)
    timeouts[-1] = True
    empty = np.ones((common.GRID, common.GRID), dtype=bool)
    empty[1:-1, 1:-1] = False
    return {
        "observations": np.concatenate([c[:-1] for c in chains]),
        "next_observations": np.concatenate([c[1:] for c in chains]),
        "actions": np.random.default_rng(0).uniform(-1, 1, (n0 + n1, 2)).astype(np.float32),
        "rewards": np.where(terminals, 0.0, -1.0).astype(np.float32),
        "terminals": terminals, "timeouts": timeouts,
        "episode_ids": np.repeat([0, 1], [n0, n1]),
        "goals": np.repeat([[5, 3], [1, 6]], [n0, n1], axis=0),
        "layouts": np.stack([empty, empty]), "layout_ids": np.array([0, 0]),
        "expert_options": np.arange(n0 + n1) % common.NUM_OPTIONS,
    }


def test_hl_dataset_on_two_hand_made_episodes():
    data = _hand_made_dataset()
    segments = common.hl_dataset(data, GAMMA)
    starts = [0, 3, 5, 15, 17]  # tile change, episode end, H = 10 steps, tile change
    assert len(segments) == 5
    assert segments.starts.tolist() == starts
    assert segments.lengths.tolist() == [3, 2, 10, 2, 2]
    assert segments.episodes.tolist() == [0, 0, 1, 1, 1]
    assert segments.start_tiles.tolist() == [[3, 3], [4, 3], [3, 5], [3, 5], [3, 6]]
    g = GAMMA
    np.testing.assert_allclose(segments.rewards, [-(1 + g + g**2), -1.0,  # the goal step gives 0
                                                  -(1 - g**10) / (1 - g), -(1 + g), -(1 + g)],
                               rtol=1e-6)
    np.testing.assert_allclose(segments.discounts, [g**3, g**2, g**10, g**2, g**2], rtol=1e-6)
    assert segments.dones.tolist() == [0, 1, 0, 0, 0]  # the time limit bootstraps
    ends = [data["observations"][3], data["next_observations"][4], data["observations"][15],
            data["observations"][17], data["next_observations"][18]]
    np.testing.assert_array_equal(segments.end_states, np.stack(ends))
    assert common.tile_of(segments.end_states[1]) == (5, 3)  # the goal, not episode 1's start
    # East, East; no tile change in H steps: the next change (North); North; no change left in
    # the episode: the prior's best neighbour towards the goal (1, 6), West
    assert segments.labels.tolist() == [1, 1, 0, 0, 3]
    assert segments.expert_options.tolist() == [s % common.NUM_OPTIONS for s in starts]

    features, actions, rows = segments.ll_inputs(np.array([0, 1]))  # packed: 3 + 2 real steps
    assert features.shape == (5, common.NUM_OPTIONS, common.FEATURE_DIM)
    np.testing.assert_array_equal(actions, data["actions"][:5])
    assert rows.tolist() == [0, 0, 0, 1, 1]
    for option, (di, dj) in enumerate(common.DIRECTIONS):  # sub-goal = start tile + direction
        to_subgoal = np.array([3 + di + 0.5, 3 + dj + 0.5]) - data["observations"][:3, :2]
        np.testing.assert_allclose(features[:3, option, 7:9], to_subgoal, rtol=1e-6)
    labelled, _, _ = segments.ll_inputs(np.array([2, 0]), options=np.array([3, 1]))
    assert labelled.shape == (13, common.FEATURE_DIM)  # segment 2's 10 steps, then segment 0's 3
    to_west = np.array([3 - 1 + 0.5, 5 + 0.5]) - data["observations"][5:15, :2]
    np.testing.assert_allclose(labelled[:10, 7:9], to_west, rtol=1e-6)
    z_end = segments.z_end(np.array([1]))
    assert z_end.shape == (1, 6, common.CROP, common.CROP)
    assert z_end[0, 1].max() == 0.0  # at the goal no tile of the prior crop is higher


def _padded_log_likelihoods(ll, segments, data, index, options):
    """log pi(a_t | s_t, o) (B, K, H) the direct way: each segment padded to H steps (its last
    step repeated), features built from the dataset for each of the K `options` (B, K) and step,
    and the (B, H) mask of the real steps."""
    lengths = segments.lengths[index]
    steps = segments.starts[index][:, None] + np.minimum(np.arange(common.H), lengths[:, None] - 1)
    mask = np.arange(common.H)[None] < lengths[:, None]
    b, k, h = len(index), options.shape[1], common.H
    subgoals = segments.start_tiles[index][:, None] + common.DIRECTIONS[options]  # (B, K, 2)
    states = np.broadcast_to(data["observations"][steps][:, None], (b, k, h, 6)).reshape(-1, 6)
    targets = np.broadcast_to(subgoals[:, :, None], (b, k, h, 2)).reshape(-1, 2)
    episodes = np.broadcast_to(segments.episodes[index][:, None, None], (b, k, h)).reshape(-1)
    features = common.ll_features(states, targets, common.dataset_maps(data), episodes)
    log_pi = ll.log_prob(torch.as_tensor(data["actions"][steps])[:, None],
                         torch.as_tensor(features.reshape(b, k, h, -1)))
    return log_pi.double().numpy(), mask


def test_packed_losses_equal_the_padded_computation(tiny_dataset):
    """Stage 1's and HHIM's losses of a fixed batch, evaluated on the real steps only, equal a
    direct computation over segments padded to H with a mask (and Eq. 4 by brute force)."""
    data = dataset_io.load_dataset(tiny_dataset)
    segments = common.hl_dataset(data)
    torch.manual_seed(0)
    hl, ll = networks.VRN(), networks.GaussianMLP()
    index = np.random.default_rng(0).integers(len(segments), size=128)
    assert segments.lengths[index].min() < common.H  # the batch has padding to leave out
    with torch.no_grad():
        hl_loss, ll_loss, posterior = horible_stage1.em_losses(hl, ll, segments, index)
        hhim_hl_loss, hhim_ll_loss = hhim.hhim_losses(hl, ll, segments, index)
        z = torch.as_tensor(common.vrn_input(segments.start_states[index], segments.maps,
                                             segments.episodes[index]))
        log_omega = torch.log_softmax(hl.scores(z), -1).double().numpy()
        all_options = np.broadcast_to(np.arange(common.NUM_OPTIONS), (len(index), 4))
        log_pi, mask = _padded_log_likelihoods(ll, segments, data, index, all_options)
        labelled, _ = _padded_log_likelihoods(ll, segments, data, index,
                                              segments.labels[index][:, None])
    expected = _brute_force_posterior(log_omega, log_pi, mask)  # Eq. (4)
    segment_log_pi = np.where(mask[:, None], log_pi, 0.0).sum(-1)
    np.testing.assert_allclose(posterior.numpy(), expected, rtol=1e-5, atol=1e-7)
    assert hl_loss.item() == pytest.approx(-(expected * log_omega).sum(-1).mean(), rel=1e-5)
    assert ll_loss.item() == pytest.approx(-(expected * segment_log_pi).sum(-1).mean(), rel=1e-5)
    labels = segments.labels[index]
    assert hhim_hl_loss.item() == pytest.approx(
        -log_omega[np.arange(len(index)), labels].mean(), rel=1e-5)  # Eq. (15)
    assert hhim_ll_loss.item() == pytest.approx(
        -np.where(mask, labelled[:, 0], 0.0).sum(-1).mean(), rel=1e-5)  # Eq. (16)


# ----------------------------------------------------------------------------------------------
# BCQ (Eq. 11, 13-14)
# ----------------------------------------------------------------------------------------------


def test_bcq_mask_and_target_on_a_hand_made_q_table():
    imitation = torch.log(torch.tensor([[0.5, 0.2, 0.1, 0.2],  # ratios 1, .4, .2, .4
                                        [0.25, 0.25, 0.25, 0.25],
                                        [0.05, 0.05, 0.1, 0.8]]))  # ratios .0625, .0625, .125, 1
    allowed = networks.bcq_allowed(imitation, 0.3)
    assert allowed.tolist() == [[True, True, False, True], [True] * 4, [False, False, False, True]]
    online = torch.tensor([[1.0, 5.0, 9.0, 2.0], [1.0, 5.0, 9.0, 2.0], [7.0, 8.0, 9.0, -3.0]])
    assert networks.constrained_argmax(online, allowed).tolist() == [1, 2, 3]
    # allowed sets of 3, 4 and 1 options; the imitation argmaxes 0, 0 (a tie: the first), 3
    assert networks.bcq_constraint_shares(online, imitation, 0.3) == pytest.approx(
        {"allowed_1": 1 / 3, "allowed_2": 0.0, "allowed_3_or_more": 2 / 3,
         "overrules_imitation": 2 / 3})
    assert networks.bcq_constraint_shares(online, imitation, 0.0) == pytest.approx(  # no constraint
        {"allowed_1": 0.0, "allowed_2": 0.0, "allowed_3_or_more": 1.0, "overrules_imitation": 1.0})
    target = torch.tensor([[10.0, 20.0, 30.0, 40.0]] * 3)
    rewards = torch.tensor([-3.0, -2.0, -1.0])
    discounts = torch.tensor([0.9, 0.8, 0.7])
    y = networks.bcq_target(online, target, imitation, rewards, discounts, torch.zeros(3), 0.3)
    # o' from the online Q among the allowed options, valued by the target network
    assert torch.allclose(y, torch.tensor([-3 + 0.9 * 20, -2 + 0.8 * 30, -1 + 0.7 * 40]))
    y_done = networks.bcq_target(online, target, imitation, rewards, discounts,
                                 torch.tensor([1.0, 0.0, 1.0]), 0.3)
    assert torch.allclose(y_done, torch.tensor([-3.0, -2 + 0.8 * 30, -1.0]))  # no bootstrap


def test_a_chain_of_runs_keeps_one_vrn_form(runs, tiny_dataset, tmp_path, capsys):
    code, stderr = main_exit(capsys, "horible_stage1.py", "--dataset", tiny_dataset, *TINY,
                             "--vrn-residual", "--init", f"{runs['hhim']}/checkpoint.pt",
                             "--out", tmp_path / "x")
    assert code == 2 and "residual=False, this run has --vrn-residual True" in stderr
    stage1 = f"{runs['stage1_init']}/checkpoint.pt"  # HBCQ takes only its LL, unless it inits Q
    code, stderr = main_exit(capsys, "hbcq.py", "--dataset", tiny_dataset, *TINY, "--vrn-residual",
                             "--init-from-stage1", "--stage1", stage1, "--out", tmp_path / "y")
    assert code == 2 and "give every run of a chain the same" in stderr


def test_polyak_update():
    online, target = networks.VRN(), networks.VRN()
    before = [p.clone() for p in target.parameters()]
    networks.polyak_update(target, online, 0.25)
    for new, old, param in zip(target.parameters(), before, online.parameters()):
        assert torch.allclose(new, 0.25 * param + 0.75 * old)


# ----------------------------------------------------------------------------------------------
# The scripts end to end
# ----------------------------------------------------------------------------------------------


def _train(script, out, dataset, *extra) -> str:
    run_main(script, "--dataset", dataset, *TINY, "--out", out, *extra)
    assert os.path.isfile(out / "checkpoint.pt") and os.path.isfile(out / "results.json")
    return str(out)


@pytest.fixture(scope="session")
def runs(tiny_dataset, tmp_path_factory):
    """The chain of docs/algorithms.md: hhim -> stage 1 w init -> stage 2 and hbcq; stage 1
    w/o init."""
    root = tmp_path_factory.mktemp("runs")
    out = {"hhim": _train("hhim.py", root / "hhim", tiny_dataset)}
    out["stage1_init"] = _train("horible_stage1.py", root / "stage1_init", tiny_dataset,
                                "--init", f"{out['hhim']}/checkpoint.pt")
    out["stage1"] = _train("horible_stage1.py", root / "stage1", tiny_dataset)
    stage1 = f"{out['stage1_init']}/checkpoint.pt"
    out["horible_vrn"] = _train("horible_stage2.py", root / "stage2", tiny_dataset,
                                "--stage1", stage1)
    out["hbcq"] = _train("hbcq.py", root / "hbcq", tiny_dataset, "--stage1", stage1)
    return out


def _checkpoint(folder: str) -> dict:
    return checkpoints.load_checkpoint(f"{folder}/checkpoint.pt")


def _weights(entry: dict) -> torch.Tensor:
    return torch.cat([v.flatten().float() for v in entry["state_dict"].values()])


@pytest.mark.parametrize("algorithm", ["hhim", "stage1_init", "stage1", "horible_vrn", "hbcq"])
def test_checkpoint_and_results(runs, algorithm):
    checkpoint = _checkpoint(runs[algorithm])
    assert checkpoint["algorithm"] == algorithm and checkpoint["policy"]["kind"] == "hierarchical"
    assert (checkpoint["policy"]["imitation"] is None) == (algorithm in ("hhim", "stage1_init",
                                                                         "stage1"))
    assert isinstance(checkpoints.load_policy(f"{runs[algorithm]}/checkpoint.pt"),
                      evaluation.HierarchicalPolicy)
    with open(f"{runs[algorithm]}/results.json") as f:
        results = json.load(f)
    assert results["algorithm"] == algorithm and results["curve"][-1]["iteration"] == 20
    for protocol in evaluation.PROTOCOLS:
        assert set(results[protocol]["best"]) == set(results[protocol]["last"]) == \
            {"setting_1", "setting_2", "setting_3"}
    if algorithm in ("horible_vrn", "hbcq"):  # how far the constraint let Q overrule
        shares = results["bcq_constraint"]
        assert shares["threshold"] == networks.BCQ_THRESHOLD and shares["states"] > 0
        assert shares["allowed_1"] + shares["allowed_2"] + shares["allowed_3_or_more"] == (
            pytest.approx(1.0))
        assert 0.0 <= shares["overrules_imitation"] <= 1.0


def test_stage1_init_starts_from_hhim_and_reports_option_recovery(runs):
    hhim, stage1 = _checkpoint(runs["hhim"])["policy"], _checkpoint(runs["stage1_init"])["policy"]
    for level in ("hl", "ll"):  # 20 Adam steps of 3e-4 move every weight by a few 1e-3 at most
        change = (_weights(stage1[level]) - _weights(hhim[level])).abs()
        assert 0 < change.max() < 0.05, level
    for name in ("stage1", "stage1_init"):
        with open(f"{runs[name]}/results.json") as f:
            results = json.load(f)
        assert 0 <= results["option_accuracy"] <= results["option_accuracy_best_permutation"] <= 1
        assert sorted(results["best_permutation"]) == [0, 1, 2, 3]


def test_stage2_freezes_omega_and_trains_q_from_stage1(runs):
    stage1, stage2 = _checkpoint(runs["stage1_init"])["policy"], _checkpoint(runs["horible_vrn"])
    policy = stage2["policy"]
    assert torch.equal(_weights(policy["imitation"]), _weights(stage1["hl"]))  # omega, frozen
    assert torch.equal(_weights(policy["ll"]), _weights(stage1["ll"]))  # the stage-1 pi
    change = (_weights(policy["hl"]) - _weights(stage1["hl"])).abs()  # Q, from phi^D
    assert 0 < change.max() < 0.05
    assert policy["threshold"] == networks.BCQ_THRESHOLD


def test_hbcq_learns_its_own_imitation_model_and_keeps_the_stage1_ll(runs):
    stage1, policy = _checkpoint(runs["stage1_init"])["policy"], _checkpoint(runs["hbcq"])["policy"]
    assert torch.equal(_weights(policy["ll"]), _weights(stage1["ll"]))
    assert (_weights(policy["imitation"]) - _weights(stage1["hl"])).abs().max() > 0.05
    assert (_weights(policy["hl"]) - _weights(stage1["hl"])).abs().max() > 0.05  # Q from scratch


def test_hhim_learns_the_collectors_hl_actions_only_with_labels_collector(tiny_dataset, tmp_path,
                                                                         monkeypatch, capsys):
    """--labels collector, the ablation: the losses see the dataset's expert options as o-bar; a
    dataset without them is a one-line error."""
    seen = []

    def spy(hl, ll, segments, index):
        seen.append((segments.labels, segments.expert_options))
        return losses(hl, ll, segments, index)

    losses = hhim.hhim_losses
    monkeypatch.setattr(hhim, "hhim_losses", spy)
    for labels in ("heuristic", "collector"):
        run_main("hhim.py", "--dataset", tiny_dataset, *TINY, "--iterations", "1", "--labels",
                 labels, "--out", tmp_path / labels)
    (heuristic, expert), (collector, _) = seen
    assert np.array_equal(collector, expert) and not np.array_equal(heuristic, expert)
    data = dict(np.load(tiny_dataset))
    del data["expert_options"]
    np.savez(tmp_path / "no_options.npz", **data)
    capsys.readouterr()
    code, stderr = main_exit(capsys, "hhim.py", "--dataset", tmp_path / "no_options.npz",
                             "--labels", "collector", "--out", tmp_path / "x")
    assert code == 2 and stderr.count("\n") == 1 and "has no expert options" in stderr
    assert not (tmp_path / "x").exists()


def test_hbcq_takes_an_hhim_ll_only_when_it_learns_q_from_scratch(runs, tiny_dataset, tmp_path,
                                                                 capsys):
    hhim_checkpoint = f"{runs['hhim']}/checkpoint.pt"
    code, stderr = main_exit(capsys, "hbcq.py", "--dataset", tiny_dataset, *TINY,
                             "--init-from-stage1", "--stage1", hhim_checkpoint,
                             "--out", tmp_path / "x")
    assert code == 2 and "'hhim' checkpoint" in stderr
    # Q from scratch takes only the LL, so a residual Q over a checkpoint of the default VRN form
    _train("hbcq.py", tmp_path / "y", tiny_dataset, "--stage1", hhim_checkpoint, "--vrn-residual")
    policy = _checkpoint(str(tmp_path / "y"))["policy"]
    assert torch.equal(_weights(policy["ll"]), _weights(_checkpoint(runs["hhim"])["policy"]["ll"]))
    assert policy["hl"]["spec"]["residual"]
    assert not _checkpoint(runs["hhim"])["policy"]["hl"]["spec"]["residual"]


def test_reloaded_policy_acts(runs):
    """The checkpoint that no --eval-only test below reloads."""
    policy = checkpoints.load_policy(f"{runs['stage1']}/checkpoint.pt")
    result = evaluation.evaluate(policy, common.start_goal_pairs(1)[:2], seed=0)
    assert len(result["successes"]) == 2 and all(1 <= n <= common.T_MAX for n in result["lengths"])


@pytest.mark.parametrize("script,algorithm", [("horible_stage1.py", "stage1_init"),
                                              ("hbcq.py", "hbcq")])  # without, with imitation
def test_eval_only_reproduces_the_final_evaluation(runs, script, algorithm, capsys):
    """Reload and act: --eval-only gives the success rates of the training run's last evaluation
    under both protocols. With one evaluation, each protocol's best checkpoint is that policy."""
    path = f"{runs[algorithm]}/checkpoint.pt"
    capsys.readouterr()
    run_main(script, "--eval-only", "--checkpoint", path, "--eval-episodes", "1", "--eval-layouts",
             "1")
    rates = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["success_rate"]
    with open(f"{runs[algorithm]}/results.json") as f:
        results = json.load(f)
    assert rates == {protocol: results[protocol]["last"] for protocol in evaluation.PROTOCOLS}
    last = _checkpoint(runs[algorithm])["policy"]
    for protocol in evaluation.PROTOCOLS:
        best = checkpoints.load_checkpoint(f"{runs[algorithm]}/best_{protocol}.pt")
        assert best["iteration"] == results[protocol]["best_iteration"] == 20
        for level in ("hl", "ll"):
            assert torch.equal(_weights(best["policy"][level]), _weights(last[level]))


@pytest.fixture(scope="session")
def bc_checkpoint(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("bc") / "checkpoint.pt")
    checkpoints.save_checkpoint(path, "bc", harness.TrainArgs(),
                                checkpoints.flat_entry(networks.GaussianMLP()))
    return path


@pytest.mark.parametrize("command", [["horible_stage2.py", "--stage1"], ["hbcq.py", "--stage1"],
                                     ["horible_stage1.py", "--init"],
                                     ["plot_options.py", "--checkpoint"]])
def test_a_wrong_kind_of_checkpoint_exits_with_one_line(tiny_dataset, bc_checkpoint, command,
                                                        tmp_path, capsys):
    extra = [] if command[0] == "plot_options.py" else ["--dataset", tiny_dataset]
    code, stderr = main_exit(capsys, *command, bc_checkpoint, *extra, "--out", tmp_path / "x")
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "'bc' checkpoint" in lines[0]


# ----------------------------------------------------------------------------------------------
# Fig. 3
# ----------------------------------------------------------------------------------------------


def test_option_trajectories_follow_each_direction():
    """With the expert's LL controller, holding HL action o moves the agent along direction o."""
    paths = plot_options.option_trajectories(collect_data.controller, 30)
    assert paths.shape == (common.NUM_OPTIONS, 4, 31, 2)
    assert np.allclose(paths[:, :, 0], common.tile_center(plot_options.CENTRE))
    for option, direction in enumerate(common.DIRECTIONS):
        moved = paths[option, :, -1] - paths[option, :, 0]
        assert (moved @ direction > 1.5).all(), option  # past the first sub-goal: re-targeted
        assert (np.abs(moved @ direction[::-1]) < 0.5).all(), option


def test_plot_options_writes_a_png(runs, tmp_path):
    out = tmp_path / "fig3.png"
    run_main("plot_options.py", "--checkpoint", f"{runs['stage1_init']}/checkpoint.pt",
             "--out", out, "--steps", "10")
    import matplotlib.image
    image = matplotlib.image.imread(str(out))
    assert image.ndim == 3 and min(image.shape[:2]) > 300
