"""HORIBLe-VRN stage 2: offline RL refinement of the HL VRN (Sect. 4.4, Alg. 2 lines 12-20).

A modified discrete BCQ in the HL abstraction. The stage-1 Soft-VRN omega is the frozen generative
model of Eq. (11); Q and its target network start from the same stage-1 HL weights (l. 12). The
latent HL action of each segment is replaced by the expectation over p(o | D_{h_i}, Theta^D) of
Eq. (4), computed once under the stage-1 parameters (l. 13): the TD loss of Eq. (13) is weighted
by it (Eq. 12). The next HL action o' is the online Q's argmax among the options omega allows
(Eq. 14), valued by the target network; Polyak target updates every step (l. 17). The evaluated
policy: HL = constrained argmax of Q (Eq. 10-11), LL = the stage-1 pi. How well Q fits the
returns of episodes kept out of training: benchmarks/q_fit.py.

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

import checkpoints
import cli
import common
import harness
import networks

ALGORITHM = "horible_vrn"


@dataclass
class Args(harness.BCQArgs):
    pass  # the options of the HL offline RL (harness.BCQArgs): --stage1, --kappa, --threshold, ...


def td_loss(q: networks.VRN, target: networks.VRN, omega: networks.VRN, segments: common.HLData,
            posteriors: torch.Tensor, index: np.ndarray, args: Args):
    """The loss of Eq. (12) on segments `index`: the Huber TD error of Eq. (13) of every option,
    weighted by its posterior (B, O), towards the target of the allowed next option (Eq. 14).
    Returns (loss, Q(z^I_{h_i}, .) (B, O))."""
    z, z_next, rewards, discounts, dones = common.hl_transitions(segments, index,
                                                                 networks.device_of(q))
    with torch.no_grad():
        y = networks.bcq_target(q.scores(z_next), target.scores(z_next), omega.scores(z_next),
                                rewards, discounts, dones, args.threshold)  # Eq. (13)-(14)
    q_values = q.scores(z)
    td = F.huber_loss(q_values, y[:, None].expand_as(q_values), reduction="none",
                      delta=args.kappa)  # Eq. (13)
    return (posteriors * td).sum(-1).mean(), q_values  # Eq. (12)


def main(args: Args) -> None:
    if args.eval_only:
        return harness.eval_only(args, {ALGORITHM})
    run = harness.Run(ALGORITHM, args)
    entry = checkpoints.stage1_entry_or_exit(args)
    harness.seed_everything(args.seed)
    device = harness.train_device(args)
    omega = networks.build_network(entry["hl"]).to(device).requires_grad_(False)
    ll = networks.build_network(entry["ll"]).to(device).requires_grad_(False)
    q = networks.build_network(entry["hl"]).to(device).train()  # Alg. 2, l. 12: phi <- phi^D
    target = copy.deepcopy(q).requires_grad_(False)  # phi_target <- phi^D
    segments = common.hl_dataset(harness.load_training_data(args), harness.discount(args),
                                 harness.world_of(args).subgoal_horizon)
    posteriors = torch.as_tensor(common.segment_posteriors(  # Alg. 2, l. 13: Eq. (4), Theta^D
        omega, ll, segments, np.arange(len(segments)), desc="posteriors p(o | D)"), device=device)

    optimizer = torch.optim.Adam(q.parameters(), lr=args.learning_rate)
    rng = np.random.default_rng(args.seed)

    for iteration in trange(1, args.iterations + 1, desc=run.algorithm, mininterval=2):
        index = rng.integers(len(segments), size=args.batch_size)  # Alg. 2, l. 15
        loss, q_values = td_loss(q, target, omega, segments, posteriors[index], index, args)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()  # Alg. 2, l. 16
        networks.polyak_update(target, q, args.tau)  # Alg. 2, l. 17
        if iteration % 100 == 0:
            run.log(iteration, {"losses/td": loss.item(), "charts/q_mean": q_values.mean().item()})
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            # the policy of Eq. (10)-(11)
            run.evaluate(iteration, checkpoints.hierarchical_entry(q, ll, omega, args.threshold))
    run.finish(checkpoints.hierarchical_entry(q, ll, omega, args.threshold),
               bcq_constraint=harness.bcq_constraint(q, omega, segments, args.threshold))  # Alg. 2, l. 19-20


if __name__ == "__main__":
    main(cli.parse(Args))
