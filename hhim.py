"""Heuristic Hierarchical Imitation (HHIM), the "HHIM" row of Table 1 (Sect. 5.3, Eq. 15-16).

Each HL segment gets the heuristic label o-bar: the direction of its tile change (common.HLData
.labels). Behavioural cloning then fits the Soft-VRN HL policy omega(o | z^I) to the labels
(Eq. 15) and the LL Gaussian MLP pi(a | s, z_sg) to the segment's actions towards the sub-goal tile
of its label (Eq. 16). Its checkpoint initialises stage 1 (Alg. 2, stage 0.5; `--init` of
horible_stage1.py), for which the paper runs 2500 iterations instead of the default 10000.

    python hhim.py --dataset optimal.npz
    python hhim.py --dataset optimal.npz --iterations 2500 --out runs/hhim_init-optimal-s0
    python hhim.py --dataset optimal.npz --labels collector   # ablation: the collector's HL actions
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar, Literal

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import trange

import checkpoints
import cli
import common
import harness
import networks

ALGORITHM = "hhim"


@dataclass
class Args(harness.VRNArgs):
    RANGES: ClassVar[dict] = {**harness.VRNArgs.RANGES, "learning_rate": cli.POSITIVE}
    iterations: int = 10000
    """gradient steps (the paper: 10000 for the HHIM row, 2500 as the init of stage 1)"""
    batch_size: int = 256
    """HL segments per gradient step (each with up to H LL steps)"""
    learning_rate: float = 3e-4
    """Adam learning rate of both levels"""
    labels: Literal["heuristic", "collector"] = "heuristic"
    """the labels o-bar: heuristic (Sect. 5.3, the direction of each segment's tile change) or
    collector (the collector's own HL actions, the dataset's expert options: an ablation that
    shows what the heuristic labels cost)"""


def hhim_losses(hl: networks.VRN, ll: networks.GaussianMLP, segments: common.HLData,
                index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """The losses of segments `index`: the HL cross-entropy to the labels o-bar (Eq. 15) and the
    LL negative log-likelihood of each segment's actions towards the sub-goal of its label,
    summed over its steps (Eq. 16); both averaged over the segments."""
    device = networks.device_of(hl)
    labels = segments.labels[index]
    z = torch.as_tensor(segments.z_start(index), device=device)
    hl_loss = F.cross_entropy(hl.scores(z), torch.as_tensor(labels, device=device))  # Eq. (15)
    features, actions, _ = segments.ll_inputs(index, labels, ll.mlp_input)  # sub-goal of o-bar
    log_pi = ll.log_prob(torch.as_tensor(actions, device=device),
                         torch.as_tensor(features, device=device))  # (R,), real steps only
    return hl_loss, -log_pi.sum() / len(index)  # Eq. (16)


def main(args: Args) -> None:
    if args.eval_only:
        return harness.eval_only(args, {ALGORITHM})
    run = harness.Run(ALGORITHM, args)
    harness.seed_everything(args.seed)
    device = harness.train_device(args)
    segments = common.hl_dataset(harness.load_training_data(args),
                                 horizon=harness.world_of(args).subgoal_horizon)
    if args.labels == "collector":
        if segments.expert_options is None:
            cli.exit_with_error(f"--labels collector: {args.dataset} has no expert options (the "
                                "collector's HL actions)")
        segments = replace(segments, labels=segments.expert_options)

    hl = networks.VRN(residual=args.vrn_residual).to(device)
    ll = networks.GaussianMLP(mlp_input=args.mlp_input)
    ll.fit_input(segments.ll_statistics_inputs(args.mlp_input))
    ll = ll.to(device)
    optimizer = torch.optim.Adam([*hl.parameters(), *ll.parameters()], lr=args.learning_rate)
    rng = np.random.default_rng(args.seed)

    for iteration in trange(1, args.iterations + 1, desc=run.algorithm, mininterval=2):
        index = rng.integers(len(segments), size=args.batch_size)
        hl_loss, ll_loss = hhim_losses(hl, ll, segments, index)
        optimizer.zero_grad()
        (hl_loss + ll_loss).backward()
        optimizer.step()
        if iteration % 100 == 0:
            run.log(iteration, {"losses/hl_cross_entropy": hl_loss.item(),
                                "losses/ll_nll": ll_loss.item()})
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            run.evaluate(iteration, checkpoints.hierarchical_entry(hl, ll))
    run.finish(checkpoints.hierarchical_entry(hl, ll))


if __name__ == "__main__":
    main(cli.parse(Args))
