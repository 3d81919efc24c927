"""The textbook online RL parts of the collector (train_collector.py): a replay ring buffer, the
double DQN target of its HL, and SAC for its LL.

SAC with twin critics, automatic entropy tuning and Polyak target critics, as CleanRL's
sac_continuous_action; its actor is networks.SquashedGaussianMLP over `common.ll_features`, so
that the collector's checkpoints load as every other hierarchical policy.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common
import networks


def double_dqn_target(q_next_online: torch.Tensor, q_next_target: torch.Tensor,
                      rewards: torch.Tensor, discounts: torch.Tensor, dones: torch.Tensor):
    """r^Z + (1 - d) gamma^Z Q_target(z', argmax_o Q_online(z', o)) (van Hasselt et al.)."""
    best = q_next_online.argmax(dim=1, keepdim=True)
    return rewards + (1.0 - dones) * discounts * q_next_target.gather(1, best)[:, 0]


class Replay:
    """A ring buffer of named numpy arrays."""

    def __init__(self, capacity: int, **fields):
        self.data = {k: np.zeros((capacity, *shape), dtype) for k, (shape, dtype) in fields.items()}
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, **batch) -> None:
        n = len(next(iter(batch.values())))
        rows = (self.pos + np.arange(n)) % self.capacity
        for k, v in batch.items():
            self.data[k][rows] = v
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, rng: np.random.Generator, n: int) -> dict:
        rows = rng.integers(self.size, size=n)
        return {k: v[rows] for k, v in self.data.items()}

    def state(self) -> dict:
        return {"data": {k: v[:self.size] for k, v in self.data.items()}, "pos": self.pos}

    def load(self, state: dict) -> None:
        for k, v in state["data"].items():
            self.data[k][:len(v)] = v
        self.size, self.pos = len(next(iter(state["data"].values()))), state["pos"]


class SoftQ(nn.Module):
    """A soft Q-network over (LL features, action)."""

    def __init__(self, hidden: int):
        super().__init__()
        self.body = networks.mlp(common.FEATURE_DIM + 2, 1, hidden)

    def forward(self, features, actions):
        return self.body(torch.cat([features, actions], dim=1))[:, 0]


class SAC:
    """SAC with twin critics and a tuned entropy weight (CleanRL's sac_continuous_action)."""

    def __init__(self, hidden: int, policy_lr: float, q_lr: float, gamma: float, tau: float,
                 target_entropy: float, device: torch.device):
        self.gamma, self.tau, self.target_entropy = gamma, tau, target_entropy
        self.actor = networks.SquashedGaussianMLP(hidden=hidden).to(device)
        self.q1, self.q2 = SoftQ(hidden).to(device), SoftQ(hidden).to(device)
        self.q1_target, self.q2_target = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = torch.zeros(1, requires_grad=True, device=device)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=policy_lr)
        self.q_optimizer = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()],
                                            lr=q_lr)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=q_lr)

    def update(self, batch: dict) -> dict:
        f, a, r, f_next, d = (batch[k] for k in ("features", "actions", "rewards",
                                                  "next_features", "dones"))
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a_next, logp_next = self.actor.sample(f_next)
            q_next = torch.min(self.q1_target(f_next, a_next), self.q2_target(f_next, a_next))
            target = r + (1.0 - d) * self.gamma * (q_next - alpha * logp_next)
        q_loss = F.mse_loss(self.q1(f, a), target) + F.mse_loss(self.q2(f, a), target)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()

        actions, logp = self.actor.sample(f)
        actor_loss = (alpha * logp - torch.min(self.q1(f, actions), self.q2(f, actions))).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        alpha_loss = -(self.log_alpha.exp() * (logp.detach() + self.target_entropy)).mean()
        self.alpha_optimizer.zero_grad()
        alpha_loss.backward()
        self.alpha_optimizer.step()
        networks.polyak_update(self.q1_target, self.q1, self.tau)
        networks.polyak_update(self.q2_target, self.q2, self.tau)
        return {"losses/ll_q": q_loss.item(), "losses/ll_actor": actor_loss.item(),
                "losses/alpha": alpha.item()}

    def modules(self) -> dict:
        return {"actor": self.actor, "q1": self.q1, "q2": self.q2, "q1_target": self.q1_target,
                "q2_target": self.q2_target, "actor_optimizer": self.actor_optimizer,
                "q_optimizer": self.q_optimizer, "alpha_optimizer": self.alpha_optimizer}
