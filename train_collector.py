"""The data collector of Sect. 5.2: a hierarchical policy (Sect. 3.2) trained online on setting 1.

HL: the VRN (non-residual form, `networks.VRN(residual=False, mask_walls=True)`: it chooses only
among the free neighbours) trained by double DQN [34] (squared TD error) with HER [1] ("future"
goals: tiles the episode reached later, the prior recomputed for each), acting by epsilon-greedy
argmax while training and by argmax when evaluated. LL: the MLP
`networks.SquashedGaussianMLP` trained by SAC [17] (`online_rl.SAC`: twin critics, automatic
entropy tuning) on the sub-goal task. The HL decides exactly at Algorithm 1's segment starts
(episode start, tile change, H steps), from the same z^I (`common.vrn_input`), and the LL sees the
same features (`common.ll_features`) as the offline learners, so its data fits their generative
model.

LL sub-task (`ll_outcomes`): it ends when the agent leaves the tile where the HL action began;
progress towards the sub-goal tile is rewarded, and an arrival the more the slower it is; gamma
0.98; running out of the H steps does not end it (the critic bootstraps).
Schedule: for the first 300k env steps the HL acts uniformly at random (among the free
neighbours) and does not learn, and SAC pre-trains the LL on these random sub-goals; then the LL
is fixed and the HL learns over it (epsilon 1 -> 0.02 over 210k steps), so that the HL's MDP is
stationary.
HL transitions: r^Z and gamma^Z of Eq. (5) from the env's reward (-1 per step, 0 on the step that
reaches the goal) over up to --hl-n-step consecutive segments (n-step targets), done only on
reaching the goal.

Every --checkpoint-every env steps, and every --rise-checkpoint-every in the HL's first stretch of
learning (where its success climbs from near 0 past the mediocre level: the mediocre checkpoint
lies there), it saves `checkpoint_STEPS.pt` (loads with `checkpoints.load_policy`), evaluates it
on setting 1 and rewrites `collector.json` (every checkpoint with its success) and
`learning_curve.png`; `train_state.pt` (networks, optimisers, buffers, counters, RNG) lets
`--resume` continue a stopped run (episodes in flight restart). The run ends with
`checkpoint_final.pt`: the HL weights averaged over the last --hl-average-last checkpoints
(stochastic weight averaging, against the two-tile loops that single checkpoints' Q noise makes),
the last LL, evaluated on --final-eval-episodes per layout of setting 1.

The runs behind each default, and what was dropped: docs/collector.md. A run is read by
`select_collectors.py` (-> collectors/) and `benchmarks/collector_{premise,failures}.py`.

    python train_collector.py                                    # runs/collector-s0
    python train_collector.py --out runs/collector-s0 --resume   # continue a stopped run
"""

from __future__ import annotations

import copy
import json
import os
import time
from dataclasses import asdict, dataclass
from typing import Annotated, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch.optim.swa_utils import AveragedModel
from tqdm import tqdm

import checkpoints
import cli
import common
import evaluation
import harness
import networks
import online_rl
from env_pointmaze import PointMazeEnv

ALGORITHM = "collector"


@dataclass
class Args:
    RANGES: ClassVar[dict] = {
        **{name: cli.AT_LEAST_1 for name in (
            "total_steps", "checkpoint_every", "num_envs", "eval_episodes", "hl_average_last",
            "final_eval_episodes", "hl_channels",
            "hl_batch_size", "hl_buffer_size", "hl_update_every", "hl_n_step", "ll_hidden",
            "ll_batch_size", "ll_buffer_size")},
        **{name: cli.NON_NEGATIVE for name in (
            "seed", "rise_checkpoint_every", "hl_learning_starts", "her_k", "ll_learning_starts",
            "ll_updates", "ll_learning_ends", "ll_arrival_speed", "ll_progress_weight",
            "exploration_steps")},
        **{name: cli.POSITIVE for name in ("hl_learning_rate", "ll_policy_lr", "ll_q_lr")},
        **{name: cli.UNIT for name in ("hl_gamma", "epsilon_start", "epsilon_end", "ll_gamma")},
        "hl_tau": cli.UNIT_OPEN_LOW, "ll_tau": cli.UNIT_OPEN_LOW,
        "target_entropy": cli.Range()}
    total_steps: int = 1_200_000
    """environment steps of the whole run (all envs together)"""
    checkpoint_every: int = 50_000
    """save a checkpoint and evaluate it on setting 1 every this many env steps"""
    rise_checkpoint_every: int = 2_500
    """also checkpoint every this many env steps in the HL's first --checkpoint-every env steps
    of learning, where its success climbs from near 0 past the mediocre level: the mediocre
    checkpoint (the one nearest 0.70, select_collectors.py) lies there; 0 = none"""
    seed: int = 0
    """seed of the networks, the exploration and the episodes"""
    out: Annotated[str | None, cli.unset("PATH")] = None
    """run folder (default: runs/collector-sSEED)"""
    resume: bool = False
    """continue the run in --out from its train_state.pt"""
    cuda: bool = False
    """train on the GPU (the simulation runs on the CPU either way)"""
    num_envs: int = 8
    """environments stepped in lockstep"""
    eval_episodes: int = 10
    """evaluation episodes per layout of setting 1 at each checkpoint (12 layouts)"""
    hl_average_last: int = 5
    """the run ends with `checkpoint_final.pt`: the HL weights averaged over its last this many
    checkpoints (stochastic weight averaging), the last LL; 1 = the last checkpoint as it is"""
    final_eval_episodes: int = 50
    """evaluation episodes per layout of setting 1 for checkpoint_final.pt (600 at 50)"""

    hl_channels: int = networks.VRN_CHANNELS
    """hidden channels of the HL VRN's 3x3 convolutions"""
    hl_learning_rate: float = 5e-4
    """Adam learning rate of the HL VRN"""
    hl_batch_size: int = 64
    """HL transitions per DQN gradient step"""
    hl_buffer_size: int = 300_000
    """HL replay capacity (real and relabelled transitions)"""
    hl_gamma: float = 0.998
    """discount per env step; an HL segment of L steps is discounted by gamma^L (Eq. 5); near 1,
    so that far from the goal the returns of paths of different lengths still differ by more than
    the Q noise (docs/collector.md)"""
    hl_tau: float = 0.02
    """Polyak rate of the HL target network, every HL gradient step"""
    hl_learning_starts: int = 300_000
    """env steps before the HL learns and stops acting uniformly at random (the LL pre-trains on
    these random sub-goals)"""
    hl_update_every: int = 1
    """lockstep steps of the envs per HL gradient step"""
    hl_n_step: int = 5
    """HL segments per DQN transition (n-step targets; fewer where the goal or the episode's end
    comes first)"""
    her_k: int = 4
    """HER: relabelled copies of each HL transition ("future" goals)"""
    epsilon_start: float = 1.0
    """HL exploration rate when the HL starts learning"""
    epsilon_end: float = 0.02
    """final HL exploration rate"""
    exploration_steps: int = 210_000
    """env steps after --hl-learning-starts over which epsilon decays linearly (absolute, so that a
    run extended with a larger --total-steps and --resume is the longer run)"""

    ll_hidden: int = 128
    """width of the two hidden layers of the SAC actor (the LL policy) and critics"""
    ll_policy_lr: float = 3e-4
    """Adam learning rate of the SAC actor"""
    ll_q_lr: float = 1e-3
    """Adam learning rate of the SAC critics and of the entropy weight"""
    ll_batch_size: int = 256
    """LL transitions per SAC gradient step"""
    ll_buffer_size: int = 1_000_000
    """LL replay capacity"""
    ll_gamma: float = 0.98
    """discount of the LL sub-task (docs/collector.md)"""
    ll_arrival_speed: float = 12.0
    """the LL's reward for entering its sub-goal tile is exp(-(speed / this)^2), speed in tiles/s:
    an arrival that the next sub-goal can still turn from; 0 = a plain +1"""
    ll_progress_weight: float = 1.0
    """every LL step also earns this times the distance (tiles) it closed towards the sub-goal
    tile's centre (0 = the sparse arrival reward alone)"""
    ll_tau: float = 0.005
    """Polyak rate of the SAC target critics"""
    ll_learning_starts: int = 5_000
    """env steps of uniformly random LL actions before SAC learns"""
    ll_updates: int = 1
    """SAC gradient steps per lockstep step of the envs"""
    ll_learning_ends: int = 300_000
    """env steps after which the LL stops learning and the HL trains over a fixed LL (0 = never)"""
    target_entropy: float = -2.0
    """SAC's entropy target (the action has 2 dimensions)"""


# --- The maps of every (data layout, goal), so that HER can relabel to any reached tile -------


class GoalMaps:
    """common.EpisodeMaps with a row for every free tile of every data layout as goal, its prior
    computed when the row is first asked for; `of(layout_id, goal)` -> the row."""

    def __init__(self):
        self.index, layouts, goals = [], [], []
        for lid in range(common.NUM_DATA_LAYOUTS):
            layout = common.layouts()[lid]
            index = np.full((common.GRID, common.GRID), -1, dtype=np.int64)
            for tile in np.argwhere(~layout):
                index[tuple(tile)] = len(goals)
                layouts.append(lid)
                goals.append(tile)
            self.index.append(index)
        self.layout_ids, self.goals = np.array(layouts), np.array(goals)
        walls = np.pad(common.layouts()[:common.NUM_DATA_LAYOUTS], ((0, 0), (common.PAD,) * 2,
                       (common.PAD,) * 2), constant_values=True).astype(np.float32)
        self.maps = common.EpisodeMaps(walls[self.layout_ids],
                                       np.zeros_like(walls[self.layout_ids]))
        self.ready = np.zeros(len(goals), dtype=bool)

    def of(self, layout_id: int, goal) -> int:
        row = int(self.index[layout_id][goal[0], goal[1]])
        self.prepare([row])
        return row

    def prepare(self, rows) -> None:
        """Compute the priors of `rows` that are not there yet."""
        for row in np.unique(rows)[~self.ready[np.unique(rows)]]:
            built = common.EpisodeMaps.build(common.layouts()[self.layout_ids[row]][None],
                                             self.goals[row][None])
            self.maps.prior[row], self.ready[row] = built.prior[0], True


# --- HL: segment returns (Eq. 5), HER, n-step windows -----------------------------------------


def segment_returns(lengths: np.ndarray, dones: np.ndarray, gamma: float) -> np.ndarray:
    """r^Z of Eq. (5) under the env's reward: -1 for each step, 0 for the step reaching the goal."""
    paid = lengths - dones.astype(np.int64)
    return (-(1.0 - gamma ** paid) / (1.0 - gamma)).astype(np.float32)


def her_relabel(start_tiles: np.ndarray, end_tiles: np.ndarray, k: int, rng: np.random.Generator):
    """HER, "future" strategy, on one episode's HL segments: k goals per segment i drawn from the
    end tiles of segments i..last. A goal equal to segment i's start tile is dropped (under it the
    episode had already ended). Returns (segment index, goal tile) of the relabelled copies."""
    n = len(start_tiles)
    if n == 0 or k == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2), np.int64)
    segment = np.repeat(np.arange(n), k)
    future = segment + (rng.random(len(segment)) * (n - segment)).astype(np.int64)
    goals = end_tiles[future]
    keep = (goals != start_tiles[segment]).any(axis=1)
    return segment[keep], goals[keep]


def n_step_windows(first: np.ndarray, goals: np.ndarray, end_tiles: np.ndarray,
                   lengths: np.ndarray, n: int):
    """n-step HL transitions: the one starting at segment first[r] towards goals[r] spans up to n
    segments, to the first that ends in the goal (done) or to the episode's last. Returns the
    window's last segment, its total length in steps, and done."""
    last, done = first.copy(), (end_tiles[first] == goals).all(axis=1)
    for _ in range(n - 1):
        extend = ~done & (last + 1 < len(end_tiles))
        last[extend] += 1
        done[extend] = (end_tiles[last[extend]] == goals[extend]).all(axis=1)
    total = np.cumsum(np.concatenate([[0], lengths]))
    return last, total[last + 1] - total[first], done


# --- LL: the sub-task's reward (SAC learns it: online_rl.SAC) ---------------------------------


def ll_outcomes(states: np.ndarray, next_states: np.ndarray, segment_tiles: np.ndarray,
                subgoals: np.ndarray, arrival_speed: float, progress_weight: float):
    """The LL sub-task as the LL sees it: (reward, sub-episode end, hit) of each transition.

    The sub-episode ends when the agent leaves the tile where the HL action began; it is a hit
    when the new tile is the sub-goal, rewarded exp(-(|v| / arrival_speed)^2) (|v| in tiles/s at
    the step that enters it; 1 with arrival_speed 0). Every step also earns progress_weight times
    the distance (tiles) it closed towards the sub-goal tile's centre."""
    tiles = common.tiles_of(next_states[:, :2])
    left = (tiles != segment_tiles).any(axis=1)
    hit = (tiles == subgoals).all(axis=1)
    speed = np.linalg.norm(next_states[:, 3:5], axis=1)
    arrival = np.exp(-(speed / arrival_speed) ** 2) if arrival_speed > 0 else np.ones_like(speed)
    centres = subgoals + 0.5
    progress = (np.linalg.norm(centres - states[:, :2], axis=1)
                - np.linalg.norm(centres - next_states[:, :2], axis=1))
    return (hit * arrival + progress_weight * progress).astype(np.float32), left, hit


# --- Training ---------------------------------------------------------------------------------


class Collector:
    """The online hierarchical learner: lockstep envs, the HL and LL replays and updates."""

    def __init__(self, args: Args, device: torch.device):
        self.args, self.device = args, device
        self.rng = np.random.default_rng(args.seed)
        self.goal_maps = GoalMaps()
        self.pairs = common.start_goal_pairs(1)
        self.hl = networks.VRN(channels=args.hl_channels, residual=False,
                               mask_walls=True).to(device)
        self.hl_target = copy.deepcopy(self.hl)
        self.hl_optimizer = torch.optim.Adam(self.hl.parameters(), lr=args.hl_learning_rate)
        self.sac = online_rl.SAC(args.ll_hidden, args.ll_policy_lr, args.ll_q_lr, args.ll_gamma,
                                 args.ll_tau, args.target_entropy, device)
        f = common.FEATURE_DIM
        self.hl_replay = online_rl.Replay(
            args.hl_buffer_size, start_states=((6,), np.float32), end_states=((6,), np.float32),
            maps=((), np.int64), options=((), np.int64), rewards=((), np.float32),
            discounts=((), np.float32), dones=((), np.float32))
        self.ll_replay = online_rl.Replay(
            args.ll_buffer_size, features=((f,), np.float32), actions=((2,), np.float32),
            rewards=((), np.float32), next_features=((f,), np.float32), dones=((), np.float32))
        self.env_steps = self.hl_gradient_steps = self.ll_gradient_steps = 0
        self.episodes = self.successes = self.ll_ends = self.ll_hits = 0
        self.wall_time_before = self.wall_time = 0.0  # seconds trained before a --resume, in all
        self.envs = [PointMazeEnv() for _ in range(args.num_envs)]

    # -- episodes -------------------------------------------------------------------------------

    def start_episodes(self) -> None:
        n = self.args.num_envs
        self.states = np.zeros((n, 6))
        self.layout_ids = np.zeros(n, dtype=np.int64)
        self.map_rows = np.zeros(n, dtype=np.int64)
        self.episode_steps = np.zeros(n, dtype=np.int64)
        self.options = np.zeros(n, dtype=np.int64)
        self.segment_tiles = np.zeros((n, 2), dtype=np.int64)
        self.segment_states = np.zeros((n, 6))
        self.segment_steps = np.zeros(n, dtype=np.int64)
        self.segments: list[list] = [[] for _ in range(n)]
        seed = int(self.rng.integers(2**31))
        for k in range(n):
            self.reset_env(k, seed + k)

    def reset_env(self, k: int, seed: int | None = None) -> None:
        lid, start, goal = self.pairs[int(self.rng.integers(len(self.pairs)))]
        obs, _ = self.envs[k].reset(seed=seed, options={"layout": lid, "start": start,
                                                        "goal": goal})
        self.states[k] = obs["state"]
        self.layout_ids[k], self.map_rows[k] = lid, self.goal_maps.of(lid, goal)
        self.episode_steps[k] = 0
        self.segments[k] = []
        self.segment_steps[k] = common.H  # forces an HL decision at the episode start

    def epsilon(self) -> float:
        """1 before --hl-learning-starts, then linear from --epsilon-start to --epsilon-end over
        --exploration-steps env steps, then constant."""
        a = self.args
        if self.env_steps < a.hl_learning_starts:
            return 1.0
        progress = (self.env_steps - a.hl_learning_starts) / max(1, a.exploration_steps)
        return a.epsilon_start + min(1.0, max(0.0, progress)) * (a.epsilon_end - a.epsilon_start)

    def choose_options(self, rows: np.ndarray) -> np.ndarray:
        """Epsilon-greedy argmax of the VRN's Q at z^I (Alg. 1's segment starts); the random
        choice is uniform over the free neighbours (the masking VRN's argmax is always free)."""
        z = common.vrn_input(self.states[rows], self.goal_maps.maps, self.map_rows[rows])
        options = networks.random_free_options(z, self.rng)[0]
        greedy = self.rng.random(len(rows)) >= self.epsilon()
        if greedy.any():
            with torch.no_grad():
                q = self.hl.scores(torch.as_tensor(z[greedy], device=self.device))
            options[greedy] = q.argmax(dim=1).cpu().numpy()
        return options

    def close_segment(self, k: int, end_state: np.ndarray) -> None:
        self.segments[k].append((self.segment_states[k].copy(), int(self.options[k]),
                                 int(self.segment_steps[k]), end_state.copy()))

    def store_episode(self, k: int) -> None:
        """The episode's HL transitions, real and HER-relabelled, n-step, into the HL replay."""
        starts, options, lengths, ends = (np.array(v) for v in zip(*self.segments[k]))
        lid = int(self.layout_ids[k])
        start_tiles, end_tiles = common.tiles_of(starts[:, :2]), common.tiles_of(ends[:, :2])
        index, her_goals = her_relabel(start_tiles, end_tiles, self.args.her_k, self.rng)
        first = np.concatenate([np.arange(len(starts)), index])
        goals = np.concatenate([np.tile(self.goal_maps.goals[self.map_rows[k]], (len(starts), 1)),
                                her_goals.reshape(-1, 2)])
        last, steps, dones = n_step_windows(first, goals, end_tiles, lengths, self.args.hl_n_step)
        maps = np.concatenate([np.full(len(starts), self.map_rows[k]),
                               [self.goal_maps.of(lid, g) for g in her_goals]]).astype(np.int64)
        self.hl_replay.add(
            start_states=starts[first], end_states=ends[last], maps=maps, options=options[first],
            rewards=segment_returns(steps, dones, self.args.hl_gamma),
            discounts=(self.args.hl_gamma ** steps).astype(np.float32),
            dones=dones.astype(np.float32))

    def step(self) -> None:
        """One lockstep step of all envs: HL decisions where segments start, LL actions, storage."""
        tiles = common.tiles_of(self.states[:, :2])
        new = (tiles != self.segment_tiles).any(axis=1) | (self.segment_steps >= common.H)
        for k in np.flatnonzero(new & (self.episode_steps > 0)):  # the previous segment ends here
            self.close_segment(k, self.states[k])
        if new.any():
            rows = np.flatnonzero(new)
            self.options[rows] = self.choose_options(rows)
            self.segment_tiles[rows], self.segment_states[rows] = tiles[rows], self.states[rows]
            self.segment_steps[rows] = 0
        subgoals = self.segment_tiles + common.DIRECTIONS[self.options]
        features = common.ll_features(self.states, subgoals, self.goal_maps.maps, self.map_rows)
        if self.env_steps < self.args.ll_learning_starts:
            actions = self.rng.uniform(-1, 1, size=(len(self.envs), 2)).astype(np.float32)
        else:
            with torch.no_grad():
                actions = self.sac.actor.sample(torch.as_tensor(features, device=self.device))[0]
            actions = actions.cpu().numpy()
        next_states = self.states.copy()
        terminated = np.zeros(len(self.envs), dtype=bool)
        for k, env in enumerate(self.envs):
            obs, _, terminated[k], _, _ = env.step(actions[k])
            next_states[k] = obs["state"]
        self.episode_steps += 1
        self.segment_steps += 1
        self.env_steps += len(self.envs)

        ll_rewards, left, hit = ll_outcomes(self.states, next_states, self.segment_tiles, subgoals,
                                            self.args.ll_arrival_speed, self.args.ll_progress_weight)
        self.ll_ends += int(left.sum())
        self.ll_hits += int(hit.sum())
        self.ll_replay.add(
            features=features, actions=actions, rewards=ll_rewards,
            next_features=common.ll_features(next_states, subgoals, self.goal_maps.maps,
                                             self.map_rows),
            dones=left.astype(np.float32))
        self.states = next_states
        for k in np.flatnonzero(terminated | (self.episode_steps >= common.T_MAX)):
            self.close_segment(k, next_states[k])
            self.store_episode(k)
            self.episodes += 1
            self.successes += int(terminated[k])
            self.reset_env(k)

    # -- updates --------------------------------------------------------------------------------

    def tensors(self, batch: dict) -> dict:
        return {k: torch.as_tensor(v, device=self.device) for k, v in batch.items()}

    def update_hl(self) -> dict:
        batch = self.hl_replay.sample(self.rng, self.args.hl_batch_size)
        maps = self.goal_maps.maps
        z = torch.as_tensor(common.vrn_input(batch["start_states"], maps, batch["maps"]),
                            device=self.device)
        z_next = torch.as_tensor(common.vrn_input(batch["end_states"], maps, batch["maps"]),
                                 device=self.device)
        b = self.tensors(batch)
        with torch.no_grad():
            target = online_rl.double_dqn_target(self.hl.scores(z_next),
                                                 self.hl_target.scores(z_next), b["rewards"],
                                                 b["discounts"], b["dones"])
        q = self.hl.scores(z).gather(1, b["options"][:, None])[:, 0]
        loss = F.mse_loss(q, target)
        self.hl_optimizer.zero_grad()
        loss.backward()
        self.hl_optimizer.step()
        networks.polyak_update(self.hl_target, self.hl, self.args.hl_tau)
        self.hl_gradient_steps += 1
        return {"losses/hl_td": loss.item(), "losses/hl_q": q.mean().item()}

    def ll_learning(self) -> bool:
        return self.args.ll_learning_ends == 0 or self.env_steps < self.args.ll_learning_ends

    def update(self) -> dict:
        logs = {}
        if self.env_steps >= self.args.ll_learning_starts and self.ll_learning():
            for _ in range(self.args.ll_updates):
                logs = self.sac.update(self.tensors(self.ll_replay.sample(
                    self.rng, self.args.ll_batch_size)))
                self.ll_gradient_steps += 1
        if (self.env_steps >= self.args.hl_learning_starts and self.hl_replay.size > 0
                and (self.env_steps // self.args.num_envs) % self.args.hl_update_every == 0):
            logs.update(self.update_hl())
        return logs

    # -- checkpoints ----------------------------------------------------------------------------

    def policy_entry(self) -> dict:
        return checkpoints.hierarchical_entry(self.hl, self.sac.actor)

    def modules(self) -> dict:
        """Everything with a state_dict that train_state.pt keeps."""
        return {"hl": self.hl, "hl_target": self.hl_target, "hl_optimizer": self.hl_optimizer,
                **{f"sac_{k}": v for k, v in self.sac.modules().items()}}

    def state(self) -> dict:
        return {"modules": {k: v.state_dict() for k, v in self.modules().items()},
                "log_alpha": self.sac.log_alpha.detach().cpu(),
                "hl_replay": self.hl_replay.state(), "ll_replay": self.ll_replay.state(),
                "counters": [self.env_steps, self.hl_gradient_steps, self.ll_gradient_steps,
                             self.episodes, self.successes, self.wall_time],
                "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state()}

    def load(self, state: dict) -> None:
        for k, v in self.modules().items():
            v.load_state_dict(state["modules"][k])
        with torch.no_grad():
            self.sac.log_alpha.copy_(state["log_alpha"])
        self.hl_replay.load(state["hl_replay"])
        self.goal_maps.prepare(self.hl_replay.data["maps"][:self.hl_replay.size])
        self.ll_replay.load(state["ll_replay"])
        (self.env_steps, self.hl_gradient_steps, self.ll_gradient_steps, self.episodes,
         self.successes, self.wall_time_before) = state["counters"]
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])


def evaluate_setting1(policy_entry: dict, episodes_per_layout: int, seed: int) -> dict:
    """Success on setting 1 of a checkpoint's policy (deterministic actions): the evaluation of
    every checkpoint."""
    episodes = evaluation.evaluation_episodes(1, episodes_per_layout, seed)
    return evaluation.evaluate(checkpoints.policy_from_entry(policy_entry), episodes, seed)


def plot_curve(path: str, history: list, final: dict | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([h["env_steps"] for h in history], [h["success_setting_1"] for h in history], "o-")
    if final:
        ax.plot(final["env_steps"], final["success_setting_1"], "r*", markersize=12,
                label=f"final: HL averaged over {len(final['averaged'])} checkpoints "
                      f"({final['episodes']} episodes)")
        ax.legend(fontsize=8, loc="lower right")
    for level, label in ((0.70, "mediocre (0.70)"), (0.97, "optimal (0.97)")):
        ax.axhline(level, color="grey", lw=0.8, ls="--")
        ax.text(0, level + 0.01, label, fontsize=8, color="grey")
    ax.set(xlabel="environment steps", ylabel="success, setting 1", ylim=(0, 1.05),
           title="train_collector.py: checkpoints evaluated on setting 1")
    fig.tight_layout()
    fig.savefig(path + ".tmp.png", dpi=120)
    plt.close(fig)
    os.replace(path + ".tmp.png", path)  # a reader never sees a half-written figure


def save_checkpoint(collector: Collector, out: str, history: list, timing: dict) -> dict:
    """checkpoint_STEPS.pt, its setting-1 success, collector.json, learning_curve.png and
    train_state.pt; returns the new entry of collector.json."""
    args = collector.args
    path = os.path.join(out, f"checkpoint_{collector.env_steps:07d}.pt")
    checkpoints.save_checkpoint(path, ALGORITHM, args, collector.policy_entry(),
                                env_steps=collector.env_steps)
    result = evaluate_setting1(collector.policy_entry(), args.eval_episodes,
                               evaluation.eval_seed(args.seed))
    history.append({
        "env_steps": collector.env_steps, "checkpoint": os.path.basename(path),
        "success_setting_1": result["success_rate"], "mean_length": result["mean_length"],
        "training_success": collector.successes / max(1, collector.episodes),
        "ll_subgoal_hits": collector.ll_hits / max(1, collector.ll_ends),
        "epsilon": collector.epsilon(), "alpha": float(collector.sac.log_alpha.exp()),
        "hl_gradient_steps": collector.hl_gradient_steps,
        "ll_gradient_steps": collector.ll_gradient_steps, **timing})
    collector.episodes = collector.successes = collector.ll_ends = collector.ll_hits = 0
    collector.wall_time = timing["wall_time_s"]
    state_path = os.path.join(out, "train_state.pt")
    torch.save(collector.state(), state_path + ".tmp")
    os.replace(state_path + ".tmp", state_path)
    write_run_record(out, args, history)
    return history[-1]


def write_run_record(out: str, args: Args, history: list, final: dict | None = None) -> None:
    """collector.json (every checkpoint with its success, and the final one) and its curve."""
    tmp = os.path.join(out, "collector.json.tmp")
    with open(tmp, "w") as f:
        json.dump({"args": asdict(args), "physics": common.physics(), "checkpoints": history,
                   **({"final": final} if final else {})}, f, indent=2)
    os.replace(tmp, os.path.join(out, "collector.json"))
    plot_curve(os.path.join(out, "learning_curve.png"), history, final)


def averaged_entry(entries: list) -> dict:
    """The last entry with its HL replaced by the average of all entries' HL weights
    (`torch.optim.swa_utils.AveragedModel`, the stochastic weight averaging of Izmailov et al.)."""
    average = AveragedModel(networks.build_network(entries[0]["hl"]))
    for entry in entries:  # the first update copies, the later ones average
        average.update_parameters(networks.build_network(entry["hl"]))
    return {**entries[-1], "hl": {**entries[-1]["hl"], "state_dict": average.module.state_dict()}}


def save_final(out: str, args: Args, history: list) -> dict:
    """checkpoint_final.pt: the HL averaged over the last --hl-average-last checkpoints, with the
    last one's LL, evaluated on setting 1 over --final-eval-episodes per layout."""
    names = [point["checkpoint"] for point in history[-args.hl_average_last:]]
    entry = averaged_entry([checkpoints.load_checkpoint_or_exit(os.path.join(out, name))["policy"]
                            for name in names])
    path = os.path.join(out, "checkpoint_final.pt")
    checkpoints.save_checkpoint(path, ALGORITHM, args, entry, env_steps=history[-1]["env_steps"],
                                averaged=names)
    result = evaluate_setting1(entry, args.final_eval_episodes, evaluation.eval_seed(args.seed))
    final = {"checkpoint": os.path.basename(path), "averaged": names,
             "env_steps": history[-1]["env_steps"], "episodes": 12 * args.final_eval_episodes,
             "success_setting_1": result["success_rate"], "mean_length": result["mean_length"]}
    write_run_record(out, args, history, final)
    return final


def next_checkpoint_step(env_steps: int, args: Args) -> int:
    """The first checkpoint after `env_steps`: every --checkpoint-every, and every
    --rise-checkpoint-every after --hl-learning-starts until the next regular one after it."""
    regular = (env_steps // args.checkpoint_every + 1) * args.checkpoint_every
    if not args.rise_checkpoint_every:
        return regular
    rise_start = args.hl_learning_starts
    rise_end = (rise_start // args.checkpoint_every + 1) * args.checkpoint_every
    rise = rise_start + max(1, (env_steps - rise_start) // args.rise_checkpoint_every + 1) \
        * args.rise_checkpoint_every
    return min(regular, rise) if rise < rise_end else regular


def main(args: Args) -> None:
    out = args.out or os.path.join("runs", f"{ALGORITHM}-s{args.seed}")
    state_path = os.path.join(out, "train_state.pt")
    if os.path.exists(state_path) and not args.resume:
        cli.exit_with_error(f"{out} holds a run already: --resume continues it, or choose "
                            "another --out")
    if args.resume and not os.path.exists(state_path):
        cli.exit_with_error(f"--resume: no {state_path}")
    cli.check_writable(out, "--out", folder=True)
    os.makedirs(out, exist_ok=True)
    harness.seed_everything(args.seed)
    device = harness.train_device(args)
    collector = Collector(args, device)
    history: list = []
    if args.resume:
        collector.load(torch.load(state_path, weights_only=False))
        with open(os.path.join(out, "collector.json")) as f:
            history = json.load(f)["checkpoints"]
        print(f"resuming {out} at {collector.env_steps} env steps")
    writer = harness.tensorboard_writer(out)
    collector.start_episodes()
    start, steps_at_start = time.time(), collector.env_steps
    updates_at_start = collector.ll_gradient_steps + collector.hl_gradient_steps
    next_checkpoint = next_checkpoint_step(collector.env_steps, args)
    bar = tqdm(total=args.total_steps, initial=collector.env_steps, desc=ALGORITHM, unit="step",
               mininterval=5)
    while collector.env_steps < args.total_steps:
        before = collector.env_steps
        collector.step()
        logs = collector.update()
        bar.update(collector.env_steps - before)
        if writer is not None and collector.env_steps % 1000 < args.num_envs:
            for tag, value in {**logs, "charts/epsilon": collector.epsilon()}.items():
                writer.add_scalar(tag, value, collector.env_steps)
        if collector.env_steps >= next_checkpoint or collector.env_steps >= args.total_steps:
            next_checkpoint = next_checkpoint_step(collector.env_steps, args)
            seconds = time.time() - start
            point = save_checkpoint(collector, out, history, {
                "env_steps_per_s": round((collector.env_steps - steps_at_start) / seconds, 1),
                "updates_per_s": round((collector.ll_gradient_steps + collector.hl_gradient_steps
                                        - updates_at_start) / seconds, 1),
                "wall_time_s": round(collector.wall_time_before + seconds, 1)})
            if writer is not None:
                writer.add_scalar("eval/success_setting_1", point["success_setting_1"],
                                  collector.env_steps)
            tqdm.write(f"[{ALGORITHM}] {collector.env_steps} env steps: setting-1 success "
                       f"{point['success_setting_1']:.3f} (mean length {point['mean_length']:.0f}"
                       f"), LL sub-goal hits {point['ll_subgoal_hits']:.2f}, epsilon "
                       f"{point['epsilon']:.2f}, {point['env_steps_per_s']:.0f} env steps/s, "
                       f"{point['updates_per_s']:.0f} updates/s")
    bar.close()
    final = save_final(out, args, history)
    print(f"[{ALGORITHM}] wrote {len(history)} checkpoints to {out} (collector.json, "
          f"learning_curve.png); checkpoint_final.pt (HL averaged over "
          f"{len(final['averaged'])}): setting-1 success {final['success_setting_1']:.3f} of "
          f"{final['episodes']} episodes")


if __name__ == "__main__":
    main(cli.parse(Args))
