"""The ADR task distribution: boundary sampling and threshold updates (pure logic).

Automatic Domain Randomisation (paper, "Automatic Domain Randomisation (ADR)" and its
appendix) draws each task parameter uniformly from a range [low, high]. With probability
p_b one parameter, chosen uniformly, is instead fixed at one of its boundaries; the
training cultural transmission (CT) metric of such a task goes to that boundary's queue.
At an update the mean of each non-empty queue is compared with th_L and th_H: above th_H
the boundary moves out by the parameter's step (expansion), below th_L it moves in
(contraction), otherwise it stays. A parameter whose initial value equals its minimum
(or its maximum) is one-sided: that side is fixed and only the other boundary moves.

`PAPER_PARAMETERS` holds the paper's seven parameters (table "Task parameters
controlled by ADR") in `TaskParams` units. Where the ADR table disagrees with the
appendix's task-space definitions, the appendix wins, because `TaskParams` (and the
in-distribution table of the evaluated agent) use the appendix units:

  parameter                     paper table (min/init/max/step)   ours
  world_size                    20 / 20 / 32 / 1                  same
  horizontal_obstacle_density   0.0001 / 0.0001 / 0.01 / 0.0001   max 0.007 per m^2
  vertical_obstacle_density     0 / 0 / 0.2 / 0.0005              max 0.05 per m^2
  terrain_amplitude             "max value" 10 / 10 / 15 / 0.1    0 / 0 / 5 m (value - 10 m)
  terrain_frequency             0.01 / 0.01 / 0.1 / 0.002         same
  bot_speed                     7 / 11 / 14 / 0.1                 same (two-sided)
  dropout_probability           2/1800 / 20/1800 / 40/1800 / 2/1800  same (two-sided)

The obstacle densities' appendix caps (0.007 and 0.05 per m^2) lie above the evaluated
agent's in-distribution ranges ([0.0001, 0.0024] and [0, 0.0255]), so both tables agree
on the unit and the ADR table's maxima (0.01, 0.2) are read as loose bounds. The
"bumpy terrain max value" is the terrain's top height over a 10 m base, so the
amplitude is value - 10 m: the in-distribution range [0, 3.4] m and the 5 m cap of the
appendix match that reading.

The ADR ablations use `uniform_values` (MEDAL--DR) and `endpoint_values` (MEDAL---);
`task_kwargs` turns any of these samples into `TaskParams` keyword arguments.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from goalcycle_suite.params import RANGES, TaskParams

SIDES = ("low", "high")
Boundary = tuple[str, str]

# Only float fields: ADR samples continuous values, which an integer field would reject.
_FLOAT_FIELDS = tuple(f.name for f in dataclasses.fields(TaskParams)
                      if f.name in RANGES and f.type in ("float", float))

# Relative to the step: how close a computed boundary must be to a limit to snap onto it.
_SNAP_TOLERANCE = 1e-9


def _check_number(owner: str, field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{owner}: {field}={value!r} must be a real number")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{owner}: {field}={value!r} must be finite")
    return value


@dataclasses.dataclass(frozen=True)
class ADRParameter:
    """One task parameter under ADR, in `TaskParams` units.

    Attributes:
      name: the `TaskParams` float field it sets.
      minimum, maximum: the limits the boundaries never cross (inside TaskParams' range).
      initial: where both boundaries start; contraction never passes it.
      step: how far one expansion or contraction moves a boundary (the paper's Delta_i).
      paper_name: the row of the paper's ADR table.
      mapping: how the paper's numbers become ours.
      harder_end: "high" or "low", the end at which the task is hardest (the MEDAL---
        ablation trains there); it must be a side that ADR moves.
    """

    name: str
    minimum: float
    initial: float
    maximum: float
    step: float
    paper_name: str = ""
    mapping: str = ""
    harder_end: str = "high"

    def __post_init__(self) -> None:
        if self.name not in _FLOAT_FIELDS:
            raise ValueError(f"ADRParameter {self.name!r}: not a TaskParams float field; "
                             f"allowed names are {list(_FLOAT_FIELDS)}")
        owner = f"ADRParameter {self.name!r}"
        for field in ("minimum", "initial", "maximum", "step"):
            object.__setattr__(self, field, _check_number(owner, field, getattr(self, field)))
        valid_low, valid_high = RANGES[self.name]
        for field in ("minimum", "maximum"):
            value = getattr(self, field)
            if not valid_low <= value <= valid_high:
                raise ValueError(f"{owner}: {field}={value!r} is outside TaskParams' valid "
                                 f"range [{valid_low}, {valid_high}]")
        if not self.minimum < self.maximum:
            raise ValueError(f"{owner}: minimum={self.minimum!r} must be below "
                             f"maximum={self.maximum!r} (a fixed value needs no ADR)")
        if not self.minimum <= self.initial <= self.maximum:
            raise ValueError(f"{owner}: initial={self.initial!r} must lie in "
                             f"[minimum, maximum] = [{self.minimum}, {self.maximum}]")
        if not self.step > 0:
            raise ValueError(f"{owner}: step={self.step!r} must be > 0")
        if not isinstance(self.paper_name, str) or not isinstance(self.mapping, str):
            raise TypeError(f"{owner}: paper_name and mapping must be strings")
        if self.harder_end not in self.variable_sides:
            raise ValueError(f"{owner}: harder_end={self.harder_end!r} must be one of the "
                             f"sides ADR moves, {list(self.variable_sides)}")

    @property
    def variable_sides(self) -> tuple[str, ...]:
        """The boundaries ADR moves: a side that starts at its limit stays there."""
        return tuple(side for side, limit in zip(SIDES, (self.minimum, self.maximum))
                     if limit != self.initial)

    @property
    def one_sided(self) -> bool:
        return len(self.variable_sides) == 1

    def max_steps(self, side: str) -> int:
        """Steps from the initial value to the limit on `side` (the last one may be short)."""
        distance = self.maximum - self.initial if side == "high" else self.initial - self.minimum
        return max(0, math.ceil(distance / self.step - _SNAP_TOLERANCE))

    def boundary_at(self, side: str, steps: int) -> float:
        """The boundary `steps` steps out from the initial value on `side`.

        Computed from the integer count rather than by repeated addition, and snapped
        onto the limit when within a hair of it, so no float drift builds up.
        """
        if side == "high":
            value = self.initial + steps * self.step
            return self.maximum if value >= self.maximum - _SNAP_TOLERANCE * self.step else value
        value = self.initial - steps * self.step
        return self.minimum if value <= self.minimum + _SNAP_TOLERANCE * self.step else value

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


PAPER_PARAMETERS: tuple[ADRParameter, ...] = (
    ADRParameter(
        "world_size", 20.0, 20.0, 32.0, 1.0, paper_name="World size",
        mapping="metres, as in the ADR table"),
    ADRParameter(
        "horizontal_obstacle_density", 0.0001, 0.0001, 0.007, 0.0001,
        paper_name="Horizontal obstacle density",
        mapping="logs per m^2; table max 0.01 capped at the appendix's 0.007 per m^2 "
                "(in-distribution [0.0001, 0.0024] uses the same unit)"),
    ADRParameter(
        "vertical_obstacle_density", 0.0, 0.0, 0.05, 0.0005,
        paper_name="Vertical obstacle density",
        mapping="pillars per m^2; table max 0.2 capped at the appendix's 0.05 per m^2 "
                "(in-distribution [0, 0.0255] uses the same unit)"),
    ADRParameter(
        "terrain_amplitude", 0.0, 0.0, 5.0, 0.1, paper_name="Bumpy terrain max value",
        mapping="metres; table 10/10/15 read as amplitude = value - 10 m "
                "(in-distribution [0, 3.4] m, appendix cap 5 m)"),
    ADRParameter(
        "terrain_frequency", 0.01, 0.01, 0.1, 0.002, paper_name="Bumpy terrain frequency",
        mapping="per metre, lowest noise octave, as in the ADR table"),
    ADRParameter(
        "bot_speed", 7.0, 11.0, 14.0, 0.1, paper_name="Bot speed",
        mapping="the paper's scale (14 = full avatar speed), as in the ADR table; "
                "two-sided, hardest at 7 (the slowest expert demonstrates least per episode)",
        harder_end="low"),
    ADRParameter(
        "dropout_probability", 2 / 1800, 20 / 1800, 40 / 1800, 2 / 1800,
        paper_name="Probabilistic dropout transition probability",
        mapping="per-step flip probability, as in the ADR table; two-sided, "
                "hardest at 40/1800"),
)


class ADRDistribution:
    """The ADR distribution P_phi over task parameters, and its threshold updates.

    Every range starts at [initial, initial], so training begins with a single simple
    task. Boundaries are `(name, "low")` or `(name, "high")`; only the sides a parameter
    moves (`ADRParameter.variable_sides`) are boundaries that take CT values.

    Args:
      parameters: the ADR parameters, distinct names.
      thresholds: (th_L, th_H); a queue mean above th_H expands, below th_L contracts.
      boundary_probability: p_b, the chance that a sample fixes one boundary.
    """

    def __init__(self, parameters: Sequence[ADRParameter] = PAPER_PARAMETERS,
                 thresholds: tuple[float, float] = (0.75, 0.85),
                 boundary_probability: float = 0.5) -> None:
        parameters = tuple(parameters)
        if not parameters:
            raise ValueError("ADRDistribution needs at least one ADRParameter")
        for parameter in parameters:
            if not isinstance(parameter, ADRParameter):
                raise TypeError(f"ADRDistribution: {parameter!r} is not an ADRParameter")
        names = [p.name for p in parameters]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"ADRDistribution: parameters {duplicates} appear more than once")
        if len(thresholds) != 2:
            raise ValueError(f"ADRDistribution: thresholds={thresholds!r} must be (th_L, th_H)")
        low_threshold = _check_number("ADRDistribution", "th_L", thresholds[0])
        high_threshold = _check_number("ADRDistribution", "th_H", thresholds[1])
        if not low_threshold <= high_threshold:
            raise ValueError(f"ADRDistribution: th_L={low_threshold} must not exceed "
                             f"th_H={high_threshold}")
        boundary_probability = _check_number(
            "ADRDistribution", "boundary_probability", boundary_probability)
        if not 0.0 <= boundary_probability <= 1.0:
            raise ValueError(f"ADRDistribution: boundary_probability={boundary_probability} "
                             "must lie in [0, 1]")

        self._parameters = parameters
        self._by_name = {p.name: p for p in parameters}
        self._thresholds = (low_threshold, high_threshold)
        self._boundary_probability = boundary_probability
        self._boundaries: tuple[Boundary, ...] = tuple(
            (p.name, side) for p in parameters for side in p.variable_sides)
        # The state: each boundary's distance from the initial value in whole steps.
        self._steps_out = {b: 0 for b in self._boundaries}
        self._queues: dict[Boundary, list[float]] = {b: [] for b in self._boundaries}
        self._evaluations = {b: 0 for b in self._boundaries}
        self._expansions = {b: 0 for b in self._boundaries}
        self._contractions = {b: 0 for b in self._boundaries}
        self._last_mean_ct: dict[Boundary, float | None] = {b: None for b in self._boundaries}
        self._num_updates = 0

    # ----------------------------------------------------------------- read access

    @property
    def parameters(self) -> tuple[ADRParameter, ...]:
        return self._parameters

    @property
    def thresholds(self) -> tuple[float, float]:
        return self._thresholds

    @property
    def boundary_probability(self) -> float:
        return self._boundary_probability

    @property
    def boundaries(self) -> tuple[Boundary, ...]:
        """Every boundary ADR moves, in parameter order, low before high."""
        return self._boundaries

    @property
    def num_updates(self) -> int:
        return self._num_updates

    @property
    def evaluations(self) -> dict[Boundary, int]:
        """Per boundary: how many updates found its queue non-empty."""
        return dict(self._evaluations)

    @property
    def expansions(self) -> dict[Boundary, int]:
        """Per boundary: how many updates moved it outwards (a clamped move does not count)."""
        return dict(self._expansions)

    @property
    def contractions(self) -> dict[Boundary, int]:
        """Per boundary: how many updates moved it inwards (a clamped move does not count)."""
        return dict(self._contractions)

    @property
    def last_mean_ct(self) -> dict[Boundary, float | None]:
        """Per boundary: the queue mean of its latest evaluation (None before the first)."""
        return dict(self._last_mean_ct)

    @property
    def queues(self) -> dict[Boundary, list[float]]:
        return {b: list(q) for b, q in self._queues.items()}

    def boundary_value(self, boundary: Boundary) -> float:
        name, side = self._check_boundary(boundary)
        parameter = self._by_name[name]
        if side not in parameter.variable_sides:
            return parameter.initial
        return parameter.boundary_at(side, self._steps_out[(name, side)])

    @property
    def ranges(self) -> dict[str, tuple[float, float]]:
        """name -> (low, high); always low <= initial <= high."""
        return {p.name: (self.boundary_value((p.name, "low")),
                         self.boundary_value((p.name, "high"))) for p in self._parameters}

    def normalised_ranges(self) -> dict[str, float]:
        """(high - low) / (maximum - minimum) per parameter: the paper's analysis criterion
        (the evaluated agent was chosen with a mean >= 0.55 and a minimum >= 0.10)."""
        return {p.name: (high - low) / (p.maximum - p.minimum)
                for p, (low, high) in zip(self._parameters, self.ranges.values())}

    # ------------------------------------------------------------------- sampling

    def sample(self, rng: np.random.Generator) -> tuple[dict[str, float], Boundary | None]:
        """Draws one task's parameter values from P_phi, with boundary sampling.

        With probability p_b one parameter, chosen uniformly among all parameters, is
        fixed at a boundary: low or high with equal chance when two-sided, the moving
        side when one-sided. Every other value is uniform in its range.

        Returns:
          (values, boundary): values maps each parameter name to a float; boundary is
          the (name, side) that was fixed, or None when none was.
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"sample: rng must be a numpy.random.Generator, got {type(rng)}")
        boundary = None
        if rng.random() < self._boundary_probability:
            parameter = self._parameters[int(rng.integers(len(self._parameters)))]
            sides = parameter.variable_sides
            side = sides[int(rng.integers(len(sides)))] if len(sides) > 1 else sides[0]
            boundary = (parameter.name, side)
        values = {}
        for name, (low, high) in self.ranges.items():
            if boundary is not None and name == boundary[0]:
                values[name] = low if boundary[1] == "low" else high
            else:
                values[name] = _uniform(rng, low, high)
        return values, boundary

    # -------------------------------------------------------------------- updates

    def record(self, boundary: Boundary, ct: float) -> None:
        """Appends a training CT value measured at a boundary-sampled task to its queue."""
        name, side = self._check_boundary(boundary)
        if side not in self._by_name[name].variable_sides:
            raise ValueError(f"record: boundary ({name!r}, {side!r}) is fixed at "
                             f"{self.boundary_value((name, side))}; ADR moves only "
                             f"{[(name, s) for s in self._by_name[name].variable_sides]}")
        ct = _check_number(f"record({name!r}, {side!r})", "ct", ct)
        self._queues[(name, side)].append(ct)

    def update(self) -> dict[Boundary, tuple[float, float]]:
        """Moves every boundary whose queue holds CT values, then empties those queues.

        Mean > th_H: the boundary moves one step out (high up, low down); mean < th_L:
        one step in; otherwise it stays. Boundaries stay within [minimum, maximum] and
        never cross the initial value.

        Returns:
          (old, new) value for each boundary that was evaluated, moved or not.
        """
        low_threshold, high_threshold = self._thresholds
        changes = {}
        for boundary in self._boundaries:
            queue = self._queues[boundary]
            if not queue:
                continue
            mean_ct = float(np.mean(queue))
            queue.clear()
            parameter = self._by_name[boundary[0]]
            old_steps = self._steps_out[boundary]
            old_value = self.boundary_value(boundary)
            if mean_ct > high_threshold:
                new_steps = min(old_steps + 1, parameter.max_steps(boundary[1]))
            elif mean_ct < low_threshold:
                new_steps = max(old_steps - 1, 0)
            else:
                new_steps = old_steps
            self._steps_out[boundary] = new_steps
            self._expansions[boundary] += new_steps > old_steps
            self._contractions[boundary] += new_steps < old_steps
            self._evaluations[boundary] += 1
            self._last_mean_ct[boundary] = mean_ct
            changes[boundary] = (old_value, self.boundary_value(boundary))
        self._num_updates += 1
        return changes

    # ---------------------------------------------------------------------- state

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume, as JSON-serialisable built-in types."""
        def per_boundary(table: Mapping[Boundary, Any]) -> dict[str, dict[str, Any]]:
            nested: dict[str, dict[str, Any]] = {}
            for (name, side), value in table.items():
                nested.setdefault(name, {})[side] = value
            return nested

        return {
            "parameters": [p.to_dict() for p in self._parameters],
            "thresholds": list(self._thresholds),
            "boundary_probability": self._boundary_probability,
            "ranges": {name: list(bounds) for name, bounds in self.ranges.items()},
            "steps_out": per_boundary(self._steps_out),
            "queues": per_boundary({b: list(q) for b, q in self._queues.items()}),
            "evaluations": per_boundary(self._evaluations),
            "expansions": per_boundary(self._expansions),
            "contractions": per_boundary(self._contractions),
            "last_mean_ct": per_boundary(self._last_mean_ct),
            "num_updates": self._num_updates,
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> "ADRDistribution":
        """Rebuilds a distribution from `state_dict()`, e.g. after a JSON round trip."""
        parameters = [ADRParameter(**p) for p in state["parameters"]]
        distribution = cls(parameters, tuple(state["thresholds"]),
                           state["boundary_probability"])

        def read(key: str) -> dict[Boundary, Any]:
            nested = state[key]
            found = {(name, side) for name, sides in nested.items() for side in sides}
            if found != set(distribution._boundaries):
                raise ValueError(f"from_state_dict: {key!r} has boundaries {sorted(found)}, "
                                 f"expected {sorted(distribution._boundaries)}")
            return {b: nested[b[0]][b[1]] for b in distribution._boundaries}

        for boundary, steps in read("steps_out").items():
            limit = distribution._by_name[boundary[0]].max_steps(boundary[1])
            if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= limit:
                raise ValueError(f"from_state_dict: steps_out of {boundary} = {steps!r} "
                                 f"must be an integer in [0, {limit}]")
            distribution._steps_out[boundary] = steps
        if set(state["ranges"]) != set(distribution._by_name):
            raise ValueError(f"from_state_dict: 'ranges' names {sorted(state['ranges'])}, "
                             f"expected {sorted(distribution._by_name)}")
        for name, bounds in state["ranges"].items():
            restored = distribution.ranges[name]
            if len(bounds) != 2 or not all(
                    math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-15)
                    for a, b in zip(restored, bounds)):
                raise ValueError(f"from_state_dict: range of {name!r} = {bounds} does not "
                                 f"match its steps_out, which give {restored}")
        for boundary, queue in read("queues").items():
            distribution._queues[boundary] = [
                _check_number(f"from_state_dict queue {boundary}", "ct", ct) for ct in queue]
        for key, table in (("evaluations", distribution._evaluations),
                           ("expansions", distribution._expansions),
                           ("contractions", distribution._contractions)):
            for boundary, count in read(key).items():
                table[boundary] = int(count)
        for boundary, mean_ct in read("last_mean_ct").items():
            distribution._last_mean_ct[boundary] = None if mean_ct is None else float(mean_ct)
        distribution._num_updates = int(state["num_updates"])
        return distribution

    # -------------------------------------------------------------------- helpers

    def _check_boundary(self, boundary: Any) -> Boundary:
        if not isinstance(boundary, (tuple, list)) or len(boundary) != 2:
            raise ValueError(f"boundary {boundary!r} must be a (name, side) pair")
        name, side = boundary
        if name not in self._by_name:
            raise ValueError(f"boundary {tuple(boundary)!r}: unknown parameter {name!r}; "
                             f"the parameters are {list(self._by_name)}")
        if side not in SIDES:
            raise ValueError(f"boundary {tuple(boundary)!r}: side {side!r} must be one of "
                             f"{SIDES}")
        return name, side


def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    # Clipped: low + (high - low) * u can round one ulp past high, outside TaskParams' range.
    return min(max(float(rng.uniform(low, high)), low), high)


def uniform_values(parameters: Iterable[ADRParameter],
                   rng: np.random.Generator) -> dict[str, float]:
    """MEDAL--DR's task: each parameter uniform over its whole [minimum, maximum].

    Domain randomisation over the ranges ADR may reach, with no curriculum and no
    adaptation (the paper's ablation "samples uniformly the same values as MEDAL-ADR").
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"uniform_values: rng must be a numpy.random.Generator, got {type(rng)}")
    return {p.name: _uniform(rng, p.minimum, p.maximum) for p in parameters}


def endpoint_values(parameters: Iterable[ADRParameter]) -> dict[str, float]:
    """MEDAL---'s task: no randomisation, every parameter at the end point of its ADR range.

    One-sided parameters sit at the limit of their moving side (the maximum for all of
    the paper's). Two-sided ones sit at their `harder_end`: bot_speed at its minimum 7,
    since the slowest expert demonstrates least per episode, and dropout_probability at
    its maximum 40/1800.
    """
    return {p.name: p.maximum if p.harder_end == "high" else p.minimum for p in parameters}


def task_kwargs(values: Mapping[str, float]) -> dict[str, float]:
    """Sampled values -> `TaskParams` keyword arguments, e.g. for `suite.load`.

    Pass the result through `TaskParams(**kwargs)` or `task_kwargs=` of `suite.load`;
    the dropout scheme and other settings are the caller's to add.
    """
    kwargs = {}
    for name, value in values.items():
        if name not in _FLOAT_FIELDS:
            raise ValueError(f"task_kwargs: {name!r} is not a TaskParams float field; "
                             f"allowed names are {list(_FLOAT_FIELDS)}")
        kwargs[name] = _check_number(f"task_kwargs[{name!r}]", "value", value)
    return kwargs
