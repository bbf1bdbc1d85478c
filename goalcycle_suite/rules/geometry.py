"""Small per-step geometry kernels of the task, compiled: numpy's per-call cost would
dominate on arrays of a few players and goals."""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def goals_containing(positions, goals, radius2, out):
    """out[p] = the goal whose sphere contains player p's centre, or -1 (goals never overlap)."""
    for p in range(positions.shape[0]):
        out[p] = -1
        for g in range(goals.shape[0]):
            dx = positions[p, 0] - goals[g, 0]
            dy = positions[p, 1] - goals[g, 1]
            dz = positions[p, 2] - goals[g, 2]
            if dx * dx + dy * dy + dz * dz < radius2:
                out[p] = g
                break


@numba.njit(cache=True)
def nearest_egocentric(positions, yaw, out):
    """Writes the nearest other player's offset from player 0 in its frame (x forward,
    y left, z up) into `out`; players are rows 1.. of `positions`."""
    best = np.inf
    bx = by = bz = 0.0
    for p in range(1, positions.shape[0]):
        dx = positions[p, 0] - positions[0, 0]
        dy = positions[p, 1] - positions[0, 1]
        dz = positions[p, 2] - positions[0, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best:
            best, bx, by, bz = d2, dx, dy, dz
    c, s = math.cos(yaw), math.sin(yaw)
    out[0] = c * bx + s * by
    out[1] = -s * bx + c * by
    out[2] = bz


@numba.njit(cache=True)
def clip_action(action, out):
    """out = action clipped to [-1, 1] (as np.clip does); False, leaving `out` partly
    written, when some entry is not finite."""
    for i in range(action.shape[0]):
        x = action[i]
        if not math.isfinite(x):
            return False
        out[i] = min(max(x, -1.0), 1.0)
    return True


@numba.njit(cache=True)
def goal_entries(qpos, xyz_adr, goals, radius2, inside, out):
    """Fills `out` as goals_containing does for the players whose (x, y, z) sit at the
    rows of `xyz_adr` in qpos; returns how many players are in a goal they were not in
    (`inside`: each player's goal at the last step, -1 for none)."""
    entries = 0
    for p in range(xyz_adr.shape[0]):
        out[p] = -1
        for g in range(goals.shape[0]):
            dx = qpos[xyz_adr[p, 0]] - goals[g, 0]
            dy = qpos[xyz_adr[p, 1]] - goals[g, 1]
            dz = qpos[xyz_adr[p, 2]] - goals[g, 2]
            if dx * dx + dy * dy + dz * dz < radius2:
                out[p] = g
                break
        if out[p] >= 0 and out[p] != inside[p]:
            entries += 1
    return entries


@numba.njit(cache=True)
def nearest_egocentric_in(qpos, xyz_adr, yaw_adr, out):
    """nearest_egocentric for the players whose (x, y, z) sit at the rows of `xyz_adr` in
    qpos, in the frame of player 0 with its yaw at qpos[yaw_adr]."""
    best = np.inf
    bx = by = bz = 0.0
    x0, y0, z0 = qpos[xyz_adr[0, 0]], qpos[xyz_adr[0, 1]], qpos[xyz_adr[0, 2]]
    for p in range(1, xyz_adr.shape[0]):
        dx = qpos[xyz_adr[p, 0]] - x0
        dy = qpos[xyz_adr[p, 1]] - y0
        dz = qpos[xyz_adr[p, 2]] - z0
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best:
            best, bx, by, bz = d2, dx, dy, dz
    c, s = math.cos(qpos[yaw_adr]), math.sin(qpos[yaw_adr])
    out[0] = c * bx + s * by
    out[1] = -s * bx + c * by
    out[2] = bz


@numba.njit(cache=True)
def entries_and_sensor(qpos, xyz_adr, goals, radius2, inside, out, seen, yaw_adr, sensor):
    """goal_entries (returned, `out` filled) and, in the same call, the AVATAR sensor:
    nearest_egocentric_in into `sensor` when `seen`, zeros otherwise."""
    entries = goal_entries(qpos, xyz_adr, goals, radius2, inside, out)
    if seen:
        nearest_egocentric_in(qpos, xyz_adr, yaw_adr, sensor)
    else:
        sensor[:] = 0.0
    return entries
