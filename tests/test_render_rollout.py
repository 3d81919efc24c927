"""render_rollout.py: the GIF of an evaluation episode, on untrained checkpoints (no training)."""

import numpy as np
import pytest
import torch
from PIL import Image, ImageSequence

import checkpoints
import common
import evaluation
import harness
import networks
import render_rollout
from conftest import main_exit, run_main

EVERY, PX = 25, 8
EPISODE = 1  # of setting 3 with --eval-episodes 1: 12 episodes


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
    """A hierarchical (hhim) and a flat (bc) checkpoint with untrained networks."""
    folder = tmp_path_factory.mktemp("render")
    torch.manual_seed(0)
    paths = {"hhim": str(folder / "hhim.pt"), "bc": str(folder / "bc.pt")}
    checkpoints.save_checkpoint(
        paths["hhim"], "hhim", harness.TrainArgs(),
        checkpoints.hierarchical_entry(networks.VRN(), networks.GaussianMLP()))
    checkpoints.save_checkpoint(paths["bc"], "bc", harness.TrainArgs(),
                                checkpoints.flat_entry(networks.GaussianMLP()))
    return paths


def test_gif_of_the_evaluation_episode(untrained, tmp_path, capsys):
    out = tmp_path / "rollout.gif"
    run_main("render_rollout.py", "--checkpoint", untrained["hhim"], "--checkpoint",
             untrained["bc"], "--eval-episodes", "1", "--episode", EPISODE, "--every", EVERY,
             "--tile-pixels", PX, "--out", out)
    printed = capsys.readouterr().out

    # the episode is the evaluation's: the batched rollout that evaluation.evaluate runs
    episodes, reset_seed = evaluation.setting_episodes(3, 1, evaluation.eval_seed(0))
    lengths, runs = {}, {}
    for name, path in untrained.items():
        result = evaluation.rollout(checkpoints.load_policy(path), episodes, reset_seed, record=True)
        runs[name] = run = render_rollout.play(checkpoints.load_policy(path), episodes, reset_seed,
                                               EPISODE)
        lengths[name] = int(result.lengths[EPISODE])
        assert run["length"] == lengths[name]
        assert run["success"] == result.successes[EPISODE]
        assert np.array_equal(run["states"][:-1], result.transitions["observations"][EPISODE])
        assert f"{name} ({path}): " in printed and f"in {lengths[name]} steps" in printed
    assert len(runs["hhim"]["subgoals"]) == lengths["hhim"] and runs["bc"]["subgoals"] is None
    assert f"wrote {out}" in printed

    gif = Image.open(out)
    size = common.GRID * PX
    assert gif.size == (2 * size + render_rollout.GAP, render_rollout.TITLE + size)
    last = max(lengths.values())
    times = np.array(sorted({*range(0, last + 1, EVERY), last}))
    assert gif.n_frames == len(times) > 1
    frames = np.stack([np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(gif)])
    subgoal = (frames == render_rollout.SUBGOAL).all(axis=-1)
    running = times < lengths["hhim"]
    assert (subgoal[:, :, :size].any(axis=(1, 2)) == running).all()  # the HL panel, while it runs
    assert not subgoal[:, :, size:].any()  # the flat panel has no sub-goal
    trail = (frames == render_rollout.TRAIL).all(axis=-1)
    assert trail[-1, :, :size].any() and trail[-1, :, size:].any()


@pytest.mark.parametrize("problem", ["missing", "not a checkpoint"])
def test_bad_checkpoint_is_one_line(problem, untrained, tmp_path, capsys):
    path = tmp_path / "x.pt"
    if problem == "not a checkpoint":
        path.write_text("hello")
    code, stderr = main_exit(capsys, "render_rollout.py", "--checkpoint", untrained["hhim"],
                             "--checkpoint", path, "--out", tmp_path / "r.gif")
    assert code == 2 and stderr.count("\n") == 1 and stderr.startswith(f"error: {path}")
    assert not (tmp_path / "r.gif").exists()
