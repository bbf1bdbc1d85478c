"""Tests for the cyclic-order reward rule in goalcycle_suite.rules.game."""

from __future__ import annotations

import collections
import itertools

import numpy as np
import pytest

from goalcycle_suite.rules.game import (
    BOTH_DIRECTIONS,
    FORWARD_DIRECTION,
    REVERSE_DIRECTION,
    PlayerGameState,
    canonical_order,
    enter_goal,
    reverse_order,
    rewarding_orders,
    sample_order,
    score_route,
    successor,
)

SIGMA = (0, 2, 4, 1, 3)
ORDERS = rewarding_orders(SIGMA)  # sigma^-1 = (0, 3, 1, 4, 2)

# Chi-square critical values at p = 0.001 for df = (n-1)! - 1; a correct
# sampler fails with probability 1e-3, and the seed is fixed anyway.
CHI2_CRITICAL_P001 = {5: 20.515, 23: 49.728}


def follow(order: tuple[int, ...], start: int, steps: int) -> list[int]:
    """The goals met walking ``steps`` goals along ``order`` from ``start``."""
    position = order.index(start)
    return [order[(position + k) % len(order)] for k in range(steps)]


# --- orders -----------------------------------------------------------------


@pytest.mark.parametrize("n", [4, 5])
def test_sample_order_is_uniform_over_directed_cycles(n: int) -> None:
    rng = np.random.default_rng(1234)
    num_orders = len(list(itertools.permutations(range(1, n))))
    draws = 600 * num_orders
    counts = collections.Counter(sample_order(n, rng) for _ in range(draws))

    expected_orders = {(0,) + rest for rest in itertools.permutations(range(1, n))}
    assert set(counts) == expected_orders  # every canonical order, nothing else
    expected = draws / num_orders
    chi2 = sum((count - expected) ** 2 / expected for count in counts.values())
    assert chi2 < CHI2_CRITICAL_P001[num_orders - 1]


def test_sample_order_is_deterministic_for_a_seed() -> None:
    first = [sample_order(6, np.random.default_rng(7)) for _ in range(3)]
    again = [sample_order(6, np.random.default_rng(7)) for _ in range(3)]
    assert first == again
    rng = np.random.default_rng(7)
    sequence = [sample_order(6, rng) for _ in range(20)]
    rng = np.random.default_rng(7)
    assert [sample_order(6, rng) for _ in range(20)] == sequence
    assert len(set(sequence)) > 1  # the generator's state actually advances


def test_sample_order_returns_plain_ints_starting_at_zero() -> None:
    order = sample_order(8, np.random.default_rng(0))
    assert order[0] == 0
    assert sorted(order) == list(range(8))
    assert all(type(goal) is int for goal in order)


def test_sample_order_two_goals() -> None:
    assert sample_order(2, np.random.default_rng(0)) == (0, 1)


def test_reverse_order() -> None:
    assert reverse_order((0, 1, 2, 3)) == (0, 3, 2, 1)
    assert reverse_order((0, 2, 4, 1, 3)) == (0, 3, 1, 4, 2)
    assert reverse_order((0, 1)) == (0, 1)
    # A rotation of the same cycle has the same reverse.
    assert reverse_order((2, 3, 0, 1)) == (0, 3, 2, 1)
    assert reverse_order(reverse_order(SIGMA)) == SIGMA


def test_reverse_order_inverts_successor() -> None:
    backward = reverse_order(SIGMA)
    for goal in range(5):
        assert successor(backward, successor(SIGMA, goal)) == goal


def test_rewarding_orders_are_sigma_and_its_reverse() -> None:
    assert rewarding_orders(SIGMA) == ((0, 2, 4, 1, 3), (0, 3, 1, 4, 2))
    assert rewarding_orders((4, 1, 3, 0, 2)) == rewarding_orders(SIGMA)


def test_canonical_order_rotates_to_goal_zero() -> None:
    assert canonical_order((3, 0, 1, 2)) == (0, 1, 2, 3)


def test_successor_wraps_around() -> None:
    assert [successor(SIGMA, goal) for goal in SIGMA] == [2, 4, 1, 3, 0]


# --- reward rule --------------------------------------------------------------


def test_first_goal_pays_and_keeps_both_directions() -> None:
    reward, state = enter_goal(PlayerGameState(), 4, ORDERS)
    assert reward == 1.0
    assert state == PlayerGameState(last_goal=4, directions=BOTH_DIRECTIONS)


@pytest.mark.parametrize("direction", [0, 1], ids=["sigma", "sigma_inverse"])
@pytest.mark.parametrize("start", range(5))
def test_following_either_order_pays_every_goal(direction: int, start: int) -> None:
    route = follow(ORDERS[direction], start, steps=3 * 5 + 1)  # three full cycles
    total, rewards = score_route(route, ORDERS)
    assert rewards == (1.0,) * len(route)
    assert total == len(route)


def test_second_goal_fixes_the_direction() -> None:
    _, state = enter_goal(PlayerGameState(), 0, ORDERS)
    _, forward = enter_goal(state, successor(SIGMA, 0), ORDERS)
    _, backward = enter_goal(state, successor(ORDERS[1], 0), ORDERS)
    assert forward.directions == FORWARD_DIRECTION
    assert backward.directions == REVERSE_DIRECTION


@pytest.mark.parametrize("direction", [0, 1], ids=["sigma", "sigma_inverse"])
def test_other_direction_pays_minus_one_once_direction_is_fixed(direction: int) -> None:
    chosen, other = ORDERS[direction], ORDERS[1 - direction]
    route = follow(chosen, 0, steps=3)  # 0 -> a -> b fixes the direction
    _, rewards = score_route(route, ORDERS)
    assert rewards == (1.0, 1.0, 1.0)
    # Turning back (the other order's successor of b is a) is a mistake.
    turned_back = route + [successor(other, route[-1])]
    assert turned_back[-1] == route[-2]
    _, rewards = score_route(turned_back, ORDERS)
    assert rewards == (1.0, 1.0, 1.0, -1.0)


def test_wrong_goal_pays_minus_one_and_acts_as_a_new_first_goal() -> None:
    _, state = enter_goal(PlayerGameState(), 0, ORDERS)
    wrong = 1  # neither successor(sigma, 0) == 2 nor successor(sigma^-1, 0) == 3
    reward, state = enter_goal(state, wrong, ORDERS)
    assert reward == -1.0
    assert state == PlayerGameState(last_goal=wrong, directions=BOTH_DIRECTIONS)


@pytest.mark.parametrize("direction", [0, 1], ids=["sigma", "sigma_inverse"])
def test_after_a_mistake_either_successor_of_the_wrong_goal_pays(direction: int) -> None:
    # Fix sigma first so the restart has to forget a fixed direction too.
    route = [0, 2, 4, 3]  # 4 -> 3 is wrong in both orders
    _, rewards = score_route(route, ORDERS)
    assert rewards == (1.0, 1.0, 1.0, -1.0)
    recovered = route + follow(ORDERS[direction], 3, steps=6)[1:]
    _, rewards = score_route(recovered, ORDERS)
    assert rewards == (1.0, 1.0, 1.0, -1.0) + (1.0,) * 5


def test_reentering_the_goal_just_left_pays_zero_and_changes_nothing() -> None:
    _, state = enter_goal(PlayerGameState(), 0, ORDERS)
    _, state = enter_goal(state, 2, ORDERS)
    reward, again = enter_goal(state, 2, ORDERS)
    assert reward == 0.0
    assert again == state
    assert score_route([0, 2, 2, 2, 4], ORDERS) == (3.0, (1.0, 1.0, 0.0, 0.0, 1.0))


def test_reentry_right_after_a_mistake_pays_zero() -> None:
    total, rewards = score_route([0, 1, 1, 4], ORDERS)
    # 1 is wrong after 0; re-entering 1 is neutral; 4 = successor(sigma^-1, 1).
    assert rewards == (1.0, -1.0, 0.0, 1.0)
    assert total == 1.0


def test_reentering_an_older_goal_is_a_mistake() -> None:
    # 0 -> 2 -> 0: 0 is the reverse successor of 2, but sigma is fixed by then.
    assert score_route([0, 2, 0], ORDERS)[1] == (1.0, 1.0, -1.0)


def test_repeated_mistakes_each_cost_one() -> None:
    # Each goal is wrong relative to the one before: 0->1, 1->0 (sigma: 1->3,
    # reverse: 1->4), ...
    assert score_route([0, 1, 0, 1], ORDERS)[1] == (1.0, -1.0, -1.0, -1.0)


def test_state_is_immutable() -> None:
    state = PlayerGameState()
    with pytest.raises(AttributeError):
        state.last_goal = 3  # type: ignore[misc]
    enter_goal(state, 0, ORDERS)
    assert state == PlayerGameState()


def test_two_goals_always_pay_when_alternating() -> None:
    orders = rewarding_orders(sample_order(2, np.random.default_rng(0)))
    assert orders == ((0, 1), (0, 1))  # sigma and its reverse coincide
    route = [1, 0, 1, 0, 1, 0, 1]
    assert score_route(route, orders) == (7.0, (1.0,) * 7)
    assert score_route([0, 0, 1, 1, 0], orders)[1] == (1.0, 0.0, 1.0, 0.0, 1.0)


def test_three_goals_either_direction_then_fixed() -> None:
    orders = rewarding_orders((0, 1, 2))
    assert score_route([0, 1, 2, 0], orders)[1] == (1.0,) * 4
    assert score_route([0, 2, 1, 0], orders)[1] == (1.0,) * 4
    assert score_route([0, 1, 0], orders)[1] == (1.0, 1.0, -1.0)


def test_score_route_of_empty_route() -> None:
    assert score_route([], ORDERS) == (0.0, ())


# --- validation ----------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 0, -3])
def test_sample_order_rejects_too_few_goals(n: int) -> None:
    with pytest.raises(ValueError, match=rf"n must be an integer >= 2, got {n}"):
        sample_order(n, np.random.default_rng(0))


@pytest.mark.parametrize(
    "order", [(0, 1, 1), (1, 2, 3), (0,), (), (0, 2), (0, 1.5, 2)], ids=repr
)
def test_orders_must_be_permutations(order: tuple) -> None:
    with pytest.raises(ValueError, match="order must"):
        reverse_order(order)
    with pytest.raises(ValueError, match="order must"):
        successor(order, 0)


@pytest.mark.parametrize("goal", [-1, 5, 17])
def test_goal_must_be_in_range(goal: int) -> None:
    with pytest.raises(ValueError, match=rf"goal must be an integer in \[0, 4\], got {goal}"):
        enter_goal(PlayerGameState(), goal, ORDERS)
    with pytest.raises(ValueError, match="goal"):
        successor(SIGMA, goal)


def test_enter_goal_rejects_mismatched_orders() -> None:
    with pytest.raises(ValueError, match="orders"):
        enter_goal(PlayerGameState(), 0, ((0, 1, 2), (0, 2, 1, 3)))
    with pytest.raises(ValueError, match="orders"):
        enter_goal(PlayerGameState(), 0, (SIGMA,))


def test_state_rejects_empty_direction_mask() -> None:
    with pytest.raises(ValueError, match="directions"):
        PlayerGameState(last_goal=0, directions=0)
