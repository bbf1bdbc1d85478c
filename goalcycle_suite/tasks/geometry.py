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
