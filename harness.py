"""What every training script shares: its arguments, seeding, device, --eval-only, and the
bookkeeping of its run folder (evaluations, TensorBoard, checkpoint.pt, results.json).

A training script's `main` makes a `Run` before any work, calls `run.evaluate` with its policy
entry every --eval-every iterations and `run.finish` with it at the end. Every evaluation runs
both protocols (evaluation.PROTOCOLS); per protocol, the best evaluation (the highest setting-1
success) and the last go into results.json, and the best one's policy into best_PROTOCOL.pt.
Usage and options: docs/algorithms.md.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import numpy as np
import torch

from checkpoints import load_checkpoint_or_exit, policy_from_entry, save_checkpoint
from cli import (AT_LEAST_1, NON_NEGATIVE, POSITIVE, UNIT, UNIT_OPEN_LOW, Range, check_writable,
                 exit_with_error, unset)
from common import NUM_DATA_LAYOUTS, HLData, hl_transitions
from dataset_io import MINARI_PREFIX, load_dataset_or_exit
from evaluation import PROTOCOLS, Policy, eval_seed, evaluate_settings
from networks import BCQ_THRESHOLD, VALUE_SCALE, bcq_constraint_shares, device_of
from env_pointmaze import SETTINGS_REVISION
from worlds import DEFAULT_WORLD, POINTMAZENAV, World, WorldName, get_world


@dataclass
class TrainArgs:
    RANGES: ClassVar[dict] = {"iterations": AT_LEAST_1, "batch_size": AT_LEAST_1,
                              "seed": NON_NEGATIVE, "eval_every": AT_LEAST_1,
                              "eval_episodes": AT_LEAST_1,
                              "eval_layouts": Range(1, NUM_DATA_LAYOUTS)}
    dataset: str = "optimal.npz"
    """the dataset to learn from: an .npz (collect_data.py writes one), or minari:NAME from the
    local Minari store (export_minari.py)"""
    world: WorldName = DEFAULT_WORLD
    """the world of the dataset and of the evaluations: pointmazenav (PointMazeNav-v0) or a
    Gymnasium-Robotics PointMaze maze (pip install -e ".[pointmaze]"; worlds.py)"""
    iterations: int = 10000
    """gradient steps"""
    batch_size: int = 256
    """samples per gradient step"""
    seed: int = 0
    """seed of the network initialisation and of the batches"""
    cuda: bool = False
    """train on the GPU (evaluation rollouts run on the CPU either way)"""
    eval_every: int = 2500
    """evaluate in the three settings every this many iterations (and at the end)"""
    eval_episodes: int = 10
    """evaluation episodes per layout in each setting (12 layouts: 120 per setting; PointMaze
    worlds run as many)"""
    eval_layouts: int = NUM_DATA_LAYOUTS
    """evaluate on the first this many of each setting's 12 layouts (Sect. 5.4 has all 12; fewer:
    a quicker, coarser check; PointMaze worlds: this many times --eval-episodes pairs)"""
    out: Annotated[str | None, unset("PATH")] = None
    """run folder for checkpoint.pt and results.json (default: runs/ALGORITHM-DATASET-sSEED)"""
    overwrite: bool = False
    """replace the finished run (checkpoint.pt, results.json) that --out may hold"""
    eval_only: bool = False
    """only evaluate --checkpoint in the three settings and print the success rates"""
    checkpoint: Annotated[str | None, unset("PATH")] = None
    """the checkpoint that --eval-only evaluates (with --eval-only only)"""
    mlp_input: Literal["relative", "paper"] = "relative"
    """the MLP input (common.mlp_input): relative (the offset within the tile, the target minus
    the position, the velocities, cos/sin of the heading, the 8 occupancies) or paper (Sect. 5.1:
    the state s, the target tile's index, the 8 occupancies; standardised by the dataset's
    statistics, which the checkpoint keeps); a run that builds on another's checkpoint needs the
    form of that checkpoint"""


@dataclass
class VRNArgs(TrainArgs):
    """The arguments of a script whose policy has a VRN."""

    vrn_residual: bool = False
    """the residual VRN (the prior crop plus a learned correction), an ablation (bc.py: with
    --arch vrn only); default: the refined-value VRN of Sect. 3.3 (networks.VRN)"""


@dataclass
class BCQArgs(VRNArgs):
    """The HL offline RL of horible_stage2.py and hbcq.py; defaults of discrete BCQ (sfujim/BCQ)."""

    RANGES: ClassVar[dict] = {**TrainArgs.RANGES, "learning_rate": POSITIVE, "gamma": UNIT,
                              "tau": UNIT_OPEN_LOW, "threshold": UNIT, "kappa": POSITIVE}

    stage1: Annotated[str | None, unset("PATH")] = None
    """a horible_stage1.py checkpoint (stage1/stage1_init): its LL pi; stage 2 also uses its HL
    (hbcq.py without --init-from-stage1 also takes an hhim.py checkpoint's LL, an ablation)"""
    batch_size: int = 64
    """HL segments per gradient step"""
    learning_rate: float = 3e-4
    """Adam learning rate alpha_BCQ"""
    gamma: Annotated[float | None, unset("FLOAT")] = None
    """discount gamma of r^Z and gamma^Z (Eq. 5), per env step (default: the world's, 0.99 in
    PointMazeNav-v0)"""
    tau: float = 0.005
    """Polyak rate of the target network, every step (Alg. 2, l. 17)"""
    threshold: float = BCQ_THRESHOLD
    """tau_BCQ of Eq. (11): o is allowed where omega(o | z) / max omega >= this (0: every o, Q's
    own argmax)"""
    kappa: float = VALUE_SCALE
    """kappa of the Huber loss l_kappa of Eq. (13): quadratic for TD errors below it, linear
    above; the VRN's value unit (returns are -1 per step), calibrated on the held-out fit of Q
    (docs/algorithms.md, horible_stage2.py)"""


def seed_everything(seed: int) -> None:
    import random
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def world_of(args: TrainArgs) -> World:
    """The world of --world; a PointMaze world without gymnasium-robotics exits in one line."""
    try:
        return get_world(args.world)
    except ImportError as error:
        exit_with_error(f"--world {args.world}: {error}")


def load_training_data(args: TrainArgs) -> dict:
    """The dataset of --dataset, of the world of --world (a mismatch exits in one line)."""
    return load_dataset_or_exit(args.dataset, world_of(args))


def discount(args) -> float:
    """--gamma, or the world's discount per step."""
    return world_of(args).gamma if args.gamma is None else args.gamma


def train_device(args: TrainArgs) -> torch.device:
    if args.cuda and not torch.cuda.is_available():
        exit_with_error("--cuda given but no CUDA device is available")
    return torch.device("cuda" if args.cuda else "cpu")


def eval_policy_settings(policy: Policy, args: TrainArgs) -> dict:
    """{protocol: {"setting_S": success rate}} of `policy` in settings 1-3 (Sect. 5.4) under
    both protocols."""
    return {protocol: {f"setting_{s}": r["success_rate"] for s, r in
                       evaluate_settings(policy, args.eval_episodes, eval_seed(args.seed),
                                         protocol, world_of(args), args.eval_layouts).items()}
            for protocol in PROTOCOLS}


def eval_only(args: TrainArgs, algorithms) -> None:
    """--eval-only: evaluate a checkpoint of one of `algorithms` and print its success rates."""
    if args.checkpoint is None:
        exit_with_error("--eval-only needs --checkpoint PATH")
    world = world_of(args)
    checkpoint = load_checkpoint_or_exit(args.checkpoint, algorithms, world)
    rates = eval_policy_settings(policy_from_entry(checkpoint["policy"], world), args)
    print(json.dumps({"checkpoint": args.checkpoint, "success_rate": rates}))


CONSTRAINT_STATES = 4000  # segment starts on which stage 2 and HBCQ measure their constraint


def bcq_constraint(q, imitation, segments: HLData, threshold: float) -> dict:
    """networks.bcq_constraint_shares of Q and the imitation model at the start states of
    CONSTRAINT_STATES segments (all, if fewer) drawn with a fixed seed, for results.json."""
    index = np.random.default_rng(0).permutation(len(segments))[:CONSTRAINT_STATES]
    z = hl_transitions(segments, index, device_of(q))[0]
    with torch.no_grad():
        return {"states": len(index), "threshold": threshold,
                **bcq_constraint_shares(q.scores(z), imitation.scores(z), threshold)}


def tensorboard_writer(folder: str):
    """A TensorBoard SummaryWriter logging into `folder`, or None when tensorboard is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(folder)


RUN_FILES = ("checkpoint.pt", "results.json")  # what a finished run folder holds


def best_evaluation(curve: list, protocol: str) -> dict:
    """A run's best policy under `protocol`: the evaluation with the highest setting-1 success
    (the layouts of the data), ties to the later one; its three settings are reported together."""
    return max(reversed(curve), key=lambda point: point[protocol]["setting_1"])


def run_folder(algorithm: str, args: TrainArgs) -> str:
    """A run's folder: --out, or runs/ALGORITHM-DATASET-sSEED; refused in one line when it holds
    a finished run (unless --overwrite) or cannot be written."""
    stem = os.path.splitext(os.path.basename(args.dataset.removeprefix(MINARI_PREFIX)))[0]
    out = args.out or os.path.join("runs", f"{algorithm}-{stem}-s{args.seed}")
    finished = [name for name in RUN_FILES if os.path.exists(os.path.join(out, name))]
    if finished and not args.overwrite:
        exit_with_error(f"{out} holds a finished run ({', '.join(finished)}): pass "
                        "--overwrite to replace it, or another --out")
    check_writable(out, "--out", folder=True)
    return out


class Run:
    """Bookkeeping of one training run: run folder, TensorBoard when installed, evaluations
    (per protocol the best and the last), `checkpoint.pt` (the last policy), `best_PROTOCOL.pt`
    and `results.json`.

    Made before any work (its wall time counts from then): it refuses a folder that cannot be
    written, and one that holds a finished run unless --overwrite. The folder itself is made at
    the first log, so that a run refused later (a bad dataset) leaves nothing behind."""

    def __init__(self, algorithm: str, args: TrainArgs):
        if args.checkpoint is not None:
            exit_with_error("--checkpoint is what --eval-only evaluates; a training run takes none")
        self.algorithm, self.args, self.start = algorithm, args, time.time()
        self.world = world_of(args)
        self.out = run_folder(algorithm, args)
        self.opened, self.writer = False, None
        self.curve: list = []
        self.last_logged: dict = {}  # each logged scalar's last value, kept in results.json

    def _open(self) -> None:
        """Make the run folder and its TensorBoard writer, once; the event files of a run that
        --overwrite replaces go first, so that TensorBoard shows this run alone."""
        if self.opened:
            return
        self.opened = True
        os.makedirs(self.out, exist_ok=True)
        for name in os.listdir(self.out) if self.args.overwrite else ():
            if name.startswith("events.out.tfevents."):
                os.remove(os.path.join(self.out, name))
        self.writer = tensorboard_writer(self.out)

    def log(self, iteration: int, scalars: dict) -> None:
        self._open()
        self.last_logged.update({tag: float(value) for tag, value in scalars.items()
                                 if not tag.startswith("eval_")})
        if self.writer is not None:
            for tag, value in scalars.items():
                self.writer.add_scalar(tag, value, iteration)

    def evaluate(self, iteration: int, policy_entry: dict) -> dict:
        """Evaluate the policy of `policy_entry` (as a checkpoint reloads it) under both
        protocols; a new best under a protocol is saved to best_PROTOCOL.pt."""
        rates = eval_policy_settings(policy_from_entry(policy_entry, self.world), self.args)
        self.curve.append({"iteration": iteration, **rates})
        self._open()
        for protocol in PROTOCOLS:
            self.log(iteration, {f"eval_{protocol}/success_{k}": r
                                 for k, r in rates[protocol].items()})
            if best_evaluation(self.curve, protocol)["iteration"] == iteration:
                save_checkpoint(os.path.join(self.out, f"best_{protocol}.pt"), self.algorithm,
                                self.args, policy_entry, self.world, iteration=iteration,
                                protocol=protocol)
        from tqdm import tqdm
        tqdm.write(f"[{self.algorithm}] iteration {iteration}: success " + ", ".join(
            f"{protocol} " + " ".join(f"s{k[-1]}={r:.3f}" for k, r in rates[protocol].items())
            for protocol in PROTOCOLS))
        return rates

    def finish(self, policy_entry: dict, **extra) -> dict:
        """Save checkpoint.pt (the last policy) and results.json: per protocol the best
        evaluation (best_evaluation) and the last, each with its three settings."""
        if not self.curve:
            raise RuntimeError("finish() before any evaluation")
        save_checkpoint(os.path.join(self.out, "checkpoint.pt"), self.algorithm, self.args,
                        policy_entry, self.world)
        protocols = {}
        for protocol in PROTOCOLS:
            best = best_evaluation(self.curve, protocol)
            protocols[protocol] = {"best": best[protocol], "best_iteration": best["iteration"],
                                   "last": self.curve[-1][protocol]}
        results = {"algorithm": self.algorithm, "dataset": self.args.dataset, "seed": self.args.seed,
                   "world": self.world.name, "mlp_input": self.args.mlp_input,
                   **({"settings_revision": SETTINGS_REVISION} if self.world is POINTMAZENAV
                      else {}), **protocols, "curve": self.curve,
                   "wall_time_s": round(time.time() - self.start, 1),
                   "last_logged": self.last_logged, **extra}
        tmp = os.path.join(self.out, "results.json.tmp")
        with open(tmp, "w") as f:
            json.dump(results, f, indent=2)
        os.replace(tmp, os.path.join(self.out, "results.json"))
        if self.writer is not None:
            self.writer.close()
        headline = PROTOCOLS[0]
        print(f"[{self.algorithm}] wrote {self.out}/checkpoint.pt and results.json ({headline}: "
              f"best {results[headline]['best']}, last {results[headline]['last']}, "
              f"{results['wall_time_s']} s)")
        return results
