"""`Snapshot`: a frozen, read-only record of a task's state for tools, bots and plots."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


def read_only(array) -> np.ndarray:
    """A read-only copy (never a view of live simulation memory)."""
    copy = np.array(array, dtype=float, copy=True)
    copy.setflags(write=False)
    return copy


@dataclasses.dataclass(frozen=True)
class PlayerSnapshot:
    """One player. yaw: radians in the world frame, 0 = +x, counter-clockwise positive."""

    position: np.ndarray
    yaw: float
    score: float
    visible: bool
    last_goal: int | None
    crouched: bool = False


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """The task's state after a step; players[0] is the focal player.

    goal_positions (n, 3) and goal_colors (n, 3, RGB in [0, 1]) are read-only arrays;
    orders = (sigma, sigma^-1) as tuples of goal indices; crossings of sigma's path.
    layout is the episode's whole world (terrain, obstacles): for planners and recorders.
    """

    goal_positions: np.ndarray
    goal_colors: np.ndarray
    goal_radius: float
    orders: tuple[tuple[int, ...], tuple[int, ...]]
    crossings: int
    world_size: float
    step: int
    players: tuple[PlayerSnapshot, ...]
    layout: Any = dataclasses.field(default=None, repr=False, compare=False)


def _filler(cls):
    """A constructor of the frozen dataclass `cls` taking every field by position.

    It makes the instance `cls(*values)` makes (these classes run nothing after their
    fields are set) by filling its `__dict__` at once instead of one `object.__setattr__`
    per field: the task builds a snapshot every step, and those calls were a tenth of
    what the step's Python cost.
    """
    names = tuple(field.name for field in dataclasses.fields(cls))
    assert not hasattr(cls, "__post_init__") and not hasattr(cls, "__slots__")
    new = object.__new__

    def make(*values):
        instance = new(cls)
        instance.__dict__.update(zip(names, values))
        return instance

    return make


make_player_snapshot = _filler(PlayerSnapshot)
make_snapshot = _filler(Snapshot)
