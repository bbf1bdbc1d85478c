"""The paper's 14x14 LIDAR and AVATAR sensors.

LIDAR: 196 rays from the avatar's centre, uniform in altitude (-90..+90 degrees, axis 0)
and azimuth (counter-clockwise from forward over 360 degrees, axis 1). Per ray, 9
channels: a one-hot of the first thing hit (vertical obstacle, horizontal obstacle,
goal, avatar, terrain), the distance / 128 m (1 when nothing is hit), the goal's RGB.

Avatars are seen as their silhouettes (goalcycle_suite.avatar: a cylinder in group
GROUP_SILHOUETTE, bigger than the collision sphere so that the ray grid finds a player
several metres away); every geom of an avatar's body reports the avatar class. Goals are
opaque to everything but avatars: a ray that meets a goal first reports the goal, unless
the first thing it would meet without the goals is an avatar, which it then reports (a
player shows through the translucent spheres, from inside one or from outside). Without
that, goals (w/8 + 2 m across) would hide a player trailing another, who keeps entering
the goals it has just left, most of the time (benchmarks/coplayer_visibility.py).

Cost: one `mj_multiRay` against obstacles, goals and avatars (and a flat terrain's
plane), and a second one, with the goals left out, for the rays that met a goal and
pass within the bounding sphere of some co-player's geom (only those can meet one;
with none there is no second cast). A
heightfield is left out of those calls, because MuJoCo tests every cell for a ray that
starts inside its bounding box (milliseconds per batch); a compiled grid walk over the
same triangles replaces it and agrees with `mujoco.mj_ray` (tests/suite/test_lidar.py).
"""

from __future__ import annotations

import mujoco
import numba
import numpy as np

from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas.goalcycle_arena import (
    CLASS_AVATAR, CLASS_GOAL, CLASS_NONE, CLASS_TERRAIN, GROUP_HIDDEN, GROUP_SENSED,
    GROUP_SILHOUETTE, GROUP_TERRAIN)

NUM_RAYS = dims.LIDAR_ROWS * dims.LIDAR_COLS
DISTANCE_CHANNEL = 5  # after the one-hot of the five classes (CLASS_VERTICAL .. CLASS_TERRAIN)
RGB_CHANNEL = 6       # the goal's red; green and blue follow
ALTITUDES = np.radians(np.linspace(-90.0, 90.0, dims.LIDAR_ROWS))
AZIMUTHS = np.radians(np.arange(dims.LIDAR_COLS) * 360.0 / dims.LIDAR_COLS)


def local_ray_directions() -> np.ndarray:
    """(196, 3) unit vectors in the avatar's frame (x forward, y left, z up), row-major."""
    alt, az = np.meshgrid(ALTITUDES, AZIMUTHS, indexing="ij")
    dirs = np.stack([np.cos(alt) * np.cos(az), np.cos(alt) * np.sin(az), np.sin(alt)], axis=-1)
    dirs = dirs.reshape(-1, 3)
    dirs[np.abs(dirs) < 1e-12] = 0.0  # exact zeros straight up and down
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


@numba.njit(cache=True, error_model="numpy")
def _ray_terrain(ox, oy, oz, dx, dy, dz, heights, x0, y0, cell, cell_max, hmin, hmax, tmax):
    """Distance to the first hit of one ray with a triangulated heightfield, or -1."""
    rows, cols = heights.shape
    size_x = cell * (cols - 1)
    size_y = cell * (rows - 1)
    t0, t1 = 0.0, tmax
    # Clip to the grid's footprint (slabs in x and y) and to its height range.
    for o, d, lo, hi in ((ox, dx, x0, x0 + size_x), (oy, dy, y0, y0 + size_y)):
        if d == 0.0:
            if o < lo or o > hi:
                return -1.0
        else:
            ta = (lo - o) / d
            tb = (hi - o) / d
            if ta > tb:
                ta, tb = tb, ta
            t0 = max(t0, ta)
            t1 = min(t1, tb)
    if dz < 0.0:
        t1 = min(t1, (hmin - oz) / dz)
        if oz > hmax:
            t0 = max(t0, (hmax - oz) / dz)
    elif dz > 0.0:
        if oz >= hmax:
            return -1.0
        t1 = min(t1, (hmax - oz) / dz)
    elif oz > hmax or oz < hmin:
        return -1.0
    if t0 > t1:
        return -1.0

    tmid = t0 + 1e-9 * (1.0 + t1)
    col = min(max(int(np.floor((ox + tmid * dx - x0) / cell)), 0), cols - 2)
    row = min(max(int(np.floor((oy + tmid * dy - y0) / cell)), 0), rows - 2)
    step_c = 1 if dx > 0 else -1
    step_r = 1 if dy > 0 else -1
    t = t0
    while t <= t1:
        # Where this cell's x and y walls are crossed.
        if dx != 0.0:
            tx = (x0 + (col + (1 if dx > 0 else 0)) * cell - ox) / dx
        else:
            tx = np.inf
        if dy != 0.0:
            ty = (y0 + (row + (1 if dy > 0 else 0)) * cell - oy) / dy
        else:
            ty = np.inf
        t_exit = min(tx, ty, t1)
        za = oz + t * dz
        zb = oz + t_exit * dz
        if min(za, zb) <= cell_max[row, col]:
            cx = x0 + col * cell
            cy = y0 + row * cell
            h00 = heights[row, col]
            h10 = heights[row, col + 1]
            h01 = heights[row + 1, col]
            h11 = heights[row + 1, col + 1]
            # Split the segment where it crosses the cell's diagonal u = v.
            ua = (ox + t * dx - cx) / cell
            va = (oy + t * dy - cy) / cell
            ub = (ox + t_exit * dx - cx) / cell
            vb = (oy + t_exit * dy - cy) / cell
            ga = ua - va
            gb = ub - vb
            ts = np.empty(3)
            ts[0] = t
            n = 1
            if (ga > 0.0 and gb < 0.0) or (ga < 0.0 and gb > 0.0):
                ts[n] = t + ga / (ga - gb) * (t_exit - t)
                n += 1
            ts[n] = t_exit
            n += 1
            for k in range(n - 1):
                sa = ts[k]
                sb = ts[k + 1]
                sm = 0.5 * (sa + sb)
                um = (ox + sm * dx - cx) / cell
                vm = (oy + sm * dy - cy) / cell
                lower = um >= vm
                fa = 0.0
                fb = 0.0
                for j in range(2):
                    s = sa if j == 0 else sb
                    u = (ox + s * dx - cx) / cell
                    v = (oy + s * dy - cy) / cell
                    if lower:
                        h = h00 + u * (h10 - h00) + v * (h11 - h10)
                    else:
                        h = h00 + v * (h01 - h00) + u * (h11 - h01)
                    if j == 0:
                        fa = oz + s * dz - h
                    else:
                        fb = oz + s * dz - h
                if fa >= 0.0 and fb <= 0.0 and fa != fb:
                    return sa + fa / (fa - fb) * (sb - sa)
                if fa < 0.0:
                    return sa  # started below the surface
        if t_exit >= t1:
            break
        if tx <= ty:
            col += step_c
        else:
            row += step_r
        if col < 0 or col > cols - 2 or row < 0 or row > rows - 2:
            break
        t = t_exit
    return -1.0


@numba.njit(cache=True, error_model="numpy")
def terrain_distances(origin, dirs, heights, x0, y0, cell, cell_max, hmin, hmax, tmax, out):
    """Fills `out` with each ray's terrain distance (-1 where it misses)."""
    for i in range(dirs.shape[0]):
        out[i] = _ray_terrain(origin[0], origin[1], origin[2], dirs[i, 0], dirs[i, 1], dirs[i, 2],
                              heights, x0, y0, cell, cell_max, hmin, hmax, tmax)


@numba.njit(cache=True)
def _assemble(geomid, dist, terrain_dist, geom_class, geom_rgb, view, out):
    for i in range(geomid.shape[0]):
        for c in range(out.shape[1]):
            out[i, c] = 0.0
        g = geomid[i]
        d = dist[i]
        cls = -1
        if g >= 0:
            cls = geom_class[g]
        td = terrain_dist[i]
        if td >= 0.0 and (cls < 0 or td < d):
            cls = CLASS_TERRAIN
            d = td
        if cls < 0:
            out[i, DISTANCE_CHANNEL] = 1.0
            continue
        out[i, cls] = 1.0
        out[i, DISTANCE_CHANNEL] = min(d, view) / view
        if cls == CLASS_GOAL:
            out[i, RGB_CHANNEL] = geom_rgb[g, 0]
            out[i, RGB_CHANNEL + 1] = geom_rgb[g, 1]
            out[i, RGB_CHANNEL + 2] = geom_rgb[g, 2]


@numba.njit(cache=True)
def _rotate(local, c, s, world):
    """world = local turned by yaw (c = cos yaw, s = sin yaw) about z."""
    for i in range(local.shape[0]):
        world[i, 0] = c * local[i, 0] - s * local[i, 1]
        world[i, 1] = s * local[i, 0] + c * local[i, 1]
        world[i, 2] = local[i, 2]


# Slack on the bounding spheres of the culling test below, far above rounding errors.
_CULL_SLACK = 1e-6


@numba.njit(cache=True)
def _goal_rays(geomid, dist, terrain_dist, geom_class, world_dirs, origin, avatar_geoms,
               avatar_bodies, exclude_body, geom_xpos, geom_rbound, rays, rays_dirs):
    """Writes into `rays` the indices of the rays whose first hit is a goal and that may
    meet a co-player's avatar beyond it, and their directions into `rays_dirs`; returns
    how many. A ray that passes outside the bounding sphere of every avatar geom not on
    `exclude_body` cannot hit one, and would report the goal whatever a second cast
    found: it is not cast again."""
    n = 0
    for i in range(geomid.shape[0]):
        g = geomid[i]
        if g < 0 or geom_class[g] != CLASS_GOAL:
            continue
        td = terrain_dist[i]
        if not (td < 0.0 or td >= dist[i]):
            continue
        dx, dy, dz = world_dirs[i, 0], world_dirs[i, 1], world_dirs[i, 2]
        may_meet = False
        for k in range(avatar_geoms.shape[0]):
            if avatar_bodies[k] == exclude_body:
                continue
            a = avatar_geoms[k]
            r = geom_rbound[a] + _CULL_SLACK
            vx = geom_xpos[a, 0] - origin[0]
            vy = geom_xpos[a, 1] - origin[1]
            vz = geom_xpos[a, 2] - origin[2]
            t = vx * dx + vy * dy + vz * dz
            v2 = vx * vx + vy * vy + vz * vz
            # Starts inside the sphere, or passes it ahead within its radius.
            if v2 <= r * r or (t > 0.0 and v2 - t * t <= r * r):
                may_meet = True
                break
        if may_meet:
            rays[n] = i
            rays_dirs[n, 0] = dx
            rays_dirs[n, 1] = dy
            rays_dirs[n, 2] = dz
            n += 1
    return n


@numba.njit(cache=True)
def _swap_groups(groups, ids, values):
    """Exchanges groups[ids] and values (hides the goals for a cast, then restores them)."""
    for k in range(ids.shape[0]):
        g = ids[k]
        old = groups[g]
        groups[g] = values[k]
        values[k] = old


@numba.njit(cache=True)
def _avatars_through_goals(rays, n, geomid_b, dist_b, terrain_dist, geom_class, geomid, dist):
    """Where a goal ray, cast again without the goals, meets an avatar before the
    terrain, the avatar replaces the goal."""
    for k in range(n):
        g = geomid_b[k]
        if g >= 0 and geom_class[g] == CLASS_AVATAR:
            i = rays[k]
            td = terrain_dist[i]
            if td < 0.0 or dist_b[k] < td:
                geomid[i] = g
                dist[i] = dist_b[k]


@numba.njit(cache=True)
def _assemble_and_select(geomid, dist, terrain_dist, geom_class, geom_rgb, view, out,
                         world_dirs, origin, avatar_geoms, avatar_bodies, exclude_body,
                         geom_xpos, geom_rbound, rays, rays_dirs):
    """_assemble, then _goal_rays (the rays to cast again), in one call."""
    _assemble(geomid, dist, terrain_dist, geom_class, geom_rgb, view, out)
    return _goal_rays(geomid, dist, terrain_dist, geom_class, world_dirs, origin, avatar_geoms,
                      avatar_bodies, exclude_body, geom_xpos, geom_rbound, rays, rays_dirs)


@numba.njit(cache=True)
def _reassemble_through_goals(rays, n, geomid_b, dist_b, terrain_dist, geom_class, geomid,
                              dist, geom_rgb, view, out):
    """_avatars_through_goals, then `out` assembled anew."""
    _avatars_through_goals(rays, n, geomid_b, dist_b, terrain_dist, geom_class, geomid, dist)
    _assemble(geomid, dist, terrain_dist, geom_class, geom_rgb, view, out)


def avatar_parts(model, geom_class: np.ndarray) -> np.ndarray:
    """A copy of `geom_class` (int8) in which the unclassed geoms of every body that holds
    an avatar-class geom are avatar-class too (the world body's geoms are never avatars)."""
    classes = np.array(geom_class, dtype=np.int8)
    bodies = np.unique(model.geom_bodyid[classes == CLASS_AVATAR])
    bodies = bodies[bodies != 0]
    classes[(classes == CLASS_NONE) & np.isin(model.geom_bodyid, bodies)] = CLASS_AVATAR
    return classes


class Lidar:
    """Casts the LIDAR for one avatar. Geom tables are built once per environment."""

    def __init__(self, model, geom_class: np.ndarray, terrain_geom_id: int, hfield_id: int | None):
        """`geom_class`: each geom's class (CLASS_NONE for none). A geom without one on the
        body of an avatar-class geom (the avatar's silhouette) is given the avatar class."""
        self._local_dirs = local_ray_directions()
        self._world_dirs = np.empty_like(self._local_dirs)
        self._geom_class = avatar_parts(model, geom_class)
        self._goal_ids = np.flatnonzero(self._geom_class == CLASS_GOAL)
        self._avatar_geoms = np.flatnonzero(self._geom_class == CLASS_AVATAR)
        self._avatar_bodies = np.asarray(model.geom_bodyid)[self._avatar_geoms].astype(np.int64)
        self._goal_groups = np.full(len(self._goal_ids), GROUP_HIDDEN, dtype=model.geom_group.dtype)
        self._rays = np.empty(NUM_RAYS, dtype=np.int64)  # the second cast's rays
        self._rays_n = 0
        self._rays_dirs = np.empty((NUM_RAYS, 3))
        self._rays_geomid = np.empty(NUM_RAYS, dtype=np.int32)
        self._rays_dist = np.empty(NUM_RAYS)
        self.geom_rgb = np.zeros((model.ngeom, 3))
        self._geomid = np.empty(NUM_RAYS, dtype=np.int32)
        self._dist = np.empty(NUM_RAYS)
        self._terrain_dist = np.full(NUM_RAYS, -1.0)
        self._hfield_id = hfield_id
        self._terrain_geom_id = terrain_geom_id
        self._groups = np.zeros(6, dtype=np.uint8)
        self._groups[GROUP_SENSED] = 1
        self._groups[GROUP_SILHOUETTE] = 1
        self._groups[GROUP_TERRAIN] = 1 if hfield_id is None else 0
        self._heights = None

    def refresh_terrain(self, model) -> None:
        """Reads the heightfield as MuJoCo stores it (float32 samples) after a new episode."""
        if self._hfield_id is None:
            return
        h = self._hfield_id
        rows, cols = model.hfield_nrow[h], model.hfield_ncol[h]
        start = model.hfield_adr[h]
        samples = model.hfield_data[start:start + rows * cols].astype(np.float64).reshape(rows, cols)
        size = model.hfield_size[h]
        pos = model.geom_pos[self._terrain_geom_id]
        self._heights = np.ascontiguousarray(samples * size[2] + pos[2])
        quads = np.stack([self._heights[:-1, :-1], self._heights[1:, :-1],
                          self._heights[:-1, 1:], self._heights[1:, 1:]])
        self._cell_max = np.ascontiguousarray(quads.max(axis=0))
        self._x0 = pos[0] - size[0]
        self._y0 = pos[1] - size[1]
        self._cell = 2 * size[0] / (cols - 1)
        self._hmin = float(self._heights.min())
        self._hmax = float(self._heights.max())

    def cast(self, model, data, origin: np.ndarray, yaw: float, exclude_body: int,
             out: np.ndarray) -> None:
        """Writes the (196, 9) reading into `out` (float32)."""
        world = self._world_dirs
        # numpy's cos and sin (not libm's through numba): the same bits on every machine
        # as the directions have always had.
        _rotate(self._local_dirs, np.cos(yaw), np.sin(yaw), world)
        geomid, dist, terrain_dist = self._geomid, self._dist, self._terrain_dist
        mujoco.mj_multiRay(model, data, origin, world.ravel(), self._groups, 1, exclude_body,
                           geomid, dist, None, NUM_RAYS, dims.VIEW_DISTANCE)
        if self._heights is not None:
            terrain_distances(origin, world, self._heights, self._x0, self._y0, self._cell,
                              self._cell_max, self._hmin, self._hmax, dims.VIEW_DISTANCE,
                              terrain_dist)
        n = _assemble_and_select(geomid, dist, terrain_dist, self._geom_class, self.geom_rgb,
                                 dims.VIEW_DISTANCE, out, world, origin, self._avatar_geoms,
                                 self._avatar_bodies, exclude_body, data.geom_xpos,
                                 model.geom_rbound, self._rays, self._rays_dirs)
        self._rays_n = n
        if n:
            self.see_avatars_through_goals(model, data, origin, exclude_body)
            _reassemble_through_goals(self._rays, n, self._rays_geomid, self._rays_dist,
                                      terrain_dist, self._geom_class, geomid, dist,
                                      self.geom_rgb, dims.VIEW_DISTANCE, out)

    def see_avatars_through_goals(self, model, data, origin, exclude_body: int) -> None:
        """Casts the `_rays_n` rays selected in `_rays` (their first hit is a goal, and
        they may meet a co-player beyond it) again without the goals, into the `_rays_*`
        buffers. Public so that benchmarks/env_speed.py can time this second cast."""
        n = self._rays_n
        groups = model.geom_group
        swap = self._goal_groups  # GROUP_HIDDEN for every goal between casts
        _swap_groups(groups, self._goal_ids, swap)  # hidden for this cast only
        try:
            mujoco.mj_multiRay(model, data, origin, self._rays_dirs[:n].ravel(), self._groups, 1,
                               exclude_body, self._rays_geomid[:n], self._rays_dist[:n], None, n,
                               dims.VIEW_DISTANCE)
        finally:
            _swap_groups(groups, self._goal_ids, swap)
