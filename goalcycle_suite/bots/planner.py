"""Grid path planning over a world layout (pure numpy and numba, no MuJoCo).

The expert bot plans once per episode: for every goal, a Dijkstra distance field over a
0.5 m grid of the world, in which pillars (grown by the avatar's radius) and the barrier
are walls, logs cost a little extra (they take a jump or a crouch), steep ground costs
more, and the other goals cost a lot (entering one would be a mistake). Each step the bot
then follows the field downhill a few cells ahead, which costs microseconds.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas.layout import WorldLayout

GRID_CELL = 0.5
_PILLAR_MARGIN = dims.AVATAR_RADIUS + 0.2
_BARRIER_MARGIN = dims.AVATAR_RADIUS + 0.2
_LOG_COST = 3.0          # metres of detour a log crossing is worth avoiding
_OTHER_GOAL_COST = 60.0  # per cell inside a goal that is not the target
_SLOPE_COST = 2.0        # extra cost per cell at 45 degrees

_NEIGHBOURS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)],
                       dtype=np.int64)
_STEP_LENGTHS = np.hypot(_NEIGHBOURS[:, 0], _NEIGHBOURS[:, 1]).astype(np.float64)


@numba.njit(cache=True)
def _heap_push(keys, items, size, key, item):
    """Pushes (key, item) onto the binary min-heap in keys[:size], items[:size]."""
    i = size
    while i > 0:
        parent = (i - 1) >> 1
        if keys[parent] <= key:
            break
        keys[i] = keys[parent]
        items[i] = items[parent]
        i = parent
    keys[i] = key
    items[i] = item
    return size + 1


@numba.njit(cache=True)
def _heap_pop(keys, items, size):
    """Removes the smallest key of the heap; returns (key, item, new size)."""
    key, item = keys[0], items[0]
    size -= 1
    last_key, last_item = keys[size], items[size]
    i = 0
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        if child + 1 < size and keys[child + 1] < keys[child]:
            child += 1
        if keys[child] >= last_key:
            break
        keys[i] = keys[child]
        items[i] = items[child]
        i = child
    keys[i] = last_key
    items[i] = last_item
    return key, item, size


@numba.njit(cache=True)
def _dijkstra(cell_cost, sources, neighbours, step_lengths):
    """Distances (in metres-equivalent) from every cell to the nearest source cell.

    A binary heap on arrays with lazy deletion. With positive step costs every cell's
    distance is the least of its neighbours' distances plus the step, whatever order
    the cells are settled in, so the distances do not depend on how ties are broken.
    """
    rows, cols = cell_cost.shape
    dist = np.full((rows, cols), np.inf)
    # Every cell is settled once and pushes at most one entry per neighbour.
    capacity = sources.shape[0] + rows * cols * neighbours.shape[0]
    keys = np.empty(capacity)
    items = np.empty(capacity, dtype=np.int64)
    size = 0
    for k in range(sources.shape[0]):
        r, c = sources[k, 0], sources[k, 1]
        dist[r, c] = 0.0
        size = _heap_push(keys, items, size, 0.0, r * cols + c)
    while size > 0:
        d, index, size = _heap_pop(keys, items, size)
        r = index // cols
        c = index % cols
        if d > dist[r, c]:
            continue
        for k in range(neighbours.shape[0]):
            rr = r + neighbours[k, 0]
            cc = c + neighbours[k, 1]
            if rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                continue
            cost = cell_cost[rr, cc]
            if not np.isfinite(cost):
                continue
            # Diagonal moves may not cut the corner of a wall.
            if neighbours[k, 0] != 0 and neighbours[k, 1] != 0:
                if not (np.isfinite(cell_cost[r, cc]) and np.isfinite(cell_cost[rr, c])):
                    continue
            nd = d + step_lengths[k] * (0.5 * (cell_cost[r, c] + cost))
            if nd < dist[rr, cc]:
                dist[rr, cc] = nd
                size = _heap_push(keys, items, size, nd, rr * cols + cc)
    return dist


@numba.njit(cache=True)
def clear_line(clear, r0, c0, r1, c1):
    """True when every cell the segment between two cell centres passes is clear."""
    n = 2 * max(abs(r1 - r0), abs(c1 - c0)) + 1
    for k in range(n + 1):
        t = k / n
        r = int(r0 + (r1 - r0) * t + 0.5)
        c = int(c0 + (c1 - c0) * t + 0.5)
        if not clear[r, c]:
            return False
    return True


@numba.njit(cache=True)
def _descend(dist, clear, row, col, min_steps, max_steps, neighbours):
    """Follows the field downhill from (row, col); returns the farthest cell of the first
    `max_steps` that a straight line reaches over clear cells (at least `min_steps` down),
    which straightens the grid's 45-degree zigzags into direct lines."""
    rows, cols = dist.shape
    start_r, start_c = row, col
    best_r, best_c = row, col
    for step in range(max_steps):
        best = dist[row, col]
        next_r, next_c = row, col
        for k in range(neighbours.shape[0]):
            rr = row + neighbours[k, 0]
            cc = col + neighbours[k, 1]
            if 0 <= rr < rows and 0 <= cc < cols and dist[rr, cc] < best:
                best = dist[rr, cc]
                next_r, next_c = rr, cc
        if best == dist[row, col]:
            break
        row, col = next_r, next_c
        if step < min_steps or clear_line(clear, start_r, start_c, row, col):
            best_r, best_c = row, col
        else:
            break
    return best_r, best_c


@numba.njit(cache=True)
def _field_inputs(base, zones, cores, target, exempt, near_log, other_goal_cost):
    """What the field to goal `target` is computed from (the arrays it always was):
    the cost per cell (base, plus other_goal_cost where a finite cell lies in the
    avoided zone of a goal that is neither `target` nor `exempt`, -1 for none), the
    source cells (the finite cells of the target's core, row-major) and the clear cells
    (finite, off logs, outside the avoided zones)."""
    goals, rows, cols = zones.shape
    cost = base.copy()
    clear = np.empty((rows, cols), dtype=np.bool_)
    count = 0
    for r in range(rows):
        for c in range(cols):
            avoided = False
            for g in range(goals):
                if g != target and g != exempt and zones[g, r, c]:
                    avoided = True
                    break
            if avoided and np.isfinite(cost[r, c]):
                cost[r, c] += other_goal_cost
            finite = np.isfinite(cost[r, c])
            clear[r, c] = finite and not near_log[r, c] and not avoided
            if finite and cores[target, r, c]:
                count += 1
    sources = np.empty((count, 2), dtype=np.int64)
    k = 0
    for r in range(rows):
        for c in range(cols):
            if cores[target, r, c] and np.isfinite(cost[r, c]):
                sources[k, 0] = r
                sources[k, 1] = c
                k += 1
    return cost, sources, clear


class GoalPlanner:
    """Distance fields to every goal of one layout, and waypoints along them."""

    def __init__(self, layout: WorldLayout, cell: float = GRID_CELL):
        w = layout.params.world_size
        self.cell = cell
        self.size = int(np.ceil(w / cell))
        self.origin = -w / 2
        centres = self.origin + cell * (np.arange(self.size) + 0.5)
        xs, ys = np.meshgrid(centres, centres)  # rows follow y, columns follow x
        base = np.ones((self.size, self.size))
        base += _SLOPE_COST * np.tan(np.radians(layout.terrain.slope_deg_at(xs, ys)))
        walls = (np.abs(xs) > w / 2 - _BARRIER_MARGIN) | (np.abs(ys) > w / 2 - _BARRIER_MARGIN)
        for x, y, _, radius in layout.pillars:
            walls |= np.hypot(xs - x, ys - y) < radius + _PILLAR_MARGIN
        self.near_log = np.zeros_like(walls)
        for x, y, _, yaw, half, raised in layout.logs:
            along = (xs - x) * np.cos(yaw) + (ys - y) * np.sin(yaw)
            across = -(xs - x) * np.sin(yaw) + (ys - y) * np.cos(yaw)
            self.near_log |= (np.abs(along) <= half) & \
                (np.abs(across) < dims.log_radius(bool(raised)) + dims.AVATAR_RADIUS)
        base = np.where(self.near_log, base + _LOG_COST, base)
        base[walls] = np.inf
        self.walls = walls
        goals = layout.goal_positions
        radius = layout.goal_radius
        # The avoided zone is wider than the sphere: inertia carries the avatar off its path.
        inside = [np.hypot(xs - g[0], ys - g[1]) < radius + dims.AVATAR_RADIUS + 0.75 for g in goals]
        self._base = base
        self._xs, self._ys = xs, ys
        self._goals = goals
        self._radius = radius
        self._inside = inside
        # Per goal: its avoided zone and its core (the cells a field starts from).
        self._zones = np.stack(inside)
        self._cores = np.stack([np.hypot(xs - g[0], ys - g[1]) < radius - 0.5 for g in goals])
        self._fields: dict[tuple[int, int | None], tuple[np.ndarray, np.ndarray]] = {}
        self._last_key = None  # distance_and_waypoint's last question and answer
        self._last_answer = None

    def _field(self, target: int, exempt: int | None) -> tuple[np.ndarray, np.ndarray]:
        """(distances, clear cells) to `target`; every other goal but `exempt` is avoided.

        `exempt` is the goal the avatar is in or just left: re-entering it costs nothing
        in the game, so paths may cross it. Fields are built on first use and kept.
        """
        key = (target, exempt)
        if key not in self._fields:
            cost, sources, clear = _field_inputs(
                self._base, self._zones, self._cores, target, -1 if exempt is None else exempt,
                self.near_log, _OTHER_GOAL_COST)
            if len(sources) == 0:  # a goal hemmed in by pillars: aim at its centre cell
                sources = np.array([self.cell_of(self._goals[target][:2])], dtype=np.int64)
            field = _dijkstra(cost, sources, _NEIGHBOURS, _STEP_LENGTHS)
            self._fields[key] = (field, clear)
        return self._fields[key]

    def cell_of(self, xy) -> tuple[int, int]:
        # Plain arithmetic: this runs every step, where numpy's per-call cost dominates.
        last = self.size - 1
        col = int((float(xy[0]) - self.origin) // self.cell)
        row = int((float(xy[1]) - self.origin) // self.cell)
        col = 0 if col < 0 else (last if col > last else col)
        row = 0 if row < 0 else (last if row > last else row)
        return row, col

    def centre_of(self, row: int, col: int) -> np.ndarray:
        return np.array([self.origin + self.cell * (col + 0.5), self.origin + self.cell * (row + 0.5)])

    def distance_to_go(self, target: int, xy, exempt: int | None = None) -> float:
        return float(self._field(target, exempt)[0][self.cell_of(xy)])

    def waypoint(self, target: int, xy, exempt: int | None = None, lookahead: int = 4,
                 reach: int = 16) -> np.ndarray | None:
        """A point `lookahead` to `reach` cells down the target's field, as far as a straight
        line stays clear; None when the target is unreachable from here."""
        waypoint = self.distance_and_waypoint(target, xy, exempt, lookahead, reach)[1]
        return None if waypoint is None else waypoint.copy()

    def distance_and_waypoint(self, target: int, xy, exempt: int | None = None,
                              lookahead: int = 4, reach: int = 16
                              ) -> tuple[float, np.ndarray | None]:
        """(distance_to_go, waypoint) with one field lookup: what a bot asks every step.

        The waypoint is a read-only array. Both depend only on the cell `xy` is in (and
        the arguments), so the last answer is kept for the next call from the same cell.
        """
        row, col = self.cell_of(xy)
        key = (target, exempt, row, col, lookahead, reach)
        if key == self._last_key:
            return self._last_answer
        field, clear = self._field(target, exempt)
        distance = float(field[row, col])
        waypoint = None
        if not math.isfinite(distance):
            # Pushed into a grown wall: start from the best reachable neighbour.
            best, start = np.inf, (row, col)
            for dr, dc in _NEIGHBOURS:
                r, c = start[0] + dr, start[1] + dc
                if 0 <= r < self.size and 0 <= c < self.size and field[r, c] < best:
                    best, row, col = field[r, c], r, c
            if math.isfinite(best):
                waypoint = self.centre_of(
                    *_descend(field, clear, row, col, lookahead, reach, _NEIGHBOURS))
        else:
            waypoint = self.centre_of(*_descend(field, clear, row, col, lookahead, reach,
                                                _NEIGHBOURS))
        if waypoint is not None:
            waypoint.setflags(write=False)
        self._last_key, self._last_answer = key, (distance, waypoint)
        return distance, waypoint
