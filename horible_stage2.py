"""HORIBLe-VRN stage 2: offline RL refinement of the HL VRN (Sect. 4.4, Alg. 2 lines 12-20).

A modified discrete BCQ in the HL abstraction. The stage-1 Soft-VRN omega is the frozen generative
model of Eq. (11); Q and its target network start from the same stage-1 HL weights (l. 12). The
latent HL action of each segment is replaced by the expectation over p(o | D_{h_i}, Theta^D) of
Eq. (4), computed once under the stage-1 parameters (l. 13): the TD loss of Eq. (13) is weighted
by it (Eq. 12). The next HL action o' is the online Q's argmax among the options omega allows
(Eq. 14), valued by the target network; Polyak target updates every step (l. 17). The evaluated
policy: HL = constrained argmax of Q (Eq. 10-11), LL = the stage-1 pi.

`--holdout-episodes N` keeps N episodes out of training and measures, at each evaluation, how well
Q fits their discounted Monte-Carlo HL returns: Q(z^I_h, o_h) of the collector's HL action o_h
against the return from h on, for the episodes that reached the goal (R², `q_fit.png`).

    python horible_stage2.py --dataset mediocre.npz \
        --stage1 runs/stage1_init-mediocre-s0/checkpoint.pt
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm, trange

import common

ALGORITHM = "horible_vrn"


@dataclass
class Args(common.BCQArgs):
    RANGES: ClassVar[dict] = {**common.BCQArgs.RANGES, "holdout_episodes": common.NON_NEGATIVE}
    holdout_episodes: int = 0
    """episodes (a fixed random subset) kept out of training, on which the fit of Q to the
    discounted Monte-Carlo HL returns is measured (R², q_fit.png); 0: train on all"""


def monte_carlo_returns(segments: common.HLData) -> tuple[np.ndarray, np.ndarray]:
    """(S,) discounted HL returns from each segment on, G_i = r^Z_i + gamma^Z_i G_{i+1} within
    an episode (Eq. 5), and (S,) whether G_i is complete (its episode ended at the goal, not at
    the time limit)."""
    returns = np.zeros(len(segments))
    complete = np.zeros(len(segments), dtype=bool)
    following, reached = 0.0, False
    for i in range(len(segments) - 1, -1, -1):
        if i + 1 == len(segments) or segments.episodes[i + 1] != segments.episodes[i]:
            following, reached = 0.0, bool(segments.dones[i])  # the episode's last segment
        following = segments.rewards[i] + segments.discounts[i] * following
        returns[i], complete[i] = following, reached
    return returns, complete


def holdout_split(segments: common.HLData, episodes_out: int) -> tuple[np.ndarray, np.ndarray]:
    """(training segments, held-out segments): all segments of `episodes_out` episodes (a fixed
    random subset, seeded by EVAL_SEED) are held out."""
    episodes = np.unique(segments.episodes)
    if episodes_out >= len(episodes):
        common.exit_with_error(f"--holdout-episodes {episodes_out}: the dataset has only "
                               f"{len(episodes)} episodes")
    held_out = np.isin(segments.episodes, np.random.default_rng(common.EVAL_SEED).choice(
        episodes, size=episodes_out, replace=False))
    return np.flatnonzero(~held_out), np.flatnonzero(held_out)


def q_fit(q: common.VRN, segments: common.HLData, index: np.ndarray, returns: np.ndarray,
          device) -> tuple[float, np.ndarray]:
    """R² of Q(z^I_h, o_h) (o_h: the collector's HL action) against the returns of `index`, and
    the predictions."""
    predicted = []
    with torch.no_grad():
        for chunk in np.array_split(index, max(1, len(index) // 4096)):
            z = torch.as_tensor(segments.z_start(chunk), device=device)
            options = torch.as_tensor(segments.expert_options[chunk], device=device)
            predicted.append(q.scores(z).gather(1, options[:, None])[:, 0].cpu().numpy())
    predicted = np.concatenate(predicted)
    target = returns[index]
    r2 = 1.0 - ((predicted - target) ** 2).sum() / ((target - target.mean()) ** 2).sum()
    return float(r2), predicted


def plot_q_fit(path: str, target: np.ndarray, predicted: np.ndarray, r2: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.scatter(target, predicted, s=2, alpha=0.3)
    low = min(target.min(), predicted.min())
    ax.plot([low, 0], [low, 0], "k--", lw=1)
    ax.set_xlabel("discounted Monte-Carlo HL return from h")
    ax.set_ylabel("Q(z^I_h, o_h)")
    ax.set_title(f"held-out segments: R² = {r2:.3f} (n = {len(target)})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def td_loss(q: common.VRN, target: common.VRN, omega: common.VRN, segments: common.HLData,
            posteriors: torch.Tensor, index: np.ndarray, args: Args):
    """The loss of Eq. (12) on segments `index`: the Huber TD error of Eq. (13) of every option,
    weighted by its posterior (B, O), towards the target of the allowed next option (Eq. 14).
    Returns (loss, Q(z^I_{h_i}, .) (B, O))."""
    z, z_next, rewards, discounts, dones = common.hl_transitions(segments, index,
                                                                 common.device_of(q))
    with torch.no_grad():
        y = common.bcq_target(q.scores(z_next), target.scores(z_next), omega.scores(z_next),
                              rewards, discounts, dones, args.threshold)  # Eq. (13)-(14)
    q_values = q.scores(z)
    td = F.huber_loss(q_values, y[:, None].expand_as(q_values), reduction="none",
                      delta=args.kappa)  # Eq. (13)
    return (posteriors * td).sum(-1).mean(), q_values  # Eq. (12)


def main(args: Args) -> None:
    if args.eval_only:
        return common.eval_only(args, {ALGORITHM})
    run = common.Run(ALGORITHM, args)
    entry = common.stage1_entry_or_exit(args)
    common.seed_everything(args.seed)
    device = common.train_device(args)
    omega = common.build_network(entry["hl"]).to(device).requires_grad_(False)
    ll = common.build_network(entry["ll"]).to(device).requires_grad_(False)
    q = common.build_network(entry["hl"]).to(device).train()  # Alg. 2, l. 12: phi <- phi^D
    target = copy.deepcopy(q).requires_grad_(False)  # phi_target <- phi^D
    segments = common.hl_dataset(common.load_dataset_or_exit(args.dataset), args.gamma)
    train_index, fit_index = holdout_split(segments, args.holdout_episodes)
    if len(fit_index):  # the R² diagnostic: the held-out segments with a complete return
        returns, complete = monte_carlo_returns(segments)
        fit_index = fit_index[complete[fit_index]]
    posteriors = torch.as_tensor(common.segment_posteriors(  # Alg. 2, l. 13: Eq. (4), Theta^D
        omega, ll, segments, np.arange(len(segments)), desc="posteriors p(o | D)"), device=device)

    optimizer = torch.optim.Adam(q.parameters(), lr=args.learning_rate)
    rng = np.random.default_rng(args.seed)

    for iteration in trange(1, args.iterations + 1, desc=run.algorithm, mininterval=2):
        index = train_index[rng.integers(len(train_index), size=args.batch_size)]  # Alg. 2, l. 15
        loss, q_values = td_loss(q, target, omega, segments, posteriors[index], index, args)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()  # Alg. 2, l. 16
        common.polyak_update(target, q, args.tau)  # Alg. 2, l. 17
        if iteration % 100 == 0:
            run.log(iteration, {"losses/td": loss.item(), "charts/q_mean": q_values.mean().item()})
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            run.evaluate(iteration, common.hierarchical_policy(q.eval(), ll, omega, args.threshold))
            if len(fit_index):
                r2, predicted = q_fit(q, segments, fit_index, returns, device)
                run.log(iteration, {"diagnostics/q_fit_r2": r2})
                tqdm.write(f"[{run.algorithm}] iteration {iteration}: held-out R² of Q against "
                           f"the Monte-Carlo HL returns {r2:.3f} ({len(fit_index)} segments)")
            q.train()
    fit = {}
    if len(fit_index):
        plot_q_fit(os.path.join(run.out, "q_fit.png"), returns[fit_index], predicted, r2)
        fit = {"q_fit_r2": r2, "q_fit_segments": len(fit_index)}
    run.finish(common.hierarchical_entry(q, ll, omega, args.threshold), **fit)  # Alg. 2, l. 19-20


if __name__ == "__main__":
    main(common.cli(Args))
