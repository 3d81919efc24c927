"""The expert collector: a tiny CLI run of each quality, the expert's HL timing and choices, and
the expert on a user's own maze."""

import contextlib
import io
import os

import numpy as np
import pytest

import collect_data
import common
import dataset_io
import evaluation
from conftest import main_exit, run_main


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


# --hl-epsilon and --ll-noise: the two axes of sub-optimality, from the committed collector

SMALL = ["--rollouts-per-pair", "1", "--pairs-per-layout", "2", "--eval-episodes", "0"]


@pytest.fixture(scope="module")
def collect_small(tmp_path_factory):
    """collect(*argv) -> the loaded dataset of a 24-episode collection by collectors/optimal.pt."""
    folder, made = tmp_path_factory.mktemp("suboptimal"), {}

    def collect(*argv):
        if argv not in made:
            path = folder / f"{len(made)}.npz"
            with contextlib.redirect_stdout(io.StringIO()):
                run_main("collect_data.py", "--quality", "optimal", *SMALL, *argv, "--out", path)
            made[argv] = dataset_io.load_dataset(str(path))
        return made[argv]
    return collect


def _first_steps(data) -> np.ndarray:
    return np.flatnonzero(np.append(True, np.diff(data["episode_ids"]) != 0))


def _non_wall_options(data, index) -> np.ndarray:
    """Whether the option executed at each step of `index` points from the agent's tile into a
    free tile of its episode's layout."""
    tiles = common.tiles_of(data["observations"][index, :2])
    cells = tiles + common.DIRECTIONS[data["expert_options"][index]]
    return ~data["layouts"][data["episode_ids"][index], cells[:, 0], cells[:, 1]]


def test_hl_epsilon_executes_random_non_wall_options(collect_small):
    greedy, random_hl = collect_small(), collect_small("--hl-epsilon", "1")
    assert greedy["meta"]["collector"].endswith("optimal.pt")
    for data in (greedy, random_hl):
        starts = _segment_starts(data)
        assert _non_wall_options(data, starts).all()  # no option ever points into a wall
    # the first decisions are taken in the same states (same seed): epsilon 1 replaces the argmax
    # by a uniform non-wall option, which differs from it in about half the episodes or more
    g, r = _first_steps(greedy), _first_steps(random_hl)
    assert np.array_equal(greedy["observations"][g], random_hl["observations"][r])
    differs = greedy["expert_options"][g] != random_hl["expert_options"][r]
    assert 0.3 <= differs.mean() < 1.0
    assert _success_rate(random_hl) < _success_rate(greedy)
    starts = _segment_starts(random_hl)
    assert len(np.unique(random_hl["expert_options"][starts])) == 4


def test_ll_noise_perturbs_the_actions_within_the_action_space(collect_small):
    clean, noisy = collect_small(), collect_small("--ll-noise", "0.2")
    assert (np.abs(noisy["actions"]) <= 1.0).all()
    c, n = _first_steps(clean), _first_steps(noisy)  # the same start states and first HL actions
    assert np.array_equal(clean["observations"][c], noisy["observations"][n])
    assert np.array_equal(clean["expert_options"][c], noisy["expert_options"][n])
    difference = noisy["actions"][n] - clean["actions"][c]
    assert (np.abs(difference) > 1e-4).mean() > 0.5 and np.abs(difference).max() < 1.0


def test_ll_noise_has_the_given_std(collect_small):
    """The noisy LL against the collector's on the states of a dataset: the difference is
    Gaussian noise of std --ll-noise where the clean action leaves room for it."""
    data = collect_small()
    states, tiles = data["observations"], common.tiles_of(data["observations"][:, :2])
    subgoals = tiles + common.DIRECTIONS[data["expert_options"]]
    path = os.path.join(collect_data.COLLECTORS, "optimal.pt")
    clean = collect_data.collecting_policy(path, "optimal", 0)
    noisy = collect_data.collecting_policy(path, "optimal", 0, ll_noise=0.1)
    features = common.mlp_input(clean.mlp_input, states, subgoals, common.dataset_maps(data),
                                data["episode_ids"])
    a, b = clean.low_level(features, None), noisy.low_level(features, None)
    assert (np.abs(b) <= 1.0).all()
    room = np.abs(a) < 0.6  # clipping would need noise of 4 std
    diff = (b - a)[room]
    assert room.sum() > 1000 and np.std(diff) == pytest.approx(0.1, rel=0.1)
    assert abs(np.mean(diff)) < 0.01
    again = collect_data.collecting_policy(path, "optimal", 0, ll_noise=0.1)
    assert np.array_equal(again.low_level(features, None), b)  # seeded from --seed


def test_same_seed_same_dataset_and_meta_records_the_options(collect_small):
    argv = ("--hl-epsilon", "0.5", "--ll-noise", "0.1")
    first = collect_small(*argv)
    second = collect_small(*argv, "--batch", "500")  # a second collection, same options and seed
    for key in first:
        if key != "meta":
            assert np.array_equal(first[key], second[key]), key
    other_seed = collect_small(*argv, "--seed", "1")
    assert not np.array_equal(first["observations"][:5], other_seed["observations"][:5])
    assert (first["meta"]["hl_epsilon"], first["meta"]["ll_noise"]) == (0.5, 0.1)
    assert (collect_small()["meta"]["hl_epsilon"], collect_small()["meta"]["ll_noise"]) == (0, 0)


def test_suboptimality_applies_to_a_collector_checkpoint(collect_small):
    path = os.path.join(collect_data.COLLECTORS, "mediocre.pt")
    data = collect_small("--collector", path, "--hl-epsilon", "0.3", "--ll-noise", "0.1")
    assert data["meta"]["collector"].endswith("mediocre.pt")
    assert (data["meta"]["hl_epsilon"], data["meta"]["ll_noise"]) == (0.3, 0.1)
    assert _non_wall_options(data, _segment_starts(data)).all()
    assert (np.abs(data["actions"]) <= 1.0).all()


@pytest.mark.parametrize("argv, message", [
    (["--hl-epsilon", "1.5"], "--hl-epsilon 1.5: must be in [0, 1]"),
    (["--hl-epsilon", "-0.1"], "--hl-epsilon -0.1: must be in [0, 1]"),
    (["--ll-noise", "-1"], "--ll-noise -1.0: must be >= 0"),
    (["--ll-noise", "nan"], "--ll-noise nan: must be >= 0"),
])
def test_bad_suboptimality_values_are_one_line_errors(capsys, tmp_path, argv, message):
    status, error = main_exit(capsys, "collect_data.py", *argv, "--out", tmp_path / "x.npz")
    assert status == 2 and error == f"error: {message}\n"
    assert not (tmp_path / "x.npz").exists()


def test_random_free_options_are_uniform_over_the_free_neighbours():
    import networks
    z = np.zeros((3000, 1, common.CROP, common.CROP), dtype=np.float32)  # channel 0: walls
    rows, cols = zip(*networks.READOUT)
    z[:1000, 0, rows[0], cols[0]] = z[:1000, 0, rows[1], cols[1]] = 1.0  # North, East walled
    z[2000:, 0, list(rows), list(cols)] = 1.0  # all four walled
    options, some = networks.random_free_options(z, np.random.default_rng(0))
    assert some.tolist() == [True] * 2000 + [False] * 1000
    assert set(options[:1000]) == {2, 3} and abs((options[:1000] == 2).mean() - 0.5) < 0.05
    assert np.bincount(options[1000:2000], minlength=4).min() > 200  # all four, about 250 each
    assert (options[2000:] == 0).all()
