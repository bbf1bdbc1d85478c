"""The compiled kernels and shortcuts of the fast step give what the code they replaced gave.

Each test runs a plain reference (the numpy or heapq code the kernel replaced, or the
full computation a cull or a cache skips) beside the fast path on many inputs and
requires equal results, bit for bit. tests/suite/test_trajectory_identity.py checks whole
episodes; these cover inputs an episode rarely reaches (ties in the planner's costs,
stand-up next to walls and obstacles, co-players behind goals, signed zeros).
"""

from __future__ import annotations

import dataclasses
import heapq

import mujoco
import numpy as np
import pytest

from goalcycle_suite import avatar, lidar, suite
from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas.goalcycle_arena import CLASS_GOAL, GROUP_HIDDEN
from goalcycle_suite.arenas.layout import sample_layout
from goalcycle_suite.bots import planner
from goalcycle_suite.snapshot import (PlayerSnapshot, Snapshot, make_player_snapshot,
                                      make_snapshot)
from goalcycle_suite.rules import geometry
from goalcycle_suite.avatar import validate_action


# ---- planner ----------------------------------------------------------------------------

def reference_dijkstra(cell_cost, sources, neighbours, step_lengths):
    """The heapq Dijkstra the array heap replaced."""
    rows, cols = cell_cost.shape
    dist = np.full((rows, cols), np.inf)
    heap = []
    for r, c in sources:
        dist[r, c] = 0.0
        heapq.heappush(heap, (0.0, r * cols + c))
    while heap:
        d, index = heapq.heappop(heap)
        r, c = divmod(index, cols)
        if d > dist[r, c]:
            continue
        for k in range(len(neighbours)):
            rr, cc = r + neighbours[k, 0], c + neighbours[k, 1]
            if not (0 <= rr < rows and 0 <= cc < cols) or not np.isfinite(cell_cost[rr, cc]):
                continue
            if neighbours[k, 0] != 0 and neighbours[k, 1] != 0 and not (
                    np.isfinite(cell_cost[r, cc]) and np.isfinite(cell_cost[rr, c])):
                continue
            nd = d + step_lengths[k] * (0.5 * (cell_cost[r, c] + cell_cost[rr, cc]))
            if nd < dist[rr, cc]:
                dist[rr, cc] = nd
                heapq.heappush(heap, (nd, rr * cols + cc))
    return dist


def test_dijkstra_matches_the_heapq_version_with_ties_and_walls():
    rng = np.random.default_rng(0)
    for trial in range(60):
        n = int(rng.integers(3, 40))
        cost = 1.0 + rng.choice([0.0, 0.5, 3.0, 60.0], size=(n, n))
        if trial % 2:
            cost += rng.uniform(0.0, 2.0, size=(n, n))
        cost[rng.random((n, n)) < 0.25] = np.inf
        open_cells = np.argwhere(np.isfinite(cost))
        if len(open_cells) == 0:
            continue
        pick = rng.choice(len(open_cells), size=min(len(open_cells), int(rng.integers(1, 12))),
                          replace=False)
        sources = open_cells[pick].astype(np.int64)
        fast = planner._dijkstra(cost, sources, planner._NEIGHBOURS, planner._STEP_LENGTHS)
        slow = reference_dijkstra(cost, sources, planner._NEIGHBOURS, planner._STEP_LENGTHS)
        assert fast.tobytes() == slow.tobytes(), trial


def reference_field_inputs(plan, target, exempt):
    """The numpy construction of a field's cost, sources and clear cells it replaced."""
    cost = plan._base.copy()
    avoided = np.zeros_like(plan.walls)
    for other, zone in enumerate(plan._inside):
        if other not in (target, exempt):
            avoided |= zone
    cost[avoided & np.isfinite(cost)] += planner._OTHER_GOAL_COST
    goal = plan._goals[target]
    core = np.hypot(plan._xs - goal[0], plan._ys - goal[1]) < plan._radius - 0.5
    sources = np.argwhere(core & np.isfinite(cost))
    return cost, sources, np.isfinite(cost) & ~plan.near_log & ~avoided


@pytest.mark.parametrize("task", ["five_goals", "complex_five_goals", "complex_four_goals"])
def test_field_inputs_waypoints_and_distances_match_the_plain_versions(task):
    params = suite.task_params(task)
    rng = np.random.default_rng(1)
    for seed in range(3):
        plan = planner.GoalPlanner(sample_layout(params, np.random.default_rng(seed), 2))
        for target in range(params.num_goals):
            for exempt in [None, *range(params.num_goals)]:
                cost, sources, clear = planner._field_inputs(
                    plan._base, plan._zones, plan._cores, target,
                    -1 if exempt is None else exempt, plan.near_log, planner._OTHER_GOAL_COST)
                ref_cost, ref_sources, ref_clear = reference_field_inputs(plan, target, exempt)
                assert cost.tobytes() == ref_cost.tobytes()
                np.testing.assert_array_equal(sources, ref_sources)
                np.testing.assert_array_equal(clear, ref_clear)
                field, kept_clear = plan._field(target, exempt)
                np.testing.assert_array_equal(kept_clear, ref_clear)
                w = params.world_size / 2
                for xy in rng.uniform(-w - 1, w + 1, size=(6, 2)):
                    # The cached answer (asked twice) is the uncached one.
                    first = plan.distance_and_waypoint(target, xy, exempt)
                    again = plan.distance_and_waypoint(target, xy, exempt)
                    plan._last_key = None
                    fresh = plan.distance_and_waypoint(target, xy, exempt)
                    for answer in (first, again):
                        assert answer[0] == fresh[0] == plan.distance_to_go(target, xy, exempt)
                        assert (answer[1] is None) == (fresh[1] is None)
                        if fresh[1] is not None:
                            assert answer[1].tobytes() == fresh[1].tobytes()
                            assert not answer[1].flags.writeable
                    waypoint = plan.waypoint(target, xy, exempt)
                    assert waypoint is None or waypoint.flags.writeable


# ---- actions, snapshots, avatar ----------------------------------------------------------

def test_clip_action_is_np_clip_with_signed_zeros_and_bounds():
    values = np.array([-0.0, 0.0, -1.0, 1.0, -1.5, 1.5, 0.3, -0.7, 1e-300, -1e-300,
                       np.nextafter(1.0, 2.0), np.nextafter(-1.0, -2.0)])
    rng = np.random.default_rng(2)
    for _ in range(200):
        action = rng.choice(values, size=5) if rng.random() < 0.5 else rng.uniform(-2, 2, 5)
        assert validate_action(action).tobytes() == np.clip(action, -1.0, 1.0).tobytes()
    for bad in (np.nan, np.inf, -np.inf):
        out = np.empty(5)
        assert not geometry.clip_action(np.array([0.0, 0.1, bad, 0.2, 0.3]), out)
        with pytest.raises(ValueError, match="action\\[2\\]"):
            validate_action([0.0, 0.1, bad, 0.2, 0.3])


def test_snapshot_fillers_make_what_the_constructors_make():
    position = np.arange(3.0)
    position.setflags(write=False)
    fields = (position, 0.25, 2.0, True, 3, False)
    fast, plain = make_player_snapshot(*fields), PlayerSnapshot(*fields)
    assert type(fast) is PlayerSnapshot and vars(fast) == vars(plain) and repr(fast) == repr(plain)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.score = 1.0
    record = (np.zeros((2, 3)), np.ones((2, 3)), 2.5, ((0, 1), (0, 1)), 0, 23.0, 7,
              (fast,), "layout")
    fast_snapshot, plain_snapshot = make_snapshot(*record), Snapshot(*record)
    assert vars(fast_snapshot).keys() == vars(plain_snapshot).keys()
    assert all(vars(fast_snapshot)[k] is vars(plain_snapshot)[k] for k in vars(plain_snapshot))
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast_snapshot.step = 8


def test_set_radius_writes_what_the_formula_gives():
    env = suite.load("goalcycle", "five_goals", task_kwargs={"random": 0})
    env.reset()
    model, h = env.physics.model.ptr, env.task.avatars[1].handles
    for radius in (dims.CROUCH_RADIUS, dims.AVATAR_RADIUS, 0.4):
        avatar.set_radius(model, h, radius)
        scale = radius / dims.AVATAR_RADIUS
        r, hh = dims.SILHOUETTE_RADIUS * scale, dims.SILHOUETTE_HALF_HEIGHT * scale
        assert model.geom_size[h.geom_id, 0] == radius == model.geom_rbound[h.geom_id]
        np.testing.assert_array_equal(model.geom_aabb[h.geom_id], (0, 0, 0, radius, radius, radius))
        np.testing.assert_array_equal(model.geom_size[h.silhouette_id, :2], (r, hh))
        assert model.geom_rbound[h.silhouette_id] == np.hypot(r, hh)
        np.testing.assert_array_equal(model.geom_aabb[h.silhouette_id], (0, 0, 0, r, r, hh))


def test_pushes_up_is_the_numpy_test():
    rng = np.random.default_rng(3)
    for _ in range(300):
        n = int(rng.integers(1, 6))
        geoms = rng.integers(0, 4, size=(n, 2)).astype(np.int32)
        frames = rng.uniform(-1, 1, size=(n, 9))
        normal_z = frames[:, 2]
        up = np.where(geoms[:, 1] == 2, normal_z, np.where(geoms[:, 0] == 2, -normal_z, 0.0))
        assert avatar._pushes_up(geoms, frames, 2) == bool(np.any(up > 0.3))


def reference_room_to_stand(model, data, handles, position) -> bool:
    """The numpy room_to_stand the compiled candidate test replaced."""
    g = handles.geom_id
    centre = np.array([position[0], position[1],
                       position[2] + dims.AVATAR_RADIUS - dims.CROUCH_RADIUS])
    contype, conaffinity = model.geom_contype[g], model.geom_conaffinity[g]
    collides = ((model.geom_contype & conaffinity) | (model.geom_conaffinity & contype)) != 0
    near = (np.linalg.norm(data.geom_xpos - centre, axis=1)
            < model.geom_rbound + dims.AVATAR_RADIUS + avatar.STAND_TOLERANCE)
    ground = np.isin(model.geom_type, (int(mujoco.mjtGeom.mjGEOM_PLANE),
                                       int(mujoco.mjtGeom.mjGEOM_HFIELD)))
    candidates = np.flatnonzero(collides & near & (model.geom_bodyid != handles.body_id) & ~ground)
    saved_pos = data.geom_xpos[g].copy()
    saved_radius = float(model.geom_size[g, 0])
    data.geom_xpos[g] = centre
    avatar.set_radius(model, handles, dims.AVATAR_RADIUS)
    try:
        return not any(mujoco.mj_geomDistance(model, data, g, int(other), 1.0, None)
                       < -avatar.STAND_TOLERANCE for other in candidates)
    finally:
        data.geom_xpos[g] = saved_pos
        avatar.set_radius(model, handles, saved_radius)


@pytest.mark.parametrize("task", ["four_goals", "complex_five_goals"])
def test_room_to_stand_matches_the_numpy_version(task):
    env = suite.load("goalcycle", task, task_kwargs={"random": 4, "world_size": 16.0,
                                                       "vertical_obstacle_density": 0.05,
                                                       "horizontal_obstacle_density": 0.007})
    rng = np.random.default_rng(4)
    outcomes = set()
    for episode in range(3):
        env.reset()
        model, data = env.physics.model.ptr, env.physics.data.ptr
        h, other = env.task.avatars[0].handles, env.task.avatars[1].handles
        layout = env.task.layout
        avatar.set_radius(model, h, dims.CROUCH_RADIUS)
        # Around obstacles, the walls and the co-player, and anywhere.
        anchors = [*layout.pillars[:, :2], *layout.logs[:, :2], (7.6, 0.0), (0.0, -7.6),
                   data.qpos[other.qpos[:2]].copy()]
        for _ in range(120):
            anchor = anchors[int(rng.integers(len(anchors)))] if rng.random() < 0.8 else (0, 0)
            x, y = np.asarray(anchor) + rng.normal(0.0, 1.2, 2)
            ground = layout.terrain.height_at(np.array([x]), np.array([y]))[0]
            data.qpos[h.qpos[:3]] = (x, y, ground + rng.uniform(0.2, 2.5))
            mujoco.mj_kinematics(model, data)
            position = data.qpos[h.qpos[:3]].copy()
            fast = avatar.room_to_stand(model, data, h, position)
            assert fast == reference_room_to_stand(model, data, h, position)
            outcomes.add(fast)
    assert outcomes == {True, False}


# ---- LIDAR ------------------------------------------------------------------------------

def uncull_cast(the_lidar, model, data, origin, yaw, exclude_body, out):
    """Lidar.cast with every goal ray cast again (the reading the cull must not change);
    returns how many rays saw an avatar through a goal."""
    world = the_lidar._world_dirs
    lidar._rotate(the_lidar._local_dirs, np.cos(yaw), np.sin(yaw), world)
    geomid, dist = the_lidar._geomid, the_lidar._dist
    mujoco.mj_multiRay(model, data, origin, world.ravel(), the_lidar._groups, 1, exclude_body,
                       geomid, dist, None, lidar.NUM_RAYS, dims.VIEW_DISTANCE)
    terrain = the_lidar._terrain_dist
    if the_lidar._heights is not None:
        lidar.terrain_distances(origin, world, the_lidar._heights, the_lidar._x0, the_lidar._y0,
                                the_lidar._cell, the_lidar._cell_max, the_lidar._hmin,
                                the_lidar._hmax, dims.VIEW_DISTANCE, terrain)
    classes = the_lidar._geom_class
    replaced = 0
    rays = np.array([i for i in range(lidar.NUM_RAYS) if geomid[i] >= 0
                     and classes[geomid[i]] == CLASS_GOAL
                     and (terrain[i] < 0.0 or terrain[i] >= dist[i])], dtype=np.int64)
    if len(rays):
        groups = model.geom_group
        saved = groups[the_lidar._goal_ids].copy()
        groups[the_lidar._goal_ids] = GROUP_HIDDEN
        geomid_b, dist_b = np.empty(len(rays), np.int32), np.empty(len(rays))
        try:
            mujoco.mj_multiRay(model, data, origin, world[rays].ravel(), the_lidar._groups, 1,
                               exclude_body, geomid_b, dist_b, None, len(rays),
                               dims.VIEW_DISTANCE)
        finally:
            groups[the_lidar._goal_ids] = saved
        before = geomid[rays].copy()
        lidar._avatars_through_goals(rays, len(rays), geomid_b, dist_b, terrain, classes,
                                     geomid, dist)
        replaced = int(np.sum(geomid[rays] != before))
    lidar._assemble(geomid, dist, terrain, classes, the_lidar.geom_rgb, dims.VIEW_DISTANCE, out)
    return replaced


@pytest.mark.parametrize("task", ["four_goals", "complex_five_goals"])
def test_culled_recast_reads_what_casting_every_goal_ray_reads(task):
    env = suite.load("goalcycle", task, task_kwargs={"random": 5, "world_size": 16.0})
    rng = np.random.default_rng(5)
    seen_through = 0
    for episode in range(3):
        env.reset()
        model, data = env.physics.model.ptr, env.physics.data.ptr
        task_ = env.task
        focal, other = task_.avatars[0].handles, task_.avatars[1].handles
        goals = task_.layout.goal_positions
        for _ in range(150):
            # The co-player in or beside a goal, the focal player around it.
            goal = goals[int(rng.integers(len(goals)))]
            data.qpos[other.qpos[:3]] = goal + np.append(rng.normal(0, 1.5, 2), rng.uniform(-0.5, 1))
            data.qpos[focal.qpos[:3]] = goal + np.append(rng.normal(0, 5.0, 2), rng.uniform(-0.5, 2))
            data.qpos[focal.qpos[3]] = rng.uniform(-np.pi, np.pi)
            if rng.random() < 0.3:
                avatar.set_radius(model, other, dims.CROUCH_RADIUS if rng.random() < 0.5
                                  else dims.AVATAR_RADIUS)
            mujoco.mj_kinematics(model, data)
            origin = data.qpos[focal.qpos[:3]].copy()
            yaw = data.qpos[focal.qpos[3]]
            fast = np.empty((lidar.NUM_RAYS, dims.LIDAR_CHANNELS), np.float32)
            slow = np.empty_like(fast)
            task_.lidar_sensor.cast(model, data, origin, yaw, focal.body_id, fast)
            groups_after = model.geom_group.copy()
            seen_through += uncull_cast(task_.lidar_sensor, model, data, origin, yaw,
                                        focal.body_id, slow)
            assert fast.tobytes() == slow.tobytes()
            np.testing.assert_array_equal(model.geom_group, groups_after)  # goals restored
    assert seen_through > 10  # rays that saw a co-player through a goal
