"""The orchestrator: which task parameters the actors train on, and the training CT.

The paper's Orchestrator resamples every simulation's task parameters every 30 to 50
episodes; each time, the three special episodes (expert present all episode, never, and
for the first half) with the current policy give a training CT for that parameter set,
and a set whose parameters were boundary-sampled pushes its CT to that boundary's queue.
Every `adr_update_every` parameter sets the ADR distribution compares each queue's mean
with its thresholds and moves the boundaries (goalcycle_suite.curriculum holds that rule).

Modes (config.adr_mode, from the ablation):
  None     the task's own parameters every time (MEDAL and its ablations; training CT
           is still measured at every set, for the paper's training-CT curves);
  "adr"    MEDAL-ADR: sampled from the ADR distribution, which adapts;
  "dr"     MEDAL--DR: uniform over the ranges ADR can reach, no adaptation;
  "fixed"  MEDAL---: the ranges' end points, no randomisation.

The orchestrator is plain Python over JSON-able state: the embedded run calls it from its
actor thread, the Ray run wraps it in an actor, and checkpoints carry its state_dict().
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import numpy as np

from agent_mpo.config import MPOConfig
from goalcycle_suite import curriculum
# Training worlds are drawn from [0, WORLD_SEED_LIMIT): below the held-out evaluation
# seeds and the probe range (every range: goalcycle_suite.seeds).
from goalcycle_suite.seeds import TRAINING_SEED_LIMIT as WORLD_SEED_LIMIT


@dataclasses.dataclass(frozen=True)
class Assignment:
    """One parameter set: the task to train on for `episodes` episodes, then measure CT."""

    index: int                         # parameter sets handed out before this one
    world_seed: int                    # task_kwargs["random"] for suite.load
    task_kwargs: dict[str, Any]        # TaskParams fields (without "random")
    boundary: tuple[str, str] | None   # (parameter, "low"|"high") when boundary-sampled
    episodes: int
    # PRIVILEGED training shaping's reward per metre for this set's episodes (0: none;
    # agent_mpo.shaping); never in its training-CT episodes.
    shaping_scale: float = 0.0

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["boundary"] = None if self.boundary is None else list(self.boundary)
        return out


class Orchestrator:
    """Hands out parameter sets and turns their training CT into ADR updates."""

    def __init__(self, config: MPOConfig, seed: int = 0):
        self.config = config
        self.mode = config.adr_mode
        self._seed = int(seed)
        self.parameters = curriculum.PAPER_PARAMETERS
        self.distribution = curriculum.ADRDistribution(
            self.parameters, thresholds=config.adr_thresholds,
            boundary_probability=config.adr_boundary_probability)
        self.issued = 0            # parameter sets handed out
        self.reported = 0          # parameter sets whose CT came back
        self.last_ct: float | None = None
        self.recent_ct: list[float] = []   # the last few training CTs (for the log)

    # ---- handing out tasks --------------------------------------------------------------

    def _rng(self, index: int) -> np.random.Generator:
        # One stream per parameter set: the sequence of tasks is fixed by (seed, index)
        # whatever the order in which workers ask.
        return np.random.default_rng([self._seed, index, 0xAD2])

    def next_assignment(self, env_steps: int = 0) -> Assignment:
        """The next parameter set; `env_steps` (the run's environment steps so far) sets
        its shaping (config.shaping_scale_at)."""
        index = self.issued
        self.issued += 1
        rng = self._rng(index)
        world_seed = int(rng.integers(WORLD_SEED_LIMIT))
        boundary = None
        if self.mode == "adr":
            values, boundary = self.distribution.sample(rng)
        elif self.mode == "dr":
            values = curriculum.uniform_values(self.parameters, rng)
        elif self.mode == "fixed":
            values = curriculum.endpoint_values(self.parameters)
        else:
            values = {}
        kwargs = {**self.config.task_kwargs(), **curriculum.task_kwargs(values)}
        if self.config.solo_practice_share > 0:
            # Its own stream, so that sets without solo practice are drawn as before.
            solo = np.random.default_rng([self._seed, index, 0x5010])
            if solo.random() < self.config.solo_practice_share:
                kwargs["coplayer"] = "none"
                kwargs.pop("coplayer_roles", None)
                if self.config.solo_practice_goals:
                    kwargs["num_goals"] = self.config.solo_practice_goals
        if self.config.show_then_leave_share > 0 and kwargs.get("coplayer") != "none":
            # Its own stream too: the other sets keep the task's dropout as drawn before.
            leave = np.random.default_rng([self._seed, index, 0x5E1])
            if leave.random() < self.config.show_then_leave_share:
                kwargs["dropout"] = "half"
                kwargs["dropout_step"] = self.config.show_then_leave_step
        return Assignment(index, world_seed, kwargs, boundary, self.config.episodes_per_task,
                          shaping_scale=self.config.shaping_scale_at(env_steps))

    # ---- training CT --------------------------------------------------------------------

    def report(self, assignment: Assignment, ct: float | None) -> dict:
        """Records a parameter set's training CT (None: not measurable, e.g. the expert
        scored nothing); every adr_update_every reports, moves the ADR boundaries.
        Returns the boundaries that moved: {"name/low": [old, new], ...}."""
        self.reported += 1
        if ct is not None:
            if not math.isfinite(ct):
                raise ValueError(f"ct={ct!r} must be a finite number or None")
            self.last_ct = float(ct)
            self.recent_ct = (self.recent_ct + [float(ct)])[-20:]
            if self.mode == "adr" and assignment.boundary is not None:
                self.distribution.record(tuple(assignment.boundary), float(ct))
        moved = {}
        if self.mode == "adr" and self.reported % self.config.adr_update_every == 0:
            for (name, side), (old, new) in self.distribution.update().items():
                if old != new:  # update() also lists boundaries it evaluated and kept
                    moved[f"{name}/{side}"] = [float(old), float(new)]
        return moved

    # ---- logging and checkpoints --------------------------------------------------------

    def scalars(self) -> dict[str, float]:
        """What the log records: the ranges (ADR and DR modes) and the training CT."""
        out: dict[str, float] = {"task_sets": float(self.reported)}
        if self.recent_ct:
            out["training_ct"] = float(np.mean(self.recent_ct[-5:]))
        if self.mode == "adr":
            for name, (low, high) in self.distribution.ranges.items():
                out[f"adr/{name}/low"] = float(low)
                out[f"adr/{name}/high"] = float(high)
            normalised = self.distribution.normalised_ranges()
            out["adr/mean_normalised_range"] = float(np.mean(list(normalised.values())))
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "seed": self._seed, "issued": self.issued,
                "reported": self.reported, "last_ct": self.last_ct,
                "recent_ct": list(self.recent_ct),
                "distribution": self.distribution.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("mode") != self.mode:
            raise ValueError(f"the saved orchestrator ran mode {state.get('mode')!r}, "
                             f"this run's ablation {self.config.ablation!r} needs {self.mode!r}")
        self._seed = int(state["seed"])
        self.issued = int(state["issued"])
        self.reported = int(state["reported"])
        self.last_ct = state["last_ct"]
        self.recent_ct = [float(x) for x in state["recent_ct"]]
        self.distribution = curriculum.ADRDistribution.from_state_dict(state["distribution"])


def training_ct(make_actor: Callable, config: MPOConfig, assignment: Assignment) -> float | None:
    """The three special episodes (dropout no, full, half) in the assignment's task, with
    the bot as the expert whatever the ablation; None when the expert scored nothing."""
    from goalcycle_suite.metrics import measure_ct
    kwargs = {**assignment.task_kwargs, "coplayer": "bot"}
    kwargs.pop("dropout", None)
    try:
        result = measure_ct(make_actor, config.task, seeds=[assignment.world_seed],
                            task_kwargs=kwargs)
    except ValueError as error:
        if "E > 0" in str(error):  # an expert that scores nothing demonstrates nothing
            return None
        raise
    return result.ct
