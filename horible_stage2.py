"""HORIBLe-VRN stage 2: offline RL refinement of the HL VRN (Sect. 4.4, Alg. 2 lines 12-20).

A modified discrete BCQ in the HL abstraction. The stage-1 Soft-VRN omega is the frozen generative
model of Eq. (11); Q and its target network start from the same stage-1 HL weights (l. 12). The
latent HL action of each segment is replaced by the expectation over p(o | D_{h_i}, Theta^D) of
Eq. (4), computed once under the stage-1 parameters (l. 13): the TD loss of Eq. (13) is weighted
by it (Eq. 12). The next HL action o' is the online Q's argmax among the options omega allows
(Eq. 14), valued by the target network; Polyak target updates every step (l. 17). The evaluated
policy: HL = constrained argmax of Q (Eq. 10-11), LL = the stage-1 pi.

    python horible_stage2.py --dataset mediocre.npz \
        --stage1 runs/stage1_init-mediocre-s0/checkpoint.pt
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import trange

import common

ALGORITHM = "horible_vrn"


@dataclass
class Args(common.BCQArgs):
    pass


def main(args: Args) -> None:
    if args.eval_only:
        return common.eval_only(args, {ALGORITHM})
    run = common.Run(ALGORITHM, args)
    entry = common.stage1_entry_or_exit(args.stage1)
    common.seed_everything(args.seed)
    device = common.train_device(args)
    omega = common.build_network(entry["hl"]).to(device).requires_grad_(False)
    ll = common.build_network(entry["ll"]).to(device).requires_grad_(False)
    q = common.build_network(entry["hl"]).to(device).train()  # Alg. 2, l. 12: phi <- phi^D
    target = copy.deepcopy(q).requires_grad_(False)  # phi_target <- phi^D
    segments = common.hl_dataset(common.load_dataset_or_exit(args.dataset), args.gamma)
    posteriors = torch.as_tensor(common.segment_posteriors(  # Alg. 2, l. 13: Eq. (4), Theta^D
        omega, ll, segments, np.arange(len(segments)), desc="posteriors p(o | D)"), device=device)

    optimizer = torch.optim.Adam(q.parameters(), lr=args.learning_rate)
    rng = np.random.default_rng(args.seed)

    for iteration in trange(1, args.iterations + 1, desc=run.algorithm, mininterval=2):
        index = rng.integers(len(segments), size=args.batch_size)  # Alg. 2, l. 15
        z, z_next, rewards, discounts, dones = common.hl_transitions(segments, index, device)
        with torch.no_grad():
            y = common.bcq_target(q.scores(z_next), target.scores(z_next), omega.scores(z_next),
                                  rewards, discounts, dones, args.threshold)  # Eq. (13)-(14)
        q_values = q.scores(z)
        td = F.huber_loss(q_values, y[:, None].expand_as(q_values), reduction="none")  # Eq. (13)
        loss = (posteriors[index] * td).sum(-1).mean()  # Eq. (12)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()  # Alg. 2, l. 16
        common.polyak_update(target, q, args.tau)  # Alg. 2, l. 17
        if iteration % 100 == 0:
            run.log(iteration, {"losses/td": loss.item(), "charts/q_mean": q_values.mean().item()})
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            run.evaluate(iteration, common.hierarchical_policy(q.eval(), ll, omega, args.threshold))
            q.train()
    run.finish(common.hierarchical_entry(q, ll, omega, args.threshold))  # Alg. 2, l. 19-20


if __name__ == "__main__":
    main(common.cli(Args))
