"""What an agent believes at a step, as a recording stores it (agent-agnostic).

The suite never imports an agent: whoever drives the focal player (agent_mpo's
`belief_of`, or any other agent) builds a `Belief` for the state it acted on and hands
it to `RecordingEnvironment.record_belief` before taking the step. The recorder writes
it on the belief topics (schemas.TOPIC_BELIEF_*), at that state's time, and
`read_trajectory` reads them back as `Trajectory.beliefs` (a `BeliefTrack`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import numpy as np

ACTION_SIZE = 5  # the focal action (goalcycle_suite.avatar.ACTION_NAMES)
_NAME_CHARACTERS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_")


def _finite(field: str, value, allowed: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"Belief.{field}={value!r} is not a number; expected {allowed}") \
            from None
    if isinstance(value, bool) or not math.isfinite(number):
        raise ValueError(f"Belief.{field}={value!r} is not a finite number; expected {allowed}")
    return number


def _vector(field: str, value, size: int, allowed: str, bound: float | None = None):
    try:
        shape = None if isinstance(value, (str, bytes, Mapping)) else np.shape(value)
    except ValueError:  # a ragged sequence
        shape = None
    if shape != (size,):
        raise ValueError(f"Belief.{field}={value!r} has shape {shape}; expected {allowed}")
    numbers = tuple(_finite(f"{field}[{i}]", v, allowed) for i, v in enumerate(value))
    if bound is not None:
        outside = [f"{field}[{i}]={v!r}" for i, v in enumerate(numbers) if abs(v) > bound]
        if outside:
            raise ValueError(f"Belief.{', '.join(outside)} is outside [-{bound:g}, {bound:g}]; "
                             f"expected {allowed}")
    return numbers


@dataclasses.dataclass(frozen=True)
class Belief:
    """An agent's belief in one state (the state its action was chosen in).

    coplayer_position: where the agent believes the co-player is, (x, y, z) in the world
      frame of the recording (frame "world", as the /scene avatars), or None.
    mean_action: the policy's mean action, ACTION_SIZE numbers in [-1, 1], or None.
    value: the value estimate (e.g. the critic at the mean action), or None.
    neurons: belief units' activations, {name: value}; names are letters, digits and
      "_" (e.g. "unit_17"), and every belief of an episode has the same names.
    Every number must be finite; bad input raises ValueError naming the field.
    """

    coplayer_position: tuple[float, float, float] | None = None
    mean_action: tuple[float, ...] | None = None
    value: float | None = None
    neurons: Mapping[str, float] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.coplayer_position is not None:
            object.__setattr__(self, "coplayer_position", _vector(
                "coplayer_position", self.coplayer_position, 3,
                "None or 3 finite numbers (x, y, z) in metres, world frame"))
        if self.mean_action is not None:
            object.__setattr__(self, "mean_action", _vector(
                "mean_action", self.mean_action, ACTION_SIZE,
                f"None or {ACTION_SIZE} finite numbers in [-1, 1] (the focal action)", 1.0))
        if self.value is not None:
            object.__setattr__(self, "value", _finite("value", self.value,
                                                      "None or a finite number"))
        if not isinstance(self.neurons, Mapping):
            raise ValueError(f"Belief.neurons={self.neurons!r} is not a mapping; expected "
                             "{name: finite number}")
        neurons = {}
        for name, value in self.neurons.items():
            if not isinstance(name, str) or not name or not set(name) <= _NAME_CHARACTERS:
                raise ValueError(f"Belief.neurons has the name {name!r}; expected non-empty "
                                 "names of letters, digits and '_' (e.g. 'unit_17')")
            neurons[name] = _finite(f"neurons[{name!r}]", value, "a finite number")
        object.__setattr__(self, "neurons", neurons)


@dataclasses.dataclass(frozen=True, eq=False)
class BeliefTrack:
    """The beliefs of a recording, one row per state that has one (K rows).

    steps (K,): the state each belief belongs to (the state its action was chosen in);
    coplayer_positions (K, 3) world frame, mean_actions (K, ACTION_SIZE), values (K,):
    NaN where the belief had none; coplayer_errors (K,): the distance in metres from the
    believed co-player position to the nearest visible co-player (NaN where either is
    missing); neurons: {name: (K,)} activations (NaN where missing).
    """

    steps: np.ndarray
    coplayer_positions: np.ndarray
    mean_actions: np.ndarray
    values: np.ndarray
    coplayer_errors: np.ndarray
    neurons: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.steps)
