"""The fit of stage 2's Q to the returns of episodes it never saw (the calibration of kappa).

It keeps --holdout-episodes episodes of --dataset out (a fixed random subset, seeded by
evaluation.EVAL_SEED), writes the others to `OUT/train.npz` (a valid dataset, its episodes
renumbered), runs horible_stage2.py on it with every other option given here, and measures the
finished checkpoint's Q on the held-out episodes that reached the goal: the R² of Q(z^I_h, o_h),
o_h the collector's HL action, against the discounted Monte-Carlo HL return from h on
(`monte_carlo_returns`, Eq. 5 summed over the episode's segments). Written to `OUT/q_fit.json`,
with the scatter plot `OUT/q_fit.png`; the run's checkpoint.pt and results.json are
horible_stage2.py's. Stage 2 on the training episodes is exactly what horible_stage2.py trains
(the same segments in the same order, so the same batches); the R² after N iterations is a run
with --iterations N. The ceiling of the figure: benchmarks/q_fit_ceiling.py.

    python benchmarks/q_fit.py --dataset optimal.npz \
        --stage1 runs/stage1_init-optimal-s0/checkpoint.pt --holdout-episodes 600
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import checkpoints  # noqa: E402
import cli  # noqa: E402
import common  # noqa: E402
import dataset_io  # noqa: E402
import evaluation  # noqa: E402
import harness  # noqa: E402
import horible_stage2  # noqa: E402
import networks  # noqa: E402


@dataclass
class Args(horible_stage2.Args):
    RANGES: ClassVar[dict] = {**horible_stage2.Args.RANGES, "holdout_episodes": cli.AT_LEAST_1}
    holdout_episodes: int = 600
    """episodes (a fixed random subset) kept out of stage 2's training, on which the fit of Q is
    measured"""
    out: Annotated[str | None, cli.unset("PATH")] = None
    """run folder: train.npz, stage 2's checkpoint.pt and results.json, q_fit.json, q_fit.png
    (default: runs/q_fit-DATASET-sSEED)"""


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
    random subset, seeded by evaluation.EVAL_SEED) are held out."""
    episodes = np.unique(segments.episodes)
    if episodes_out >= len(episodes):
        cli.exit_with_error(f"--holdout-episodes {episodes_out}: the dataset has only "
                            f"{len(episodes)} episodes")
    held_out = np.isin(segments.episodes, np.random.default_rng(evaluation.EVAL_SEED).choice(
        episodes, size=episodes_out, replace=False))
    return np.flatnonzero(~held_out), np.flatnonzero(held_out)


def fit_r2(q: networks.VRN, segments: common.HLData, index: np.ndarray, returns: np.ndarray,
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


def without_episodes(data: dict, held_out: np.ndarray, source: str) -> dict:
    """A loaded dataset without the episodes `held_out`, the others renumbered in order: a
    dataset that load_dataset accepts (its meta records what was held out of which file)."""
    keep = ~np.isin(np.arange(len(data["layout_ids"])), held_out)
    steps = keep[data["episode_ids"]]
    subset = {key: data[key][keep if length == "E" else steps]
              for key, (_, _, length) in {**dataset_io.DATASET_SCHEMA,
                                          **dataset_io.OPTIONAL_SCHEMA}.items() if key in data}
    subset["episode_ids"] = (np.cumsum(keep) - 1)[data["episode_ids"][steps]]
    subset["meta"] = json.dumps({**data["meta"], "held_out_of": source,
                                 "held_out_episodes": len(held_out)})
    return subset


def main(args: Args) -> dict:
    out = harness.run_folder("q_fit", args)
    checkpoints.stage1_entry_or_exit(args)  # refused before any work
    data = dataset_io.load_dataset_or_exit(args.dataset)
    segments = common.hl_dataset(data, harness.discount(args))
    _, held_out = holdout_split(segments, args.holdout_episodes)
    os.makedirs(out, exist_ok=True)
    train_path = os.path.join(out, "train.npz")
    held_out_episodes = np.unique(segments.episodes[held_out])
    dataset_io.save_dataset(train_path, without_episodes(data, held_out_episodes, args.dataset))
    horible_stage2.main(dataclasses.replace(args, dataset=train_path, out=out))

    entry = checkpoints.load_checkpoint_or_exit(os.path.join(out, "checkpoint.pt"))["policy"]
    returns, complete = monte_carlo_returns(segments)
    fit_index = held_out[complete[held_out]]  # the held-out segments with a complete return
    r2, predicted = fit_r2(networks.build_network(entry["hl"]), segments, fit_index, returns,
                           torch.device("cpu"))
    plot_q_fit(os.path.join(out, "q_fit.png"), returns[fit_index], predicted, r2)
    record = {"dataset": args.dataset, "holdout_episodes": args.holdout_episodes,
              "iterations": args.iterations, "kappa": args.kappa, "q_fit_r2": r2,
              "q_fit_segments": len(fit_index)}
    with open(os.path.join(out, "q_fit.json"), "w") as f:
        json.dump(record, f, indent=2)
    print(f"held-out R² of Q against the Monte-Carlo HL returns after {args.iterations} "
          f"iterations: {r2:.3f} ({len(fit_index)} segments of {args.holdout_episodes} episodes); "
          f"wrote {out}/q_fit.json and q_fit.png")
    return record


if __name__ == "__main__":
    main(cli.parse(Args))
