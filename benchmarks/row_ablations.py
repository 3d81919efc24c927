"""Evaluation-time ablations that test the stated causes of Table 1 rows far from the paper.

The causes and the readings: docs/results.md.

Each test evaluates a trained checkpoint twice on the same setting-1 episodes (Table 1's episodes
for the run's seed: the same start and goal tiles, the same reset seeds): once as Table 1 does (the
run's last evaluation), once with one thing taken away. The two success rates are paired, so
their difference is the effect of what was taken away.

- `empty-maze`: the same start and goal tiles with the inner walls removed (the outer ring stays).
  What remains is the continuous control of reaching a tile some 10-30 tiles away under momentum.
  A flat policy that fails there fails at control, not at finding its way through the maze.
- `map-only-hl`: a hierarchical checkpoint whose HL sees, of z^I, only the layout and prior crops;
  the four broadcast channels (theta, xdot, ydot, thetadot) are zeroed. Options that mean a compass
  direction (Fig. 3a) need only the map to be chosen; options that mean a direction relative to
  the agent's heading (Fig. 3b) do not, so their success falls.

    python benchmarks/row_ablations.py --test empty-maze --checkpoints results/runs/bc-optimal-s0/checkpoint.pt
    python benchmarks/row_ablations.py --test map-only-hl --checkpoints results/runs/stage1-optimal-s0/checkpoint.pt
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import checkpoints  # noqa: E402
import cli  # noqa: E402
import common  # noqa: E402
import evaluation  # noqa: E402


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"eval_episodes": cli.AT_LEAST_1, "seed": cli.NON_NEGATIVE}
    test: Literal["empty-maze", "map-only-hl"]
    """which ablation (see the module docstring)"""
    checkpoints: tuple[str, ...]
    """checkpoints of any training script (map-only-hl: hierarchical ones)"""
    eval_episodes: int = 10
    """setting-1 episodes per layout (12 layouts), as Table 1's evaluation"""
    seed: int = 0
    """the training run's --seed: its Table 1 evaluation episodes and reset seeds are used"""
    protocol: Literal["sampled", "mean"] = "sampled"
    """the evaluation protocol (evaluation.PROTOCOLS) of both evaluations"""
    out: Annotated[str | None, cli.unset("PATH")] = None
    """also write the figures as JSON here"""


def empty_maze_episodes(episodes: list) -> list:
    """The same (start, goal) tiles on a layout with walls on the outer ring only."""
    empty = np.zeros((common.GRID, common.GRID), dtype=bool)
    empty[[0, -1], :] = empty[:, [0, -1]] = True
    return [(empty, start, goal) for _, start, goal in episodes]


def map_only_hl(policy: evaluation.Policy) -> evaluation.Policy:
    """The same hierarchical policy, its HL choosing from z^I with the broadcast channels zeroed."""
    if not isinstance(policy, evaluation.HierarchicalPolicy):
        cli.exit_with_error("map-only-hl needs a hierarchical checkpoint (hhim, stage 1/2, hbcq)")
    choose_options = policy.choose_options

    def choose_from_map(z: np.ndarray) -> np.ndarray:
        z = z.copy()
        z[:, 2:] = 0.0
        return choose_options(z)

    return evaluation.HierarchicalPolicy(choose_from_map, policy.low_level, policy.horizon,
                                         policy.mlp_input)


def main(args: Args) -> None:
    if args.out:
        cli.check_writable(args.out, "--out")
    episodes, reset_seed = evaluation.setting_episodes(1, args.eval_episodes,
                                                       evaluation.eval_seed(args.seed))
    figures = []
    for path in args.checkpoints:
        checkpoint = checkpoints.load_checkpoint_or_exit(path)
        policy = checkpoints.policy_from_entry(checkpoint["policy"])
        if args.test == "empty-maze":
            ablated, ablated_episodes = policy, empty_maze_episodes(episodes)
        else:
            ablated, ablated_episodes = map_only_hl(policy), episodes
        as_in_table, without = (
            evaluation.evaluate(p, e, reset_seed, args.protocol)["success_rate"]
            for p, e in ((policy, episodes), (ablated, ablated_episodes)))
        figures.append({"checkpoint": path, "algorithm": checkpoint["algorithm"],
                        "setting_1": as_in_table, args.test: without})
        print(f"{path} ({checkpoint['algorithm']}): setting 1 {as_in_table:.3f}, "
              f"{args.test} {without:.3f} ({len(episodes)} episodes)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"test": args.test, "eval_episodes": args.eval_episodes, "seed": args.seed,
                       "protocol": args.protocol, "results": figures}, f, indent=2)


if __name__ == "__main__":
    main(cli.parse(Args))
