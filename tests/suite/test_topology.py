"""Tests for crossing counts and topology sampling in goalcycle_suite.rules.topology."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from goalcycle_suite.rules.game import reverse_order
from goalcycle_suite.rules.topology import (
    crossings,
    crossings_of_orders,
    cycle_orders,
    max_crossings,
    possible_crossings,
    sample_order_with_crossings,
)

UNIT_SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
# Goal 3 lies strictly inside the triangle of goals 0, 1, 2.
POINT_IN_TRIANGLE = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0], [1.5, 1.0]])


def regular_polygon(n: int) -> np.ndarray:
    angles = 2 * np.pi * np.arange(n) / n
    return np.column_stack([np.cos(angles), np.sin(angles)])


def brute_force_crossings(points: np.ndarray, order: tuple[int, ...]) -> int:
    """Independent scalar reference: test every edge pair, skip those sharing a goal."""

    def turn(a, b, c) -> float:
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    edges = [(order[k], order[(k + 1) % len(order)]) for k in range(len(order))]
    count = 0
    for (a, b), (c, d) in itertools.combinations(edges, 2):
        if {a, b} & {c, d}:
            continue
        p, q, r, s = points[a], points[b], points[c], points[d]
        if turn(p, q, r) * turn(p, q, s) < 0 and turn(r, s, p) * turn(r, s, q) < 0:
            count += 1
    return count


def random_layouts(n: int, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Alternate uniform layouts with near-convex ones, where high counts live."""
    layouts = []
    for k in range(count):
        if k % 2:
            angles = np.sort(rng.uniform(0, 2 * np.pi, n))
            radii = 1 + 0.1 * rng.random(n)
            layouts.append(np.column_stack([radii * np.cos(angles), radii * np.sin(angles)]))
        else:
            layouts.append(rng.random((n, 2)))
    return layouts


def directed_orders(n: int) -> set[tuple[int, ...]]:
    return {(0,) + rest for rest in itertools.permutations(range(1, n))}


# --- crossings ------------------------------------------------------------------


def test_convex_quadrilateral() -> None:
    assert crossings(UNIT_SQUARE, (0, 1, 2, 3)) == 0  # hull order
    assert crossings(UNIT_SQUARE, (0, 2, 1, 3)) == 1  # bow-tie: the diagonals cross
    assert crossings(UNIT_SQUARE, (0, 1, 3, 2)) == 1  # the other bow-tie


def test_regular_pentagon() -> None:
    pentagon = regular_polygon(5)
    assert crossings(pentagon, (0, 1, 2, 3, 4)) == 0
    assert crossings(pentagon, (0, 2, 4, 1, 3)) == 5  # pentagram: every pair crosses
    assert crossings(pentagon, (0, 1, 3, 2, 4)) == 1  # hand-counted: only 1-3/2-4


def test_regular_hexagon_hand_counted() -> None:
    hexagon = regular_polygon(6)
    # On a circle two chords cross iff their endpoints interleave.  Edges
    # 03 31 14 42 25 50: 03/14 03/42 03/25 31/42 31/25 14/25 cross -> 6.
    assert crossings(hexagon, (0, 3, 1, 4, 2, 5)) == 6
    # Edges 02 24 41 13 35 50: 02/41 02/13 24/13 24/35 41/35 cross -> 5.
    assert crossings(hexagon, (0, 2, 4, 1, 3, 5)) == 5
    assert crossings(hexagon, tuple(range(6))) == 0


def test_point_inside_triangle_never_crosses() -> None:
    # Two segments on four points can only cross if the points are in convex position.
    assert [crossings(POINT_IN_TRIANGLE, order) for order in cycle_orders(4)] == [0, 0, 0]


def test_two_and_three_goals_never_cross() -> None:
    assert crossings(np.array([[0.0, 0.0], [1.0, 0.0]]), (0, 1)) == 0
    assert crossings(regular_polygon(3), (0, 2, 1)) == 0


def test_crossings_match_an_independent_brute_force() -> None:
    rng = np.random.default_rng(5)
    for n in (4, 5, 6, 7):
        points = rng.normal(size=(n, 2))
        orders = [tuple(int(g) for g in rng.permutation(n)) for _ in range(30)]
        expected = [brute_force_crossings(points, order) for order in orders]
        assert [crossings(points, order) for order in orders] == expected
        assert crossings_of_orders(points, np.array(orders)).tolist() == expected


def test_crossings_ignore_direction_and_starting_goal() -> None:
    rng = np.random.default_rng(11)
    points = rng.random((7, 2))
    for order in cycle_orders(7)[::17]:
        count = crossings(points, order)
        assert crossings(points, reverse_order(order)) == count
        assert crossings(points, order[3:] + order[:3]) == count


def test_crossings_validates_inputs() -> None:
    with pytest.raises(ValueError, match="order must visit all 4 points"):
        crossings(UNIT_SQUARE, (0, 1, 2))
    with pytest.raises(ValueError, match="order must"):
        crossings(UNIT_SQUARE, (0, 1, 2, 2))
    with pytest.raises(ValueError, match=r"points must have shape \(n, 2\)"):
        crossings(np.zeros((4, 3)), (0, 1, 2, 3))


# --- the table of achievable counts -------------------------------------------


@pytest.mark.parametrize("n", range(2, 9))
def test_table_matches_the_closed_form(n: int) -> None:
    top = max_crossings(n)
    expected = set(range(top + 1))
    if n % 2 and n >= 5:
        expected.discard(top - 1)  # only the star polygon gets that far
    assert possible_crossings(n) == tuple(sorted(expected))


def test_known_maxima() -> None:
    assert [max_crossings(n) for n in range(2, 9)] == [0, 0, 1, 5, 7, 14, 17]


@pytest.mark.parametrize("n", [4, 5, 6])
def test_table_is_exactly_what_random_layouts_produce(n: int) -> None:
    rng = np.random.default_rng(2024 + n)
    orders = np.array(cycle_orders(n))
    seen: set[int] = set()
    for points in random_layouts(n, 200, rng):
        seen.update(crossings_of_orders(points, orders).tolist())
    assert seen == set(possible_crossings(n))


def test_no_pentagon_has_four_crossings_even_near_convex_position() -> None:
    # The gap in the n = 5 table, probed where it is most likely to fail.
    rng = np.random.default_rng(3)
    orders = np.array(cycle_orders(5))
    for _ in range(300):
        points = regular_polygon(5) + 0.3 * rng.normal(size=(5, 2))
        assert 4 not in crossings_of_orders(points, orders)


@pytest.mark.parametrize("n", [1, 9, 0])
def test_possible_crossings_rejects_unsupported_sizes(n: int) -> None:
    with pytest.raises(ValueError, match=rf"n must be an integer in \[2, 8\], got {n}"):
        possible_crossings(n)


# --- cycle_orders -------------------------------------------------------------


@pytest.mark.parametrize("n", range(3, 8))
def test_cycle_orders_enumerate_each_undirected_cycle_once(n: int) -> None:
    cycles = cycle_orders(n)
    assert len(cycles) == math.factorial(n - 1) // 2
    assert all(cycle[0] == 0 and cycle[1] < cycle[-1] for cycle in cycles)
    reverses = {reverse_order(cycle) for cycle in cycles}
    assert not reverses & set(cycles)
    assert reverses | set(cycles) == directed_orders(n)


def test_cycle_orders_small_cases() -> None:
    assert cycle_orders(2) == [(0, 1)]
    assert cycle_orders(3) == [(0, 1, 2)]
    assert cycle_orders(4) == [(0, 1, 2, 3), (0, 1, 3, 2), (0, 2, 1, 3)]


def test_cycle_orders_returns_a_fresh_list() -> None:
    cycle_orders(4).clear()
    assert len(cycle_orders(4)) == 3


# --- sample_order_with_crossings ------------------------------------------------


def test_sampled_orders_have_the_requested_count_and_cover_both_directions() -> None:
    rng = np.random.default_rng(8)
    points = rng.random((6, 2))
    counts = dict(zip(cycle_orders(6), crossings_of_orders(points, np.array(cycle_orders(6)))))
    for target in possible_crossings(6):
        matching = {cycle for cycle, count in counts.items() if count == target}
        if not matching:
            assert sample_order_with_crossings(points, target, rng) is None
            continue
        num_draws = 60 * len(matching)
        draws = {sample_order_with_crossings(points, target, rng) for _ in range(num_draws)}
        assert all(crossings(points, order) == target for order in draws)
        # Uniform over the matching directed orders, so with this many draws
        # every cycle shows up in both directions.
        assert draws == matching | {reverse_order(cycle) for cycle in matching}


def test_sampling_is_roughly_uniform_over_matching_orders() -> None:
    # The square has 2 bow-ties, i.e. 4 directed orders with one crossing.
    rng = np.random.default_rng(9)
    draws = [sample_order_with_crossings(UNIT_SQUARE, 1, rng) for _ in range(4000)]
    counts = {order: draws.count(order) for order in set(draws)}
    assert set(counts) == {(0, 2, 1, 3), (0, 3, 1, 2), (0, 1, 3, 2), (0, 2, 3, 1)}
    assert all(abs(count - 1000) < 150 for count in counts.values())  # ~5 sigma


def test_sampling_is_deterministic_for_a_seed() -> None:
    points = np.random.default_rng(4).random((7, 2))

    def draws(seed: int) -> list:
        rng = np.random.default_rng(seed)
        return [sample_order_with_crossings(points, target, rng) for target in (0, 3, 5, 6) * 5]

    assert draws(42) == draws(42)
    assert len(set(draws(42))) > 4


def test_impossible_topology_returns_none() -> None:
    rng = np.random.default_rng(0)
    # Four points not in convex position: no bow-tie, every cycle is simple.
    assert sample_order_with_crossings(POINT_IN_TRIANGLE, 1, rng) is None
    simple = {sample_order_with_crossings(POINT_IN_TRIANGLE, 0, rng) for _ in range(200)}
    assert simple == directed_orders(4)
    # Five crossings need the pentagram on a convex pentagon.
    dented = regular_polygon(5)
    dented[0] *= 0.1  # pull one vertex inside the hull of the others
    assert sample_order_with_crossings(dented, 5, rng) is None
    stars = {sample_order_with_crossings(regular_polygon(5), 5, rng) for _ in range(50)}
    assert stars == {(0, 2, 4, 1, 3), (0, 3, 1, 4, 2)}
    # Counts outside the table are never available.
    assert sample_order_with_crossings(regular_polygon(5), 4, rng) is None
    assert sample_order_with_crossings(regular_polygon(5), -1, rng) is None


def test_sampling_with_two_and_three_goals() -> None:
    rng = np.random.default_rng(0)
    assert sample_order_with_crossings(np.array([[0.0, 0.0], [1.0, 1.0]]), 0, rng) == (0, 1)
    triangle_orders = {sample_order_with_crossings(regular_polygon(3), 0, rng) for _ in range(40)}
    assert triangle_orders == {(0, 1, 2), (0, 2, 1)}


def test_sampling_rejects_bad_layouts() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"n must be an integer in \[2, 8\], got 9"):
        sample_order_with_crossings(np.zeros((9, 2)), 0, rng)
    with pytest.raises(ValueError, match="points must have shape"):
        sample_order_with_crossings(np.zeros(4), 0, rng)
