"""World generation: terrain, obstacles, goals, spawn points, topology (no MuJoCo)."""

import collections

import numpy as np
import pytest

from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas import layout as layout_lib
from goalcycle_suite.arenas.terrain import generate_terrain
from goalcycle_suite.params import TaskParams
from goalcycle_suite.rules import topology

COMPLEX = TaskParams(world_size=32.0, horizontal_obstacle_density=0.005,
                     vertical_obstacle_density=0.04, terrain_amplitude=2.0,
                     terrain_frequency=0.06)


def layouts(params, seeds, players=2):
    return [layout_lib.sample_layout(params, np.random.default_rng(s), players) for s in seeds]


def test_terrain_is_seeded_bounded_and_flat_when_asked():
    a = generate_terrain(32.0, 3.0, 0.1, seed=1)
    b = generate_terrain(32.0, 3.0, 0.1, seed=1)
    c = generate_terrain(32.0, 3.0, 0.1, seed=2)
    np.testing.assert_array_equal(a.heights, b.heights)
    assert not np.allclose(a.heights, c.heights)
    assert np.abs(a.heights).max() <= 3.0
    assert a.heights.max() - a.heights.min() > 1.0  # actually bumpy
    assert generate_terrain(32.0, 0.0, 0.1, seed=1).flat
    assert generate_terrain(32.0, 3.0, 0.0, seed=1).flat
    # The grid spans the world exactly and matches MuJoCo's sample layout.
    assert a.heights.shape[0] == a.heights.shape[1]
    assert a.cell * (a.heights.shape[0] - 1) == pytest.approx(32.0)
    assert a.height_at(-16.0, -16.0) == pytest.approx(a.heights[0, 0])
    assert a.height_at(-16.0 + a.cell, -16.0) == pytest.approx(a.heights[0, 1])  # +x is a column


def test_higher_frequency_gives_rougher_terrain():
    smooth = generate_terrain(32.0, 3.0, 0.02, seed=5)
    rough = generate_terrain(32.0, 3.0, 0.12, seed=5)
    assert np.abs(np.diff(rough.heights, axis=1)).mean() > 2 * np.abs(np.diff(smooth.heights, axis=1)).mean()


def test_goals_never_overlap_stay_inside_and_clear_of_obstacles():
    for lay in layouts(COMPLEX, range(30)):
        goals = lay.goal_positions
        r = lay.goal_radius
        assert r == pytest.approx((32.0 / 8 + 2) / 2)
        distances = np.linalg.norm(goals[:, None, :2] - goals[None, :, :2], axis=-1)
        assert np.all(distances[np.triu_indices(len(goals), 1)] >= 2 * r)
        assert np.all(np.abs(goals[:, :2]) <= 16.0 - r + 1e-9)
        for x, y, _, radius in lay.pillars:
            assert np.all(np.hypot(goals[:, 0] - x, goals[:, 1] - y) >= radius + dims.AVATAR_RADIUS)
        for g in goals:
            assert layout_lib._distance_to_logs(g[:2], lay.logs) >= dims.LOG_RADIUS + dims.AVATAR_RADIUS
        # Colours: distinct, from the palette of 8.
        assert len(set(lay.goal_color_ids.tolist())) == len(goals)
        assert set(lay.goal_color_ids.tolist()) <= set(range(8))


def test_spawn_points_clear_of_goals_obstacles_and_each_other():
    for lay in layouts(COMPLEX, range(30), players=3):
        spawns = lay.spawn_positions
        for p in spawns:
            assert np.all(np.linalg.norm(lay.goal_positions[:, :2] - p[:2], axis=1)
                          >= lay.goal_radius + dims.AVATAR_RADIUS)
            for x, y, _, radius in lay.pillars:
                assert np.hypot(p[0] - x, p[1] - y) >= radius + dims.AVATAR_RADIUS
            assert layout_lib._distance_to_logs(p[:2], lay.logs) >= dims.LOG_RADIUS + dims.AVATAR_RADIUS
            # Standing on the ground, inside the barrier.
            assert p[2] == pytest.approx(lay.terrain.height_at(p[0], p[1]) + dims.AVATAR_RADIUS, abs=0.05)
            assert np.all(np.abs(p[:2]) < 16.0)
        d = np.linalg.norm(spawns[:, None, :2] - spawns[None, :, :2], axis=-1)
        assert np.all(d[np.triu_indices(len(spawns), 1)] >= 2 * dims.AVATAR_RADIUS)


def test_obstacle_slopes_respected():
    steep = COMPLEX.replace(terrain_amplitude=3.0, terrain_frequency=0.08,
                            vertical_obstacle_density=0.05, horizontal_obstacle_density=0.007)
    pillars = logs = 0
    for lay in layouts(steep, range(15)):
        for x, y, _, radius in lay.pillars:
            assert lay.terrain.max_slope_deg_over(x, y, radius) < dims.VERTICAL_MAX_SLOPE_DEG
        for x, y, *_ in lay.logs:
            assert lay.terrain.slope_deg_at(x, y) < dims.HORIZONTAL_MAX_SLOPE_DEG
        pillars += len(lay.pillars)
        logs += len(lay.logs)
    expected = 15 * 0.05 * 32 * 32
    # Steep terrain rejects candidates: fewer pillars than on flat ground, but some.
    assert 0 < pillars < 0.9 * expected
    assert logs > 0


def test_obstacle_counts_match_densities_in_expectation():
    params = TaskParams(world_size=24.0, vertical_obstacle_density=0.05,
                        horizontal_obstacle_density=0.007)
    lays = layouts(params, range(200), players=1)
    lam_v, lam_h = 0.05 * 24 * 24, 0.007 * 24 * 24  # the paper: ~29 and ~4 at 24 m
    pillar_counts = np.array([len(l.pillars) for l in lays])
    assert abs(pillar_counts.mean() - lam_v) < 4 * np.sqrt(lam_v / len(lays))
    # Logs that the barrier would cut to under 1 m are dropped, so a few fall short.
    log_counts = np.array([len(l.logs) for l in lays])
    assert 0.85 * lam_h < log_counts.mean() < lam_h + 4 * np.sqrt(lam_h / len(lays))


def test_obstacle_shapes():
    params = TaskParams(world_size=37.0, vertical_obstacle_density=0.03,
                        horizontal_obstacle_density=0.007)
    lays = layouts(params, range(20), players=1)
    radii = np.concatenate([l.pillars[:, 3] for l in lays])
    assert radii.min() >= 0.375 and radii.max() <= 1.125
    assert radii.max() - radii.min() > 0.6
    logs = np.concatenate([l.logs for l in lays])
    assert np.all(logs[:, 4] <= dims.LOG_LENGTH / 2 + 1e-9)
    assert np.mean(np.isclose(logs[:, 4], dims.LOG_LENGTH / 2)) > 0.2  # uncut ones are 16 m
    raised = logs[:, 5] == 1
    assert 0 < raised.mean() < 0.5  # a minority
    # Lying logs rest on the flat ground; raised ones leave a crouch-height gap.
    np.testing.assert_allclose(logs[~raised, 2], dims.LOG_RADIUS)
    np.testing.assert_allclose(logs[raised, 2], dims.RAISED_LOG_RADIUS + dims.RAISED_LOG_CLEARANCE)
    # Every log lies inside the barrier.
    for x, y, _, yaw, half, _ in logs:
        for sign in (-1, 1):
            end = np.array([x, y]) + sign * half * np.array([np.cos(yaw), np.sin(yaw)])
            assert np.all(np.abs(end) <= 37.0 / 2 + 1e-6)


@pytest.mark.parametrize("num_goals", [4, 5])
def test_uniform_topology_makes_crossing_counts_equally_likely(num_goals):
    params = TaskParams(world_size=32.0, num_goals=num_goals, uniform_topology=True)
    counts = collections.Counter(l.crossings for l in layouts(params, range(300), players=1))
    possible = topology.possible_crossings(num_goals)
    assert set(counts) == set(possible)
    expected = 300 / len(possible)
    chi2 = sum((counts[k] - expected) ** 2 / expected for k in possible)
    assert chi2 < 20.0  # p ~ 5e-4 for 4 degrees of freedom


def test_without_uniform_topology_zero_crossings_dominate():
    params = TaskParams(world_size=32.0, num_goals=5, uniform_topology=False)
    counts = collections.Counter(l.crossings for l in layouts(params, range(300), players=1))
    # Random orders over random layouts are far from uniform over topologies.
    assert counts[5] < 300 / 5 / 2


def test_crossings_and_orders_are_consistent():
    for lay in layouts(COMPLEX, range(10)):
        sigma, inverse = lay.orders
        assert topology.crossings(lay.goal_positions[:, :2], sigma) == lay.crossings
        assert topology.crossings(lay.goal_positions[:, :2], inverse) == lay.crossings
        assert sorted(sigma) == list(range(COMPLEX.num_goals))


def test_layouts_are_deterministic_for_a_seed():
    a, b = layouts(COMPLEX, [11, 11])
    np.testing.assert_array_equal(a.goal_positions, b.goal_positions)
    np.testing.assert_array_equal(a.pillars, b.pillars)
    np.testing.assert_array_equal(a.logs, b.logs)
    np.testing.assert_array_equal(a.terrain.heights, b.terrain.heights)
    assert a.orders == b.orders
