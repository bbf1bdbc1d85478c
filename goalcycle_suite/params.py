"""`TaskParams`: every world, game, episode and co-player parameter of a task.

Names follow the paper's tables ("Task space in detail", the ADR parameter table).
Tasks, the ADR curriculum and the evaluation all build worlds from this one record.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

COPLAYERS = ("bot", "none", "replay")
DROPOUT_SCHEMES = ("no", "full", "half", "probabilistic")
# Goal relocation after the expert drops out (path or order?): "none"; "new_positions":
# every goal (its colour, its place in the order) moves to a fresh position;
# "permuted_colours": the same positions, the goals (colours) permuted among them.
RELOCATIONS = ("none", "new_positions", "permuted_colours")
# What each bot co-player demonstrates (TaskParams.coplayer_roles): "expert" a rewarding
# order (the default), "wrong" an incorrect full cycle, "noisy" a rewarding order with
# random actions at rate distractor_noise, "random" random actions only.
COPLAYER_ROLES = ("expert", "wrong", "noisy", "random")

# Closed ranges of the numeric fields: (low, high). The paper's appendix bounds (public:
# the ADR curriculum reads them).
RANGES: dict[str, tuple[float, float]] = {
    "world_size": (16.0, 37.0),
    "horizontal_obstacle_density": (0.0, 0.007),
    "vertical_obstacle_density": (0.0, 0.05),
    "terrain_amplitude": (0.0, 5.0),
    "terrain_frequency": (0.0, 0.12),
    "num_goals": (2, 8),
    "bot_speed": (0.0, 14.0),
    "bot_noise": (0.0, 1.0),
    "dropout_probability": (0.0, 1.0),
    "episode_length": (1, 1_000_000),
}


@dataclasses.dataclass(frozen=True)
class TaskParams:
    """One GoalCycle3D task: world, game, episode and co-players.

    Attributes:
      world_size: side w of the square playable terrain, metres, in [16, 37].
      horizontal_obstacle_density: expected logs per square metre, in [0, 0.007].
      vertical_obstacle_density: expected pillars per square metre, in [0, 0.05].
      terrain_amplitude: height range of the bumpy terrain, metres, in [0, 5].
      terrain_frequency: frequency of the lowest noise octave, per metre, in [0, 0.12].
        Either of amplitude or frequency at 0 gives a flat world (a plane).
      num_goals: number of goal spheres n, in [2, 8] (the registered tasks use 4-6).
      uniform_topology: rejection-sample layouts so that every crossing count possible
        for n goals is equally likely (the paper's training default).
      episode_length: control steps per episode (the paper: 1800).
      coplayer: "bot" (the expert bot), "none", or "replay" (a recorded player replayed
        kinematically without collisions, the paper's human-proxy co-player).
      num_coplayers: how many co-player avatars (ignored when coplayer is "none").
      bot_speed: the expert bot's speed on the paper's scale; 14 is the avatar's full
        speed, and a value s drives at s/14 of it (the paper's ADR range is 7 to 14).
      bot_noise: probability per step that the bot takes a random action.
      dropout: "no", "full", "half" or "probabilistic" expert dropout.
      dropout_probability: per-step flip probability of the "probabilistic" scheme.
      dropout_step: the last step co-players can be visible: the "half" scheme's
        switch (None: floor(N / 2), N the episode length) and, for "probabilistic", the
        end of the flipping (None: no end); "no" and "full" ignore it. The recall,
        generalisation and neural-probe analyses set it.
      replay_path: the MCAP recording a "replay" co-player plays back (the world is
        rebuilt from it); replay_player: which recorded player it replays.
      coplayer_roles: None (every bot co-player an expert, the default) or one role per
        co-player (COPLAYER_ROLES): "expert" shows a rewarding order (noise bot_noise),
        "wrong" an incorrect full cycle (needs >= 4 goals), "noisy" a rewarding order with
        a random action at rate distractor_noise, "random" random actions: distractor
        experts beside the expert, for selective social learning (eval selectivity).
      distractor_noise: the "noisy" role's random-action rate, in [0, 1].
      relocation: "none" (default), "new_positions" or "permuted_colours": after
        `relocation_step` the goals move, keeping their colours and their places in the
        rewarding order (so the order of colours still pays, a remembered path does
        not): to fresh positions clear of the old goals, of the obstacles and of the
        players, or to a permutation of their own positions that is no symmetry of the
        cycle (with 3 goals every permutation is one). Off by default.
      relocation_step: the goals are where they were in states 0..relocation_step and
        move during the next step (None: the "half" scheme's switch, dropout_step or
        floor(N / 2), so that they move as the expert drops out).
    """

    world_size: float = 32.0
    horizontal_obstacle_density: float = 0.0
    vertical_obstacle_density: float = 0.0
    terrain_amplitude: float = 0.0
    terrain_frequency: float = 0.0
    num_goals: int = 5
    uniform_topology: bool = True
    episode_length: int = 1800
    coplayer: str = "bot"
    num_coplayers: int = 1
    bot_speed: float = 11.0
    bot_noise: float = 0.0
    dropout: str = "no"
    dropout_probability: float = 20.0 / 1800.0
    dropout_step: int | None = None
    replay_path: str | None = None
    replay_player: int = 0
    relocation: str = "none"
    relocation_step: int | None = None
    coplayer_roles: tuple[str, ...] | None = None
    distractor_noise: float = 0.5

    def __post_init__(self) -> None:
        for name, (low, high) in RANGES.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(
                    f"TaskParams.{name}={value!r} must be a number in [{low}, {high}]")
            if not math.isfinite(value) or not low <= value <= high:
                raise ValueError(
                    f"TaskParams.{name}={value!r} is outside the valid range [{low}, {high}]")
        for name in ("num_goals", "episode_length", "num_coplayers"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value:
                raise ValueError(f"TaskParams.{name}={value!r} must be an integer")
            object.__setattr__(self, name, int(value))
        if not 1 <= self.num_coplayers <= 4:
            raise ValueError(
                f"TaskParams.num_coplayers={self.num_coplayers!r} is outside the valid range [1, 4]")
        if self.coplayer not in COPLAYERS:
            raise ValueError(
                f"TaskParams.coplayer={self.coplayer!r} is not one of {COPLAYERS}")
        if self.dropout not in DROPOUT_SCHEMES:
            raise ValueError(
                f"TaskParams.dropout={self.dropout!r} is not one of {DROPOUT_SCHEMES}")
        if self.coplayer == "replay" and not self.replay_path:
            raise ValueError("TaskParams.replay_path must name a recording when coplayer='replay'")
        if isinstance(self.replay_player, bool) or not isinstance(self.replay_player, int) \
                or self.replay_player < 0:
            raise ValueError(f"TaskParams.replay_player={self.replay_player!r} must be an integer >= 0")
        if self.dropout_step is not None and (
                isinstance(self.dropout_step, bool) or not isinstance(self.dropout_step, int)
                or not 0 <= self.dropout_step <= self.episode_length):
            raise ValueError(f"TaskParams.dropout_step={self.dropout_step!r} must be None or an "
                             f"integer in [0, episode_length={self.episode_length}]")
        if self.coplayer_roles is not None:
            roles = self.coplayer_roles
            if isinstance(roles, str) or not isinstance(roles, (tuple, list)):
                raise ValueError(f"TaskParams.coplayer_roles={roles!r} must be None or a "
                                 f"sequence of roles from {COPLAYER_ROLES}")
            roles = tuple(roles)
            object.__setattr__(self, "coplayer_roles", roles)
            bad = [r for r in roles if r not in COPLAYER_ROLES]
            if bad:
                raise ValueError(f"TaskParams.coplayer_roles={roles!r}: {bad} not among "
                                 f"{COPLAYER_ROLES}")
            if len(roles) != self.num_coplayers:
                raise ValueError(f"TaskParams.coplayer_roles={roles!r} names {len(roles)} "
                                 f"roles; num_coplayers={self.num_coplayers} needs one each")
            if "wrong" in roles and self.num_goals < 4:
                raise ValueError(f"TaskParams.coplayer_roles={roles!r}: a 'wrong' co-player "
                                 f"needs num_goals >= 4 (num_goals={self.num_goals} has no "
                                 "incorrect full cycle)")
        if isinstance(self.distractor_noise, bool) or not isinstance(
                self.distractor_noise, (int, float)) or not 0.0 <= self.distractor_noise <= 1.0:
            raise ValueError(f"TaskParams.distractor_noise={self.distractor_noise!r} must be a "
                             "number in [0, 1]")
        if self.relocation not in RELOCATIONS:
            raise ValueError(
                f"TaskParams.relocation={self.relocation!r} is not one of {RELOCATIONS}")
        if self.relocation_step is not None and (
                isinstance(self.relocation_step, bool) or not isinstance(self.relocation_step, int)
                or not 0 <= self.relocation_step < self.episode_length):
            raise ValueError(f"TaskParams.relocation_step={self.relocation_step!r} must be None "
                             f"or an integer in [0, episode_length - 1 = "
                             f"{self.episode_length - 1}]")
        if not isinstance(self.uniform_topology, bool):
            raise ValueError(
                f"TaskParams.uniform_topology={self.uniform_topology!r} must be True or False")

    @property
    def flat(self) -> bool:
        """A world without bumps is built on a plane, which is cheaper than a heightfield."""
        return self.terrain_amplitude == 0.0 or self.terrain_frequency == 0.0

    @property
    def goal_radius(self) -> float:
        """The paper fixes the goal diameter at w/8 + 2 metres."""
        return (self.world_size / 8.0 + 2.0) / 2.0

    @property
    def relocation_at(self) -> int | None:
        """The step during which the goals move (None: they never do)."""
        if self.relocation == "none":
            return None
        last = self.relocation_step if self.relocation_step is not None else self.half_switch_step
        return min(last + 1, self.episode_length)

    @property
    def half_switch_step(self) -> int:
        """The last step of the "half" dropout's visible part: dropout_step, else floor(N/2)."""
        return self.dropout_step if self.dropout_step is not None else self.episode_length // 2

    @property
    def has_coplayers(self) -> bool:
        return self.coplayer != "none"

    def replace(self, **changes: Any) -> "TaskParams":
        return dataclasses.replace(self, **changes)

    # The fields that make the world and the game: a replay must match them.
    WORLD_AND_GAME_FIELDS = ("world_size", "horizontal_obstacle_density",
                             "vertical_obstacle_density", "terrain_amplitude",
                             "terrain_frequency", "num_goals", "uniform_topology")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_kwargs(cls, base: "TaskParams", kwargs: Mapping[str, Any]) -> "TaskParams":
        """Overrides `base` with `kwargs`, naming any key that is not a field."""
        unknown = sorted(set(kwargs) - set(cls.field_names()))
        if unknown:
            raise ValueError(
                f"unknown task_kwargs {unknown}; valid keys are 'random' and {list(cls.field_names())}")
        return dataclasses.replace(base, **kwargs)
