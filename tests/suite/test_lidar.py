"""The 14x14 LIDAR and the AVATAR sensor: layout, classes, colours, distances, dropout.

Scenes are hand-built (a sampled `WorldLayout` with its obstacles, goals and spawn points
replaced, played through `GoalCycleTask.use_layout`), so every expected reading can be
worked out by hand. Goals not in use are parked 1 km up, beyond the 128 m view.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest

from goalcycle_suite import dimensions as dims
from goalcycle_suite import lidar, suite
from goalcycle_suite.coplayers import CoPlayer
from goalcycle_suite.params import TaskParams
from tests.suite import scenes
from tests.suite.scenes import (AVATAR, COLS, FAR_GOALS, GOAL, HORIZONTAL, R, ROWS, STAND_Z, TERRAIN,
                    VERTICAL, VIEW, W, ray_silhouette)

ONLY_TERRAIN_GROUP = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)
NUDGES = [np.zeros(3)] + [1e-9 * np.array(v, dtype=float)
                          for v in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0))]


def _params(**overrides) -> TaskParams:
    base = dict(world_size=W, vertical_obstacle_density=0.01, horizontal_obstacle_density=0.002,
                coplayer="none", num_goals=4, episode_length=100_000)
    base.update(overrides)
    return TaskParams(**base)


def _build(params: TaskParams, seed: int = 0, coplayers=None):
    env = suite.build_environment(params, np.random.RandomState(seed), coplayers)
    env.reset()
    return env


def stage(env, pillars=(), logs=(), spawns=((0.0, 0.0, STAND_Z),), yaws=(0.0,),
          goals=FAR_GOALS):
    """Plays the next episodes in a hand-built scene; returns the reset TimeStep."""
    return scenes.stage(env, pillars, logs, spawns, yaws, goals)


def world_direction(row: int, col: int, yaw: float) -> np.ndarray:
    alt, az = lidar.ALTITUDES[row], lidar.AZIMUTHS[col] + yaw
    return np.array([np.cos(alt) * np.cos(az), np.cos(alt) * np.sin(az), np.sin(alt)])


def ray_sphere(origin, direction, centre, radius) -> float:
    """Distance along a unit ray to a sphere's near surface (nan when it misses)."""
    oc = np.asarray(centre, dtype=float) - origin
    b = direction @ oc
    disc = b * b - (oc @ oc - radius * radius)
    return b - np.sqrt(disc) if disc >= 0 else np.nan




def heading(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), np.sin(yaw), 0.0])


def focal_position(env) -> np.ndarray:
    q = env.physics.named.data.qpos
    return np.array([q["focal/x"][0], q["focal/y"][0], q["focal/z"][0]])


def nothing(reading: np.ndarray) -> bool:
    """True for rays that hit nothing: no class, distance 1, no colour."""
    return bool(np.all(reading[..., :5] == 0) and np.all(reading[..., 5] == 1.0)
                and np.all(reading[..., 6:] == 0))


class Idle(CoPlayer):
    """A co-player that stands where it spawned."""

    def act(self, snapshot, player):
        return np.zeros(5)


@pytest.fixture(scope="module")
def env():
    """A flat 16 m world with pillar and log pools and no co-player."""
    return _build(_params())


# ---- layout conventions ----------------------------------------------------------------

def test_ray_directions_are_unit_and_laid_out_as_documented():
    dirs = lidar.local_ray_directions()
    assert dirs.shape == (ROWS * COLS, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    grid = dirs.reshape(ROWS, COLS, 3)
    np.testing.assert_array_equal(grid[0], np.tile([0.0, 0.0, -1.0], (COLS, 1)))  # straight down
    np.testing.assert_array_equal(grid[ROWS - 1], np.tile([0.0, 0.0, 1.0], (COLS, 1)))  # up
    altitudes = np.degrees(np.arcsin(grid[:, 0, 2]))
    np.testing.assert_allclose(altitudes, np.linspace(-90.0, 90.0, ROWS), atol=1e-9)
    assert altitudes[6] == pytest.approx(-90.0 / 13) and altitudes[7] == pytest.approx(90.0 / 13)
    # Azimuth: column 0 forward (+x), then counter-clockwise (towards +y, the left).
    np.testing.assert_allclose(grid[7, 0], [np.cos(np.radians(90 / 13)), 0.0,
                                            np.sin(np.radians(90 / 13))], atol=1e-12)
    azimuths = np.degrees(np.arctan2(grid[7, :, 1], grid[7, :, 0]))
    np.testing.assert_allclose(np.mod(azimuths, 360.0), np.arange(COLS) * 360.0 / COLS, atol=1e-9)
    assert grid[7, 3, 1] > 0.9 * np.cos(np.radians(90 / 13))  # column 3: ~77 degrees left
    assert grid[7, 11, 1] < -0.9 * np.cos(np.radians(90 / 13))  # column 11: ~77 degrees right


def test_down_rays_hit_the_ground_and_up_rays_see_nothing_in_an_empty_flat_world(env):
    spawn = (1.0, -2.0, STAND_Z)
    ts = stage(env, spawns=[spawn], yaws=[0.4])
    for step in range(2):  # at reset, and once the avatar has settled onto the ground
        reading = ts.observation["lidar"]
        z = focal_position(env)[2]
        down = reading[0]
        assert np.all(down[:, TERRAIN] == 1) and np.all(down[:, :TERRAIN] == 0)
        np.testing.assert_allclose(down[:, 5], z / VIEW, rtol=1e-6)
        assert nothing(reading[ROWS - 1])
        # Every ray below the horizon hits the ground at z / sin(-altitude); none above it.
        for row in range(ROWS // 2):
            expected = z / np.sin(-lidar.ALTITUDES[row]) / VIEW
            assert np.all(reading[row, :, TERRAIN] == 1)
            np.testing.assert_allclose(reading[row, :, 5], expected, rtol=1e-6)
        assert nothing(reading[ROWS // 2:])
        for _ in range(10):
            ts = env.step(np.zeros(5))
    assert z < STAND_Z - 0.01  # the second pass did see the settled height


@pytest.mark.parametrize("side,column", [("left", 3), ("right", 11)])
def test_azimuth_runs_counter_clockwise(env, side, column):
    yaw0 = 0.4
    origin = np.array([-1.0, 0.5, STAND_Z])
    angle = yaw0 + (1 if side == "left" else -1) * 3 * 2 * np.pi / COLS  # ~77 degrees
    centre = origin[:2] + 5.0 * np.array([np.cos(angle), np.sin(angle)])
    reading = stage(env, pillars=[(*centre, 0.0, 0.5)], spawns=[origin],
                    yaws=[yaw0]).observation["lidar"]
    seen = np.flatnonzero(reading[:, :, VERTICAL].any(axis=0))
    assert list(seen) == [column], f"a pillar {side} of the heading appeared in columns {seen}"
    assert reading[7, column, VERTICAL] == 1
    # The horizontal-ish ray meets the cylinder 4.5 m out (5 m to the axis, 0.5 m radius).
    d = world_direction(7, column, yaw0)
    expected = 4.5 / np.hypot(d[0], d[1])
    assert reading[7, column, 5] * VIEW == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("raised", [False, True], ids=["lying", "raised"])
def test_a_log_across_the_way_is_a_horizontal_obstacle(env, raised):
    yaw0 = 0.3
    origin = np.array([-2.0, -1.0, STAND_Z])
    radius = dims.log_radius(raised)
    axis_z = radius + (dims.RAISED_LOG_CLEARANCE if raised else 0.0)
    centre = origin[:2] + 2.5 * heading(yaw0)[:2]
    log = (*centre, axis_z, yaw0 + np.pi / 2, 3.0, float(raised))  # across the heading
    reading = stage(env, logs=[log], spawns=[origin], yaws=[yaw0]).observation["lidar"]
    assert not np.any(reading[..., VERTICAL]) and not np.any(reading[..., GOAL])
    hits = 0
    for row in range(ROWS // 2 - 1, ROWS - 1):
        d = world_direction(row, 0, yaw0)
        # In the vertical plane of the heading the log is a circle 2.5 m out.
        along, up = np.hypot(d[0], d[1]), d[2]
        expected = ray_sphere(np.zeros(2), np.array([along, up]),
                              np.array([2.5, axis_z - origin[2]]), radius)
        if np.isnan(expected):
            assert reading[row, 0, HORIZONTAL] == 0, row
            continue
        assert reading[row, 0, HORIZONTAL] == 1 and reading[row, 0, :5].sum() == 1, row
        assert reading[row, 0, 5] * np.float64(VIEW) == pytest.approx(expected, rel=1e-6), row
        hits += 1
    assert hits >= 2
    # A raised log is seen only by rays that rise: the lower ones pass under it.
    assert raised == (not reading[:ROWS // 2, :, HORIZONTAL].any())
    # It lies across the way: the rays 25.7 degrees either side meet it too.
    assert reading[:, 1, HORIZONTAL].any() and reading[:, COLS - 1, HORIZONTAL].any()


# ---- goals -----------------------------------------------------------------------------

def test_a_goal_straight_ahead_reports_its_class_colour_and_distance(env):
    yaw0 = -1.1
    origin = np.array([0.5, 1.0, STAND_Z])
    goals = FAR_GOALS.copy()
    goals[0] = origin + 5.0 * heading(yaw0)
    # A pillar right behind the goal must stay hidden: the first object hit is reported.
    behind = origin[:2] + 9.0 * heading(yaw0)[:2]
    ts = stage(env, goals=goals, pillars=[(*behind, 0.0, 1.0)], spawns=[origin], yaws=[yaw0])
    reading = ts.observation["lidar"]
    layout = env.task.layout
    radius = layout.goal_radius
    colour = np.asarray(dims.GOAL_PALETTE[int(layout.goal_color_ids[0])], dtype=np.float32)
    for row in (6, 7):  # -6.9 and +6.9 degrees: there is no 0-degree row
        ray = reading[row, 0]
        assert ray[GOAL] == 1 and ray[:5].sum() == 1
        np.testing.assert_array_equal(ray[6:], colour)
        expected = ray_sphere(origin, world_direction(row, 0, yaw0), goals[0], radius)
        assert ray[5] * np.float64(VIEW) == pytest.approx(expected, rel=1e-6)
    # Every ray that reports the goal carries its colour; every other ray none.
    is_goal = reading[..., GOAL] == 1
    np.testing.assert_array_equal(reading[is_goal][:, 6:], np.tile(colour, (is_goal.sum(), 1)))
    assert np.all(reading[~is_goal][:, 6:] == 0)
    # The pillar behind the goal is seen only by rays that pass the goal.
    assert not np.any(reading[6:8, 0, VERTICAL])


# ---- the barrier -----------------------------------------------------------------------

def test_the_barrier_is_invisible_to_the_lidar_but_there(env):
    origin = np.array([0.3, W / 2 - 1.5, STAND_Z])
    yaw0 = np.pi / 2  # facing the +y barrier, 1.5 m away
    reading = stage(env, spawns=[origin], yaws=[yaw0]).observation["lidar"]
    physics = env.physics
    model, data = physics.model.ptr, physics.data.ptr
    focal_body = physics.model.name2id("focal/body", "body")
    geomid = np.zeros(1, dtype=np.int32)
    for row in range(ROWS // 2, ROWS - 1):  # +6.9 .. +76 degrees
        for col in (0, 1, COLS - 1):
            assert nothing(reading[row, col]), (row, col)
            d = world_direction(row, col, yaw0)
            hit = mujoco.mj_ray(model, data, origin, d, None, 1, focal_body, geomid)
            assert physics.model.id2name(int(geomid[0]), "geom") == "barrier_2", (row, col)
            assert hit == pytest.approx(1.5 / d[1], rel=1e-9)
    assert nothing(reading[ROWS - 1])


# ---- co-players and dropout ------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def coplayer_env(dropout: str):
    params = _params(vertical_obstacle_density=0.0, horizontal_obstacle_density=0.0,
                     coplayer="bot", num_coplayers=1, dropout=dropout)
    return _build(params, coplayers=[Idle()])


def stage_pair(env, ego_offset, yaw0=0.5, origin=(-3.0, 1.0, STAND_Z)):
    """Focal at `origin`; the co-player at `ego_offset` in the focal avatar's frame."""
    origin = np.asarray(origin, dtype=float)
    c, s = np.cos(yaw0), np.sin(yaw0)
    fx, ly, uz = ego_offset
    other = origin + np.array([c * fx - s * ly, s * fx + c * ly, uz])
    ts = stage(env, spawns=[origin, other], yaws=[yaw0, 2.0])
    return ts, origin, other


def test_a_visible_coplayer_is_seen_and_located():
    env = coplayer_env("no")
    yaw0 = 0.5
    ts, origin, other = stage_pair(env, (3.0, 0.0, 0.0), yaw0)
    obs = ts.observation
    for row in (6, 7):
        ray = obs["lidar"][row, 0]
        assert ray[AVATAR] == 1 and ray[:5].sum() == 1 and np.all(ray[6:] == 0)
        # The LIDAR sees a co-player's silhouette (a 0.7 m radius cylinder, see
        # goalcycle_suite.avatar), not its 0.5 m collision sphere: the distance is to the
        # cylinder's side (2.32 m here), no longer to the sphere (2.63 m).
        expected = ray_silhouette(origin, world_direction(row, 0, yaw0), other)
        assert ray[5] * np.float64(VIEW) == pytest.approx(expected, rel=1e-6)
    assert obs["avatar"].dtype == np.float32 and obs["avatar"].shape == (3,)
    np.testing.assert_allclose(obs["avatar"], [3.0, 0.0, 0.0], atol=1e-6)
    assert obs["avatar_visible"] == 1.0
    # x forward, y left, z up: behind and to the left, and higher up.
    for ego in [(-2.0, 3.0, 0.0), (1.0, -2.5, 1.5)]:
        ts, _, _ = stage_pair(env, ego, yaw0)
        np.testing.assert_allclose(ts.observation["avatar"], ego, atol=1e-6)
    assert env.task.snapshot(env.physics).players[1].visible


def _run_into_coplayer(env, yaw0=0.5):
    """The focal avatar runs at full speed at a co-player 3 m ahead, for 40 steps.

    Returns, per step, the gap between the centres and how far ahead of the focal
    centre (along the run) the co-player's centre is; the focal avatar's progress; how
    far the co-player was moved; and the observations.
    """
    ts, origin, other = stage_pair(env, (3.0, 0.0, 0.0), yaw0)
    q = env.physics.named.data.qpos

    def coplayer():
        return np.array([q["coplayer_0/x"][0], q["coplayer_0/y"][0], q["coplayer_0/z"][0]])

    start = coplayer()
    gaps, ahead, observations = [], [], []
    for _ in range(40):
        ts = env.step(np.array([1.0, 0, 0, 0, 0]))
        observations.append(ts.observation)
        offset = coplayer() - focal_position(env)
        gaps.append(np.linalg.norm(offset))
        ahead.append(offset @ heading(yaw0))
    progress = (focal_position(env) - origin) @ heading(yaw0)
    moved = np.linalg.norm((coplayer() - start)[:2])
    return np.asarray(gaps), np.asarray(ahead), progress, moved, observations


def test_a_dropped_out_coplayer_is_not_seen_and_walked_through():
    env = coplayer_env("full")
    ts, _, _ = stage_pair(env, (3.0, 0.0, 0.0))
    obs = ts.observation
    assert not np.any(obs["lidar"][..., AVATAR]), "the LIDAR saw a dropped-out co-player"
    assert nothing(obs["lidar"][7, 0])  # the ray it would have blocked sees nothing
    np.testing.assert_array_equal(obs["avatar"], np.zeros(3, dtype=np.float32))
    assert obs["avatar_visible"] == 0.0
    assert not env.task.snapshot(env.physics).players[1].visible
    gaps, ahead, progress, moved, observations = _run_into_coplayer(env)
    assert gaps.min() < 0.3, "never reached the co-player's place"
    assert ahead[-1] < -2 * R, "did not come out on the far side"
    assert progress > 3.0 + 2 * R + 1.0, "did not walk through the dropped-out co-player"
    assert moved < 1e-6, "the dropped-out co-player was pushed"
    for o in observations:
        assert not np.any(o["lidar"][..., AVATAR]) and o["avatar_visible"] == 0.0
        assert not np.any(o["avatar"])


def test_a_visible_coplayer_blocks_the_way():
    gaps, ahead, progress, moved, observations = _run_into_coplayer(coplayer_env("no"))
    assert gaps.min() > 2 * R - 0.05, "the spheres passed through each other"
    assert np.all(ahead > 2 * R - 0.05), "got past a visible co-player"
    assert progress > 2.0 - 0.05, "never reached the co-player"  # it touched, then pushed
    assert observations[-1]["avatar_visible"] == 1.0
    assert observations[-1]["lidar"][6:8, 0, AVATAR].all()


# ---- terrain against MuJoCo's own ray cast ---------------------------------------------

@functools.lru_cache(maxsize=None)
def bumpy_env(amplitude: float, frequency: float):
    params = _params(vertical_obstacle_density=0.0, horizontal_obstacle_density=0.0,
                     terrain_amplitude=amplitude, terrain_frequency=frequency)
    env = _build(params, seed=int(10 * amplitude + 100 * frequency))
    stage(env, spawns=[(0.0, 0.0, 10.0)])
    return env


@pytest.mark.parametrize("frequency", [0.05, 0.12])
@pytest.mark.parametrize("amplitude", [1.0, 3.0, 5.0])
def test_terrain_hits_match_mj_ray_over_bumpy_terrain(amplitude, frequency):
    env = bumpy_env(amplitude, frequency)
    physics = env.physics
    model, data = physics.model.ptr, physics.data.ptr
    terrain_id = physics.model.name2id("terrain", "geom")
    assert physics.model.geom_type[terrain_id] == mujoco.mjtGeom.mjGEOM_HFIELD
    terrain = env.task.layout.terrain
    assert terrain.max_height - terrain.min_height > 0.5 * amplitude  # really bumpy
    q = physics.named.data.qpos
    local = lidar.local_ray_directions()
    rng = np.random.default_rng(int(amplitude * 1000 + frequency * 100))
    geomid = np.zeros(1, dtype=np.int32)
    hits = misses = 0
    for _ in range(50):
        x, y = rng.uniform(-W / 2 + 0.05, W / 2 - 0.05, size=2)
        origin = np.array([x, y, float(terrain.height_at(x, y)) + rng.uniform(0.3, 3.0)])
        yaw0 = rng.uniform(-np.pi, np.pi)
        q["focal/x"], q["focal/y"], q["focal/z"], q["focal/yaw"] = (*origin, yaw0)
        mujoco.mj_kinematics(model, data)
        reading = env.task.cast_lidar(physics).reshape(-1, 9)
        c, s = np.cos(yaw0), np.sin(yaw0)
        world = np.column_stack([c * local[:, 0] - s * local[:, 1],
                                 s * local[:, 0] + c * local[:, 1], local[:, 2]])
        for i in range(ROWS * COLS):
            expected = mujoco.mj_ray(model, data, origin, world[i], ONLY_TERRAIN_GROUP, 1, -1,
                                     geomid)
            if 0 <= expected <= VIEW:
                assert geomid[0] == terrain_id
                assert reading[i, TERRAIN] == 1 and reading[i, :5].sum() == 1, (origin, i)
                got = np.float64(reading[i, 5]) * VIEW
                assert abs(got - expected) <= 1e-6 * expected, (origin, i, got, expected)
                hits += 1
            else:
                assert nothing(reading[i]), (origin, i, reading[i])
                misses += 1
    assert hits > 1000 and misses > 1000  # both kinds well represented

    # Terrain.height_at is MuJoCo's surface (heights stored as float32 samples).
    points = rng.uniform(-W / 2, W / 2, size=(200, 2))
    points = np.vstack([points, [[-W / 2, -W / 2], [W / 2, W / 2], [0.1, 0.1], [0.2, 0.45]]])
    down = np.array([0.0, 0.0, -1.0])
    for x, y in points:
        top = terrain.max_height + 10.0
        d = mujoco.mj_ray(model, data, np.array([x, y, top]), down, ONLY_TERRAIN_GROUP, 1, -1,
                          geomid)
        assert d > 0
        assert float(terrain.height_at(x, y)) == pytest.approx(top - d, abs=1e-5)


def test_terrain_hits_match_mj_ray_along_grid_lines_and_through_vertices():
    """Rays that run exactly along cell walls or start over grid vertices (yaw 0, 90, 45
    degrees: many directions with an exactly zero x or y component).

    Here mj_ray itself is unreliable: a ray lying exactly in a cell wall's plane can slip
    between the two triangles that share that wall (at (0, 0, h + 0.7) with yaw 0, row 5
    column 0 meets the ground 1.78 m out, but mj_ray reports 8.56 m, and 1.78 m again
    when the origin moves by 1e-9 m). The reference is therefore the nearest mj_ray hit
    from the origin and from four origins 1e-9 m beside it.
    """
    env = bumpy_env(3.0, 0.12)
    physics = env.physics
    model, data = physics.model.ptr, physics.data.ptr
    terrain = env.task.layout.terrain
    q = physics.named.data.qpos
    local = lidar.local_ray_directions()
    geomid = np.zeros(1, dtype=np.int32)
    cell = terrain.cell
    starts = [(-W / 2 + 4 * cell, -W / 2 + 7 * cell), (0.0, 0.0), (3 * cell, -5.5 * cell),
              (-W / 2 + cell, 0.0), (W / 2 - cell, W / 2 - cell), (1.25 * cell, 2 * cell)]
    checked = 0
    for x, y in starts:
        for yaw0 in (0.0, np.pi / 2, np.pi / 4, -np.pi):
            origin = np.array([x, y, float(terrain.height_at(x, y)) + 0.7])
            q["focal/x"], q["focal/y"], q["focal/z"], q["focal/yaw"] = (*origin, yaw0)
            mujoco.mj_kinematics(model, data)
            reading = env.task.cast_lidar(physics).reshape(-1, 9)
            c, s = np.cos(yaw0), np.sin(yaw0)
            world = np.column_stack([c * local[:, 0] - s * local[:, 1],
                                     s * local[:, 0] + c * local[:, 1], local[:, 2]])
            for i in range(ROWS * COLS):
                candidates = [mujoco.mj_ray(model, data, origin + nudge, world[i],
                                            ONLY_TERRAIN_GROUP, 1, -1, geomid)
                              for nudge in NUDGES]
                candidates = [d for d in candidates if d >= 0]
                expected = min(candidates) if candidates else -1.0
                if 0 <= expected <= VIEW:
                    assert reading[i, TERRAIN] == 1, (origin, yaw0, i, expected)
                    got = np.float64(reading[i, 5]) * VIEW
                    assert abs(got - expected) <= 1e-6 * expected, (origin, yaw0, i, got, expected)
                else:
                    assert nothing(reading[i]), (origin, yaw0, i, reading[i])
                checked += 1
    assert checked == len(starts) * 4 * ROWS * COLS


# ---- observation invariants ------------------------------------------------------------

def test_observations_are_well_formed_in_a_busy_world():
    params = _params(vertical_obstacle_density=0.04, horizontal_obstacle_density=0.006,
                     terrain_amplitude=2.0, terrain_frequency=0.08, coplayer="bot",
                     num_coplayers=1, num_goals=5)
    env = _build(params, seed=7)
    spec = env.observation_spec()["lidar"]
    assert spec.shape == (ROWS, COLS, dims.LIDAR_CHANNELS) and spec.dtype == np.float32
    rng = np.random.default_rng(8)
    classes_seen = np.zeros(5, dtype=bool)
    ts = env.reset()
    colours = env.task.layout.goal_colors.astype(np.float32)
    for t in range(150):
        obs = ts.observation
        reading = obs["lidar"]
        assert reading.dtype == np.float32 and reading.shape == (ROWS, COLS, 9)
        onehot = reading[..., :5]
        assert np.all((onehot == 0) | (onehot == 1))
        assert set(np.unique(onehot.sum(axis=-1))) <= {0.0, 1.0}
        distance = reading[..., 5]
        assert np.all((distance > 0) & (distance <= 1))
        none = onehot.sum(axis=-1) == 0
        assert np.all(distance[none] == 1)
        goal = onehot[..., GOAL] == 1
        assert np.all(reading[~goal][:, 6:] == 0)
        for rgb in reading[goal][:, 6:]:
            assert np.any(np.all(colours == rgb, axis=1)), rgb
        classes_seen |= onehot.reshape(-1, 5).any(axis=0)
        assert obs["avatar"].dtype == np.float32 and obs["avatar"].shape == (3,)
        assert obs["avatar_visible"].dtype == np.float32 and obs["avatar_visible"].shape == ()
        assert obs["prev_reward"].dtype == np.float32 and obs["prev_reward"].shape == ()
        action = rng.uniform(-1, 1, size=5)
        action[0] = 1.0
        ts = env.step(action)
    assert classes_seen[[VERTICAL, GOAL, TERRAIN]].all(), classes_seen


def test_each_step_observes_the_state_after_that_step():
    env = coplayer_env("no")
    stage_pair(env, (3.0, 0.0, 0.0))
    for t in range(6):
        ts = env.step(np.array([1.0, 0, 0, 0, 1.0 if t == 0 else 0.0]))
        np.testing.assert_array_equal(ts.observation["lidar"], env.task.cast_lidar(env.physics),
                                      err_msg=f"stale LIDAR at step {t + 1}")
