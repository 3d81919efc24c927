"""Heuristic HL BCQ (HBCQ), the "HBCQ" row of Table 1 (Sect. 5.3, Eq. 17).

Discrete BCQ for the HL VRN on the heuristic labels o-bar (common.HLData.labels) instead of the
posteriors of stage 2: the TD loss of Eq. (13) only on the labelled option (Eq. 17). As in the
original discrete BCQ, the generative model of Eq. (11) is learned alongside Q: a Soft-VRN fitted
by cross-entropy to the labels. The BCQ rule and target are those of stage 2 (Eq. 13-14, Polyak
target). Q and the imitation model start from a random initialisation (the paper learns the HL
"from scratch"); `--init-from-stage1` starts Q from the stage-1 HL weights instead, as stage 2
does. The LL policy is the stage-1 pi (`--stage1`), the one HORIBLe-VRN uses.

    python hbcq.py --dataset mediocre.npz --stage1 runs/stage1_init-mediocre-s0/checkpoint.pt
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import trange

import checkpoints
import cli
import common
import harness
import networks

ALGORITHM = "hbcq"


@dataclass
class Args(harness.BCQArgs):
    init_from_stage1: bool = False
    """start Q from the stage-1 HL weights (as stage 2 does) instead of a random initialisation"""


def hbcq_losses(q: networks.VRN, target: networks.VRN, imitation: networks.VRN,
                segments: common.HLData, labels: torch.Tensor, index: np.ndarray, args: Args):
    """The losses of segments `index` with labels o-bar (B,): the Huber TD error of the labelled
    option (Eq. 17) towards the target of Eq. (13)-(14), and the imitation model's cross-entropy.
    Returns (td_loss, imitation_loss, Q(z^I, o-bar) (B,))."""
    z, z_next, rewards, discounts, dones = common.hl_transitions(segments, index,
                                                                 networks.device_of(q))
    with torch.no_grad():
        y = networks.bcq_target(q.scores(z_next), target.scores(z_next), imitation.scores(z_next),
                                rewards, discounts, dones, args.threshold)  # Eq. (13)-(14)
    q_labelled = q.scores(z).gather(1, labels[:, None])[:, 0]
    td_loss = F.huber_loss(q_labelled, y, delta=args.kappa)  # Eq. (17)
    imitation_loss = F.cross_entropy(imitation.scores(z), labels)  # the generative model
    return td_loss, imitation_loss, q_labelled


def main(args: Args) -> None:
    if args.eval_only:
        return harness.eval_only(args, {ALGORITHM})
    run = harness.Run(ALGORITHM, args)
    entry = checkpoints.stage1_entry_or_exit(args, uses_hl=args.init_from_stage1)
    harness.seed_everything(args.seed)
    device = harness.train_device(args)
    ll = networks.build_network(entry["ll"]).to(device).requires_grad_(False)
    q = (networks.build_network(entry["hl"]) if args.init_from_stage1
         else networks.VRN(residual=args.vrn_residual)).to(device).train()
    target = copy.deepcopy(q).requires_grad_(False)
    imitation = networks.VRN(residual=args.vrn_residual).to(device)
    segments = common.hl_dataset(harness.load_training_data(args), harness.discount(args),
                                 harness.world_of(args).subgoal_horizon)
    labels = torch.as_tensor(segments.labels, device=device)

    optimizer = torch.optim.Adam([*q.parameters(), *imitation.parameters()], lr=args.learning_rate)
    rng = np.random.default_rng(args.seed)

    for iteration in trange(1, args.iterations + 1, desc=run.algorithm, mininterval=2):
        index = rng.integers(len(segments), size=args.batch_size)
        td_loss, imitation_loss, q_labelled = hbcq_losses(q, target, imitation, segments,
                                                          labels[index], index, args)
        optimizer.zero_grad()
        (td_loss + imitation_loss).backward()
        optimizer.step()
        networks.polyak_update(target, q, args.tau)
        if iteration % 100 == 0:
            run.log(iteration, {"losses/td": td_loss.item(),
                                "losses/imitation": imitation_loss.item(),
                                "charts/q_mean": q_labelled.mean().item()})
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            run.evaluate(iteration,
                         checkpoints.hierarchical_entry(q, ll, imitation, args.threshold))
    run.finish(checkpoints.hierarchical_entry(q, ll, imitation, args.threshold),
               bcq_constraint=harness.bcq_constraint(q, imitation, segments, args.threshold))


if __name__ == "__main__":
    main(cli.parse(Args))
