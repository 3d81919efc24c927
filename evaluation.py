"""Policies and the evaluation protocol (Sect. 3.2, 5.4).

The interface that `rollout` drives (`Policy`), the two-level policy of Sect. 3.2
(`HierarchicalPolicy`, `hierarchical_policy` from networks), flat policies, the prior-following HL
(the scripted expert's and the premise's reference HL), batched lockstep rollouts, and the
evaluation protocol: which episodes each setting runs and with which seeds (`evaluation_episodes`,
`setting_episodes`, `eval_seed`) under the two protocols (`PROTOCOLS`): "sampled", the Gaussian
policies' actions drawn from the learned Gaussian with seeded noise, the headline; and "mean",
their means. The HL acts by its argmax under both.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from common import (DIRECTIONS, NUM_DATA_LAYOUTS, NUM_OPTIONS, EpisodeMaps, H, mlp_input,
                    point_targets, tiles_of, vrn_input)
from networks import (BCQ_THRESHOLD, VRN, GaussianMLP, Network, bcq_allowed, constrained_argmax,
                      device_of, readout)
from worlds import POINTMAZENAV, World

# ----------------------------------------------------------------------------------------------
# Policies
# ----------------------------------------------------------------------------------------------


# how the Gaussian policies act in an evaluation; the first is the headline
PROTOCOLS = ("sampled", "mean")
NOISE_STREAM = 7  # the sampled protocol's noise: np.random.default_rng([reset seed, NOISE_STREAM])


class Policy:
    """The interface `rollout` drives: `reset` with the first batched observation, then `act`.

    Observations are batched dicts: "state" (B, 6), "goal" (B, 2), "layout" (B, 25, 25), and in
    a world whose goal is a point within the goal tile (PointMaze) "goal_point" (B, 2). Under
    the "sampled" protocol, `action_noise` gives the standard normal noise of each step's actions,
    drawn for every row of the batch from a generator seeded at `reset`.
    """

    def reset(self, obs: dict, protocol: str = "mean", seed: int = 0) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol {protocol!r}, expected one of {PROTOCOLS}")
        self.maps = EpisodeMaps.build(obs["layout"], obs["goal"])
        self.noise_rng = (np.random.default_rng([seed, NOISE_STREAM]) if protocol == "sampled"
                          else None)

    def action_noise(self, rows: int) -> np.ndarray | None:
        """(rows, 2) standard normals under the sampled protocol, None under the mean protocol."""
        if self.noise_rng is None:
            return None
        return self.noise_rng.standard_normal((rows, 2)).astype(np.float32)

    def act(self, obs: dict) -> np.ndarray:
        raise NotImplementedError


class HierarchicalPolicy(Policy):
    """The two-level architecture of Sect. 3.2.

    A new HL action o is chosen from z^I when the agent's tile differs from the tile where the
    current HL action began, when H steps have passed, or at the episode start; the LL acts
    towards the sub-goal tile z_sg = that tile + the direction of o; in the goal tile of a world
    with goal points, towards the goal point instead (common.point_targets).
    `choose_options(z_input) -> (B,) int` and `low_level(features, noise) -> (B, 2)` act on
    arrays: `features` the MLP input of form `mlp_input` (common.mlp_input), `noise` the
    protocol's action noise (None: act with the mean).
    """

    def __init__(self, choose_options, low_level, horizon: int = H, mlp_input: str = "relative"):
        self.choose_options, self.low_level, self.horizon = choose_options, low_level, horizon
        self.mlp_input = mlp_input

    def reset(self, obs: dict, protocol: str = "mean", seed: int = 0) -> None:
        super().reset(obs, protocol, seed)
        n = len(obs["state"])
        self.options = np.zeros(n, dtype=np.int64)
        self.segment_tiles = np.full((n, 2), -1, dtype=np.int64)
        self.segment_steps = np.zeros(n, dtype=np.int64)

    def act(self, obs: dict) -> np.ndarray:
        states = obs["state"]
        tiles = tiles_of(states[:, :2])
        new = (tiles != self.segment_tiles).any(axis=1) | (self.segment_steps >= self.horizon)
        if new.any():
            rows = np.flatnonzero(new)
            self.options[rows] = self.choose_options(vrn_input(states[rows], self.maps, rows))
            self.segment_tiles[new] = tiles[new]
            self.segment_steps[new] = 0
        self.segment_steps += 1
        subgoals = self.segment_tiles + DIRECTIONS[self.options]
        if "goal_point" in obs:
            at_goal = (tiles == obs["goal"]).all(axis=1)[:, None]
            subgoals = np.where(at_goal, point_targets(obs["goal_point"]), subgoals)
        features = mlp_input(self.mlp_input, states, subgoals, self.maps)
        return self.low_level(features, self.action_noise(len(states)))


def as_tensor(array: np.ndarray | None, device: torch.device) -> torch.Tensor | None:
    return None if array is None else torch.as_tensor(array, device=device)


class FlatPolicy(Policy):
    """A flat policy a = net(MLP input towards the goal tile, or the goal point where the world
    has one[, z^I]): its mean, or a sample under the sampled protocol (a deterministic net acts
    alike under both)."""

    def __init__(self, net: Network):
        self.net = net

    def act(self, obs: dict) -> np.ndarray:
        device = device_of(self.net)
        target = point_targets(obs["goal_point"]) if "goal_point" in obs else obs["goal"]
        features = mlp_input(self.net.mlp_input, obs["state"], target, self.maps)
        z = vrn_input(obs["state"], self.maps) if self.net.uses_vrn_input else None
        noise = self.action_noise(len(features))
        with torch.no_grad():
            return self.net.action(as_tensor(features, device), as_tensor(z, device),
                                   as_tensor(noise, device)).cpu().numpy()


def hierarchical_policy(hl: VRN, ll: GaussianMLP, imitation: VRN | None = None,
                        threshold: float = BCQ_THRESHOLD, horizon: int = H) -> HierarchicalPolicy:
    """The Sect. 3.2 policy: HL = argmax of the VRN scores (constrained by an imitation model's
    Eq. (11) mask when given), LL = pi(a | s, z_sg), its mean or a sample (the protocol)."""
    def choose_options(z: np.ndarray) -> np.ndarray:
        z = torch.as_tensor(z, device=device_of(hl))
        with torch.no_grad():
            scores = hl.scores(z)
            if imitation is None:
                return scores.argmax(dim=-1).cpu().numpy()
            return constrained_argmax(scores, bcq_allowed(imitation.scores(z), threshold)).cpu().numpy()

    def low_level(features: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        device = device_of(ll)
        with torch.no_grad():
            return ll.action(torch.as_tensor(features, device=device), None,
                             as_tensor(noise, device)).cpu().numpy()

    return HierarchicalPolicy(choose_options, low_level, horizon, ll.mlp_input)


class PriorFollowingHL:
    """The HL that follows the prior: the neighbour with the highest prior value (first of N, E,
    S, W on ties); with probability `random_prob` a uniformly random direction instead (the
    scripted expert's HL, collect_data.py; the premise's reference HL, docs/environment.md)."""

    def __init__(self, random_prob: float, seed: int):
        self.random_prob = random_prob
        self.rng = np.random.default_rng(seed)

    def __call__(self, z_input: np.ndarray) -> np.ndarray:
        options = readout(z_input[:, 1]).argmax(axis=1)
        noisy = self.rng.random(len(options)) < self.random_prob
        options[noisy] = self.rng.integers(NUM_OPTIONS, size=int(noisy.sum()))
        return options


# ----------------------------------------------------------------------------------------------
# Batched rollouts and the evaluation protocol (Sect. 5.4)
# ----------------------------------------------------------------------------------------------


@dataclass
class Rollouts:
    """What `rollout` returns: per-episode outcomes and, when recorded, the transitions."""

    successes: np.ndarray  # (E,) bool
    lengths: np.ndarray  # (E,) int
    transitions: dict = field(default_factory=dict)  # per key a list of per-episode arrays

    @property
    def success_rate(self) -> float:
        return float(self.successes.mean())


def rollout(policy: Policy, episodes: list, seed: int, record: bool = False,
            protocol: str = "mean", world: World = POINTMAZENAV) -> Rollouts:
    """Run `episodes` [(layout id or 25 x 25 array, start_tile, goal_tile), ...] of `world` in
    lockstep, for at most its T steps.

    All envs step together with one batched `policy.act` per step; a finished env is not stepped
    again (its action is ignored). Episode k is reset with seed `seed + k`, and the policy with
    `protocol` and `seed` (the sampled protocol's noise). With `record`, the transitions are
    kept, and the policy's `options` attribute, when it has one, as "options"; in a world with
    goal points, each episode's goal point as "goal_points".
    """
    envs = world.make_envs(len(episodes))
    first = [env.reset(seed=seed + k, options={"layout": lay, "start": s, "goal": g})[0]
             for k, (env, (lay, s, g)) in enumerate(zip(envs, episodes))]
    obs = {key: np.stack([o[key] for o in first]) for key in first[0]}
    obs["state"] = obs["state"].astype(np.float32)  # policies see the states a dataset stores
    policy.reset(obs, protocol, seed)
    n = len(envs)
    active = np.ones(n, dtype=bool)
    successes = np.zeros(n, dtype=bool)
    lengths = np.zeros(n, dtype=np.int64)
    steps = []
    for _ in range(world.episode_steps):
        actions = np.clip(np.asarray(policy.act(obs), dtype=np.float32), -1.0, 1.0)
        states = obs["state"].copy()
        step = {"observations": obs["state"], "actions": actions, "active": active.copy()}
        if record and hasattr(policy, "options"):
            step["options"] = policy.options.copy()
        if record and "goal_point" in obs:
            step["goal_points"] = obs["goal_point"].astype(np.float32)
        for k in np.flatnonzero(active):
            next_obs, _, terminated, _, _ = envs[k].step(actions[k])
            states[k] = next_obs["state"]
            lengths[k] += 1
            if terminated:
                successes[k], active[k] = True, False
        step["next_observations"], step["terminals"] = states, successes & step["active"]
        obs["state"] = states
        if record:
            steps.append(step)
        if not active.any():
            break
    transitions = {}
    if record:
        for key in steps[0]:
            if key != "active":
                stacked = np.stack([s[key] for s in steps], axis=1)  # (E, T, ...)
                transitions[key] = [stacked[k, : lengths[k]] for k in range(n)]
    return Rollouts(successes, lengths, transitions)


def evaluation_episodes(setting: int, per_layout: int, seed: int,
                        world: World = POINTMAZENAV) -> list:
    """Sect. 5.4: the episodes of one evaluation of `setting`; in PointMazeNav-v0 `per_layout`
    rollouts on each of the setting's 12 layouts, pairs sampled (World.evaluation_episodes)."""
    return world.evaluation_episodes(setting, per_layout, seed)


def evaluate(policy: Policy, episodes: list, seed: int, protocol: str = "mean",
             world: World = POINTMAZENAV) -> dict:
    """Success rate, mean episode length and per-episode outcomes of `episodes` (see rollout)."""
    result = rollout(policy, episodes, seed, protocol=protocol, world=world)
    return {"success_rate": result.success_rate, "mean_length": float(result.lengths.mean()),
            "successes": result.successes.tolist(), "lengths": result.lengths.tolist()}


def setting_episodes(setting: int, per_layout: int, seed: int, world: World = POINTMAZENAV,
                     layouts: int = NUM_DATA_LAYOUTS) -> tuple[list, int]:
    """What `evaluate_settings(..., seed)` runs for one setting: its episodes and the reset seed.
    With `layouts` below 12, only the first `layouts * per_layout` of the episodes (those of the
    setting's first `layouts` layouts in PointMazeNav-v0), with the same reset seeds."""
    episodes = evaluation_episodes(setting, per_layout, seed, world)
    return episodes[: layouts * per_layout], seed + 1000 * setting


def evaluate_settings(policy: Policy, per_layout: int, seed: int, protocol: str = "mean",
                      world: World = POINTMAZENAV, layouts: int = NUM_DATA_LAYOUTS) -> dict:
    """{setting: evaluate(...)} for the three settings, `per_layout` episodes on each of
    `layouts` layouts (see setting_episodes)."""
    return {s: evaluate(policy, *setting_episodes(s, per_layout, seed, world, layouts), protocol,
                        world) for s in (1, 2, 3)}


EVAL_SEED = 10**6  # evaluation episodes are seeded apart from training: see eval_seed


def eval_seed(seed: int) -> int:
    """The evaluation seed of a run with --seed `seed` (evaluate_settings' `seed`)."""
    return EVAL_SEED + 1000 * seed
