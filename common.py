"""What every HORIBLe-VRN script, and every checkpoint and dataset they pass on, must agree on.

The maze world (owned by `env_pointmaze`: tiles f_Z / f_S, layouts, start/goal pairs; its names
are re-exported here), the shortest-path prior (Sect. 3.3), the HL segmentation of Algorithm 1,
the policies' input features z^I and the LL features, the physics that a checkpoint or dataset
records, and the HL pre-processing of a dataset with the option posterior of Eq. (4).

The rest lives in modules named for what they hold: `networks` (the networks and the BCQ rule),
`evaluation` (policies, rollouts, the evaluation protocol), `checkpoints`, `dataset_io` (the
dataset schema, its validation, Minari), `cli` (command-line conventions) and `harness` (what a
training run shares: arguments, seeding, its run folder).

Tile convention, used everywhere: tile (i, j) is the unit square [i, i+1] x [j, j+1]; a layout is
indexed ``layout[i, j]`` (True = wall); HL action 0..3 = North (+y), East (+x), South (-y), West (-x).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from env_pointmaze import (  # noqa: F401  the world, re-exported: common.X keeps working
    DIRECTIONS,
    GRID,
    NUM_DATA_LAYOUTS,
    PAIR_DISTANCE,
    T_MAX,
    PointMazeEnv,
    bfs_distances,
    greedy_navigator_success,
    is_connected,
    layout_array,
    layouts,
    navigator_fractions,
    physics,
    start_goal_pairs,
    tile_center,
    tile_of,
    tiles_of,
)


H = 10  # sub-goal horizon H
NUM_OPTIONS = 4  # |O|: North, East, South, West
OPTION_NAMES = ("North", "East", "South", "West")
CROP = 7  # k: side of the VRN input crops
PRIOR_CLIP = 10.0  # prior crops are clipped to the agent's tile value +- 10


# ----------------------------------------------------------------------------------------------
# The maze world (Sect. 5.1): env_pointmaze owns it; the prior plan
# ----------------------------------------------------------------------------------------------


def value_prior(layout, goal) -> np.ndarray:
    """The prior plan V_p^Z (Sect. 3.3): VI with always-successful moves = minus the BFS distance.

    Free tiles: -(moves to the goal), the goal 0. Walls and unreachable tiles: the floor value
    -GRID**2, below every reachable value.
    """
    dist = bfs_distances(layout_array(layout), tuple(int(v) for v in goal))
    return np.where(dist >= 0, -dist, -(GRID**2)).astype(np.float64)


@functools.lru_cache(maxsize=4096)
def _prior_cached(layout_bytes: bytes, goal: tuple[int, int]) -> np.ndarray:
    layout = np.frombuffer(layout_bytes, dtype=bool).reshape(GRID, GRID)
    prior = value_prior(layout, goal)
    prior.setflags(write=False)
    return prior


def cached_prior(layout: np.ndarray, goal) -> np.ndarray:
    """value_prior, computed once per (layout, goal)."""
    return _prior_cached(np.ascontiguousarray(layout, dtype=bool).tobytes(),
                         (int(goal[0]), int(goal[1])))


# ----------------------------------------------------------------------------------------------
# HL time stamps (Sect. 4.2, Algorithm 1)
# ----------------------------------------------------------------------------------------------


def hl_segments(tiles: np.ndarray, episode_ends: np.ndarray, horizon: int = H) -> np.ndarray:
    """Algorithm 1, the intended rule: the sorted start index h_i of every HL segment.

    A new segment starts at the first step whose tile differs from the tile of the segment's first
    state (Alg. 1, l. 3), after the last step of an episode (l. 4), and after `horizon` steps
    (l. 5). Printed Alg. 1 also advances t in the iteration that detects a tile change; here that
    step is the first of the new segment. Segment i spans [starts[i], starts[i+1]).
    """
    rows, cols = np.asarray(tiles)[:, 0].tolist(), np.asarray(tiles)[:, 1].tolist()
    ends = np.asarray(episode_ends, dtype=bool).tolist()
    starts, h = [0], 0
    for t in range(1, len(rows)):
        if ends[t - 1] or rows[t] != rows[h] or cols[t] != cols[h] or t - h == horizon:
            starts.append(t)
            h = t
    return np.array(starts if rows else [], dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# Inputs of the policies (Sect. 3.3, 5.1)
# ----------------------------------------------------------------------------------------------

PAD = CROP // 2
NEIGHBOURS_8 = np.array([[0, 1], [1, 1], [1, 0], [1, -1], [0, -1], [-1, -1], [-1, 0], [-1, 1]])
FEATURE_DIM = 17  # see ll_features
# the two forms of the MLP input (--mlp-input): "relative" (ll_features) and "paper"
# (paper_ll_features); per form its width and the two columns that hold the target tile
MLP_INPUTS = ("relative", "paper")
FEATURE_DIMS = {"relative": FEATURE_DIM, "paper": 16}
TARGET_COLUMNS = {"relative": slice(7, 9), "paper": slice(6, 8)}
# an input towards the sub-goal of option o = the one towards the start tile + SUBGOAL_SHIFTS[form][o]
SUBGOAL_SHIFTS = {form: np.zeros((NUM_OPTIONS, dim), dtype=np.float32)
                  for form, dim in FEATURE_DIMS.items()}
for _form, _shifts in SUBGOAL_SHIFTS.items():
    _shifts[:, TARGET_COLUMNS[_form]] = DIRECTIONS


@dataclass
class EpisodeMaps:
    """Per-episode maps, padded by CROP // 2 tiles: walls (1 = wall, off-map = wall) and the prior.

    The prior never changes within an episode, so it is computed once per (layout, goal).
    """

    walls: np.ndarray  # (E, 31, 31) float32
    prior: np.ndarray  # (E, 31, 31) float32, off-map = the floor value

    @classmethod
    def build(cls, layouts_: np.ndarray, goals: np.ndarray) -> "EpisodeMaps":
        layouts_ = np.asarray(layouts_, dtype=bool)
        priors = np.stack([cached_prior(lay, g) for lay, g in zip(layouts_, goals)])
        walls = np.pad(layouts_, ((0, 0), (PAD, PAD), (PAD, PAD)), constant_values=True)
        prior = np.pad(priors, ((0, 0), (PAD, PAD), (PAD, PAD)), constant_values=-(GRID**2))
        return cls(walls.astype(np.float32), prior.astype(np.float32))


def _rows(maps: EpisodeMaps, episodes) -> np.ndarray:
    """Episode index of each batch row: `episodes`, or one episode per row when None."""
    return np.arange(len(maps.walls)) if episodes is None else np.asarray(episodes)


def _crops(padded: np.ndarray, tiles: np.ndarray, size: int, episodes: np.ndarray) -> np.ndarray:
    """(B, size, size) windows of padded maps (E, 31, 31) centred on each tile."""
    offsets = np.arange(size) - size // 2 + PAD
    rows = tiles[:, 0, None, None] + offsets[None, :, None]
    cols = tiles[:, 1, None, None] + offsets[None, None, :]
    return padded[episodes[:, None, None], rows, cols]


def _neighbours(padded: np.ndarray, tiles: np.ndarray, offsets: np.ndarray,
                episodes: np.ndarray) -> np.ndarray:
    """(B, K) entries of padded maps (E, 31, 31) at each tile plus each of the K offsets (di, dj)."""
    cells = tiles[:, None, :] + offsets[None] + PAD
    return padded[episodes[:, None], cells[..., 0], cells[..., 1]]


def vrn_input(states: np.ndarray, maps: EpisodeMaps, episodes=None) -> np.ndarray:
    """z^I (B, 6, 7, 7): layout crop, prior crop, theta, xdot, ydot, thetadot broadcast (Sect. 5.1).

    Row b uses the maps of episode `episodes[b]` (default: episode b). The prior crop holds the
    prior's values (minus the moves to the goal), clipped to [v - PRIOR_CLIP, v + PRIOR_CLIP]
    around the value v of the agent's tile; walls and off-map tiles get v - PRIOR_CLIP.
    """
    states = np.asarray(states, dtype=np.float32)
    episodes = _rows(maps, episodes)
    tiles = tiles_of(states[:, :2])
    centre = maps.prior[episodes, tiles[:, 0] + PAD, tiles[:, 1] + PAD][:, None, None]
    prior = np.clip(_crops(maps.prior, tiles, CROP, episodes), centre - PRIOR_CLIP,
                    centre + PRIOR_CLIP)
    broadcast = np.broadcast_to(states[:, 2:, None, None], (len(states), 4, CROP, CROP))
    walls = _crops(maps.walls, tiles, CROP, episodes)
    return np.concatenate([walls[:, None], prior[:, None], broadcast], axis=1).astype(np.float32)


def ll_features(states: np.ndarray, target_tiles: np.ndarray, maps: EpisodeMaps,
                episodes=None) -> np.ndarray:
    """The MLP input (B, 17) for a target tile: the LL sub-goal z_sg, or the goal for flat policies.

    [offset of the agent from its tile centre (2), cos theta, sin theta, xdot, ydot, thetadot,
    target tile centre minus position (2), occupancy of the 8 neighbour tiles N, NE, ..., NW (8)].
    Positions enter only relative to tiles, so the features do not depend on where the maze is.
    """
    states = np.asarray(states, dtype=np.float32)
    episodes = _rows(maps, episodes)
    tiles = tiles_of(states[:, :2])
    offset = states[:, :2] - (tiles + 0.5)
    target = (np.asarray(target_tiles) + 0.5) - states[:, :2]
    occupancy = _neighbours(maps.walls, tiles, NEIGHBOURS_8, episodes)
    theta = states[:, 2:3]
    return np.concatenate([offset, np.cos(theta), np.sin(theta), states[:, 3:6], target, occupancy],
                          axis=1).astype(np.float32)


def paper_ll_features(states: np.ndarray, target_tiles: np.ndarray, maps: EpisodeMaps,
                      episodes=None) -> np.ndarray:
    """The MLP input of Sect. 5.1 (B, 16): "the state s alongside the tile representing the
    sub-goal, and an 8D binary occupancy vector for the neighboring tiles".

    [s = x, y, theta, xdot, ydot, thetadot (6), target tile index (2), occupancy of the 8
    neighbour tiles N, NE, ..., NW (8)], unnormalised: the networks standardise it with the
    dataset's statistics (networks.Standardise).
    """
    states = np.asarray(states, dtype=np.float32)
    episodes = _rows(maps, episodes)
    occupancy = _neighbours(maps.walls, tiles_of(states[:, :2]), NEIGHBOURS_8, episodes)
    return np.concatenate([states, np.asarray(target_tiles, dtype=np.float32), occupancy],
                          axis=1).astype(np.float32)


def mlp_input(form: str, states: np.ndarray, target_tiles: np.ndarray, maps: EpisodeMaps,
              episodes=None) -> np.ndarray:
    """The MLP input of `form` ("relative": ll_features, "paper": paper_ll_features)."""
    features = {"relative": ll_features, "paper": paper_ll_features}[form]
    return features(states, target_tiles, maps, episodes)


def point_targets(goal_points: np.ndarray) -> np.ndarray:
    """Goal points (cell units, PointMaze) as target "tiles" of the MLP input: the point less 0.5,
    since the features aim at a target tile's centre (tile + 0.5)."""
    return np.asarray(goal_points, dtype=np.float32) - np.float32(0.5)


def flat_targets(data: dict) -> np.ndarray:
    """The target of each transition's flat-policy input: the goal point where the dataset has
    goal points (the optional key "goal_points"), else the goal tile."""
    return point_targets(data["goal_points"]) if "goal_points" in data else data["goals"]


def episode_goals(data: dict) -> np.ndarray:
    """The goal tile of each episode (E, 2) of a loaded dataset."""
    first = np.flatnonzero(np.append(True, data["episode_ids"][1:] != data["episode_ids"][:-1]))
    return data["goals"][first]


def dataset_maps(data: dict) -> EpisodeMaps:
    """The padded wall and prior maps of every episode of a loaded dataset."""
    return EpisodeMaps.build(data["layouts"], episode_goals(data))


def flat_transitions(data: dict, form: str) -> dict:
    """A dataset's transitions for flat offline RL (TD3+BC, IQL): the MLP input of `form` at s
    and s', the actions, the sparse -1 / 0 rewards and 1 - terminal (only reaching the goal ends
    the bootstrap; a time-limit end does not)."""
    targets, maps = flat_targets(data), dataset_maps(data)
    features, next_features = (mlp_input(form, data[key], targets, maps, data["episode_ids"])
                               for key in ("observations", "next_observations"))
    return {"features": features, "next_features": next_features, "actions": data["actions"],
            "rewards": data["rewards"], "not_dones": 1.0 - data["terminals"].astype(np.float32)}


# ----------------------------------------------------------------------------------------------
# The physics a checkpoint or dataset records (env_pointmaze.physics)
# ----------------------------------------------------------------------------------------------

# world v2's physics: those of every checkpoint and dataset made before they recorded their own
UNRECORDED_PHYSICS = {"TIMESTEP": 0.01, "FRAME_SKIP": 10.0, "THRUST_GEAR": 3.0,
                      "REVERSE_THRUST": 0.15, "ROTATION_GEAR": 6.0, "DAMPING_XY": 0.3,
                      "DAMPING_THETA": 5.0, "AGENT_RADIUS": 0.15}


def physics_mismatch(recorded: dict | None, current: dict | None = None) -> str | None:
    """Why a checkpoint's or dataset's recorded physics are not `current` (default: those of
    PointMazeNav-v0 now; None: they are); a file that records none was made in world v2
    (UNRECORDED_PHYSICS)."""
    recorded = UNRECORDED_PHYSICS if recorded is None else recorded
    current = physics() if current is None else current
    differs = [f"{name} {recorded.get(name)} (now {value})" for name, value in current.items()
               if recorded.get(name) != value]
    return "it was made under other physics: " + ", ".join(differs) if differs else None


# ----------------------------------------------------------------------------------------------
# HL dataset pre-processing (Sect. 4.2, Eq. 5-6) and the option posterior (Eq. 4)
# ----------------------------------------------------------------------------------------------


@dataclass
class HLData:
    """Stage 0 of Alg. 2: the dataset as S HL segments (tuples D_{h_i}).

    Segment i covers transitions [h_i, h_{i+1}); its next HL input z^I_{h_{i+1}} is built from the
    `next_observation` of its last step, which is the next segment's first observation within an
    episode and the episode's final state for its last segment. The LL terms of a batch of
    segments are packed: only their real steps are evaluated, with no padding to H.
    """

    starts: np.ndarray  # (S,) index h_i of the segment's first transition
    lengths: np.ndarray  # (S,) its number of transitions h_{i+1} - h_i, 1..H
    episodes: np.ndarray  # (S,) episode of each segment
    start_states: np.ndarray  # (S, 6) s_{h_i}
    end_states: np.ndarray  # (S, 6) s_{h_{i+1}}
    start_tiles: np.ndarray  # (S, 2) z_{h_i}
    rewards: np.ndarray  # (S,) r^Z, Eq. (5)
    discounts: np.ndarray  # (S,) gamma^Z = gamma^(h_{i+1} - h_i), Eq. (5)
    dones: np.ndarray  # (S,) 1 only where the segment ends at the goal (a time limit bootstraps)
    labels: np.ndarray  # (S,) heuristic HL labels o-bar (Sect. 5.3), see heuristic_labels
    # (S,) the expert's HL action: diagnostics only, never trained on (but by hhim.py's --labels
    # collector ablation); None where the dataset has no expert options (D4RL's)
    expert_options: np.ndarray | None
    maps: EpisodeMaps
    observations: np.ndarray  # (N, 6) and actions (N, 2) of the dataset, indexed by `steps`
    actions: np.ndarray
    # (N,) whether a step is in its goal tile and (N, 2) its goal point as a target (point_targets),
    # in a world with goal points, where the LL aims at the goal point there whatever the option
    at_goal: np.ndarray | None = None
    goal_targets: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.episodes)

    def z_start(self, index: np.ndarray) -> np.ndarray:
        return vrn_input(self.start_states[index], self.maps, self.episodes[index])

    def z_end(self, index: np.ndarray) -> np.ndarray:
        return vrn_input(self.end_states[index], self.maps, self.episodes[index])

    def start_priors(self) -> np.ndarray:
        """(S, 4) prior values of each segment's start-tile N, E, S, W neighbours."""
        return _neighbours(self.maps.prior, self.start_tiles, DIRECTIONS, self.episodes)

    def ll_inputs(self, index: np.ndarray, options: np.ndarray | None = None,
                  form: str = "relative"):
        """The LL terms of segments `index`, packed over their R real steps (no padding).

        Returns the MLP inputs of `form` towards the sub-goal z_sg = start tile + direction of o
        (towards the goal point at a step in the goal tile of a world with goal points),
        (R, O, D) under every option o, or (R, D) under `options` (B,) alone; the actions (R, 2);
        and the batch row of each step (R,), for summing the steps of each segment.
        """
        lengths = self.lengths[index]
        rows = np.repeat(np.arange(len(index)), lengths)
        first_row = np.repeat(np.cumsum(lengths) - lengths, lengths)
        steps = self.starts[index][rows] + np.arange(len(rows)) - first_row
        towards_start = mlp_input(form, self.observations[steps], self.start_tiles[index][rows],
                                  self.maps, self.episodes[index][rows])
        shifts = SUBGOAL_SHIFTS[form]  # the features are built once; each option moves the target
        if options is None:
            features = towards_start[:, None] + shifts[None]
        else:
            features = towards_start + shifts[np.asarray(options)[rows]]
        goal_rows = [] if self.at_goal is None else np.flatnonzero(self.at_goal[steps])
        if len(goal_rows):
            towards_goal = mlp_input(form, self.observations[steps[goal_rows]],
                                     self.goal_targets[steps[goal_rows]], self.maps,
                                     self.episodes[index][rows[goal_rows]])
            features[goal_rows] = towards_goal[:, None] if options is None else towards_goal
        return features, self.actions[steps], rows

    def ll_statistics_inputs(self, form: str, segments: int = 10000) -> np.ndarray:
        """(R * O, D) LL inputs whose statistics normalise the paper form: every real step of a
        fixed random subset of `segments` segments, towards the sub-goal of every option."""
        index = np.random.default_rng(0).choice(len(self), size=min(segments, len(self)),
                                                replace=False)
        features = self.ll_inputs(np.sort(index), form=form)[0]
        return features.reshape(-1, features.shape[-1])


def heuristic_labels(start_tiles, end_tiles, episodes, start_priors) -> np.ndarray:
    """o-bar of Sect. 5.3: the direction of the tile change from z_{h_i} to z_{h_{i+1}}.

    A segment without a tile change (H ran out, or the episode ended in the same tile) gets the
    direction of the next tile change in its episode (the expert was still turning towards it);
    with none left, the best neighbour of the prior. `start_priors` (S, 4): prior values of the
    start tile's N, E, S, W neighbours.
    """
    change = end_tiles - start_tiles
    changed = (change != 0).any(axis=1)
    labels = np.where(changed, (change @ DIRECTIONS.T).argmax(axis=1), -1)
    following = -1
    for i in range(len(labels) - 1, -1, -1):  # carry the next change back within each episode
        if i + 1 < len(labels) and episodes[i + 1] != episodes[i]:
            following = -1
        if labels[i] >= 0:
            following = labels[i]
        else:
            labels[i] = following
    return np.where(labels >= 0, labels, start_priors.argmax(axis=1))


def hl_dataset(data: dict, gamma: float = 0.99, horizon: int = H) -> HLData:
    """Alg. 2, stage 0 (Sect. 4.2): segments (Alg. 1), z^I at both ends, r^Z, gamma^Z, d."""
    observations, next_observations = data["observations"], data["next_observations"]
    ends = data["terminals"] | data["timeouts"]
    tiles = tiles_of(observations[:, :2])
    starts = hl_segments(tiles, ends, horizon)
    bounds = np.append(starts, len(observations))
    lengths = np.diff(bounds)
    offsets = np.arange(horizon)
    mask = offsets[None] < lengths[:, None]  # (S, H) the real steps of each segment
    steps = starts[:, None] + np.minimum(offsets[None], lengths[:, None] - 1)
    last = bounds[1:] - 1
    discount_powers = np.where(mask, gamma ** offsets[None], 0.0)
    episodes = data["episode_ids"][starts]
    maps = dataset_maps(data)
    start_tiles = tiles[starts]
    end_states = next_observations[last]
    start_priors = _neighbours(maps.prior, start_tiles, DIRECTIONS, episodes)
    has_points = "goal_points" in data
    targets = point_targets(data["goal_points"]) if has_points else None
    at_goal = (tiles == data["goals"]).all(axis=1) if has_points else None
    return HLData(
        starts=starts, lengths=lengths, episodes=episodes, start_states=observations[starts],
        end_states=end_states, start_tiles=start_tiles,
        rewards=(discount_powers * data["rewards"][steps]).sum(axis=1).astype(np.float32),
        discounts=(gamma ** lengths).astype(np.float32),
        dones=data["terminals"][last].astype(np.float32),
        labels=heuristic_labels(start_tiles, tiles_of(end_states[:, :2]), episodes,
                                start_priors),
        expert_options=data["expert_options"][starts] if "expert_options" in data else None,
        maps=maps, observations=observations,
        actions=data["actions"], at_goal=at_goal, goal_targets=targets)


def option_posterior(log_omega: torch.Tensor, log_likelihood: torch.Tensor) -> torch.Tensor:
    """Eq. (4) in log space: p(o | D_{h_i}) proportional to omega(o | z) prod_t pi(a_t | s_t, o).

    log_omega (B, O); log_likelihood (B, O): sum_t log pi(a_t | s_t, o) over the segment's steps
    (0 for a segment without steps, which then gets exp(log_omega)).
    """
    # the shift cancels in Eq. (4); without it float32 rounds log_omega + (-1e5) to ~0.004
    log_likelihood = log_likelihood - log_likelihood.max(dim=-1, keepdim=True).values
    return torch.softmax(log_omega + log_likelihood, dim=-1)


def segment_log_likelihoods(hl: torch.nn.Module, ll: torch.nn.Module, data: HLData,
                            index: np.ndarray):
    """The terms of Eq. (4), (8), (9) for segments `index` under the HL `hl` (a networks.VRN) and
    the LL `ll` (a networks.GaussianMLP), on the networks' device:
    log omega(o | z^I_{h_i}) (B, O) and sum_t log pi(a_t | s_t, o) over each segment (B, O)."""
    device = next(hl.parameters()).device
    features, actions, rows = data.ll_inputs(index, form=ll.mlp_input)
    z = torch.as_tensor(data.z_start(index), device=device)
    log_omega = torch.log_softmax(hl.scores(z), dim=-1)
    log_pi = ll.log_prob(torch.as_tensor(actions, device=device)[:, None],
                         torch.as_tensor(features, device=device))  # (R, O), real steps only
    log_likelihood = torch.zeros_like(log_omega).index_add(
        0, torch.as_tensor(rows, device=device), log_pi)
    return log_omega, log_likelihood


def segment_posteriors(hl: torch.nn.Module, ll: torch.nn.Module, data: HLData, index: np.ndarray,
                       batch_size: int = 2048, desc: str | None = None) -> np.ndarray:
    """Eq. (4) under fixed parameters for segments `index` -> (len(index), O), in batches without
    gradients; `desc` shows a progress bar."""
    from tqdm import tqdm
    chunks = []
    with torch.no_grad():
        for start in tqdm(range(0, len(index), batch_size), desc=desc, disable=desc is None,
                          mininterval=2):
            chunk = index[start:start + batch_size]
            chunks.append(option_posterior(*segment_log_likelihoods(hl, ll, data, chunk)).cpu())
    return torch.cat(chunks).numpy()


def hl_transitions(data: HLData, index: np.ndarray, device: torch.device):
    """The HL transitions of segments `index` as tensors: z^I_{h_i}, z^I_{h_{i+1}}, r^Z, gamma^Z, d
    (the inputs of Eq. 13)."""
    return tuple(torch.as_tensor(a, device=device) for a in (
        data.z_start(index), data.z_end(index), data.rewards[index], data.discounts[index],
        data.dones[index]))


def best_permutation_accuracy(predicted: np.ndarray, target: np.ndarray) -> tuple[float, tuple]:
    """Accuracy of predicted options against targets, maximised over permutations of the options
    (stage 1 without init may assign behaviours to options in any order, Fig. 3b)."""
    import itertools
    best = (-1.0, ())
    for perm in itertools.permutations(range(NUM_OPTIONS)):
        best = max(best, (float((np.array(perm)[predicted] == target).mean()), perm))
    return best
