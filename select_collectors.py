"""Choose the two collectors of collect_data.py from a train_collector.py run (Sect. 5.2).

`collectors/optimal.pt` is the run's `checkpoint_final.pt` (its last checkpoint if it has none),
`collectors/mediocre.pt` the checkpoint whose setting-1 success during training is nearest
--mediocre-success (ties to the later one). Both are evaluated in the three settings, and
`collectors/collectors.json` records each one's source checkpoint, env steps, sha256 and success.

    python train_collector.py                                 # -> runs/collector-s0
    python select_collectors.py --run runs/collector-s0       # -> collectors/
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from typing import ClassVar

import checkpoints
import cli
import evaluation


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"mediocre_success": cli.UNIT, "eval_episodes": cli.AT_LEAST_1,
                              "seed": cli.NON_NEGATIVE}
    run: str
    """a train_collector.py run folder (its collector.json and checkpoints)"""
    mediocre_success: float = 0.70
    """the setting-1 success of the paper's mediocre collector (Sect. 5.2)"""
    collectors_dir: str = "collectors"
    """where to write optimal.pt, mediocre.pt and collectors.json"""
    eval_episodes: int = 10
    """evaluation episodes per layout in each setting (12 layouts: 120 per setting)"""
    seed: int = 0
    """the evaluation seed, as a training run's --seed (evaluation.eval_seed)"""


def main(args: Args) -> None:
    try:
        with open(os.path.join(args.run, "collector.json")) as f:
            record = json.load(f)
        history = record["checkpoints"]
    except (OSError, ValueError, KeyError) as error:
        cli.exit_with_error(f"--run {args.run}: no readable collector.json ({error})")
    chosen = {"optimal": record.get("final", history[-1]),
              "mediocre": min(history, key=lambda h: (abs(h["success_setting_1"]
                                                          - args.mediocre_success),
                                                      -h["env_steps"]))}
    os.makedirs(args.collectors_dir, exist_ok=True)
    summary = {}
    for quality, point in chosen.items():
        target = os.path.join(args.collectors_dir, f"{quality}.pt")
        shutil.copyfile(os.path.join(args.run, point["checkpoint"]), target)
        policy = checkpoints.load_policy(target)
        rates = evaluation.evaluate_settings(policy, args.eval_episodes,
                                             evaluation.eval_seed(args.seed))
        summary[quality] = {"source": point["checkpoint"], "env_steps": point["env_steps"],
                            "sha256": checkpoints.sha256(target),
                            "success_during_training": point["success_setting_1"],
                            "success": {f"setting_{k}": r["success_rate"]
                                        for k, r in rates.items()},
                            "episodes_per_setting": 12 * args.eval_episodes}
        print(f"{target}: {point['checkpoint']}, success " + ", ".join(
            f"setting {k}: {r['success_rate']:.3f}" for k, r in rates.items()))
    with open(os.path.join(args.collectors_dir, "collectors.json"), "w") as f:
        json.dump({"run": args.run, **summary}, f, indent=2)


if __name__ == "__main__":
    main(cli.parse(Args))
