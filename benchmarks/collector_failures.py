"""Where a collector checkpoint fails on setting 1, and what averaging its last checkpoints gives.

It runs the checkpoint's setting-1 evaluation of `train_collector.py` (the same episodes and reset
seeds as `benchmarks/collector_premise.py` for each `--seeds` value) and sorts every failed episode into one kind:

- `loop`: the last 200 steps stay in at most 2 tiles (the HL sends the agent back and forth);
- `late`: the nearest approach to the goal (Manhattan, in tiles) comes after step 450, so the
  agent was still closing in when the time limit struck;
- `wander`: anything else (it moves, but not towards the goal); `next to goal` counts those that
  had been on a neighbour of the goal tile.

With several `--checkpoints` their HL weights are averaged (`train_collector.averaged_entry`, as
for a run's checkpoint_final.pt) and the last one's LL acts under them.

    python benchmarks/collector_failures.py --checkpoints collectors/optimal.pt
    python benchmarks/collector_failures.py \
        --checkpoints runs/collector-s0/checkpoint_1{00,05,10,15,20}0000.pt
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import checkpoints  # noqa: E402
import cli  # noqa: E402
import common  # noqa: E402
import evaluation  # noqa: E402
from train_collector import averaged_entry  # noqa: E402

LOOP_WINDOW, LOOP_TILES, LATE_STEP = 200, 2, 450
KINDS = ("loop", "late", "wander")


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"eval_episodes": cli.AT_LEAST_1}
    checkpoints: tuple[str, ...]
    """one hierarchical checkpoint, or several whose HL weights are averaged (LL of the last)"""
    eval_episodes: int = 25
    """setting-1 episodes per layout (12 layouts) for each seed"""
    seeds: tuple[int, ...] = (0, 1)
    """evaluation seeds as `train_collector.py --seed` takes them (0: the run's own evaluation)"""


def failure_kind(tiles: np.ndarray, distance: np.ndarray) -> str:
    """`loop`, `late` or `wander` for the tile sequence (T, 2) of a failed episode and its
    Manhattan distance (T,) to the goal tile."""
    last = {tuple(tile) for tile in tiles[-LOOP_WINDOW:]}
    if len(last) <= LOOP_TILES:
        return "loop"
    return "late" if distance.argmin() >= LATE_STEP else "wander"


def failures(policy: evaluation.Policy, per_layout: int, seed: int) -> dict:
    """Success rate and failure counts of one setting-1 evaluation."""
    episodes = evaluation.evaluation_episodes(1, per_layout, seed)
    result = evaluation.rollout(policy, episodes, seed, record=True)
    counts = dict.fromkeys(KINDS, 0) | {"next to goal": 0}
    for k in np.flatnonzero(~result.successes):
        tiles = common.tiles_of(result.transitions["observations"][k][:, :2])
        distance = np.abs(tiles - np.asarray(episodes[k][2])).sum(axis=1)
        kind = failure_kind(tiles, distance)
        counts[kind] += 1
        if kind == "wander" and (distance == 1).any():
            counts["next to goal"] += 1
    return {"episodes": len(episodes), "success_rate": result.success_rate, **counts}


def main(args: Args) -> None:
    entries = [checkpoints.load_checkpoint_or_exit(path)["policy"] for path in args.checkpoints]
    if any(entry["kind"] != "hierarchical" for entry in entries):
        cli.exit_with_error("--checkpoints: every checkpoint must be hierarchical")
    policy = checkpoints.policy_from_entry(averaged_entry(entries) if len(entries) > 1
                                           else entries[0])
    rows = {seed: failures(policy, args.eval_episodes, evaluation.eval_seed(seed))
            for seed in args.seeds}
    pooled = {key: sum(row[key] for row in rows.values()) for key in rows[args.seeds[0]]}
    rows["all"] = pooled | {"success_rate": float(np.mean([row["success_rate"]
                                                           for row in rows.values()]))}
    name = args.checkpoints[0] + (f" .. {args.checkpoints[-1]} (HL averaged over "
                                  f"{len(entries)})" if len(entries) > 1 else "")
    print(f"{name}, setting 1:")
    for seed, row in rows.items():
        label = "all seeds" if seed == "all" else f"seed {seed}"
        print(f"  {label}: success {row['success_rate']:.3f} of {row['episodes']} episodes; "
              "failures " + ", ".join(f"{kind} {row[kind]}" for kind in (*KINDS, "next to goal")))


if __name__ == "__main__":
    main(cli.parse(Args))
