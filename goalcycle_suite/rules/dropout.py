"""Expert dropout schedules (pure logic): when the co-players are visible.

Step t counts control steps from 1; the state at reset (t = 0) is `initial_visible()`,
and `next_visible(t)` is the state during and after step t. The paper's schemes:
  "no"            always visible;
  "full"          never visible;
  "half"          visible for t <= floor(N / 2), N the episode length (or for
                  t <= dropout_step when the task sets one);
  "probabilistic" starts visible and flips with probability p at every step (and,
                  when the task sets a dropout_step, is hidden for good after it).
"""

from __future__ import annotations

import numpy as np

from goalcycle_suite.params import DROPOUT_SCHEMES, TaskParams


class DropoutSchedule:
    def __init__(self, scheme: str, episode_length: int, probability: float,
                 rng: np.random.Generator, last_visible_step: int | None = None):
        if scheme not in DROPOUT_SCHEMES:
            raise ValueError(f"dropout={scheme!r} is not one of {DROPOUT_SCHEMES}")
        self.scheme = scheme
        self._half = episode_length // 2 if last_visible_step is None else last_visible_step
        self._last_visible_step = last_visible_step
        self._probability = probability
        self._rng = rng
        self._visible = self.initial_visible()

    def initial_visible(self) -> bool:
        return self.scheme != "full"

    def next_visible(self, step: int) -> bool:
        if self.scheme == "half":
            self._visible = step <= self._half
        elif self.scheme == "probabilistic":
            # The flip is drawn at every step, so a dropout_step does not shift the stream.
            if self._rng.random() < self._probability:
                self._visible = not self._visible
            if self._last_visible_step is not None and step > self._last_visible_step:
                return False
        return self._visible


def make_schedule(params: TaskParams, rng: np.random.Generator) -> DropoutSchedule:
    # Its own stream, so that flips do not shift any other draw of the episode.
    return DropoutSchedule(params.dropout, params.episode_length, params.dropout_probability,
                           np.random.default_rng(rng.integers(2**63)), params.dropout_step)
