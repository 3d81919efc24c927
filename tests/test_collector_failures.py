"""benchmarks/collector_failures.py: the failure kinds on hand-made tile paths, and every failure
counted once (the HL weight average is tested with train_collector.averaged_entry)."""

import os
import sys

import numpy as np
import torch

import checkpoints
import networks
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import collector_failures  # noqa: E402


def _path(*legs):
    """Tiles (T, 2) that stay on each (tile, steps) leg for `steps` steps."""
    return np.concatenate([np.tile(tile, (steps, 1)) for tile, steps in legs])


def _kind(tiles, goal):
    return collector_failures.failure_kind(tiles, np.abs(tiles - np.asarray(goal)).sum(axis=1))


def test_failure_kinds_on_hand_made_paths():
    goal = (10, 10)
    loop = _path(((5, 5), 100), ((5, 6), 150), ((5, 5), 150), ((5, 6), 100))
    assert _kind(loop, goal) == "loop"
    late = _path(*(((k, 3), 25) for k in range(3, 23)))  # 20 tiles, nearest to the goal at the end
    assert _kind(late[:470], (22, 3)) == "late"
    wander = _path(*(((9, 10), 50),), *(((k, 1), 30) for k in range(1, 16)))  # next to goal, leaves
    assert _kind(wander, goal) == "wander"


def test_main_counts_every_failure_once(tmp_path, capsys):
    torch.manual_seed(0)
    path = str(tmp_path / "checkpoint.pt")
    args = collector_failures.Args(checkpoints=(path,), eval_episodes=1, seeds=(0,))
    checkpoints.save_checkpoint(path, "collector", args, checkpoints.hierarchical_entry(
        networks.VRN(), networks.SquashedGaussianMLP()))
    collector_failures.main(args)
    line = capsys.readouterr().out.splitlines()[1]
    success = float(line.split("success ")[1].split()[0])
    counts = [int(line.split(f"{kind} ")[1].split(",")[0]) for kind in collector_failures.KINDS]
    assert sum(counts) == round(12 * (1 - success)) and success < 1  # an untrained HL fails
