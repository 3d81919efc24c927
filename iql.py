"""Implicit Q-Learning (IQL) offline RL with BC's Gaussian MLP policy, a flat baseline.

Kostrikov, Nair & Levine, "Offline Reinforcement Learning with Implicit Q-Learning" (ICLR 2022),
with the paper's antmaze settings: V(s) by expectile regression (expectile 0.9) on the target
twin Q's minimum (Eq. 5); twin Q by TD against r + gamma (1 - d) V(s') (Eq. 6), its target by
Polyak averaging (0.005); the policy extracted by advantage-weighted regression, weights
exp(beta (Q_target(s, a) - V(s))) with inverse temperature beta = 10, clipped at 100 (Eq. 7).
Rewards are the dataset's sparse -1 / 0 (the -1 shift the paper applies to antmaze's 0 / 1 is
already there); only reaching the goal ends the bootstrap (a time-limit end still bootstraps).
The critics are TD3+BC's (features normalised by the dataset's statistics); the policy is bc.py
--arch mlp's networks.GaussianMLP on the same MLP input, so its checkpoint is a flat policy that
acts under both evaluation protocols. One Adam learning rate for all networks, no schedule (the
paper's cosine decay of the actor's learning rate is left out).

    python iql.py --dataset optimal.npz
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import trange

import checkpoints
import cli
import common
import harness
import networks


@dataclass
class Args(harness.TrainArgs):
    RANGES: ClassVar[dict] = {**harness.TrainArgs.RANGES, "learning_rate": cli.POSITIVE,
                              "gamma": cli.UNIT, "tau": cli.UNIT_OPEN_LOW,
                              "expectile": cli.Range(0.5, 1), "temperature": cli.NON_NEGATIVE,
                              "max_weight": cli.POSITIVE}
    learning_rate: float = 3e-4
    """Adam learning rate of the value, the critics and the policy"""
    gamma: Annotated[float | None, cli.unset("FLOAT")] = None
    """discount factor per env step (default: the world's, 0.99 in PointMazeNav-v0)"""
    tau: float = 0.005
    """Polyak rate of the target critics"""
    expectile: float = 0.9
    """expectile of V's regression on Q (Eq. 5), in [0.5, 1]: 0.5 fits the mean over the data's
    actions (SARSA), towards 1 their maximum"""
    temperature: float = 10.0
    """inverse temperature beta of the advantage weights exp(beta A) (Eq. 7); 0: plain BC"""
    max_weight: float = 100.0
    """the advantage weights are clipped at this"""


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """IQL Eq. (5): the mean of L_2^tau(u) = |tau - 1(u < 0)| u^2 over u = Q(s, a) - V(s)."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff.pow(2)).mean()


def awr_weights(advantages: torch.Tensor, temperature: float, max_weight: float) -> torch.Tensor:
    """IQL Eq. (7): exp(beta A(s, a)), clipped at `max_weight`."""
    return torch.exp(temperature * advantages).clamp(max=max_weight)


class IQL:
    """Value, twin critic and its target, policy, their optimisers; `update` is one iteration."""

    def __init__(self, args: Args, features: np.ndarray, device: torch.device):
        self.args, self.gamma = args, harness.discount(args)
        mean, std = (s.to(device) for s in networks.input_statistics(features))
        self.critic = networks.TwinQ(mean, std).to(device)
        self.critic_target = copy.deepcopy(self.critic)
        self.value = nn.Sequential(networks.Standardise(len(mean)), networks.mlp(len(mean), 1))
        self.value[0].fit(features)
        self.value = self.value.to(device)
        self.actor = networks.GaussianMLP(mlp_input=args.mlp_input)  # bc.py --arch mlp's policy
        self.actor.fit_input(features)
        self.actor = self.actor.to(device)
        self.optimizers = [torch.optim.Adam(net.parameters(), lr=args.learning_rate)
                           for net in (self.value, self.critic, self.actor)]

    @staticmethod
    def step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def update(self, batch: dict) -> dict:
        """Value, policy, critic, target: the order of the paper's implementation."""
        args = self.args
        with torch.no_grad():
            target_q = torch.min(*self.critic_target(batch["features"], batch["actions"]))
        v = self.value(batch["features"])[:, 0]
        value_loss = expectile_loss(target_q - v, args.expectile)  # IQL Eq. (5)
        self.step(self.optimizers[0], value_loss)

        with torch.no_grad():
            advantages = target_q - self.value(batch["features"])[:, 0]
            weights = awr_weights(advantages, args.temperature, args.max_weight)  # IQL Eq. (7)
        log_probs = self.actor.log_prob(batch["actions"], batch["features"])
        actor_loss = -(weights * log_probs).mean()
        self.step(self.optimizers[2], actor_loss)

        with torch.no_grad():  # IQL Eq. (6); our rewards are already -1 / 0: no antmaze shift
            next_v = self.value(batch["next_features"])[:, 0]
            td_target = batch["rewards"] + self.gamma * batch["not_dones"] * next_v
        q1, q2 = self.critic(batch["features"], batch["actions"])
        critic_loss = F.mse_loss(q1, td_target) + F.mse_loss(q2, td_target)
        self.step(self.optimizers[1], critic_loss)
        networks.polyak_update(self.critic_target, self.critic, args.tau)
        return {"losses/value": value_loss, "losses/critic": critic_loss,
                "losses/actor": actor_loss, "charts/q_mean": q1.mean(),
                "charts/adv_mean": advantages.mean()}


def main(args: Args) -> None:
    if args.eval_only:
        return harness.eval_only(args, {"iql"})
    run = harness.Run("iql", args)
    harness.seed_everything(args.seed)
    device = harness.train_device(args)
    data = harness.load_training_data(args)
    transitions = common.flat_transitions(data, args.mlp_input)
    tensors = {k: torch.as_tensor(v, device=device) for k, v in transitions.items()}
    agent = IQL(args, transitions["features"], device)
    rng = np.random.default_rng(args.seed)

    for iteration in trange(1, args.iterations + 1, desc=run.algorithm, mininterval=2):
        index = torch.as_tensor(rng.integers(len(data["actions"]), size=args.batch_size),
                                device=device)
        losses = agent.update({k: v[index] for k, v in tensors.items()})
        if iteration % 100 == 0:
            run.log(iteration, {k: v.item() for k, v in losses.items()})
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            run.evaluate(iteration, checkpoints.flat_entry(agent.actor))
    run.finish(checkpoints.flat_entry(agent.actor))


if __name__ == "__main__":
    main(cli.parse(Args))
