"""What a change of the world's physics does to the premise's first half (Sect. 5.1).

It patches physics constants of `env_pointmaze` (`--set NAME=VALUE`) in this process, pre-trains
the collector's LL as `train_collector.py` does (its random-HL phase, `--pretrain-steps` env
steps), and evaluates the prior-following HL and the velocity tie-break HL over that LL on
setting 1, as `benchmarks/collector_premise.py` does. A world change is a recalibration of
everything downstream (collectors, datasets, Table 1); this probe tells which change is worth it.

    python benchmarks/world_probe.py --out runs/probe-world                     # the world as is
    python benchmarks/world_probe.py --set DAMPING_XY=0.15 --out runs/probe-damping
    python benchmarks/world_probe.py --set DAMPING_XY=0.15 ROTATION_GEAR=5 --out runs/probe-both
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import ClassVar

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import checkpoints  # noqa: E402
import cli  # noqa: E402
import collector_premise  # noqa: E402
import env_pointmaze  # noqa: E402
import evaluation  # noqa: E402
import train_collector  # noqa: E402

PHYSICS = ("THRUST_GEAR", "REVERSE_THRUST", "ROTATION_GEAR", "DAMPING_XY", "DAMPING_THETA")


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"pretrain_steps": cli.AT_LEAST_1,
                              "eval_episodes": cli.AT_LEAST_1, "seed": cli.NON_NEGATIVE}
    out: str
    """run folder of the LL pre-training (train_collector.py's --out)"""
    set: tuple[str, ...] = ()
    """physics constants of env_pointmaze to patch, NAME=VALUE (NAME one of THRUST_GEAR,
    REVERSE_THRUST, ROTATION_GEAR, DAMPING_XY, DAMPING_THETA), several after one --set (a second
    --set replaces the first); none: the world as it is"""
    pretrain_steps: int = 300_000
    """env steps of LL pre-training under a random HL (train_collector.py's --hl-learning-starts)"""
    seed: int = 0
    """seed of the pre-training and of the evaluation episodes"""
    eval_episodes: int = 10
    """setting-1 episodes per layout (12 layouts) for each HL"""


def patch_world(assignments) -> dict:
    """Set env_pointmaze's physics constants from NAME=VALUE strings; returns the old values.
    Compiled models are cached per layout, so the cache is cleared."""
    old = {}
    for assignment in assignments:
        name, _, value = assignment.partition("=")
        if name not in PHYSICS:
            cli.exit_with_error(f"--set {assignment}: NAME must be one of {', '.join(PHYSICS)}")
        try:
            number = float(value)
        except ValueError:
            cli.exit_with_error(f"--set {assignment}: VALUE must be a number")
        old[name] = getattr(env_pointmaze, name)
        setattr(env_pointmaze, name, number)
    env_pointmaze._compiled_model.cache_clear()
    return old


def main(args: Args) -> dict:
    patch_world(args.set)
    steps = args.pretrain_steps
    train_collector.main(train_collector.Args(
        total_steps=steps, checkpoint_every=steps, hl_learning_starts=steps,
        ll_learning_ends=steps, seed=args.seed, out=args.out, eval_episodes=args.eval_episodes,
        hl_average_last=1, final_eval_episodes=1))
    entry = checkpoints.load_checkpoint_or_exit(
        os.path.join(args.out, f"checkpoint_{steps:07d}.pt"))["policy"]
    seed = evaluation.eval_seed(args.seed)
    rates = {hl: collector_premise.evaluate_hl(entry, args.eval_episodes, seed, hl)["success_rate"]
             for hl in ("prior", "tie-break")}
    world = ", ".join(args.set) or "the world as it is"
    print(f"{world}: LL pre-trained {steps} env steps (seed {args.seed}); setting 1, "
          f"{12 * args.eval_episodes} episodes: prior-following HL {rates['prior']:.3f}, "
          f"velocity tie-break HL {rates['tie-break']:.3f}")
    return rates


if __name__ == "__main__":
    main(cli.parse(Args))
