"""One configuration record per preset, and the paper's ablations.

Presets:
  "paper": the appendix's hyperparameter table (LSTM 512, unroll 800, batch 32, 100
           policy samples, ...). It runs on CPU, slowly.
  "cpu":   sized by measurement so that training makes progress on a 2-core machine.
  "smoke": seconds, for tests.

Ablations (the paper's names; letters: Memory, Expert, Dropout, Attention Loss):
  MEDAL  everything;  ME-AL  no expert dropout;  MED--  no attention loss;
  -EDAL  an equally sized MLP instead of the LSTM;  M----  memory only (no expert).
With domain randomisation of the task (MEDAL's switches, on 5-goal games):
  MEDAL-ADR  automatic domain randomisation (goalcycle_suite.curriculum, agent_mpo.adr);
  MEDAL--DR  uniform over the ranges ADR can reach, no adaptation;
  MEDAL---   fixed at the ranges' end points, no randomisation.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

ABLATIONS = {
    #        memory  expert dropout attention
    "MEDAL": ("lstm", True, True, True),
    "ME-AL": ("lstm", True, False, True),
    "MED--": ("lstm", True, True, False),
    "-EDAL": ("mlp", True, True, True),
    "M----": ("lstm", False, False, False),
}
# The ADR ablations keep MEDAL's switches; the value is agent_mpo.adr's task-sampling mode.
ADR_ABLATIONS = {"MEDAL-ADR": "adr", "MEDAL--DR": "dr", "MEDAL---": "fixed"}
ALL_ABLATIONS = tuple(ABLATIONS) + tuple(ADR_ABLATIONS)
# What the next-goal head predicts (MPOConfig.next_goal_target).
NEXT_GOAL_TARGETS = ("position", "colour")


@dataclasses.dataclass(frozen=True)
class MPOConfig:
    preset: str = "paper"
    ablation: str = "MEDAL"

    # Networks (the paper's appendix: conv 24 2x2, linear 128, LayerNorm, tanh, 256, elu, 256).
    conv_channels: int = 24
    torso_sizes: tuple[int, int, int] = (128, 256, 256)
    core_size: int = 512
    head_size: int = 256
    attention_sizes: tuple[int, int] = (32, 64)
    min_stddev: float = 1e-4
    init_stddev: float = 0.5

    # MPO (the paper's table).
    num_samples: int = 100
    epsilon: float = 2e-2
    epsilon_mean: float = 2.4e-2
    epsilon_stddev: float = 7e-5
    temperature_init: float = 0.325
    alpha_init: float = 1.0
    discount: float = 0.99387   # per 30 Hz environment step
    retrace_lambda: float = 0.95
    # MO-MPO action penalisation (Acme's `action_penalization`), in pre-tanh space: a second
    # objective, cost -||u - clip(u, -bound, bound)||, with its own temperature and KL
    # bound `action_penalty_epsilon` (0: off, the paper's table). It keeps the Gaussian's
    # mean where tanh still tells samples apart (tanh(2) = 0.964; saturated: > 0.99).
    action_penalty_epsilon: float = 0.0
    action_penalty_bound: float = 2.0

    # Optimisation.
    critic_lr: float = 4.8e-4
    actor_lr: float = 2e-4
    dual_lr: float = 1e-2
    max_grad_norm: float = 40.0
    target_update_period: int = 100
    attention_weight: float = 10.0
    attention_scale: float = 16.0  # metres: targets are the AVATAR reading / this

    # Data.
    batch_size: int = 32
    unroll_length: int = 800
    replay_capacity: int = 256        # sequences
    min_replay_size: int = 32         # sequences before learning starts
    # Learner sequences per actor sequence (0: unlimited), Reverb's SampleToInsertRatio:
    # the learner waits when it is ahead and the embedded actor waits when it is more than
    # `rate_limit_buffer` sampled sequences ahead (agent_mpo.replay.RateLimiter).
    samples_per_insert: float = 4.0
    rate_limit_buffer: float = 64.0
    param_sync_period: int = 1        # learner steps between parameter copies to actors
    # The agent decides every `action_repeat` environment steps and holds its action in
    # between (the environment and the CT metric stay at 30 Hz); rewards within a decision
    # are summed with the per-step discount and the learner discounts by
    # discount ** action_repeat per decision. 1: the paper's 30 decisions per second.
    action_repeat: int = 1
    # R2D2's burn-in: replayed sequences hold `burn_in` more steps before the
    # `unroll_length` trained on; the learner unrolls them without gradient to refresh the
    # stored recurrent state. Consecutive sequences overlap by burn_in steps.
    burn_in: int = 0
    # A time-limit end bootstraps from the final observation's value (False: it is treated
    # as terminal, as the paper's table does not say otherwise).
    bootstrap_time_limit: bool = False
    # Every this many learner steps, the gradient norm of each loss alone (3 backward
    # passes); the other diagnostics come with every step.
    diagnostics_period: int = 100
    # Worlds each acting thread (embedded) or environment worker (Ray) steps together,
    # their decisions one batched network step (agent_mpo.acting_loop.TrainingWorlds).
    envs_per_actor: int = 1

    # Training tasks: a parameter set is kept for this many episodes (the paper: 30 to 50),
    # then resampled (ADR) and the three training-CT episodes run with the current policy.
    episodes_per_task: int = 30
    adr_boundary_probability: float = 0.5   # p_b (the paper does not give it; OpenAI's ADR: 0.5)
    adr_thresholds: tuple[float, float] = (0.75, 0.85)  # th_L, th_H
    adr_update_every: int = 4               # parameter sets between boundary updates

    # Training signals for memory, each off (0) in every preset; docs/training.md, "The
    # agent remembers". PRIVILEGED: the next-goal head's target and the shaping read the
    # game's hidden order (wrappers.GoalSensor); neither is ever a network input, and
    # neither reaches an evaluation or the training-CT episodes.
    # The next-goal head: beside the attention head, an MLP of the belief predicting the
    # goal that pays next, masked until the direction is fixed, its loss weighted
    # next_goal_weight. next_goal_target "position": its egocentric position
    # (/ next_goal_scale), L1; "colour": its colour among the palette's, cross-entropy
    # (what memory of the order alone decides).
    next_goal_weight: float = 0.0
    next_goal_scale: float = 16.0   # metres
    next_goal_target: str = "position"
    # The recent-goals head: beside them, an MLP of the belief classifying the colours of
    # the player's own last 3 goal entries (most recent first; a slot is masked until
    # that entry is made), cross-entropy weighted recent_goals_weight. Nothing hidden is
    # in that target (the agent saw those entries), but it is read from the game's state,
    # so it is privileged: a training target only. In 4-goal games, once the last 3
    # entries were correct, the goal that pays next is the fourth colour: the cue
    # "avoid the last 3 goals I entered" reads.
    recent_goals_weight: float = 0.0
    # Potential-based shaping towards the nearest goal that pays, once no co-player is
    # visible: F = k (gamma phi(s') - phi(s)), phi = -(that distance), k = shaping_scale
    # per metre until env step shaping_fade_start, then linearly to 0 at shaping_fade_end
    # (0: no fade). Added to the stored return only, never to the previous-reward input.
    shaping_scale: float = 0.0
    shaping_fade_start: int = 0
    shaping_fade_end: int = 0
    # Solo practice: this share of parameter sets has no co-player (navigation alone),
    # in games of solo_practice_goals goals (0: the task's own).
    solo_practice_share: float = 0.0
    solo_practice_goals: int = 0
    # Show then leave as a share: this share of the parameter sets that have a co-player
    # shows the expert for the first show_then_leave_step steps only (dropout "half" at
    # that step); the others keep the task's own dropout, so following stays in the mix.
    show_then_leave_share: float = 0.0
    show_then_leave_step: int = 450

    # Task used by run.py unless --task says otherwise.
    task: str = "four_goals"
    task_overrides: tuple[tuple[str, Any], ...] = (
        ("world_size", 16.0), ("dropout", "probabilistic"))

    def __post_init__(self):
        if self.ablation not in ALL_ABLATIONS:
            raise ValueError(f"ablation={self.ablation!r} is not one of {sorted(ALL_ABLATIONS)}")
        low, high = self.adr_thresholds
        if not 0.0 <= low <= high:
            raise ValueError(f"adr_thresholds={self.adr_thresholds!r} must be (th_L, th_H) "
                             "with 0 <= th_L <= th_H")
        if not 0.0 <= self.adr_boundary_probability <= 1.0:
            raise ValueError(f"adr_boundary_probability={self.adr_boundary_probability!r} "
                             "must lie in [0, 1]")
        for name in ("core_size", "num_samples", "batch_size", "unroll_length",
                     "replay_capacity", "target_update_period", "episodes_per_task",
                     "adr_update_every", "action_repeat", "diagnostics_period",
                     "envs_per_actor"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 1")
        if self.burn_in < 0:
            raise ValueError(f"burn_in={self.burn_in!r} must be >= 0")
        if self.action_penalty_epsilon < 0 or self.action_penalty_bound <= 0:
            raise ValueError(f"action_penalty_epsilon={self.action_penalty_epsilon!r} must be "
                             f">= 0 and action_penalty_bound={self.action_penalty_bound!r} > 0")
        for name in ("next_goal_weight", "shaping_scale", "recent_goals_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 0 (0: off)")
        if self.next_goal_target not in NEXT_GOAL_TARGETS:
            raise ValueError(f"next_goal_target={self.next_goal_target!r} is not one of "
                             f"{list(NEXT_GOAL_TARGETS)}")
        if not self.next_goal_scale > 0:
            raise ValueError(f"next_goal_scale={self.next_goal_scale!r} must be > 0 (metres)")
        if self.shaping_fade_start < 0 or (self.shaping_fade_end != 0 and
                                           self.shaping_fade_end <= self.shaping_fade_start):
            raise ValueError(f"shaping_fade_start={self.shaping_fade_start!r} must be >= 0 and "
                             f"shaping_fade_end={self.shaping_fade_end!r} 0 (no fade) or after it")
        if not 0.0 <= self.solo_practice_share <= 1.0:
            raise ValueError(f"solo_practice_share={self.solo_practice_share!r} must lie in [0, 1]")
        if not 0.0 <= self.show_then_leave_share <= 1.0:
            raise ValueError(f"show_then_leave_share={self.show_then_leave_share!r} must lie "
                             "in [0, 1]")
        if self.show_then_leave_share > 0 and not self.dropout:
            raise ValueError(f"show_then_leave_share={self.show_then_leave_share!r} needs expert "
                             f"dropout, which ablation {self.ablation!r} turns off")
        if not self.show_then_leave_step >= 1:
            raise ValueError(f"show_then_leave_step={self.show_then_leave_step!r} must be >= 1 "
                             "(an environment step of the episode)")
        if self.solo_practice_goals != 0 and not 2 <= self.solo_practice_goals <= 8:
            raise ValueError(f"solo_practice_goals={self.solo_practice_goals!r} must be 0 (the "
                             "task's own) or in [2, 8]")
        if self.unroll_length < 2:
            raise ValueError(f"unroll_length={self.unroll_length} must be >= 2 (Retrace needs a next step)")

    @property
    def _switches(self) -> tuple:
        return ABLATIONS["MEDAL" if self.ablation in ADR_ABLATIONS else self.ablation]

    @property
    def memory(self) -> str:
        return self._switches[0]

    @property
    def expert(self) -> bool:
        return self._switches[1]

    @property
    def dropout(self) -> bool:
        return self._switches[2]

    @property
    def attention(self) -> bool:
        return self._switches[3]

    @property
    def adr_mode(self) -> str | None:
        """"adr", "dr" or "fixed" for the ADR ablations; None: the task's own parameters."""
        return ADR_ABLATIONS.get(self.ablation)

    def task_kwargs(self) -> dict[str, Any]:
        """What the ablation means for the training task's co-player and dropout."""
        kwargs = dict(self.task_overrides)
        kwargs["coplayer"] = "bot" if self.expert else "none"
        if not self.dropout:
            kwargs["dropout"] = "no"
        elif kwargs.get("dropout", "no") == "no":
            kwargs["dropout"] = "probabilistic"
        return kwargs

    @property
    def sequence_length(self) -> int:
        """Steps per replayed sequence: the burn-in, then the steps trained on."""
        return self.burn_in + self.unroll_length

    def shaping_scale_at(self, env_steps: int) -> float:
        """The shaping's reward per metre at `env_steps` (the run's environment steps)."""
        if self.shaping_fade_end == 0 or env_steps <= self.shaping_fade_start:
            return self.shaping_scale
        remaining = (self.shaping_fade_end - env_steps) / (self.shaping_fade_end
                                                           - self.shaping_fade_start)
        return self.shaping_scale * min(max(remaining, 0.0), 1.0)

    @property
    def privileged_goal_signals(self) -> bool:
        """Whether training reads the goal readings of the game's state (wrappers.GoalSensor:
        the next-goal head, shaping, the recent-goals head)."""
        return self.next_goal_weight > 0 or self.shaping_scale > 0 or self.recent_goals_weight > 0

    @property
    def decision_discount(self) -> float:
        """The discount between two decisions (action_repeat environment steps)."""
        return self.discount ** self.action_repeat

    def replace(self, **changes) -> "MPOConfig":
        return dataclasses.replace(self, **changes)

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["task_overrides"] = [list(kv) for kv in self.task_overrides]
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "MPOConfig":
        data = dict(data)
        for key in ("torso_sizes", "attention_sizes", "adr_thresholds"):
            if key in data:
                data[key] = tuple(data[key])
        data["task_overrides"] = tuple(tuple(kv) for kv in data["task_overrides"])
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown configuration keys {sorted(unknown)}")
        return cls(**data)


PRESETS: dict[str, MPOConfig] = {
    "paper": MPOConfig(preset="paper"),
    # Chosen by measurement on the 2-core machine (benchmarks/learner_speed.py,
    # benchmarks/learning_ladder.py; docs/training.md, "The learning signal, and why the `cpu` preset is what it is").
    # The paper's encoder; a 256-unit LSTM, 40-decision unrolls after a 20-step burn-in,
    # batches of 8 and 16 policy samples keep the actor near 1,000 steps/s. The learning
    # signal: decisions every 4 steps (7.5 per second, so that one action moves the return),
    # MO-MPO action penalisation (no saturated means), bootstrapping at the time limit,
    # and the E-step's KL bound at MPO's usual 0.1 (the paper's 0.02 left the weights of
    # 16 samples at an effective sample size of 96%: the policy hardly moved). 16 worlds
    # act together (batched decisions): 1.24x the environment steps/s of one world, 1.40x
    # per CPU-second (benchmarks/distributed_speed.py --workers 0 --envs 1 4 16).
    # Unrolls of 120 decisions (16 s, two of the expert's cycles in a 16 m world; the
    # paper's 800 steps are 27 s) in batches of 4: continued from the same checkpoint for
    # 2.4 M steps, 40-decision unrolls stopped following (held-out CT 0.00) where these
    # reached CT 0.29 (docs/training.md). The replay holds as many decisions as before.
    "cpu": MPOConfig(preset="cpu", core_size=256, head_size=256, num_samples=16, batch_size=4,
                     unroll_length=120, burn_in=20, replay_capacity=1350, min_replay_size=16,
                     samples_per_insert=12.0, param_sync_period=10, action_repeat=4,
                     action_penalty_epsilon=1e-3, bootstrap_time_limit=True, epsilon=0.1,
                     envs_per_actor=16),
    "smoke": MPOConfig(preset="smoke", conv_channels=4, torso_sizes=(16, 16, 16), core_size=16,
                       head_size=16, attention_sizes=(8, 8), num_samples=4, batch_size=2,
                       unroll_length=8, replay_capacity=64, min_replay_size=2,
                       samples_per_insert=0.0, target_update_period=5,
                       episodes_per_task=2, adr_update_every=1,
                       task_overrides=(("world_size", 16.0), ("dropout", "probabilistic"),
                                       ("episode_length", 100))),
}


# What a resumed run may change (`run.py --set` on an existing logdir): how the learner
# samples, unrolls and paces itself, and how hard the action penalty pulls
# (action_penalty_epsilon, while it stays on: its dual is in a checkpoint only when it is
# on), and the training tasks' shaping, solo practice and show-then-leave share. None of
# them shapes what a checkpoint holds (the parameters, the optimiser and dual states);
# everything else is fixed by the first run.
RESUME_CHANGEABLE = frozenset({
    "unroll_length", "burn_in", "batch_size", "samples_per_insert", "replay_capacity",
    "min_replay_size", "rate_limit_buffer", "param_sync_period", "diagnostics_period",
    "action_penalty_epsilon", "shaping_scale", "shaping_fade_start", "shaping_fade_end",
    "solo_practice_share", "solo_practice_goals", "show_then_leave_share",
    "show_then_leave_step"})


# The file in a logdir where run.py records a resumed run's changes (one JSON line each).
CONFIG_CHANGES = "config_changes.jsonl"
# The file in a warm-started run's logdir naming the checkpoint it started from.
WARM_START = "warm_start.json"


def parse_overrides(items: list[str], base: MPOConfig) -> dict[str, Any]:
    """`["epsilon=0.1", "task.world_size=12"]` -> replace() arguments for `base`.

    A value is read as JSON (numbers, true/false, lists for tuples), else as a string,
    and must have the type of the field it sets; `task.<name>=<value>` sets one of the
    task's parameters in `task_overrides` (goalcycle_suite.params.TaskParams checks it
    when the task is built)."""
    # preset, ablation and task have their own flags; task_overrides is set per parameter.
    fields = {f.name for f in dataclasses.fields(MPOConfig)} - {
        "preset", "ablation", "task", "task_overrides"}
    changes: dict[str, Any] = {}
    task = dict(base.task_overrides)
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        if key.startswith("task."):
            task[key[len("task."):]] = value
            continue
        if key not in fields:
            raise ValueError(f"--set {item!r}: {key!r} is not a configuration field; "
                             f"allowed: {sorted(fields)} or task.<parameter>")
        default = getattr(base, key)
        if isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        elif isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not type(default):
            raise ValueError(f"--set {item!r}: {key} takes a {type(default).__name__} "
                             f"(now {default!r}), not {value!r}")
        changes[key] = value
    if task != dict(base.task_overrides):
        changes["task_overrides"] = tuple(task.items())
    return changes


def get_config(preset: str, ablation: str = "MEDAL", **overrides) -> MPOConfig:
    """The preset's configuration for `ablation`; the ADR ablations train on 5-goal games
    (the paper's MEDAL-ADR never saw a 4-goal game) unless `task` says otherwise."""
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is not one of {sorted(PRESETS)}")
    if ablation in ADR_ABLATIONS:
        overrides.setdefault("task", "five_goals")
    return PRESETS[preset].replace(ablation=ablation, **overrides)
