"""Layouts, pairs, tiles, the greedy navigator probe, the prior plan and Algorithm 1."""

import os
import subprocess
import sys

import numpy as np
import pytest

import common
import env_pointmaze
import evaluation


def test_env_module_owns_the_world_and_common_re_exports_it():
    code = "import sys, env_pointmaze; assert not {'common', 'torch'} & set(sys.modules)"
    root = os.path.dirname(os.path.abspath(env_pointmaze.__file__))
    assert subprocess.run([sys.executable, "-c", code], cwd=root).returncode == 0
    for name in ("GRID", "T_MAX", "NUM_DATA_LAYOUTS", "PAIR_DISTANCE", "DIRECTIONS", "tile_of",
                 "tiles_of", "tile_center", "bfs_distances", "is_connected", "layouts",
                 "layout_array", "start_goal_pairs", "greedy_navigator_success",
                 "navigator_fractions"):
        assert getattr(common, name) is getattr(env_pointmaze, name), name


def test_layouts_shape_ring_connected_deterministic():
    layouts = common.layouts()
    assert layouts.shape == (24, 25, 25) and layouts.dtype == bool
    assert layouts[:, [0, -1], :].all() and layouts[:, :, [0, -1]].all()
    for layout in layouts:
        assert common.is_connected(layout)
        assert 0.09 < layout[1:-1, 1:-1].mean() < 0.13  # open mazes: 10-12 % interior walls
    assert len({layout.tobytes() for layout in layouts}) == 24
    rng = np.random.default_rng(env_pointmaze.LAYOUT_SEED)
    assert np.array_equal(env_pointmaze._random_layout(rng), layouts[0])


def _room(*walls) -> np.ndarray:
    """An empty 25 x 25 room (outer ring) with extra wall tiles."""
    layout = np.ones((25, 25), dtype=bool)
    layout[1:-1, 1:-1] = False
    for tile in walls:
        layout[tile] = True
    return layout


def test_greedy_navigator_succeeds_where_every_greedy_move_gets_closer():
    # empty room: every move reduces the Manhattan distance by one, so exactly that many moves
    for seed in range(5):
        rng = np.random.default_rng(seed)
        assert env_pointmaze.greedy_navigator_success(_room(), (3, 3), (20, 18), rng, max_moves=32)
        assert not env_pointmaze.greedy_navigator_success(_room(), (3, 3), (20, 18), rng,
                                                          max_moves=31)
    # one wall tile in the way: it steps aside (N or S at random) and goes on along the next row
    blocked = _room((12, 12))
    for seed in range(5):
        assert env_pointmaze.greedy_navigator_success(blocked, (5, 12), (20, 12),
                                                      np.random.default_rng(seed))
    assert env_pointmaze.greedy_navigator_success(blocked, (20, 12), (20, 12),
                                                  np.random.default_rng(0), max_moves=0)


def test_greedy_navigator_gets_stuck_in_a_u_shaped_wall():
    # a cup open towards the start, the goal behind its bottom: the navigator walks in and then
    # moves between (11, 11), (11, 12), (11, 13) for ever, although a path exists
    cup = _room(*[(12, j) for j in range(9, 16)], *[(i, j) for i in range(8, 12) for j in (9, 15)])
    assert common.bfs_distances(cup, (20, 12))[3, 12] > 0
    for seed in range(5):
        assert not env_pointmaze.greedy_navigator_success(cup, (3, 12), (20, 12),
                                                          np.random.default_rng(seed))


def test_layout_openness_is_calibrated_on_the_greedy_navigator():
    # the paper's flat BC, which sees only local information, solves many of its pairs: the
    # layouts are open enough that the local navigator solves 75-90 % of every setting's pairs
    fractions = env_pointmaze.navigator_fractions()
    assert set(fractions) == {1, 2, 3}
    for setting, fraction in fractions.items():
        assert 0.75 <= fraction <= 0.90, (setting, fraction)


def _bellman_ford_prior(layout, goal):
    """Independent reference: synchronous value iteration V(z) = max_neighbour V - 1."""
    value = np.full(layout.shape, -np.inf)
    value[goal] = 0.0
    for _ in range(layout.size):
        padded = np.pad(value, 1, constant_values=-np.inf)
        best = np.max([padded[2:, 1:-1], padded[:-2, 1:-1], padded[1:-1, 2:], padded[1:-1, :-2]],
                      axis=0)
        new = np.where(layout, -np.inf, np.maximum(value, best - 1))
        new[goal] = 0.0
        if np.array_equal(new, value):
            break
        value = new
    return value


@pytest.mark.parametrize("layout_id", range(24))
def test_value_prior_matches_value_iteration(layout_id):
    layout = common.layouts()[layout_id]
    goal = tuple(np.argwhere(~layout)[layout_id * 7 % (~layout).sum()])
    prior = common.value_prior(layout_id, goal)
    reference = _bellman_ford_prior(layout, goal)
    reachable = np.isfinite(reference)
    assert np.array_equal(prior[reachable], reference[reachable])
    assert prior[goal] == 0
    assert (prior[~reachable] < prior[reachable].min()).all()


def test_value_prior_unreachable_tiles_get_the_floor():
    layout = np.ones((25, 25), dtype=bool)
    layout[1:4, 1:4] = False
    layout[10, 10] = False  # an enclosed free tile
    prior = common.value_prior(layout, (1, 1))
    assert prior[3, 3] == -4 and prior[1, 2] == -1
    assert prior[10, 10] == prior[0, 0] < prior[3, 3]


def test_tiles_and_directions():
    assert common.tile_of((3.99, 0.01)) == (3, 0)
    assert np.allclose(common.tile_center((3, 0)), (3.5, 0.5))
    assert common.tile_of(common.tile_center((7, 11))) == (7, 11)
    assert common.DIRECTIONS.tolist() == [[0, 1], [1, 0], [0, -1], [-1, 0]]  # N=+y E=+x S W


def test_start_goal_pairs():
    layouts = common.layouts()
    s1, s2, s3 = (common.start_goal_pairs(s) for s in (1, 2, 3))
    assert len(s1) == 300 and len(s2) == 600 and len(s3) == 600
    assert {lid for lid, _, _ in s1} == set(range(12)) == {lid for lid, _, _ in s2}
    assert {lid for lid, _, _ in s3} == set(range(12, 24))
    # setting 2 (Sect. 5.1): setting 1's pairs, and additionally each with start and goal swapped
    assert set(s2) == set(s1) | {(lid, goal, start) for lid, start, goal in s1}
    assert not set(s1) & {(lid, goal, start) for lid, start, goal in s1}
    for lid, start, goal in s1 + s2 + s3:
        d = common.bfs_distances(layouts[lid], goal)[start]
        assert common.PAIR_DISTANCE[0] <= d <= common.PAIR_DISTANCE[1]


def test_evaluation_episodes():
    episodes = evaluation.evaluation_episodes(3, per_layout=10, seed=1)
    assert len(episodes) == 120
    assert all(e in set(common.start_goal_pairs(3)) for e in episodes)
    assert episodes == evaluation.evaluation_episodes(3, per_layout=10, seed=1)
    assert episodes != evaluation.evaluation_episodes(3, per_layout=10, seed=2)


def test_an_evaluation_on_fewer_layouts_runs_the_first_layouts_episodes():
    full, reset_seed = evaluation.setting_episodes(2, 3, seed=7)
    assert [lid for lid, _, _ in full] == [lid for lid in dict.fromkeys(l for l, _, _ in full)
                                           for _ in range(3)]  # layout by layout, 3 each
    fewer, fewer_seed = evaluation.setting_episodes(2, 3, seed=7, layouts=2)
    assert fewer == full[:6] and fewer_seed == reset_seed
    assert len({lid for lid, _, _ in fewer}) == 2


def _segments(tiles, ends, horizon=3):
    return common.hl_segments(np.array(tiles), np.array(ends, dtype=bool), horizon).tolist()


def test_hl_segments_tile_change():
    # the step whose tile differs from the segment's first tile starts the next segment
    tiles = [(1, 1), (1, 1), (1, 2), (1, 2), (2, 2)]
    assert _segments(tiles, [0, 0, 0, 0, 1]) == [0, 2, 4]


def test_hl_segments_compares_with_the_segment_start_tile():
    # back in the start tile after leaving it: the leaving step started a segment, so the return
    # step differs from *that* segment's tile and starts another
    tiles = [(1, 1), (1, 2), (1, 1)]
    assert _segments(tiles, [0, 0, 1], horizon=10) == [0, 1, 2]


def test_hl_segments_horizon():
    tiles = [(1, 1)] * 7
    assert _segments(tiles, [0] * 6 + [1], horizon=3) == [0, 3, 6]


def test_hl_segments_episode_boundary_without_tile_change():
    # episode 0 ends at t=1 (time limit) and episode 1 starts in the same tile
    tiles = [(1, 1), (1, 1), (1, 1), (1, 1)]
    assert _segments(tiles, [0, 1, 0, 1]) == [0, 2]


def test_hl_segments_episode_boundary_with_tile_change():
    tiles = [(1, 1), (1, 1), (5, 5), (5, 5), (5, 6)]
    assert _segments(tiles, [0, 1, 0, 0, 1]) == [0, 2, 4]


def test_hl_segments_all_rules_together():
    tiles = [(1, 1)] * 4 + [(1, 2)] + [(3, 3)] * 2
    ends = [0, 0, 0, 0, 1, 0, 1]
    # horizon at 3, tile change at 4 (which also ends episode 0), episode start at 5
    assert _segments(tiles, ends) == [0, 3, 4, 5]
