"""The expert collector: a tiny CLI run of each quality, the expert's HL timing and choices, and
the expert on a user's own maze."""

import contextlib
import io

import numpy as np
import pytest

import collect_data
import common
import dataset_io
import evaluation
from conftest import run_main


@pytest.fixture(scope="module")
def optimal(tiny_dataset):
    return dataset_io.load_dataset(tiny_dataset)


@pytest.fixture(scope="module")
def mediocre(tmp_path_factory):
    path = tmp_path_factory.mktemp("mediocre") / "mediocre.npz"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        run_main("collect_data.py", "--quality", "mediocre", "--collector", "scripted",
                 "--rollouts-per-pair", "1", "--out", path, "--eval-episodes", "0")
    assert "success rate" in printed.getvalue()
    return dataset_io.load_dataset(str(path))


def _success_rate(data) -> float:
    return float(data["terminals"].sum() / len(data["layout_ids"]))


def _segment_starts(data) -> np.ndarray:
    return common.hl_segments(common.tiles_of(data["observations"][:, :2]),
                              data["terminals"] | data["timeouts"], common.H)


def _best_prior_option(data, index) -> np.ndarray:
    """Independently of the expert: the first N/E/S/W neighbour of the highest prior value."""
    episodes = data["episode_ids"][index]
    tiles = common.tiles_of(data["observations"][index, :2])
    unique, first = np.unique(episodes, return_index=True)
    priors = {e: common.value_prior(data["layouts"][e], data["goals"][index[f]])
              for e, f in zip(unique, first)}
    values = np.array([[priors[e][tuple(tile + d)] for d in common.DIRECTIONS]
                       for e, tile in zip(episodes, tiles)])
    return values.argmax(axis=1)


def test_tiny_collection_loads_with_one_episode_per_pair(optimal):
    pairs = common.start_goal_pairs(1)
    assert len(optimal["layout_ids"]) == len(pairs) == 300
    assert np.array_equal(np.unique(optimal["episode_ids"]), np.arange(300))
    first = np.flatnonzero(np.append(True, np.diff(optimal["episode_ids"]) != 0))
    assert [(int(lid), common.tile_of(optimal["observations"][t, :2]),
             tuple(int(v) for v in optimal["goals"][t]))
            for lid, t in zip(optimal["layout_ids"], first)] == pairs
    assert np.array_equal(optimal["layouts"], common.layouts()[optimal["layout_ids"]])
    lengths = np.diff(np.append(first, len(optimal["actions"])))
    assert (lengths[optimal["timeouts"][np.cumsum(lengths) - 1]] == common.T_MAX).all()
    assert (lengths <= common.T_MAX).all() and (np.abs(optimal["actions"]) <= 1).all()
    assert optimal["meta"]["quality"] == "optimal" and optimal["meta"]["H"] == common.H
    assert optimal["meta"]["dt"] == pytest.approx(0.1)


def test_optimal_expert_succeeds(optimal):
    # world v3: the prior-following scripted expert overshoots some L-shaped turns (weak braking,
    # momentum) and orbits them until the time limit; 0.849 over 6000 setting-1 episodes
    assert 0.75 <= _success_rate(optimal) <= 0.93
    goal_reached = common.tiles_of(optimal["next_observations"][optimal["terminals"], :2])
    assert np.array_equal(goal_reached, optimal["goals"][optimal["terminals"]])


@pytest.mark.parametrize("quality", ["optimal", "mediocre"])
def test_expert_options_change_only_at_segment_starts(optimal, mediocre, quality):
    data = {"optimal": optimal, "mediocre": mediocre}[quality]
    starts = _segment_starts(data)
    options = data["expert_options"]
    segment = np.cumsum(np.isin(np.arange(len(options)), starts)) - 1
    assert np.array_equal(options, options[starts][segment])  # constant within each segment
    changes = np.flatnonzero(np.diff(options) != 0) + 1
    assert np.isin(changes, starts).all()


def test_optimal_expert_hl_follows_the_prior(optimal):
    starts = _segment_starts(optimal)
    assert np.array_equal(optimal["expert_options"][starts], _best_prior_option(optimal, starts))


class _DecisionRecorder(evaluation.HierarchicalPolicy):
    """The expert, also recording which rows took a new HL decision at each step."""

    def __init__(self, policy):
        super().__init__(policy.choose_options, policy.low_level, policy.horizon)
        self.decisions = []

    def act(self, obs):
        actions = super().act(obs)
        self.decisions.append(self.segment_steps == 1)  # reset to 0, then counted, this step
        return actions


@pytest.mark.parametrize("quality", ["optimal", "mediocre"])
def test_expert_decides_exactly_at_algorithm_1_segment_starts(quality):
    episodes = (evaluation.evaluation_episodes(1, 2, seed=3)
                + evaluation.evaluation_episodes(3, 1, seed=3))
    policy = _DecisionRecorder(collect_data.expert(quality, 0))
    result = evaluation.rollout(policy, episodes, seed=77, record=True)
    decisions = np.stack(policy.decisions, axis=1)  # (E, steps)
    for k, length in enumerate(result.lengths):
        observations = result.transitions["observations"][k]
        ends = np.zeros(length, dtype=bool)
        ends[-1] = True
        starts = common.hl_segments(common.tiles_of(observations[:, :2]), ends, common.H)
        assert np.array_equal(np.flatnonzero(decisions[k, :length]), starts), k


def test_mediocre_collector_is_clearly_worse(optimal, mediocre):
    rate = _success_rate(mediocre)
    assert 0.4 <= rate <= 0.95
    assert rate < _success_rate(optimal) - 0.04
    assert mediocre["meta"]["quality"] == "mediocre"
    # its HL picks a uniformly random direction with probability MEDIOCRE_RANDOM_HL, which is
    # not the prior's choice 3 times in 4
    starts = _segment_starts(mediocre)
    wrong = float((mediocre["expert_options"][starts] != _best_prior_option(mediocre, starts)).mean())
    assert wrong == pytest.approx(0.75 * collect_data.MEDIOCRE_RANDOM_HL, abs=0.04)


def _own_maze(with_wall: bool) -> np.ndarray:
    maze = np.ones((25, 25), dtype=int)
    maze[1:-1, 1:-1] = 0
    if with_wall:
        maze[12, 1:20] = 1  # a long wall to go around, gap at the top
    return maze


@pytest.mark.parametrize("with_wall", [False, True])
def test_expert_on_a_users_own_maze(with_wall):
    maze = _own_maze(with_wall)
    episodes = [(maze, (3, 3), (20, 18))] * 4 + [(maze, (20, 3), (3, 18))] * 2
    result = evaluation.evaluate(collect_data.expert("optimal", 0), episodes, seed=5)
    # world v3: the prior-following expert may orbit the turn of an L-shaped path until the time
    # limit (4 of these 6 episodes succeed, without and with the wall)
    assert sum(result["successes"]) >= 2, result
    shortest = common.bfs_distances(maze.astype(bool), (20, 18))[3, 3]
    lengths = np.array(result["lengths"])[result["successes"]]
    assert lengths.mean() < 15 * shortest  # 0.1 s steps, about 1 tile/s or faster
