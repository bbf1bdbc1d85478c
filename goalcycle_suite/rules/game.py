"""The cyclic-order game of GoalCycle3D.

Following "Learning Robust Real-Time Cultural Transmission without Human
Data" (Game space): ``n`` goals are numbered ``0..n-1`` and a hidden *order*
sigma visits every goal once, read cyclically.  A player is rewarded for
entering goals in the order sigma *or* in its reverse sigma^-1, starting
anywhere on the cycle:

* the first goal entered in an episode pays +1;
* re-entering the goal just left pays 0 (standing on a goal is not progress);
* entering a goal that is the cyclic successor of the previous goal in a
  direction still consistent with the goals entered since the last mistake
  pays +1 -- so once two goals have fixed the direction, only that direction
  keeps paying;
* any other goal pays -1 and acts as a new first goal.

Every player is scored independently of the others.  Everything here is a
pure function of its arguments, so the rule can be unit-tested without a
physics engine and reused by scripted bots to plan routes.
"""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Iterable, Sequence

import numpy as np

Order = tuple[int, ...]

MIN_GOALS = 2

# Bit positions in PlayerGameState.directions: which of the two rewarding
# orders (sigma, sigma^-1) are still consistent with the player's recent goals.
FORWARD_DIRECTION = 0b01
REVERSE_DIRECTION = 0b10
BOTH_DIRECTIONS = FORWARD_DIRECTION | REVERSE_DIRECTION

FIRST_GOAL_REWARD = 1.0
CORRECT_GOAL_REWARD = 1.0
REENTRY_REWARD = 0.0
WRONG_GOAL_REWARD = -1.0


def validate_num_goals(n: int) -> int:
    """Return ``n`` as an int, or raise ValueError unless it is an integer >= 2."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < MIN_GOALS:
        raise ValueError(f"n must be an integer >= {MIN_GOALS}, got {n!r}")
    return int(n)


def validate_order(order: Sequence[int]) -> Order:
    """Return ``order`` as a tuple of ints, or raise ValueError.

    A valid order is a permutation of ``range(n)`` with ``n >= 2``.
    """
    try:
        # operator.index rejects floats such as 1.5 instead of truncating them.
        as_tuple = tuple(operator.index(goal) for goal in order)
    except TypeError:
        raise ValueError(f"order must contain integer goal indices, got {order!r}") from None
    if len(as_tuple) < MIN_GOALS or sorted(as_tuple) != list(range(len(as_tuple))):
        raise ValueError(
            f"order must be a permutation of range(n) with n >= {MIN_GOALS}, got {tuple(order)!r}"
        )
    return as_tuple


def validate_goal(goal: int, n: int) -> int:
    """Return ``goal`` as an int, or raise ValueError unless ``0 <= goal < n``."""
    if isinstance(goal, bool) or not isinstance(goal, (int, np.integer)) or not 0 <= goal < n:
        raise ValueError(f"goal must be an integer in [0, {n - 1}], got {goal!r}")
    return int(goal)


def canonical_order(order: Sequence[int]) -> Order:
    """Rotate a cyclic order so that it starts with goal 0.

    Rotations describe the same cycle, so comparing canonical forms compares cycles.
    """
    valid = validate_order(order)
    start = valid.index(0)
    return valid[start:] + valid[:start]


def sample_order(n: int, rng: np.random.Generator) -> Order:
    """Sample a directed cyclic order of ``n`` goals uniformly, in canonical form.

    Fixing goal 0 first and permuting the rest uniformly gives each of the
    (n-1)! directed cycles exactly one representative, hence uniformity.
    """
    n = validate_num_goals(n)
    rest = rng.permutation(n - 1) + 1
    return (0,) + tuple(int(goal) for goal in rest)


def reverse_order(order: Sequence[int]) -> Order:
    """Return sigma^-1 in canonical form: ``(0, a, b, c) -> (0, c, b, a)``."""
    canonical = canonical_order(order)
    return (0,) + canonical[:0:-1]


def rewarding_orders(order: Sequence[int]) -> tuple[Order, Order]:
    """Return ``(sigma, sigma^-1)``, both canonical; the two orders that pay."""
    return canonical_order(order), reverse_order(order)


def successor(order: Sequence[int], goal: int) -> int:
    """Return the goal that follows ``goal`` in the cyclic ``order``."""
    valid = validate_order(order)
    goal = validate_goal(goal, len(valid))
    return valid[(valid.index(goal) + 1) % len(valid)]


@dataclasses.dataclass(frozen=True)
class PlayerGameState:
    """What the reward rule remembers about one player.

    Attributes:
      last_goal: the goal entered most recently, or None before the first one.
      directions: bitmask of the rewarding orders (bit 0 = sigma, bit 1 =
        sigma^-1) consistent with every goal entered since the last mistake.
    """

    last_goal: int | None = None
    directions: int = BOTH_DIRECTIONS

    def __post_init__(self) -> None:
        # An empty mask would mean "no order pays", which the rule never reaches.
        if self.directions not in (FORWARD_DIRECTION, REVERSE_DIRECTION, BOTH_DIRECTIONS):
            raise ValueError(f"directions must be one of 0b01, 0b10, 0b11, got {self.directions!r}")
        if self.last_goal is not None and (isinstance(self.last_goal, bool) or self.last_goal < 0):
            raise ValueError(f"last_goal must be None or a goal index >= 0, got {self.last_goal!r}")


def _validate_rewarding_orders(orders: Sequence[Sequence[int]]) -> tuple[Order, Order]:
    """Check ``orders`` is a pair of permutations of the same goals."""
    if len(orders) != 2:
        raise ValueError(f"orders must be a pair (sigma, sigma^-1), got {len(orders)} orders")
    forward, backward = (validate_order(order) for order in orders)
    if len(forward) != len(backward):
        raise ValueError(
            f"orders must cover the same goals, got lengths {len(forward)} and {len(backward)}"
        )
    return forward, backward


def enter_goal(
    state: PlayerGameState, goal: int, orders: Sequence[Sequence[int]]
) -> tuple[float, PlayerGameState]:
    """Apply the reward rule to one player entering ``goal``.

    Args:
      state: the player's state before entering the goal.
      goal: index of the goal entered.
      orders: ``(sigma, sigma^-1)``, e.g. from :func:`rewarding_orders`.

    Returns:
      ``(reward, new_state)``.
    """
    forward, backward = _validate_rewarding_orders(orders)
    goal = validate_goal(goal, len(forward))

    if state.last_goal is None:
        return FIRST_GOAL_REWARD, PlayerGameState(last_goal=goal, directions=BOTH_DIRECTIONS)
    if goal == state.last_goal:
        return REENTRY_REWARD, state

    still_consistent = 0
    for bit, order in ((FORWARD_DIRECTION, forward), (REVERSE_DIRECTION, backward)):
        if state.directions & bit and successor(order, state.last_goal) == goal:
            still_consistent |= bit
    if still_consistent:
        return CORRECT_GOAL_REWARD, PlayerGameState(last_goal=goal, directions=still_consistent)
    # A mistake forgets the history: the wrong goal is a fresh starting point.
    return WRONG_GOAL_REWARD, PlayerGameState(last_goal=goal, directions=BOTH_DIRECTIONS)


def score_route(
    route: Iterable[int], orders: Sequence[Sequence[int]]
) -> tuple[float, tuple[float, ...]]:
    """Score a sequence of entered goals from the start of an episode.

    Returns:
      ``(total_reward, per_entry_rewards)``.
    """
    state = PlayerGameState()
    rewards: list[float] = []
    for goal in route:
        reward, state = enter_goal(state, goal, orders)
        rewards.append(reward)
    return float(sum(rewards)), tuple(rewards)


def paying_goals(state: PlayerGameState, orders: Sequence[Sequence[int]]) -> tuple[int, ...]:
    """The goals whose entry would pay +1 now, in increasing order: every goal before the
    first entry (or after a mistake's fresh start, only its neighbours on the cycle),
    else the successors of the last goal in each direction still consistent."""
    forward, backward = _validate_rewarding_orders(orders)
    if state.last_goal is None:
        return tuple(range(len(forward)))
    paying = {successor(order, state.last_goal)
              for bit, order in ((FORWARD_DIRECTION, forward), (REVERSE_DIRECTION, backward))
              if state.directions & bit}
    return tuple(sorted(paying))


def next_goal(state: PlayerGameState, orders: Sequence[Sequence[int]]) -> int | None:
    """The one goal whose entry pays next once the direction is fixed (two goals entered
    in order since the last mistake); None while more than one goal would pay."""
    paying = paying_goals(state, orders)
    return paying[0] if len(paying) == 1 else None
