"""Topologies of the goal cycle: how often the closed path crosses itself.

The paper characterises distinct topologies of a GoalCycle3D task "by the
number of self-intersections on the path, which we refer to as crossings":
the closed straight-line polygon that visits the goal positions in the order
sigma.  This module counts crossings, lists the counts a layout of ``n``
goals can produce, and samples an order with a requested count so that the
task can draw topologies uniformly.

All geometry is 2-D (the goals' horizontal positions).  Points are assumed
to be in general position (no three collinear), which holds almost surely
for randomly placed goals; touching or collinear overlaps are not counted.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence

import numpy as np

from goalcycle_suite.rules.game import Order, reverse_order, validate_order

MIN_GOALS = 2
# Enumerating every cycle costs (n-1)!/2 orders: 2520 for n = 8 is cheap,
# and the paper never uses more goals than that.
MAX_GOALS = 8

# Crossing counts a closed path through n points in general position can have.
#
# Derivation.  A closed n-gon has n(n-3)/2 pairs of non-adjacent edges, and
# only those can cross.  For odd n all of them can cross at once (the star
# polygon {n/((n-1)/2)} on points in convex position), so the maximum is
# n(n-3)/2.  For even n that bound cannot be met and the maximum is
# n(n-4)/2 + 1.  Every count from 0 to the maximum occurs except, for odd
# n >= 5, the count one below the maximum (no pentagon has exactly 4
# crossings, no heptagon exactly 13): only the star polygon comes close.
#
# Check.  The table is what exhaustive enumeration found: for each n in 4..8
# we counted the crossings of all (n-1)!/2 undirected cycles on 20,000-50,000
# random layouts (uniform in a square, Gaussian, jittered points on a circle,
# a circle around interior points, flattened Gaussians).  Every count listed
# appeared (the rarest, e.g. 17 for n = 8, thousands of times) and no other
# did.  tests/suite/test_topology.py repeats that check for n = 4, 5, 6.  For n = 2
# and 3 every pair of edges shares a goal, so nothing can cross.
_POSSIBLE_CROSSINGS: dict[int, tuple[int, ...]] = {
    2: (0,),
    3: (0,),
    4: (0, 1),
    5: (0, 1, 2, 3, 5),
    6: tuple(range(0, 8)),
    7: tuple(range(0, 13)) + (14,),
    8: tuple(range(0, 18)),
}


def _validate_num_goals(n: int) -> int:
    """Return ``n`` as an int, or raise ValueError unless ``2 <= n <= 8``."""
    is_integer = isinstance(n, (int, np.integer)) and not isinstance(n, bool)
    if not is_integer or not MIN_GOALS <= n <= MAX_GOALS:
        raise ValueError(f"n must be an integer in [{MIN_GOALS}, {MAX_GOALS}], got {n!r}")
    return int(n)


def _validate_points(points: np.ndarray) -> np.ndarray:
    """Return ``points`` as a float array of shape (n, 2), or raise ValueError."""
    array = np.asarray(points, dtype=float)
    if array.ndim != 2 or array.shape[1] != 2 or array.shape[0] < MIN_GOALS:
        raise ValueError(f"points must have shape (n, 2) with n >= {MIN_GOALS}, got {array.shape}")
    return array


@functools.cache
def _non_adjacent_edge_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(i, j)`` of the edge pairs of a closed n-gon that share no vertex.

    Edge ``k`` joins the k-th and (k+1)-th goal of the order; edges that share
    a goal cannot properly cross, so only these n(n-3)/2 pairs are tested.
    """
    pairs = [
        (i, j)
        for i in range(n)
        for j in range(i + 2, n)
        if not (i == 0 and j == n - 1)  # the closing edge touches edge 0
    ]
    first = np.array([i for i, _ in pairs], dtype=np.intp)
    second = np.array([j for _, j in pairs], dtype=np.intp)
    return first, second


def _orientation(origin: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sign of the turn origin -> a -> b: +1 left, -1 right, 0 collinear."""
    cross = (a[..., 0] - origin[..., 0]) * (b[..., 1] - origin[..., 1]) - (
        a[..., 1] - origin[..., 1]
    ) * (b[..., 0] - origin[..., 0])
    return np.sign(cross)


def crossings_of_orders(points: np.ndarray, orders: np.ndarray) -> np.ndarray:
    """Crossing counts of many orders of the same points at once.

    Args:
      points: array (n, 2) of goal positions.
      orders: int array (m, n); each row a permutation of range(n). Rows are
        not validated here -- use :func:`crossings` for a single checked order.

    Returns:
      int array (m,) of crossing counts.
    """
    points = _validate_points(points)
    orders = np.asarray(orders, dtype=np.intp).reshape(-1, points.shape[0])
    starts = points[orders]  # (m, n, 2): edge k starts at the k-th goal...
    ends = points[np.roll(orders, -1, axis=1)]  # ...and ends at the next one.
    first, second = _non_adjacent_edge_pairs(points.shape[0])
    p, q = starts[:, first], ends[:, first]
    r, s = starts[:, second], ends[:, second]
    # Proper intersection: each segment's endpoints lie strictly on opposite
    # sides of the other segment's line.
    straddles_pq = _orientation(p, q, r) * _orientation(p, q, s) < 0
    straddles_rs = _orientation(r, s, p) * _orientation(r, s, q) < 0
    return np.sum(straddles_pq & straddles_rs, axis=1)


def crossings(points: np.ndarray, order: Sequence[int]) -> int:
    """Number of self-intersections of the closed path visiting ``points`` in ``order``.

    Counts pairs of non-adjacent edges of the closed polygon that properly
    intersect; edges sharing an endpoint never count.
    """
    points = _validate_points(points)
    valid = validate_order(order)
    if len(valid) != points.shape[0]:
        raise ValueError(
            f"order must visit all {points.shape[0]} points, got an order of length {len(valid)}"
        )
    return int(crossings_of_orders(points, np.array([valid]))[0])


def possible_crossings(n: int) -> tuple[int, ...]:
    """Crossing counts achievable by a closed path through ``n`` points, 2 <= n <= 8."""
    return _POSSIBLE_CROSSINGS[_validate_num_goals(n)]


@functools.cache
def _cycle_orders(n: int) -> tuple[Order, ...]:
    if n == MIN_GOALS:
        return ((0, 1),)  # its only cycle is its own reverse
    return tuple(
        (0,) + rest for rest in itertools.permutations(range(1, n)) if rest[0] < rest[-1]
    )


@functools.cache
def _cycle_orders_array(n: int) -> np.ndarray:
    array = np.array(_cycle_orders(n), dtype=np.intp)
    array.flags.writeable = False  # shared by every call through the cache
    return array


def cycle_orders(n: int) -> list[Order]:
    """All undirected cycles through ``n`` goals, one canonical order each.

    The representative starts with goal 0 and has its second element smaller
    than its last (the other direction of the same cycle is its reverse).
    There are (n-1)!/2 of them for n >= 3 and one for n = 2.
    """
    return list(_cycle_orders(_validate_num_goals(n)))


def sample_order_with_crossings(
    points: np.ndarray, target: int, rng: np.random.Generator
) -> Order | None:
    """Sample a directed order of ``points`` whose closed path has ``target`` crossings.

    Draws an undirected cycle uniformly among those with ``target`` crossings,
    then one of its two directions uniformly (crossings do not depend on the
    direction), so the result is uniform over the matching directed orders.

    Returns:
      The order in canonical form, or None if no order of this layout has
      ``target`` crossings -- the caller then resamples the layout.
    """
    points = _validate_points(points)
    n = _validate_num_goals(points.shape[0])
    candidates = _cycle_orders_array(n)
    matching = np.flatnonzero(crossings_of_orders(points, candidates) == target)
    if matching.size == 0:
        return None
    cycle = tuple(int(goal) for goal in candidates[matching[rng.integers(matching.size)]])
    return reverse_order(cycle) if rng.integers(2) else cycle


def max_crossings(n: int) -> int:
    """Largest number of crossings of a closed path through ``n`` points in general position."""
    n = _validate_num_goals(n)
    if n < 4:
        return 0
    return n * (n - 3) // 2 if n % 2 else n * (n - 4) // 2 + 1

