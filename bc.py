"""Behavioural cloning, the flat "BC" and "BC VRN" rows of Table 1 (Sect. 5.3).

A Gaussian policy pi(a | s) is fitted by maximum likelihood to the dataset's actions.
`--arch mlp`: the LL MLP on the flat features (state, goal offset, 8 neighbour occupancies);
`--arch vrn`: the VRN trunk over z^I with a widened fully-connected head (networks.BCVRN;
`--vrn-residual` gives it the trunk of the residual VRN, an ablation).

    python bc.py --dataset optimal.npz --arch vrn
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import torch
from tqdm import trange

import checkpoints
import cli
import common
import harness
import networks

ALGORITHMS = {"mlp": "bc", "vrn": "bc_vrn"}


@dataclass
class Args(harness.VRNArgs):
    RANGES: ClassVar[dict] = {**harness.VRNArgs.RANGES, "learning_rate": cli.POSITIVE}
    arch: Literal["mlp", "vrn"] = "mlp"
    """mlp: the LL MLP architecture (BC); vrn: the VRN architecture (BC VRN)"""
    learning_rate: float = 3e-4
    """Adam learning rate"""


def main(args: Args) -> None:
    if args.vrn_residual and args.arch == "mlp":
        cli.exit_with_error("--vrn-residual changes the VRN of --arch vrn; --arch mlp has none")
    if args.eval_only:
        return harness.eval_only(args, set(ALGORITHMS.values()))
    run = harness.Run(ALGORITHMS[args.arch], args)
    harness.seed_everything(args.seed)
    device = harness.train_device(args)
    data = harness.load_training_data(args)
    maps = common.dataset_maps(data)
    observations, episodes = data["observations"], data["episode_ids"]
    features = common.mlp_input(args.mlp_input, observations, common.flat_targets(data), maps,
                                episodes)
    actions = torch.as_tensor(data["actions"])

    net = (networks.GaussianMLP(mlp_input=args.mlp_input) if args.arch == "mlp"
           else networks.BCVRN(residual=args.vrn_residual, mlp_input=args.mlp_input))
    net.fit_input(features)
    net = net.to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=args.learning_rate)
    rng = np.random.default_rng(args.seed)

    for iteration in trange(1, args.iterations + 1, desc=run.algorithm, mininterval=2):
        index = rng.integers(len(actions), size=args.batch_size)
        batch_features = torch.as_tensor(features[index], device=device)
        z = (torch.as_tensor(common.vrn_input(observations[index], maps, episodes[index]),
                             device=device) if net.uses_vrn_input else None)
        loss = -net.log_prob(actions[index].to(device), batch_features, z).mean()  # max likelihood
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if iteration % 100 == 0:
            run.log(iteration, {"losses/nll": loss.item()})
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            run.evaluate(iteration, checkpoints.flat_entry(net))
    run.finish(checkpoints.flat_entry(net))


if __name__ == "__main__":
    main(cli.parse(Args))
