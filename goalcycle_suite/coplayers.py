"""Co-player controllers: policies that drive the avatars other than the focal one.

After Melting Pot, a co-player is a policy, not part of the task: the task asks each
controller for an action every step and applies it through the same action interface
and physics as the focal player's. Controllers see the task's privileged `Snapshot`.
"""

from __future__ import annotations

import abc

import numpy as np

from goalcycle_suite.snapshot import Snapshot


class CoPlayer(abc.ABC):
    """A controller for one avatar (`player` indexes `Snapshot.players`)."""

    def initialize_episode(self, snapshot: Snapshot, player: int,
                           random_state: np.random.RandomState) -> None:
        """Called once per episode after the world is laid out."""

    @abc.abstractmethod
    def act(self, snapshot: Snapshot, player: int) -> np.ndarray:
        """Returns an action of shape (5,) in [-1, 1]."""


def steer_towards(position: np.ndarray, yaw: float, target: np.ndarray,
                  speed_fraction: float) -> np.ndarray:
    """Action that turns towards `target` and drives there at `speed_fraction` of full speed.

    Forward drive eases off while the target is far off the heading, so the path bends
    instead of sliding sideways; the turn command is proportional to the heading error.
    """
    delta = target[:2] - position[:2]
    heading_error = np.arctan2(delta[1], delta[0]) - yaw
    heading_error = (heading_error + np.pi) % (2 * np.pi) - np.pi
    action = np.zeros(5)
    action[2] = np.clip(3.0 * heading_error, -1.0, 1.0)
    action[0] = speed_fraction * max(0.0, np.cos(heading_error))
    return action


class StraightLineExpert(CoPlayer):
    """Drives straight at the next goal of a rewarding order; no obstacle avoidance.

    It stands in for the expert bot in flat, empty worlds and calibrates the avatar's
    speed: at bot speed 11 it enters about 20 goals per 1800-step episode in a 32 m
    world with 4 goals, as the paper's expert does (tests/test_calibration.py).
    """

    def __init__(self, speed: float = 11.0, direction: int | None = None):
        self._speed_fraction = float(np.clip(speed / 14.0, 0.0, 1.0))
        self._fixed_direction = direction
        self._order: tuple[int, ...] = ()

    def initialize_episode(self, snapshot, player, random_state):
        direction = (self._fixed_direction if self._fixed_direction is not None
                     else int(random_state.randint(2)))
        self._order = snapshot.orders[direction]

    def next_goal(self, snapshot: Snapshot, player: int) -> int:
        last = snapshot.players[player].last_goal
        if last is None:
            distances = np.linalg.norm(snapshot.goal_positions[:, :2]
                                       - snapshot.players[player].position[:2], axis=1)
            return int(np.argmin(distances))
        return self._order[(self._order.index(last) + 1) % len(self._order)]

    def act(self, snapshot, player):
        me = snapshot.players[player]
        target = snapshot.goal_positions[self.next_goal(snapshot, player)]
        return steer_towards(me.position, me.yaw, target, self._speed_fraction)
