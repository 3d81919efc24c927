"""Collect the demonstration datasets of Sect. 5.2: 20 rollouts of each setting-1 pair.

The collector is a hierarchical policy that fits the paper's generative model (Fig. 2): it takes
HL decisions exactly where Algorithm 1 puts segment starts (episode start, tile change, H steps),
from z^I, and its LL sees only `common.ll_features` (state, sub-goal tile, 8 neighbour
occupancies). By default it is the committed checkpoint of train_collector.py for the quality
(`collectors/optimal.pt`: the final weights; `collectors/mediocre.pt`: the intermediate
checkpoint nearest 70 % success), acting deterministically: HL argmax, LL tanh(mean), the way
those checkpoints' success rates were measured. `--collector scripted` is the scripted expert
(HL: the prior's best neighbour, or a random direction 42 % of the time for mediocre; LL: a
controller), kept for tests and comparison.

In a Gymnasium-Robotics PointMaze world (`--world pointmaze-large`, worlds.py) the collector is
scripted, in the manner of the D4RL generation: the HL follows the prior (mediocre: a random
direction 42 % of the time), the LL is a waypoint PD controller towards the sub-goal cell's centre
(the goal point in the goal cell) with Gaussian action noise, and episodes end at success.

Two axes of sub-optimality can be added to any collector (`suboptimal`), each seeded from
--seed: `--hl-epsilon EPS`, at each HL decision with probability EPS a uniformly random option
among those that do not point into a wall replaces the collector's own (`expert_options` records
the option executed); `--ll-noise SIGMA`, Gaussian noise of std SIGMA added to the LL's actions,
clipped to [-1, 1] (the HL untouched). The dataset's meta records both.

    python collect_data.py --quality optimal           # -> optimal.npz
    python collect_data.py --quality mediocre          # -> mediocre.npz
    python collect_data.py --world pointmaze-large --out pm-large-optimal.npz
    python collect_data.py --collector runs/collector-s0/checkpoint_0400000.pt --out x.npz
    python collect_data.py --quality optimal --minari horible/optimal-v0   # also into Minari
    python collect_data.py --quality optimal --hl-epsilon 0.3 --out optimal-hl0.3.npz
    python collect_data.py --quality optimal --ll-noise 0.2 --out optimal-ll0.2.npz
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import numpy as np
from tqdm import tqdm

import checkpoints
import cli
import common
import dataset_io
import env_pointmaze
import evaluation
import harness
import networks
import worlds

MEDIOCRE_RANDOM_HL = 0.42  # probability that the mediocre expert's HL picks a random direction
HL_EPSILON_STREAM, LL_NOISE_STREAM = 2, 3  # their generators: default_rng([--seed, stream])
COLLECTORS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "collectors")


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"rollouts_per_pair": cli.AT_LEAST_1,
                              "pairs_per_layout": cli.AT_LEAST_1, "seed": cli.NON_NEGATIVE,
                              "batch": cli.AT_LEAST_1, "eval_episodes": cli.NON_NEGATIVE,
                              "hl_epsilon": cli.UNIT, "ll_noise": cli.NON_NEGATIVE}
    world: worlds.WorldName = worlds.DEFAULT_WORLD
    """the world to collect in: pointmazenav (PointMazeNav-v0) or a Gymnasium-Robotics PointMaze
    maze, where the collector is the scripted waypoint controller"""
    quality: Literal["optimal", "mediocre"] = "optimal"
    """which committed collector (collectors/QUALITY.pt) collects; with --collector scripted:
    the scripted expert's HL follows the prior (optimal) or is random 42 % of the time (mediocre)"""
    collector: Annotated[str | None, cli.unset("PATH")] = None
    """'scripted', or a train_collector.py checkpoint (default: collectors/QUALITY.pt)"""
    out: Annotated[str | None, cli.unset("PATH")] = None
    """where to write the dataset (default: QUALITY.npz)"""
    rollouts_per_pair: Annotated[int | None, cli.unset("INT")] = None
    """rollouts of each setting-1 start/goal pair (default: 20 in PointMazeNav-v0, 25 pairs on
    each of 12 layouts; 6 in a PointMaze world, whose maze has about 1000 pairs)"""
    pairs_per_layout: Annotated[int | None, cli.unset("INT")] = None
    """collect on the first this many of each data layout's setting-1 pairs (default: all)"""
    seed: int = 0
    """seed of the start states, of the mediocre expert's HL noise, and of --hl-epsilon's and
    --ll-noise's draws"""
    batch: int = 500
    """episodes stepped together in lockstep"""
    hl_epsilon: float = 0.0
    """in [0, 1]: at each HL decision, with this probability a uniformly random option among
    those that do not point into a wall replaces the collector's (expert_options records the
    option executed)"""
    ll_noise: float = 0.0
    """>= 0: std of Gaussian noise added to the LL's actions, clipped to [-1, 1] (HL untouched)"""
    eval_episodes: int = 10
    """after collecting, evaluate the collector (with its --hl-epsilon and --ll-noise) on this
    many episodes per layout in each setting (0: skip)"""
    minari: Annotated[str | None, cli.unset("ID")] = None
    """also write the dataset into the local Minari store ($MINARI_DATASETS_PATH) as this dataset
    id, e.g. horible/optimal-v0 (pip install -e ".[minari]"; docs/datasets.md)"""


SPEED_CAP = 3.0  # the expert LL's desired speed is capped here (tiles/s)
POSITION_GAIN = 4.0  # desired velocity = POSITION_GAIN * (target centre - position), capped
VELOCITY_GAIN = 3.0  # desired acceleration = VELOCITY_GAIN * (desired - current velocity)
HEADING_GAIN, SPIN_GAIN = 40.0, 8.0  # PD on the wrapped heading error (rad/s^2 per rad, per rad/s)
TURN_FIRST_SPEED, TURN_FIRST_ANGLE = 0.5, np.pi / 4  # below this speed, no forward thrust until
# the heading is within this angle of the desired acceleration: turn first, then go


def controller(features: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
    """The expert LL: fly to the target tile centre at a capped speed, steering the heading
    (deterministic: `noise`, the evaluation protocol's, is not used).

    Desired velocity towards the target (capped at SPEED_CAP), desired acceleration to reach it,
    heading turned towards that acceleration (PD on the wrapped angle error), thrust = the
    acceleration's projection on the heading, mapped back through the env's piecewise-linear
    thrust (a negative acceleration needs 1 / REVERSE_THRUST times the action). Nearly at rest
    (below TURN_FIRST_SPEED) it turns before thrusting forward: with the weak rotation motor,
    thrust during a slow turn would leave a sideways drift that little damping keeps.
    """
    cos_t, sin_t = features[:, 2], features[:, 3]
    velocity, spin, to_target = features[:, 4:6], features[:, 6], features[:, 7:9]
    desired_velocity = POSITION_GAIN * to_target
    speed = np.linalg.norm(desired_velocity, axis=1, keepdims=True)
    desired_velocity *= np.minimum(1.0, SPEED_CAP / np.maximum(speed, 1e-6))
    accel = VELOCITY_GAIN * (desired_velocity - velocity)
    heading_error = env_pointmaze.wrap_angle(
        np.arctan2(accel[:, 1], accel[:, 0]) - np.arctan2(sin_t, cos_t))
    thrust = (accel[:, 0] * cos_t + accel[:, 1] * sin_t) / env_pointmaze.THRUST_GEAR
    turn_first = ((np.linalg.norm(velocity, axis=1) < TURN_FIRST_SPEED)
                  & (np.abs(heading_error) > TURN_FIRST_ANGLE))
    thrust = np.where(turn_first, np.minimum(thrust, 0.0), thrust)
    thrust = np.where(thrust >= 0, thrust, thrust / env_pointmaze.REVERSE_THRUST)
    rotation = (HEADING_GAIN * heading_error - SPIN_GAIN * spin) / env_pointmaze.ROTATION_GEAR
    return np.clip(np.stack([thrust, rotation], axis=1), -1.0, 1.0)


WAYPOINT_GAINS = (10.0, 1.0)  # PointMaze's LL: a = Kp (target - position) - Kd velocity (D4RL's)
WAYPOINT_NOISE = 0.3  # standard deviation of its Gaussian action noise


def waypoint_controller(seed: int):
    """The PointMaze expert LL on the relative MLP input (common.ll_features): PD control of the
    x/y forces towards the target (the sub-goal cell's centre, or the goal point), plus noise."""
    rng = np.random.default_rng([seed, 1])

    def act(features: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        to_target, velocity = features[:, 7:9], features[:, 4:6]
        action = WAYPOINT_GAINS[0] * to_target - WAYPOINT_GAINS[1] * velocity
        return np.clip(action + WAYPOINT_NOISE * rng.standard_normal(action.shape), -1.0, 1.0)
    return act


def expert(quality: str, seed: int,
           world: worlds.World = worlds.POINTMAZENAV) -> evaluation.HierarchicalPolicy:
    random_prob = MEDIOCRE_RANDOM_HL if quality == "mediocre" else 0.0
    low_level = controller if world is worlds.POINTMAZENAV else waypoint_controller(seed)
    return evaluation.HierarchicalPolicy(evaluation.PriorFollowingHL(random_prob, seed),
                                         low_level, world.subgoal_horizon)


def collector_path(args: Args) -> str:
    """'scripted' or the checkpoint that collects; a missing or wrong checkpoint exits. Without
    --collector and without a committed collectors/QUALITY.pt, the scripted expert, announced;
    in a PointMaze world, the scripted expert always."""
    if args.world != worlds.DEFAULT_WORLD:
        if args.collector not in (None, "scripted"):
            cli.exit_with_error(f"--collector {args.collector}: in --world {args.world} the "
                                "collector is the scripted one")
        return "scripted"
    path = args.collector or os.path.join(COLLECTORS, f"{args.quality}.pt")
    if args.collector is None and not os.path.exists(path):
        print(f"{os.path.relpath(path)} not found: collecting with the scripted expert "
              "(--collector scripted)")
        path = "scripted"
    if path != "scripted":
        entry = checkpoints.load_checkpoint_or_exit(path)["policy"]
        if entry["kind"] != "hierarchical":
            cli.exit_with_error(f"{path}: not a hierarchical policy")
    return path


def suboptimal(policy: evaluation.HierarchicalPolicy, hl_epsilon: float, ll_noise: float,
               seed: int) -> evaluation.HierarchicalPolicy:
    """`policy` with the two axes of sub-optimality (both 0: `policy` itself). HL: at each decision,
    with probability `hl_epsilon` a uniformly random option among those whose neighbour tile is
    not a wall (networks.walls_of z^I, the cells a masking VRN gives WALL_SCORE) replaces the
    policy's; the HierarchicalPolicy records the option executed. LL: Gaussian noise of std
    `ll_noise` on its actions, clipped to [-1, 1]. Each draws from its own generator seeded by
    `seed`, so the HL draws do not depend on `ll_noise`, nor the LL draws on `hl_epsilon`."""
    if hl_epsilon == 0 and ll_noise == 0:
        return policy
    hl_rng, ll_rng = (np.random.default_rng([seed, stream])
                      for stream in (HL_EPSILON_STREAM, LL_NOISE_STREAM))

    def choose_options(z_input: np.ndarray) -> np.ndarray:
        options = np.array(policy.choose_options(z_input), dtype=np.int64)
        rows = np.flatnonzero(hl_rng.random(len(options)) < hl_epsilon)
        random, some = networks.random_free_options(z_input[rows], hl_rng)
        options[rows[some]] = random[some]
        return options

    def low_level(features: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        actions = np.asarray(policy.low_level(features, noise), dtype=np.float32)
        noisy = actions + ll_noise * ll_rng.standard_normal(actions.shape)
        return np.clip(noisy, -1.0, 1.0).astype(np.float32)

    return evaluation.HierarchicalPolicy(
        choose_options if hl_epsilon > 0 else policy.choose_options,
        low_level if ll_noise > 0 else policy.low_level, policy.horizon, policy.mlp_input)


def collecting_policy(path: str, quality: str, seed: int,
                      world: worlds.World = worlds.POINTMAZENAV, hl_epsilon: float = 0.0,
                      ll_noise: float = 0.0) -> evaluation.HierarchicalPolicy:
    policy = expert(quality, seed, world) if path == "scripted" else checkpoints.load_policy(path)
    return suboptimal(policy, hl_epsilon, ll_noise, seed)


def diagnostics(data: dict, world: worlds.World = worlds.POINTMAZENAV) -> dict:
    """How the data's HL decisions (Alg. 1 segment starts) relate to what learners can infer:
    the agreement of the heuristic labels (common.heuristic_labels) with the collector's own HL
    actions, the share of decisions not among the prior's best neighbours (ties agree), and the
    steps per tile change (what a world's H and discount are calibrated on, worlds.py)."""
    segments = common.hl_dataset(data, horizon=world.subgoal_horizon)
    start_priors = segments.start_priors()
    chosen = np.take_along_axis(start_priors, segments.expert_options[:, None], axis=1)[:, 0]
    return {"label_agreement": float((segments.labels == segments.expert_options).mean()),
            "differs_from_prior": float((chosen < start_priors.max(axis=1)).mean()),
            "hl_decisions": len(segments),
            "steps_per_tile_change": float(len(data["actions"]) / np.sum(
                (common.tiles_of(data["observations"][:, :2])
                 != common.tiles_of(data["next_observations"][:, :2])).any(axis=1)))}


def collect(args: Args) -> dict:
    """Roll the expert out on every setting-1 pair `rollouts_per_pair` times; the dataset dict."""
    world = worlds.get_world(args.world)
    own = world is worlds.POINTMAZENAV
    rollouts = args.rollouts_per_pair or (20 if own else 6)
    episodes = [pair for pairs in worlds.pairs_by_layout(world.pairs(1)).values()
                for pair in pairs[:args.pairs_per_layout] for _ in range(rollouts)]
    path = collector_path(args)
    policy = collecting_policy(path, args.quality, args.seed, world, args.hl_epsilon,
                               args.ll_noise)
    parts: dict = {}  # per recorded key (rollout's transitions) the per-episode arrays
    successes, layout_ids, goals = [], [], []
    with tqdm(total=len(episodes), desc=f"collect {args.quality}", unit="ep") as bar:
        for start in range(0, len(episodes), args.batch):
            chunk = episodes[start:start + args.batch]
            result = evaluation.rollout(policy, chunk, seed=args.seed * 10**6 + start,
                                        record=True, world=world)
            for key, arrays in result.transitions.items():
                parts.setdefault(key, []).extend(arrays)
            successes.extend(result.successes.tolist())
            layout_ids.extend(lid for lid, _, _ in chunk)
            goals.extend(g for _, _, g in chunk)
            bar.update(len(chunk))
            bar.set_postfix(success=f"{np.mean(successes):.3f}")
    lengths = np.array([len(a) for a in parts["actions"]])
    terminals = np.concatenate(parts["terminals"])
    timeouts = np.zeros_like(terminals)
    timeouts[np.cumsum(lengths)[~np.array(successes)] - 1] = True
    layout_ids = np.array(layout_ids, dtype=np.int64)
    data = {
        "observations": np.concatenate(parts["observations"]).astype(np.float32),
        "actions": np.concatenate(parts["actions"]).astype(np.float32),
        "next_observations": np.concatenate(parts["next_observations"]).astype(np.float32),
        "rewards": np.where(terminals, 0.0, -1.0).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
        "episode_ids": np.repeat(np.arange(len(lengths)), lengths),
        "goals": np.repeat(np.array(goals, dtype=np.int64), lengths, axis=0),
        "layouts": world.layouts()[layout_ids],
        "layout_ids": layout_ids,
        "expert_options": np.concatenate(parts["options"]).astype(np.int64),
        "meta": {"quality": args.quality, "seed": args.seed, "hl_epsilon": args.hl_epsilon,
                 "ll_noise": args.ll_noise,
                 "dt": world.physics()["TIMESTEP"] * world.physics()["FRAME_SKIP"],
                 "collector": path if path == "scripted" else os.path.relpath(path),
                 "collector_sha256": None if path == "scripted" else checkpoints.sha256(path)},
    }
    if "goal_points" in parts:  # a world with goal points records them
        data["goal_points"] = np.concatenate(parts["goal_points"])
    return data


def main(args: Args) -> None:
    out = args.out or f"{args.quality}.npz"
    cli.check_writable(out, "--out")
    if args.minari is not None:
        dataset_io.check_minari_name(args.minari, "--minari")
    world = harness.world_of(args)
    t0 = time.time()
    data = collect(args)
    meta = data["meta"]
    meta["success_rate"] = float(data["terminals"].sum() / len(data["layout_ids"]))
    meta.update(diagnostics(data, world))
    data["meta"] = dataset_io.dataset_meta(world, **meta)
    dataset_io.save_dataset(out, data)
    print(f"wrote {out}: {len(data['layout_ids'])} episodes, {len(data['actions'])} transitions, "
          f"success rate {meta['success_rate']:.3f}, {time.time() - t0:.1f} s (--hl-epsilon "
          f"{meta['hl_epsilon']}, --ll-noise {meta['ll_noise']})")
    print(f"collector {meta['collector']} (sha256 {meta['collector_sha256']}): heuristic labels "
          f"agree with its HL actions on {meta['label_agreement']:.3f} of "
          f"{meta['hl_decisions']} HL decisions; {meta['differs_from_prior']:.3f} of them are not "
          f"a best neighbour of the prior; {meta['steps_per_tile_change']:.2f} steps per tile "
          "change")
    if args.minari is not None:
        dataset_io.export_minari(args.minari, dataset_io.load_dataset(out, world), out)
    if args.eval_episodes > 0:
        policy = collecting_policy(meta["collector"], args.quality, args.seed + 1, world,
                                   args.hl_epsilon, args.ll_noise)
        results = evaluation.evaluate_settings(policy, args.eval_episodes, seed=12345,
                                               world=world)
        print("collector success rates: " + ", ".join(
            f"setting {s}: {r['success_rate']:.3f}" for s, r in results.items()))


if __name__ == "__main__":
    main(cli.parse(Args))
