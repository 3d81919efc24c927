"""HORIBLe-VRN stage 1: hierarchical imitation by EM (Sect. 4.3, Alg. 2 lines 1-12).

The HL actions o_{h_i} of the segments are latent. Each iteration samples a batch of segments,
computes their posteriors p(o | D_{h_i}, Theta^old) by Eq. (4) under the current parameters (the
E-step), and takes one Adam step on the posterior-weighted log-likelihoods of the Soft-VRN HL
policy (Eq. 8, every k_HL iterations) and of the LL policy (Eq. 9, every k_LL iterations).
`--init` starts from an HHIM checkpoint ("Stage 1 w init", Alg. 2 stage 0.5), otherwise from a
random initialisation ("Stage 1"). As a diagnostic only, each evaluation reports how often the
posterior's argmax is the expert's HL action (`expert_options`, never trained on), also up to
the best permutation of the options.

    python hhim.py --dataset optimal.npz --iterations 2500 --out runs/hhim_init-optimal-s0
    python horible_stage1.py --dataset optimal.npz --init runs/hhim_init-optimal-s0/checkpoint.pt
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np
import torch
from tqdm import tqdm, trange

import checkpoints
import cli
import common
import evaluation
import harness
import networks

ALGORITHMS = {False: "stage1", True: "stage1_init"}  # keyed by whether --init is given


@dataclass
class Args(harness.VRNArgs):
    RANGES: ClassVar[dict] = {**harness.VRNArgs.RANGES, "learning_rate_hl": cli.POSITIVE,
                              "learning_rate_ll": cli.POSITIVE, "k_hl": cli.AT_LEAST_1,
                              "k_ll": cli.AT_LEAST_1, "accuracy_segments": cli.AT_LEAST_1}
    init: Annotated[str | None, cli.unset("PATH")] = None
    """an hhim.py checkpoint whose HL and LL weights initialise Theta (default: random init)"""
    batch_size: int = 256
    """HL segments per iteration (each with up to H LL steps)"""
    learning_rate_hl: float = 3e-4
    """Adam learning rate alpha_HL of the HL VRN"""
    learning_rate_ll: float = 3e-4
    """Adam learning rate alpha_LL of the LL MLP"""
    k_hl: int = 1
    """an HL gradient step every k_HL iterations (Alg. 2, l. 4)"""
    k_ll: int = 1
    """an LL gradient step every k_LL iterations (Alg. 2, l. 7)"""
    accuracy_segments: int = 20000
    """size of the fixed random subset of segments on which the option recovery is measured"""


def em_losses(hl: networks.VRN, ll: networks.GaussianMLP, segments: common.HLData,
              index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One EM iteration's losses on segments `index`: the E-step's posteriors (Eq. 4, under the
    current parameters Theta^old, without gradient), the HL loss (Eq. 8) and the LL loss (Eq. 9)
    they weight. Returns (hl_loss, ll_loss, posterior)."""
    log_omega, log_likelihood = common.segment_log_likelihoods(hl, ll, segments, index)
    with torch.no_grad():
        posterior = common.option_posterior(log_omega, log_likelihood)  # Eq. (4), Theta^old
    hl_loss = -(posterior * log_omega).sum(-1).mean()  # Eq. (8)
    ll_loss = -(posterior * log_likelihood).sum(-1).mean()  # Eq. (9)
    return hl_loss, ll_loss, posterior


def option_recovery(hl: networks.VRN, ll: networks.GaussianMLP, segments: common.HLData,
                    index: np.ndarray) -> dict:
    """Diagnostics: agreement of the posterior's argmax (Eq. 4) with the expert's HL actions
    ({} for a dataset without expert options)."""
    if segments.expert_options is None:
        return {}
    predicted = common.segment_posteriors(hl, ll, segments, index).argmax(axis=1)
    expert = segments.expert_options[index]
    best, permutation = common.best_permutation_accuracy(predicted, expert)
    return {"option_accuracy": float((predicted == expert).mean()),
            "option_accuracy_best_permutation": best, "best_permutation": list(permutation)}


def main(args: Args) -> None:
    if args.eval_only:
        return harness.eval_only(args, set(ALGORITHMS.values()))
    run = harness.Run(ALGORITHMS[args.init is not None], args)
    harness.seed_everything(args.seed)
    device = harness.train_device(args)
    torch.set_flush_denormal(True)  # posteriors of ~1e-40 (denormals) slow the LL backward 2x
    if args.init is None:
        hl = networks.VRN(residual=args.vrn_residual)
        ll = networks.GaussianMLP(mlp_input=args.mlp_input)
    else:
        entry = checkpoints.hierarchical_entry_or_exit(args.init, {"hhim"}, args, "--init")
        hl, ll = networks.build_network(entry["hl"]), networks.build_network(entry["ll"])
    segments = common.hl_dataset(harness.load_training_data(args),
                                 horizon=harness.world_of(args).subgoal_horizon)
    if args.init is None:
        ll.fit_input(segments.ll_statistics_inputs(args.mlp_input))
    hl, ll = hl.to(device).train(), ll.to(device).train()
    if segments.expert_options is None:
        tqdm.write(f"[{run.algorithm}] the dataset has no expert options: no option recovery")
    accuracy_index = np.random.default_rng(evaluation.EVAL_SEED).choice(
        len(segments), size=min(args.accuracy_segments, len(segments)), replace=False)

    optimizer_hl = torch.optim.Adam(hl.parameters(), lr=args.learning_rate_hl)
    optimizer_ll = torch.optim.Adam(ll.parameters(), lr=args.learning_rate_ll)
    rng = np.random.default_rng(args.seed)

    for iteration in trange(1, args.iterations + 1, desc=run.algorithm, mininterval=2):
        index = rng.integers(len(segments), size=args.batch_size)  # Alg. 2, l. 3
        hl_loss, ll_loss, posterior = em_losses(hl, ll, segments, index)  # Alg. 2, l. 3-8
        optimizer_hl.zero_grad()
        optimizer_ll.zero_grad()
        (hl_loss + ll_loss).backward()
        if iteration % args.k_hl == 0:
            optimizer_hl.step()  # Alg. 2, l. 5
        if iteration % args.k_ll == 0:
            optimizer_ll.step()  # Alg. 2, l. 8; Theta^old <- Theta^D (l. 10) by the next E-step
        if iteration % 100 == 0:
            run.log(iteration, {"losses/hl_nll": hl_loss.item(), "losses/ll_nll": ll_loss.item(),
                                "charts/posterior_max": posterior.max(-1).values.mean().item()})
        if iteration % args.eval_every == 0 or iteration == args.iterations:
            run.evaluate(iteration, checkpoints.hierarchical_entry(hl, ll))
            hl.eval()
            ll.eval()
            recovery = option_recovery(hl, ll, segments, accuracy_index)
            run.log(iteration, {f"diagnostics/{k}": v for k, v in recovery.items()
                                if k != "best_permutation"})
            if recovery:
                tqdm.write(f"[{run.algorithm}] iteration {iteration}: option recovery "
                           f"{recovery['option_accuracy']:.3f}, best permutation "
                           f"{recovery['option_accuracy_best_permutation']:.3f} "
                           f"{recovery['best_permutation']}")
            hl.train()
            ll.train()
    run.finish(checkpoints.hierarchical_entry(hl, ll), **recovery)


if __name__ == "__main__":
    main(cli.parse(Args))
