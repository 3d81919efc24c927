"""The premise figures of a collector checkpoint (Sect. 5.1): other HLs over the same LL.

The checkpoint's setting-1 success (the episodes and reset seeds of train_collector.py's
evaluation for --seed) with its own HL, and with other HLs over its LL: the prior-following HL
(the neighbour with the best prior value, evaluation.PriorFollowingHL), the velocity tie-break HL
(`velocity_tie_break_hl`: of the neighbours tied for the best prior value, the one least aligned
with the velocity, the state-aware reference rule), and the learners' VRNs at random
initialisation (`torch.manual_seed` of the evaluation seed), of the default and the residual form.
The premise holds when the prior-following HL stays at most 0.85 and the own HL reaches 0.97
(docs/collector.md).

    python benchmarks/collector_premise.py --checkpoint collectors/optimal.pt --eval-episodes 50
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import checkpoints  # noqa: E402
import cli  # noqa: E402
import common  # noqa: E402
import evaluation  # noqa: E402
import networks  # noqa: E402

HLS = {"own": "its own HL", "prior": "prior-following HL", "tie-break": "velocity tie-break HL",
       "untrained": "untrained VRN", "untrained residual": "untrained residual VRN"}


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"eval_episodes": cli.AT_LEAST_1, "seed": cli.NON_NEGATIVE}
    checkpoint: str
    """a hierarchical checkpoint (train_collector.py's, or any other)"""
    eval_episodes: int = 10
    """setting-1 episodes per layout (12 layouts) for each HL"""
    seed: int = 0
    """the evaluation seed, as train_collector.py's --seed (evaluation.eval_seed)"""


def velocity_tie_break_hl(z_input: np.ndarray) -> np.ndarray:
    """A state-aware reference HL: of the neighbours tied for the best prior value, the one least
    aligned with the agent's velocity (z^I channels 3, 4), so that a tile staircase is flown as a
    near-straight diagonal."""
    neighbours = networks.readout(z_input[:, 1])
    alignment = z_input[:, 3:5, networks.CENTRE, networks.CENTRE] @ common.DIRECTIONS.T
    tied = neighbours >= neighbours.max(axis=1, keepdims=True)
    return np.where(tied, -alignment, -np.inf).argmax(axis=1)


def evaluate_hl(policy_entry: dict, episodes_per_layout: int, seed: int, hl: str) -> dict:
    """Success on setting 1 over the checkpoint's LL with its own HL ("own"), the prior-following
    HL ("prior"), `velocity_tie_break_hl` ("tie-break"), or an untrained learner's VRN
    ("untrained" of the default form, "untrained residual"); deterministic actions."""
    if hl.startswith("untrained"):
        torch.manual_seed(seed)
        policy = evaluation.hierarchical_policy(networks.VRN(residual=hl.endswith("residual")),
                                                networks.build_network(policy_entry["ll"]))
    else:
        policy = checkpoints.policy_from_entry(policy_entry)
    if hl in ("prior", "tie-break"):
        choose = (evaluation.PriorFollowingHL(0.0, seed) if hl == "prior"
                  else velocity_tie_break_hl)
        policy = evaluation.HierarchicalPolicy(choose, policy.low_level, mlp_input=policy.mlp_input)
    episodes = evaluation.evaluation_episodes(1, episodes_per_layout, seed)
    return evaluation.evaluate(policy, episodes, seed)


def main(args: Args) -> dict:
    entry = checkpoints.load_checkpoint_or_exit(args.checkpoint)["policy"]
    if entry["kind"] != "hierarchical":
        cli.exit_with_error(f"{args.checkpoint}: not a hierarchical checkpoint")
    seed = evaluation.eval_seed(args.seed)
    rates = {hl: evaluate_hl(entry, args.eval_episodes, seed, hl) for hl in HLS}
    print(f"setting 1, {12 * args.eval_episodes} episodes, same LL: " + "; ".join(
        f"{name} {rates[hl]['success_rate']:.3f} (mean length {rates[hl]['mean_length']:.0f})"
        for hl, name in HLS.items()))
    return rates


if __name__ == "__main__":
    main(cli.parse(Args))
