"""train_collector.py: the HL return of a segment, HER and the n-step windows against hand-made
episodes and a brute-force walk, the LL reward, the double DQN target against a brute-force
computation (online_rl), SAC's squashed density, and a tiny run end to end (checkpoints that
load, collect, evaluate and resume); what reads a run: select_collectors.py and the premise
figures of benchmarks/collector_premise.py (its velocity tie-break HL on hand-made crops)."""

import contextlib
import io
import json
import os
import re
import sys

import numpy as np
import pytest
import torch

import checkpoints
import cli
import collect_data
import common
import dataset_io
import evaluation
import networks
import online_rl
import train_collector as tc
from conftest import ROOT, main_exit, run_main

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import collector_premise  # noqa: E402


def test_segment_returns_match_the_sum_of_discounted_step_rewards():
    gamma = 0.9
    for length in range(1, common.H + 1):
        for done in (False, True):
            rewards = [-1.0] * length
            if done:
                rewards[-1] = 0.0  # the step that reaches the goal
            expected = sum(gamma ** t * r for t, r in enumerate(rewards))
            got = tc.segment_returns(np.array([length]), np.array([done]), gamma)[0]
            assert got == pytest.approx(expected, rel=1e-6)


def test_her_relabel_future_goals_on_a_hand_made_episode():
    """Tiles (1,1) -> (1,2) -> (2,2) -> (1,2) -> (1,3): the agent comes back to (1,2). One-segment
    windows are done where the segment ends in the goal; two-segment windows stop there."""
    start_tiles = np.array([[1, 1], [1, 2], [2, 2], [1, 2]])
    end_tiles = np.array([[1, 2], [2, 2], [1, 2], [1, 3]])
    lengths = np.array([3, 2, 4, 5])
    segment, goals = tc.her_relabel(start_tiles, end_tiles, 200, np.random.default_rng(0))
    assert len(segment) == len(goals)
    _, _, dones = tc.n_step_windows(segment, goals, end_tiles, lengths, 1)
    relabelled = {}
    for i, goal, done in zip(segment, goals, dones):
        assert any((end_tiles[j] == goal).all() for j in range(i, 4))  # a future end tile
        assert not (start_tiles[i] == goal).all()  # never the tile it starts in
        relabelled.setdefault(int(i), set()).add((tuple(goal), bool(done)))
    assert relabelled == {
        0: {((1, 2), True), ((2, 2), False), ((1, 3), False)},
        1: {((2, 2), True), ((1, 3), False)},  # (1, 2) is its start tile: dropped
        2: {((1, 2), True), ((1, 3), False)},
        3: {((1, 3), True)},
    }
    last, steps, dones = tc.n_step_windows(np.array([0, 0, 1, 3]), np.array([[2, 2], [1, 3],
                                           [1, 3], [1, 3]]), end_tiles, lengths, 2)
    assert last.tolist() == [1, 1, 2, 3] and steps.tolist() == [5, 5, 6, 5]
    assert dones.tolist() == [True, False, False, True]
    empty = tc.her_relabel(start_tiles[:0], end_tiles[:0], 4, np.random.default_rng(0))
    assert all(len(a) == 0 for a in empty)


def test_ll_outcomes_on_hand_made_transitions():
    """Segment tile (3, 3), sub-goal (4, 3) (east; centre (4.5, 3.5)), every step from (3.3, 3.5),
    1.2 tiles from that centre. Four next states: still inside, 1.0 away; entered the sub-goal at
    2 tiles/s, 0.4 away; entered it at rest; left into the wrong tile (3, 4), sqrt(1.49) away."""
    states = np.tile([3.3, 3.5, 0, 0, 0, 0], (4, 1))
    next_states = np.array([[3.5, 3.5, 0, 0.5, 0, 0], [4.1, 3.5, 0, 2.0, 0, 0],
                            [4.1, 3.5, 0, 0, 0, 0], [3.5, 4.2, 0, 0, 3.0, 0]])
    segment_tiles = np.tile([3, 3], (4, 1))
    subgoals = segment_tiles + common.DIRECTIONS[1]
    rewards, ends, hits = tc.ll_outcomes(states, next_states, segment_tiles, subgoals, 4.0, 0.0)
    np.testing.assert_allclose(rewards, [0, np.exp(-0.25), 1, 0], rtol=1e-6)
    assert ends.tolist() == [False, True, True, True] and hits.tolist() == [False, True, True, False]
    plain, _, _ = tc.ll_outcomes(states, next_states, segment_tiles, subgoals, 0.0, 0.0)
    assert plain.tolist() == [0, 1, 1, 0]
    shaped, _, _ = tc.ll_outcomes(states, next_states, segment_tiles, subgoals, 0.0, 0.5)
    np.testing.assert_allclose(shaped, [0.1, 1.4, 1.4, 0.5 * (1.2 - np.sqrt(1.49))], atol=1e-6)


def test_n_step_windows_match_a_brute_force_walk(rng):
    """Random episodes: each window walks up to n segments and stops at the first ending in its
    goal (done) or at the episode's last segment; its length is the sum of its segments'."""
    for _ in range(100):
        n_segments, n = int(rng.integers(1, 8)), int(rng.integers(1, 5))
        end_tiles = rng.integers(0, 3, size=(n_segments, 2))
        lengths = rng.integers(1, common.H + 1, size=n_segments)
        first = rng.integers(0, n_segments, size=10)
        goals = rng.integers(0, 3, size=(10, 2))
        last, steps, done = tc.n_step_windows(first, goals, end_tiles, lengths, n)
        for r in range(10):
            for j in range(first[r], min(first[r] + n, n_segments)):
                if (end_tiles[j] == goals[r]).all():
                    break
            hit = bool((end_tiles[j] == goals[r]).all())
            assert (last[r], done[r], steps[r]) == (j, hit, lengths[first[r]:j + 1].sum())


def test_velocity_tie_break_hl_on_hand_made_crops():
    """North and east tie for the best prior value: moving east it takes north (the staircase),
    moving north it takes east; a unique best neighbour is taken whatever the velocity."""
    c = common.CROP // 2
    z = np.zeros((3, 6, common.CROP, common.CROP), dtype=np.float32)
    z[:, 1] = -20.0
    z[:, 1, c, c] = -10.0
    for k in range(3):
        for option in (0, 1) if k < 2 else (2,):
            di, dj = common.DIRECTIONS[option]
            z[k, 1, c + di, c + dj] = -9.0
    z[0, 3], z[1, 4], z[2, 3] = 2.0, 2.0, 2.0  # xdot east; ydot north; xdot east
    assert collector_premise.velocity_tie_break_hl(z).tolist() == [0, 1, 2]


def test_double_dqn_target_matches_brute_force(rng):
    b = 32
    q_online, q_target = (torch.as_tensor(rng.normal(size=(b, 4)), dtype=torch.float32)
                          for _ in range(2))
    rewards = torch.as_tensor(rng.uniform(-10, 0, size=b), dtype=torch.float32)
    discounts = torch.as_tensor(0.99 ** rng.integers(1, 11, size=b), dtype=torch.float32)
    dones = torch.as_tensor(rng.random(b) < 0.3, dtype=torch.float32)
    got = online_rl.double_dqn_target(q_online, q_target, rewards, discounts, dones)
    for k in range(b):
        best = max(range(4), key=lambda o: q_online[k, o].item())  # online network picks
        value = 0.0 if dones[k] else discounts[k].item() * q_target[k, best].item()  # target values
        assert got[k].item() == pytest.approx(rewards[k].item() + value, abs=1e-5)
    assert not torch.allclose(got, rewards + (1 - dones) * discounts * q_target.max(1).values)


def test_squashed_gaussian_density_matches_torch_distributions():
    net = networks.SquashedGaussianMLP()
    features = torch.randn(64, common.FEATURE_DIM)
    torch.manual_seed(0)
    actions, log_prob = net.sample(features)
    mean, log_std = net(features)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), torch.distributions.TanhTransform())
    expected = dist.log_prob(actions.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
    assert (actions.abs() < 1).all()
    assert torch.allclose(log_prob, expected, atol=1e-2)
    assert torch.allclose(net.action(features), torch.tanh(mean))


def test_untrained_default_vrn_does_not_follow_the_prior():
    """z^I with a clear best prior neighbour and no walls: the untrained residual VRN always picks
    it, the default (refined-value) VRN only as often as chance allows."""
    z = torch.randn(400, 6, common.CROP, common.CROP)
    z[:, 0] = 0.0
    c = common.CROP // 2
    best = torch.randint(4, (400,))
    z[:, 1] = -20.0
    for k in range(400):
        di, dj = common.DIRECTIONS[best[k]]
        z[k, 1, c, c] = -10.0
        z[k, 1, c + di, c + dj] = -9.0
    torch.manual_seed(0)
    residual, plain = networks.VRN(residual=True), networks.VRN()
    assert not plain.residual and plain.mask_walls
    assert (residual.scores(z).argmax(1) == best).float().mean() > 0.95
    assert (plain.scores(z).argmax(1) == best).float().mean() < 0.6


def test_masking_vrn_never_scores_a_wall_neighbour():
    """mask_walls: wall tiles of z^I get WALL_SCORE, free tiles keep the unmasked values, and the
    flag survives a checkpoint's rebuild."""
    torch.manual_seed(0)
    z = torch.randn(300, 6, common.CROP, common.CROP)
    z[:, 0] = (torch.rand(300, common.CROP, common.CROP) < 0.5).float()
    c = common.CROP // 2
    z[:, 0, c, c + 1] = 0.0  # the east neighbour is always free
    plain = networks.VRN(residual=False, mask_walls=False)
    masked = networks.build_network(networks.VRN(residual=False, mask_walls=True).entry())
    masked.load_state_dict(plain.state_dict())
    walls = networks.readout(z[:, 0]) > 0.5
    with torch.no_grad():
        got, unmasked = masked.scores(z), plain.scores(z)
    assert masked.mask_walls and walls.any()
    assert (got[walls] == networks.WALL_SCORE).all()
    assert torch.equal(got[~walls], unmasked[~walls])
    assert not walls.gather(1, got.argmax(1, keepdim=True)).any()


def test_collector_explores_only_free_neighbours():
    """While the HL acts at random (epsilon 1), every option points to a free tile, and all four
    directions occur where they are free."""
    collector = tc.Collector(cli.parse(tc.Args, ["--num-envs", "16"]), torch.device("cpu"))
    collector.start_episodes()
    rows = np.arange(16)
    tiles = common.tiles_of(collector.states[:, :2])
    options = np.stack([collector.choose_options(rows) for _ in range(50)])
    subgoals = tiles[None] + common.DIRECTIONS[options]
    layouts = common.layouts()[collector.layout_ids]
    assert not layouts[rows[None], subgoals[..., 0], subgoals[..., 1]].any()
    free = ~layouts[rows[:, None], tiles[:, None, 0] + common.DIRECTIONS[:, 0],
                    tiles[:, None, 1] + common.DIRECTIONS[:, 1]]
    chosen = (options[..., None] == np.arange(4)).any(axis=0)
    assert np.array_equal(chosen, free)


def test_averaged_entry_means_the_hl_weights_and_keeps_the_last_ll():
    torch.manual_seed(0)
    hls = [networks.VRN(), networks.VRN()]
    lls = [networks.SquashedGaussianMLP(), networks.SquashedGaussianMLP()]
    entries = [checkpoints.hierarchical_entry(hl, ll) for hl, ll in zip(hls, lls)]
    averaged = tc.averaged_entry(entries)
    for name, weight in averaged["hl"]["state_dict"].items():
        expected = (hls[0].state_dict()[name] + hls[1].state_dict()[name]) / 2
        assert torch.allclose(weight, expected)
    assert averaged["ll"] is entries[1]["ll"]
    checkpoints.policy_from_entry(averaged)  # it builds into a policy


def test_checkpoints_come_every_rise_step_in_the_hls_first_stretch_then_regularly():
    args = cli.parse(tc.Args, ["--checkpoint-every", "50", "--hl-learning-starts", "100",
                               "--rise-checkpoint-every", "10"])
    steps, schedule = 0, []
    while steps < 250:
        steps = tc.next_checkpoint_step(steps, args)
        schedule.append(steps)
    assert schedule == [50, 100, 110, 120, 130, 140, 150, 200, 250]
    args.hl_learning_starts = 120  # not on the regular grid: the rise runs to the next one
    assert [tc.next_checkpoint_step(s, args) for s in (99, 100, 120, 125, 130, 140, 150)] == \
        [100, 130, 130, 130, 140, 150, 200]
    args.rise_checkpoint_every = 0
    assert [tc.next_checkpoint_step(s, args) for s in (0, 99, 100, 130)] == [50, 100, 150, 150]


TINY = ["--total-steps", "1200", "--checkpoint-every", "600", "--num-envs", "4",
        "--eval-episodes", "1", "--ll-learning-starts", "200", "--hl-learning-starts", "400",
        "--hl-batch-size", "8", "--ll-batch-size", "16", "--hl-update-every", "1",
        "--final-eval-episodes", "1"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("collector") / "run"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(printed):
        run_main("train_collector.py", *TINY, "--out", out)
    return out, printed.getvalue()


# The tiny run's figures with the code before the split of common.py and the removal of the
# options that were not adopted (issue 26): (sum, sum of absolute values) of the HL and LL weights
# (float64), setting-1 success of each checkpoint and of the final one. Recorded with torch
# 2.13.0+cpu and mujoco 4.1.0 (one torch thread, as the tests run); other versions skip the test.
TINY_FIGURES_VERSIONS = {"torch": "2.13.0+cpu", "mujoco": "4.1.0"}
# per torch.backends.cpu.get_cpu_capability() of the recording machine (its kernels round
# differently)
TINY_FIGURES = {
    "AVX512": {
        "checkpoint_0001200.pt": {"hl": [42.89881441636476, 711.8416185364629],
                                  "ll": [-9.760418076989481, 1031.1257496906683]},
        "checkpoint_final.pt": {"hl": [35.72803107825666, 694.5611408773825],
                                "ll": [-9.760418076989481, 1031.1257496906683]},
        "success": [0.0, 0.0, 0.0],
        "ll_subgoal_hits": [0.2608695652173913, 0.5],
    },
    "AVX2": {
        "checkpoint_0001200.pt": {"hl": [42.89882633963407, 711.8416411191265],
                                  "ll": [-9.739840072585139, 1031.1268308085728]},
        "checkpoint_final.pt": {"hl": [35.72803685102872, 694.5611504885569],
                                "ll": [-9.739840072585139, 1031.1268308085728]},
        "success": [0.0, 0.0, 0.0],
        "ll_subgoal_hits": [0.2608695652173913, 0.5],
    },
}


def test_tiny_run_gives_the_figures_of_the_code_before_the_split(tiny_run):
    """The same seed gives the same numbers as before the refactor: the weight sums to a relative
    1e-6 (float rounding of another machine), the success rates to one episode of 12."""
    import mujoco
    versions = {"torch": torch.__version__, "mujoco": mujoco.__version__}
    if versions != TINY_FIGURES_VERSIONS:
        pytest.skip(f"recorded under {TINY_FIGURES_VERSIONS}, this is {versions}")
    capability = torch.backends.cpu.get_cpu_capability()
    if capability not in TINY_FIGURES:
        pytest.skip(f"recorded on CPUs with {sorted(TINY_FIGURES)}, this one has {capability}")
    figures = TINY_FIGURES[capability]
    out, _ = tiny_run
    for name in ("checkpoint_0001200.pt", "checkpoint_final.pt"):
        policy = checkpoints.load_checkpoint(str(out / name))["policy"]
        for level in ("hl", "ll"):
            flat = torch.cat([v.flatten().double() for v in policy[level]["state_dict"].values()])
            got = [float(flat.sum()), float(flat.abs().sum())]
            assert got == pytest.approx(figures[name][level], rel=1e-6), (name, level)
    with open(out / "collector.json") as f:
        record = json.load(f)
    success = [h["success_setting_1"] for h in record["checkpoints"]]
    assert success + [record["final"]["success_setting_1"]] == \
        pytest.approx(figures["success"], abs=1 / 12 + 1e-9)
    assert [h["ll_subgoal_hits"] for h in record["checkpoints"]] == \
        pytest.approx(figures["ll_subgoal_hits"], rel=1e-6)


def test_tiny_run_writes_checkpoints_that_load_and_collect(tiny_run, tmp_path):
    out, printed = tiny_run
    assert "env steps/s" in printed
    with open(out / "collector.json") as f:
        record = json.load(f)
    history = record["checkpoints"]
    assert record["physics"] == common.physics()  # the world the run was made in
    assert [h["env_steps"] for h in history] == [600, 1200]
    assert all(0.0 <= h["success_setting_1"] <= 1.0 for h in history)
    assert os.path.getsize(out / "learning_curve.png") > 0
    checkpoint = checkpoints.load_checkpoint(str(out / history[-1]["checkpoint"]))
    assert checkpoint["algorithm"] == "collector" and checkpoint["env_steps"] == 1200
    policy = checkpoints.load_policy(str(out / history[-1]["checkpoint"]))
    assert isinstance(policy, evaluation.HierarchicalPolicy)
    final = record["final"]
    assert final["averaged"] == [h["checkpoint"] for h in history] and final["episodes"] == 12
    averaged = checkpoints.load_checkpoint(str(out / "checkpoint_final.pt"))["policy"]
    ends = [checkpoints.load_checkpoint(str(out / h["checkpoint"]))["policy"] for h in history]
    for name, weight in averaged["hl"]["state_dict"].items():
        assert torch.allclose(weight, (ends[0]["hl"]["state_dict"][name]
                                       + ends[1]["hl"]["state_dict"][name]) / 2)
    assert all(torch.equal(w, ends[1]["ll"]["state_dict"][k])
               for k, w in averaged["ll"]["state_dict"].items())
    data_path = tmp_path / "from_collector.npz"
    run_main("collect_data.py", "--collector", out / history[-1]["checkpoint"],
             "--rollouts-per-pair", "1", "--out", data_path, "--eval-episodes", "0",
             "--pairs-per-layout", "1")
    data = dataset_io.load_dataset(str(data_path))
    meta = data["meta"]
    assert meta["collector_sha256"] and 0 <= meta["label_agreement"] <= 1
    assert 0 <= meta["differs_from_prior"] <= 1 and 0 <= meta["success_rate"] <= 1
    assert np.array_equal(data["layout_ids"], np.arange(common.NUM_DATA_LAYOUTS))
    assert meta["collector"].endswith(history[-1]["checkpoint"])


def test_select_copies_the_final_and_the_nearest_to_mediocre(tiny_run, tmp_path):
    out, _ = tiny_run
    with open(out / "collector.json") as f:
        history = json.load(f)["checkpoints"]
    run_main("select_collectors.py", "--run", out, "--collectors-dir", tmp_path,
             "--eval-episodes", "1", "--mediocre-success", history[0]["success_setting_1"])
    with open(tmp_path / "collectors.json") as f:
        summary = json.load(f)
    assert summary["run"] == str(out) and summary["optimal"]["source"] == "checkpoint_final.pt"
    first, last = history
    tie = first["success_setting_1"] == last["success_setting_1"]
    assert summary["mediocre"]["source"] == (last if tie else first)["checkpoint"]  # ties: later
    assert set(summary["optimal"]["success"]) == {"setting_1", "setting_2", "setting_3"}
    for quality in ("optimal", "mediocre"):
        assert isinstance(checkpoints.load_policy(str(tmp_path / f"{quality}.pt")),
                          evaluation.HierarchicalPolicy)


def test_collector_premise_prints_the_hl_figures(tiny_run, capsys):
    out, _ = tiny_run
    capsys.readouterr()
    collector_premise.main(cli.parse(collector_premise.Args, [
        "--checkpoint", str(out / "checkpoint_0001200.pt"), "--eval-episodes", "1"]))
    names = ["its own HL", "prior-following HL", "velocity tie-break HL", "untrained VRN",
             "untrained residual VRN"]
    figures = re.findall(rf"({'|'.join(names)}) ([0-9.]+)", capsys.readouterr().out)
    assert [name for name, _ in figures] == names
    assert all(0 <= float(rate) <= 1 for _, rate in figures)


def test_tiny_run_resumes_and_refuses_to_overwrite(tiny_run, tmp_path, capsys):
    out, _ = tiny_run
    code, stderr = main_exit(capsys, "train_collector.py", *TINY, "--out", out)
    assert code == 2 and "--resume" in stderr
    resumed_out = tmp_path / "resumed"
    import shutil
    shutil.copytree(out, resumed_out)
    args = [a if a != "1200" else "1800" for a in TINY]
    run_main("train_collector.py", *args, "--out", resumed_out, "--resume")
    with open(resumed_out / "collector.json") as f:
        history = json.load(f)["checkpoints"]
    assert [h["env_steps"] for h in history] == [600, 1200, 1800]
    assert history[-1]["wall_time_s"] >= history[1]["wall_time_s"]
    with open(resumed_out / "collector.json") as f:
        assert json.load(f)["final"]["averaged"] == [h["checkpoint"] for h in history]


def test_committed_collectors_load_and_match_their_record():
    """collectors/: the two checkpoints that collect_data.py uses by default, with the sha256 and
    the source run recorded by select_collectors.py."""
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "collectors")
    with open(os.path.join(root, "collectors.json")) as f:
        record = json.load(f)
    for quality in ("optimal", "mediocre"):
        path = os.path.join(root, f"{quality}.pt")
        assert collect_data.collector_path(collect_data.Args(quality=quality)) == path
        assert checkpoints.sha256(path) == record[quality]["sha256"]
        checkpoint = checkpoints.load_checkpoint(path)
        assert checkpoint["algorithm"] == "collector"
        assert checkpoint["env_steps"] == record[quality]["env_steps"]
        hl_spec = checkpoint["policy"]["hl"]["spec"]
        assert hl_spec["type"] == "VRN" and not hl_spec["residual"] and hl_spec["mask_walls"]
        assert isinstance(checkpoints.load_policy(path), evaluation.HierarchicalPolicy)
    assert record["mediocre"]["env_steps"] < record["optimal"]["env_steps"]
