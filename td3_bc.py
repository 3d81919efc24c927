"""TD3+BC offline RL with the LL MLP architecture: the "ORL" row of Table 1 (Sect. 5.3).

Fujimoto & Gu (2021), with the published defaults: actor loss -lambda Q(s, pi(s)) + (pi(s) - a)^2,
lambda = alpha / mean |Q| (detached); clipped double-Q targets with target policy smoothing;
delayed actor and target updates. Rewards are the dataset's sparse -1 / 0; only reaching the goal
ends the bootstrap (a time-limit end still bootstraps). The flat features are normalised with the
dataset's statistics, which are stored in the actor (so in the checkpoint).

    python td3_bc.py --dataset optimal.npz
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np
import torch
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
                              "policy_noise": cli.NON_NEGATIVE,
                              "noise_clip": cli.NON_NEGATIVE, "policy_delay": cli.AT_LEAST_1,
                              "alpha": cli.NON_NEGATIVE}
    learning_rate: float = 3e-4
    """Adam learning rate of actor and critics"""
    gamma: Annotated[float | None, cli.unset("FLOAT")] = None
    """discount factor per env step (default: the world's, 0.99 in PointMazeNav-v0)"""
    tau: float = 0.005
    """Polyak rate of the target networks"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise"""
    noise_clip: float = 0.5
    """clip of the target policy smoothing noise"""
    policy_delay: int = 2
    """actor and target updates every this many critic updates"""
    alpha: float = 2.5
    """weight of the RL term: lambda = alpha / mean |Q|"""


class TD3BC:
    """Actor, twin critic, their targets and optimisers; `update` is one TD3+BC iteration."""

    def __init__(self, args: Args, feature_mean: torch.Tensor, feature_std: torch.Tensor):
        self.args, self.gamma = args, harness.discount(args)
        self.actor = networks.DeterministicMLP(mlp_input=args.mlp_input).to(feature_mean.device)
        self.actor.feature_mean.copy_(feature_mean)
        self.actor.feature_std.copy_(feature_std)
        self.critic = networks.TwinQ(feature_mean, feature_std).to(feature_mean.device)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=args.learning_rate)
        self.actor_loss = torch.zeros(())

    def update(self, batch: dict, iteration: int) -> dict:
        args = self.args
        with torch.no_grad():  # clipped double-Q target with target policy smoothing
            noise = (torch.randn_like(batch["actions"]) * args.policy_noise).clamp(
                -args.noise_clip, args.noise_clip)
            next_actions = (self.actor_target(batch["next_features"]) + noise).clamp(-1.0, 1.0)
            target_q = torch.min(*self.critic_target(batch["next_features"], next_actions))
            target_q = batch["rewards"] + self.gamma * batch["not_dones"] * target_q
        q1, q2 = self.critic(batch["features"], batch["actions"])
        critic_loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()

        if iteration % args.policy_delay == 0:
            policy_actions = self.actor(batch["features"])
            q = self.critic(batch["features"], policy_actions)[0]
            lam = args.alpha / q.abs().mean().detach()
            self.actor_loss = -lam * q.mean() + F.mse_loss(policy_actions, batch["actions"])
            self.actor_optimizer.zero_grad()
            self.actor_loss.backward()
            self.actor_optimizer.step()
            networks.polyak_update(self.critic_target, self.critic, args.tau)
            networks.polyak_update(self.actor_target, self.actor, args.tau)
        return {"losses/critic": critic_loss, "losses/actor": self.actor_loss,
                "charts/q_mean": q1.mean()}


def main(args: Args) -> None:
    if args.eval_only:
        return harness.eval_only(args, {"td3_bc"})
    run = harness.Run("td3_bc", args)
    harness.seed_everything(args.seed)
    device = harness.train_device(args)
    data = harness.load_training_data(args)
    transitions = common.flat_transitions(data, args.mlp_input)
    tensors = {k: torch.as_tensor(v, device=device) for k, v in transitions.items()}
    features = transitions["features"]
    agent = TD3BC(args, *(s.to(device) for s in networks.input_statistics(features)))
    rng = np.random.default_rng(args.seed)

    for iteration in trange(1, args.iterations + 1, desc=run.algorithm, mininterval=2):
        index = torch.as_tensor(rng.integers(len(features), size=args.batch_size), device=device)
        losses = agent.update({k: v[index] for k, v in tensors.items()}, iteration)
        if iteration % 100 == 0:
            run.log(iteration, {k: v.item() for k, v in losses.items()})
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            run.evaluate(iteration, checkpoints.flat_entry(agent.actor))
    run.finish(checkpoints.flat_entry(agent.actor))


if __name__ == "__main__":
    main(cli.parse(Args))
