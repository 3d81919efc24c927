"""Checkpoints: what a training script writes and every other script reads.

A checkpoint (CHECKPOINT_FORMAT) holds the algorithm, its Args, the world and physics it was
trained under and a policy entry: a flat network, or the HL, LL and (for BCQ) imitation networks
of a hierarchical policy, each rebuilt by networks.build_network. Loading refuses a file of
another format, another world (when one is asked for), other physics or another algorithm with
one ValueError; the *_or_exit forms end a CLI with one line instead. A checkpoint that names no
world is one of PointMazeNav-v0.
"""

from __future__ import annotations

import hashlib
import os

import torch

from cli import exit_with_error
from common import physics_mismatch
from evaluation import FlatPolicy, Policy, hierarchical_policy
from networks import BCQ_THRESHOLD, VRN, GaussianMLP, Network, build_network
from worlds import DEFAULT_WORLD, POINTMAZENAV, World, get_world


CHECKPOINT_FORMAT = "horible-vrn/1"


def flat_entry(net: Network) -> dict:
    return {"kind": "flat", "net": net.entry()}


def hierarchical_entry(hl: VRN, ll: GaussianMLP, imitation: VRN | None = None,
                       threshold: float = BCQ_THRESHOLD) -> dict:
    return {"kind": "hierarchical", "hl": hl.entry(), "ll": ll.entry(),
            "imitation": None if imitation is None else imitation.entry(), "threshold": threshold}


def policy_from_entry(entry: dict, world: World = POINTMAZENAV) -> Policy:
    """The policy of a checkpoint's entry, acting in `world` (its H)."""
    if entry["kind"] == "flat":
        return FlatPolicy(build_network(entry["net"]))
    imitation = entry["imitation"] and build_network(entry["imitation"])
    return hierarchical_policy(build_network(entry["hl"]), build_network(entry["ll"]), imitation,
                               entry["threshold"], world.subgoal_horizon)


def save_checkpoint(path: str, algorithm: str, args, policy_entry: dict,
                    world: World = POINTMAZENAV, **extra) -> None:
    """Write a checkpoint atomically: weights, Args and what is needed to act."""
    from dataclasses import asdict
    checkpoint = {"format": CHECKPOINT_FORMAT, "algorithm": algorithm, "args": asdict(args),
                  "world": world.name, "physics": world.physics(), "policy": policy_entry,
                  **extra}
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(checkpoint, tmp)
    os.replace(tmp, path)


def checkpoint_world(checkpoint: dict) -> World:
    """The world a loaded checkpoint was trained in."""
    return get_world(checkpoint.get("world", DEFAULT_WORLD))


def load_checkpoint(path: str, algorithms=None, world: World | None = None) -> dict:
    """Load a checkpoint (of `world`, when given); a missing, corrupted or wrong-kind file raises
    one ValueError."""
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many kinds for a file that is not a checkpoint
        raise ValueError(f"{path}: not a readable checkpoint ({type(error).__name__})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    recorded = checkpoint.get("world", DEFAULT_WORLD)
    if world is not None and recorded != world.name:
        raise ValueError(f"{path}: a checkpoint of the world {recorded}, this run is in "
                         f"{world.name} (--world)")
    try:
        recorded_world = get_world(recorded)
    except (ValueError, ImportError) as error:
        raise ValueError(f"{path}: {error}") from None
    mismatch = physics_mismatch(checkpoint.get("physics"), recorded_world.physics())
    if mismatch:
        raise ValueError(f"{path}: {mismatch}")
    if algorithms is not None and checkpoint["algorithm"] not in algorithms:
        raise ValueError(f"{path}: a '{checkpoint['algorithm']}' checkpoint, expected one of "
                         f"{sorted(algorithms)}")
    try:
        policy_from_entry(checkpoint["policy"])
    except (KeyError, TypeError, RuntimeError) as error:
        raise ValueError(f"{path}: corrupted policy ({type(error).__name__}: {error})") from None
    return checkpoint


def load_policy(path: str) -> Policy:
    """Any script's checkpoint -> a policy that `evaluate` runs in the checkpoint's world."""
    checkpoint = load_checkpoint(path)
    return policy_from_entry(checkpoint["policy"], checkpoint_world(checkpoint))


def ll_entry_or_exit(path: str, algorithms, args, flag: str) -> dict:
    """The policy entry of a hierarchical checkpoint whose LL a run builds on (`flag`); its LL must
    take the MLP input that --mlp-input asks for (a chain of runs uses one form)."""
    entry = load_checkpoint_or_exit(path, algorithms, get_world(args.world))["policy"]
    form = entry["ll"]["spec"].get("mlp_input", "relative")
    if form != args.mlp_input:
        exit_with_error(f"{flag} {path}: its LL takes the {form} MLP input, this run has "
                        f"--mlp-input {args.mlp_input}: give every run of a chain the same")
    return entry


def hierarchical_entry_or_exit(path: str, algorithms, args, flag: str) -> dict:
    """The policy entry of a hierarchical checkpoint whose HL and LL a run builds on (`flag`); its
    HL VRN must have the form that --vrn-residual asks for, its LL the --mlp-input."""
    entry = ll_entry_or_exit(path, algorithms, args, flag)
    residual = entry["hl"]["spec"].get("residual")
    if residual != args.vrn_residual:
        exit_with_error(f"{flag} {path}: its HL VRN has residual={residual}, this run has "
                        f"--vrn-residual {args.vrn_residual}: give every run of a chain the same")
    return entry


def stage1_entry_or_exit(args, uses_hl: bool = True) -> dict:
    """The policy entry of the horible_stage1.py checkpoint `--stage1` (of stage 2 and HBCQ); a
    run that takes only its LL (`uses_hl=False`) may have the other VRN form, or be an hhim.py one."""
    if args.stage1 is None:
        exit_with_error("--stage1 PATH (a horible_stage1.py checkpoint) is required")
    if not uses_hl:
        return ll_entry_or_exit(args.stage1, {"stage1", "stage1_init", "hhim"}, args, "--stage1")
    return hierarchical_entry_or_exit(args.stage1, {"stage1", "stage1_init"}, args, "--stage1")


def load_checkpoint_or_exit(path: str, algorithms=None, world: World | None = None) -> dict:
    try:
        return load_checkpoint(path, algorithms, world)
    except ValueError as error:
        exit_with_error(str(error))


def sha256(path: str) -> str:
    """The SHA-256 of a file: a collector checkpoint's, recorded in its datasets and in
    collectors/collectors.json."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()
