"""The ceiling of stage 2's held-out fit: the VRN fitted to the Monte-Carlo HL returns directly.

`benchmarks/q_fit.py --holdout-episodes N` reports the R² of stage 2's Q(z^I_h, o_h) against the
discounted Monte-Carlo HL return from h on, on N held-out episodes. Q is learned by TD; here the
same network (networks.VRN) regresses those returns by supervised MSE on the same training
episodes (those that reached the goal), and the same held-out R² is printed: what any function of
z^I and o_h with this architecture reaches on these returns.

    python benchmarks/q_fit_ceiling.py --dataset optimal.npz
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import cli  # noqa: E402
import common  # noqa: E402
import dataset_io  # noqa: E402
import harness  # noqa: E402
import networks  # noqa: E402
import q_fit  # noqa: E402


@dataclass
class Args:
    dataset: str = "optimal.npz"
    """the dataset whose HL returns are fitted"""
    holdout_episodes: int = 600
    """held-out episodes (the same subset as benchmarks/q_fit.py --holdout-episodes)"""
    iterations: int = 10000
    """gradient steps"""
    batch_size: int = 256
    """segments per step"""
    learning_rate: float = 1e-3
    """Adam learning rate"""
    gamma: float = 0.99
    """discount of the returns (Eq. 5)"""
    seed: int = 0
    """seed of the initialisation and of the batches"""


def main(args: Args) -> None:
    harness.seed_everything(args.seed)
    segments = common.hl_dataset(dataset_io.load_dataset_or_exit(args.dataset), args.gamma)
    train, held_out = q_fit.holdout_split(segments, args.holdout_episodes)
    returns, complete = q_fit.monte_carlo_returns(segments)
    train, held_out = train[complete[train]], held_out[complete[held_out]]
    q = networks.VRN()
    optimizer = torch.optim.Adam(q.parameters(), lr=args.learning_rate)
    targets = torch.as_tensor(returns, dtype=torch.float32)
    options = torch.as_tensor(segments.expert_options)
    rng = np.random.default_rng(args.seed)
    for iteration in range(1, args.iterations + 1):
        index = train[rng.integers(len(train), size=args.batch_size)]
        z = torch.as_tensor(segments.z_start(index))
        predicted = q.scores(z).gather(1, options[index, None])[:, 0]
        loss = F.mse_loss(predicted, targets[index])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if iteration % 2000 == 0 or iteration == args.iterations:
            r2, _ = q_fit.fit_r2(q.eval(), segments, held_out, returns, "cpu")
            q.train()
            print(f"iteration {iteration}: training MSE {loss.item():.1f}, held-out R² {r2:.3f} "
                  f"({len(held_out)} segments)", flush=True)


if __name__ == "__main__":
    main(cli.parse(Args))
