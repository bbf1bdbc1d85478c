"""The expert bot: a scripted co-player that knows the rewarding order.

Like the paper's Unity bots it is an oracle (it reads the task's privileged snapshot)
with simple movement heuristics: it plans over the world's obstacle map, jumps over
lying logs, crouches under raised ones and backs off and replans when it is stuck. It
acts only through the five-dimensional action, like any player, so the same class can
drive the focal avatar as a privileged baseline (`coplayers.PrivilegedActor`).
"""

from __future__ import annotations

from typing import Sequence

import math

import numba
import numpy as np

from goalcycle_suite import dimensions as dims
from goalcycle_suite.bots.planner import GoalPlanner
from goalcycle_suite.coplayers import CoPlayer, steer_towards
from goalcycle_suite.snapshot import Snapshot
from goalcycle_suite.rules import topology

_LOG_REACTION = dims.LOG_RADIUS + dims.AVATAR_RADIUS + 1.2  # metres from a log's axis
_STUCK_WINDOW = 45       # steps (1.5 s) without progress counts as stuck
_STUCK_PROGRESS = 0.75   # metres of distance-to-go that count as progress
_UNSTICK_STEPS = 12


@numba.njit(cache=True)
def _log_posture(x, y, hx, hy, logs):
    """The posture for the logs around (x, y) when heading along (hx, hy); see Navigator."""
    jump = False
    for i in range(logs.shape[0]):
        c, s = math.cos(logs[i, 3]), math.sin(logs[i, 3])
        rx, ry = x - logs[i, 0], y - logs[i, 1]
        along = abs(rx * c + ry * s)
        across = -rx * s + ry * c
        if along >= logs[i, 4] + dims.AVATAR_RADIUS:
            continue
        if logs[i, 5] == 1.0:
            if abs(across) < _LOG_REACTION + dims.RAISED_LOG_RADIUS:
                return -1.0  # a raised log close by: crouch, whichever way we head
        elif abs(across) < _LOG_REACTION - 0.4:
            # Jump only when heading at the log, not when walking alongside or away.
            towards = -(hx * -s + hy * c) * (1.0 if across > 0 else -1.0)
            jump = jump or towards > 0.2
    return 1.0 if jump else 0.0


class Navigator:
    """Privileged movement to a chosen goal: planned path, log jumps and crouches, unsticking."""

    def __init__(self, layout, speed_fraction: float, rng: np.random.Generator):
        self.planner = GoalPlanner(layout)
        self._layout = layout
        self._logs = np.asarray(layout.logs)
        self._speed_fraction = speed_fraction
        self._rng = rng
        self._target: int | None = None
        self._progress_step = 0
        self._progress_distance = np.inf
        self._unstick_until = -1
        self._unstick_action = np.zeros(5)

    def sync(self, layout) -> None:
        """Plans anew when the world's layout changed (goals relocated mid-episode)."""
        if layout is not self._layout and layout is not None:
            self.planner = GoalPlanner(layout)
            self._layout = layout
            self._target, self._progress_distance = None, np.inf

    def act(self, snapshot: Snapshot, player: int, target: int) -> np.ndarray:
        self.sync(snapshot.layout)
        me = snapshot.players[player]
        step = snapshot.step
        if target != self._target:
            self._target, self._progress_distance, self._progress_step = target, np.inf, step
        if step < self._unstick_until:
            return self._unstick_action.copy()
        exempt = me.last_goal
        distance, waypoint = self.planner.distance_and_waypoint(target, me.position, exempt)
        if distance < self._progress_distance - _STUCK_PROGRESS:
            self._progress_distance, self._progress_step = distance, step
        elif step - self._progress_step > _STUCK_WINDOW:
            # Back off sideways with a jump, then replan from wherever that leaves us.
            self._unstick_action = np.array([-0.5, self._rng.choice([-1.0, 1.0]),
                                             self._rng.uniform(-1, 1), 0.0, 1.0])
            self._unstick_until = step + _UNSTICK_STEPS
            self._progress_distance, self._progress_step = np.inf, step + _UNSTICK_STEPS
            return self._unstick_action.copy()
        if waypoint is None or distance < 1.0:
            waypoint = snapshot.goal_positions[target, :2]
        action = steer_towards(me.position, me.yaw, waypoint, self._speed_fraction)
        if len(self._logs):
            dx, dy = float(waypoint[0] - me.position[0]), float(waypoint[1] - me.position[1])
            norm = math.hypot(dx, dy)
            hx, hy = (dx / norm, dy / norm) if norm > 1e-6 else (math.cos(me.yaw), math.sin(me.yaw))
            action[4] = _log_posture(float(me.position[0]), float(me.position[1]), hx, hy, self._logs)
        return action


class ExpertBot(CoPlayer):
    """Follows a rewarding order (sigma or sigma^-1, chosen uniformly each episode).

    Args:
      speed: the paper's bot speed; s drives at s/14 of the avatar's full speed
        (6.2 m/s), so the default 11 moves at about 4.9 m/s and 14 at full speed.
      noise: probability per step of a uniformly random action instead of the planned one.
      route: goal indices to visit cyclically instead of a rewarding order (incorrect
        demonstrations, subcycles).
      incorrect_from_step: from this step on, follow an incorrect full cycle (a cyclic
        order of all goals that is neither sigma nor sigma^-1), the paper's "bot begins
        acting incorrectly halfway".
      direction: 0 for sigma, 1 for sigma^-1, None to draw one per episode.
    """

    def __init__(self, speed: float = 11.0, noise: float = 0.0,
                 route: Sequence[int] | None = None, incorrect_from_step: int | None = None,
                 direction: int | None = None):
        if not 0.0 <= speed <= 14.0:
            raise ValueError(f"speed={speed!r} is outside the valid range [0, 14]")
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise={noise!r} is outside the valid range [0, 1]")
        if direction not in (None, 0, 1):
            raise ValueError(f"direction={direction!r} must be 0 (sigma), 1 (sigma^-1) or None")
        if route is not None and len(route) < 1:
            raise ValueError("route must name at least one goal")
        self.speed_fraction = speed / 14.0
        self.noise = noise
        self._route_override = None if route is None else tuple(int(g) for g in route)
        self._incorrect_from_step = incorrect_from_step
        self._fixed_direction = direction
        self.direction: int | None = None

    # ---- episode state ----------------------------------------------------------------

    def initialize_episode(self, snapshot: Snapshot, player: int, random_state) -> None:
        layout = snapshot.layout
        n = len(snapshot.goal_positions)
        if self._route_override is not None and any(not 0 <= g < n for g in self._route_override):
            raise ValueError(f"route={self._route_override} names goals outside [0, {n - 1}]")
        self._rng = np.random.default_rng(random_state.randint(2**31 - 1))
        # The direction is drawn first and on its own, so that it is a fair coin.
        self.direction = (self._fixed_direction if self._fixed_direction is not None
                          else int(self._rng.integers(2)))
        self._navigator = Navigator(layout, self.speed_fraction, self._rng)
        self._route = (self._route_override if self._route_override is not None
                       else snapshot.orders[self.direction])
        self._incorrect_route = self._pick_incorrect_route(snapshot, n)
        self._target_index: int | None = None
        self._last_seen_goal = snapshot.players[player].last_goal

    def _pick_incorrect_route(self, snapshot: Snapshot, n: int) -> tuple[int, ...] | None:
        if self._incorrect_from_step is None:
            return None
        correct = {frozenset(zip(o, o[1:] + o[:1])) for o in snapshot.orders}
        wrong = [c for c in topology.cycle_orders(n)
                 if frozenset(zip(c, c[1:] + c[:1])) not in correct]
        if not wrong:
            raise ValueError(f"a {n}-goal game has no incorrect full cycle")
        return wrong[int(self._rng.integers(len(wrong)))]

    @property
    def route(self) -> tuple[int, ...]:
        return self._route

    def current_target(self) -> int | None:
        return None if self._target_index is None else self._route[self._target_index]

    # ---- acting -----------------------------------------------------------------------

    def _update_target(self, snapshot: Snapshot, me) -> int:
        self._navigator.sync(snapshot.layout)
        if (self._incorrect_route is not None and snapshot.step >= self._incorrect_from_step
                and self._route is not self._incorrect_route):
            self._route = self._incorrect_route
            self._target_index = None
        if self._target_index is None:
            # Start with the nearest goal of the route.
            distances = [self._navigator.planner.distance_to_go(g, me.position) for g in self._route]
            self._target_index = int(np.argmin(distances))
            if self._route[self._target_index] == me.last_goal:  # already there: go on
                self._target_index = (self._target_index + 1) % len(self._route)
        elif me.last_goal != self._last_seen_goal:
            if me.last_goal == self.current_target():
                self._target_index = (self._target_index + 1) % len(self._route)
            elif me.last_goal in self._route:
                # Entered the wrong goal: it is now the game's first goal, so carry on
                # from it along the route, which fixes the route's direction again.
                self._target_index = (self._route.index(me.last_goal) + 1) % len(self._route)
        self._last_seen_goal = me.last_goal
        return self.current_target()

    def act(self, snapshot: Snapshot, player: int) -> np.ndarray:
        target = self._update_target(snapshot, snapshot.players[player])
        if self.noise > 0.0 and self._rng.random() < self.noise:
            return self._rng.uniform(-1.0, 1.0, size=5)
        return self._navigator.act(snapshot, player, target)
