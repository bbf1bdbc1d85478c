"""Sequence replay: fixed-length chunks of the actor's experience with their start state.

The actor's stream is cut into sequences of `unroll_length` steps every `period` steps.
Sequences may cross episode boundaries: `is_first` marks where the learner's unroll
resets the recurrent state, and a zero `discount` ends the returns there. An episode that
ends on its time limit is either terminal (discount 0 at its last decision) or, with
config.bootstrap_time_limit, followed by one step that holds the final observation with
`acted` 0: the learner bootstraps from its value and trains no Q on it. Each sequence
carries the recurrent state the actor had before its first step, so the learner's unroll
starts where acting was (after config.burn_in steps of refreshing it, R2D2's burn-in).

Storage is a preallocated ring buffer (LIDAR as float16: values lie in [0, 1]) sampled
uniformly; one lock makes `insert` and `sample` safe across the actor and learner threads.
"""

from __future__ import annotations

import threading

import numpy as np

from goalcycle_suite.wrappers import RECENT_GOALS

FIELDS = {
    # name: (per-step shape, dtype)
    "lidar": ((14, 14, 9), np.float16),
    "prev_reward": ((), np.float32),
    "avatar": ((3,), np.float32),
    "avatar_visible": ((), np.float32),
    # PRIVILEGED next-goal target (wrappers.GoalSensor; zeros when a world has none).
    "next_goal": ((3,), np.float32),
    "next_goal_known": ((), np.float32),
    "next_goal_colour": ((), np.int32),    # its palette index (-1: not fixed)
    # The colours of the player's own last entries (wrappers.GoalSensor; -1: none yet).
    "recent_goal_colours": ((RECENT_GOALS,), np.int32),
    "is_first": ((), np.bool_),
    "action": ((5,), np.float32),          # the pre-tanh Gaussian sample u
    "behaviour_log_prob": ((), np.float32),
    "reward": ((), np.float32),
    "discount": ((), np.float32),          # 0 where the episode ended, else 1
    "acted": ((), np.bool_),               # False: a time-limit bootstrap step, no action
}


_NO_NEXT_GOAL = np.zeros(3, np.float32)
_NO_RECENT_GOALS = np.full(RECENT_GOALS, -1, np.int32)


class SequenceReplay:
    """Uniform replay over sequences of `length` steps."""

    def __init__(self, capacity: int, length: int, core_size: int, seed: int = 0):
        if capacity < 1 or length < 2:
            raise ValueError(f"capacity={capacity} must be >= 1 and length={length} >= 2")
        self.capacity, self.length = capacity, length
        self._data = {name: np.zeros((capacity, length) + shape, dtype)
                      for name, (shape, dtype) in FIELDS.items()}
        self._state = np.zeros((capacity, 2, core_size), np.float32)
        self._size = 0
        self._next = 0
        self.inserted = 0
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return self._size

    def insert(self, sequence: dict[str, np.ndarray], initial_state: np.ndarray) -> None:
        with self._lock:
            i = self._next
            for name, array in sequence.items():
                self._data[name][i] = array
            self._state[i] = initial_state
            self._next = (i + 1) % self.capacity
            self._size = min(self._size + 1, self.capacity)
            self.inserted += 1

    def sample(self, batch_size: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """(fields as (T, B, ...) float32 arrays, initial states (2, B, core))."""
        with self._lock:
            if self._size == 0:
                raise ValueError("cannot sample from an empty replay")
            idx = self._rng.integers(self._size, size=batch_size)
            batch = {name: np.swapaxes(array[idx], 0, 1) for name, array in self._data.items()}
            state = np.swapaxes(self._state[idx], 0, 1)
        batch["lidar"] = batch["lidar"].astype(np.float32)
        return batch, state


class SequenceAdder:
    """Cuts the actor's stream into replay sequences (Acme's adder, without Reverb)."""

    def __init__(self, replay: SequenceReplay, period: int | None = None):
        self._replay = replay
        self._length = replay.length
        self._period = period or replay.length
        if not 1 <= self._period <= self._length:
            raise ValueError(f"period={self._period} must lie in [1, {self._length}]")
        self._steps: list[dict[str, np.ndarray]] = []
        self._states: list[np.ndarray] = []

    def add(self, observation, is_first: bool, state: np.ndarray, action: np.ndarray,
            behaviour_log_prob: float, reward: float, discount: float,
            acted: bool = True) -> None:
        """One step: the observation acted on, the state before it, and what followed
        (acted=False: the final observation of an episode cut by its time limit, kept for
        its value; action, log-probability, reward and discount are then 0)."""
        self._steps.append({
            "lidar": observation["lidar"], "prev_reward": observation["prev_reward"],
            "avatar": observation["avatar"], "avatar_visible": observation["avatar_visible"],
            "next_goal": observation.get("next_goal", _NO_NEXT_GOAL),
            "next_goal_known": observation.get("next_goal_known", 0.0),
            "next_goal_colour": observation.get("next_goal_colour", -1),
            "recent_goal_colours": observation.get("recent_goal_colours", _NO_RECENT_GOALS),
            "is_first": is_first, "action": action, "behaviour_log_prob": behaviour_log_prob,
            "reward": reward, "discount": discount, "acted": acted})
        self._states.append(state)
        if len(self._steps) == self._length:
            sequence = {name: np.stack([np.asarray(s[name], dtype=FIELDS[name][1])
                                        for s in self._steps]) for name in FIELDS}
            self._replay.insert(sequence, self._states[0])
            del self._steps[:self._period]
            del self._states[:self._period]


def make_replay(config, seed: int = 0) -> SequenceReplay:
    """The replay a configuration trains from: sequences of burn_in + unroll_length steps."""
    return SequenceReplay(config.replay_capacity, config.sequence_length, config.core_size,
                          seed=seed)


def make_adder(replay, config) -> SequenceAdder:
    """An adder for `replay` (any object with `length` and `insert`): a new sequence every
    unroll_length steps, so that consecutive ones overlap by the burn-in."""
    return SequenceAdder(replay, period=config.unroll_length)


class RateLimiter:
    """Reverb's SampleToInsertRatio for one run: sampled sequences stay within
    `buffer` of samples_per_insert x inserted ones, once replay holds min_size. The counts
    are this process's (a resumed run refills its replay), and samples_per_insert 0 lets
    both sides run free."""

    def __init__(self, samples_per_insert: float, min_size: int, buffer: float):
        self.samples_per_insert, self.min_size, self.buffer = samples_per_insert, min_size, buffer
        self.sampled = 0

    def can_sample(self, size: int, inserted: int, batch_size: int) -> bool:
        if size < self.min_size:
            return False
        return (self.samples_per_insert <= 0
                or self.sampled + batch_size <= self.samples_per_insert * inserted + self.buffer)

    def can_insert(self, size: int, inserted: int) -> bool:
        if self.samples_per_insert <= 0 or size < self.min_size:
            return True
        return self.samples_per_insert * (inserted + 1) - self.sampled <= self.buffer

    @classmethod
    def for_config(cls, config) -> "RateLimiter":
        return cls(config.samples_per_insert, config.min_replay_size, config.rate_limit_buffer)
