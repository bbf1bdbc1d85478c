"""Section "memory": what an agent keeps of an order it was shown (issue 24, item 1).

Delta_mem is a measurement of memory that neither following nor exploring passes. Each
held-out world is played in paired episodes (the same seed: the same world, game and
bot; up to the switch the same episode):

  shown        the expert bot visible for the first `switch_step` steps (dropout
               "half", dropout_step = switch_step), then gone;
  never_shown  the expert never visible (dropout "full");
  wrong        control: the bot shows an incorrect full cycle (coplayer_roles
               ("wrong",)) for the first `switch_step` steps, then goes;
  relocated    control: as shown, and at the switch the goals (colours) are permuted
               among their positions (relocation "permuted_colours", relocation_step =
               switch_step), so the path walked while the expert was there now visits
               the colours in a wrong order, and only the order of colours still pays.

Delta_mem is the score over the steps after the switch (switch_step + 1 .. the episode's
end) in `shown` minus the same world's over the same steps in `never_shown`, averaged
over worlds, with the paired standard error (std of the per-world differences, ddof 1,
over sqrt(n)). A follower stops when the expert goes (about 0 in both), an independent
explorer scores the same whether or not it was shown anything (about 0 difference);
only remembering what was shown scores. A rememberer copies the wrong cycle too: with 5
or more goals an incorrect cycle pays less than nothing on average, so it scores below
`never_shown`; with 4 goals every incorrect full cycle pays 0 per lap (two of its four
moves are edges of the rewarding cycle, in alternating directions), so it scores about
what it scores never shown, and the control reads as wrong minus shown (what showing a
wrong cycle instead of the right one costs; about 0 for an agent that scores by solo
skill). One that remembered the order (not the path) keeps its score when the goals are
permuted; one that remembered the path loses it.

Behind Delta_mem, per condition, over the steps after the switch:

  entries_per_30s            goal visits (entries into a goal other than the one last
                             entered: those that pay +1 or -1) per 30 s of play;
  correct_share_after_first  of the visits after the switch, the first one excluded
                             (its reward depends on where the agent stood in the cycle
                             at the switch), the share that paid +1; re-entries of the
                             goal just left pay 0 and are left out of the denominator
                             (and of the visits; they are counted apart as reentries);
  near_barrier_share         the share of the agent's decisions (an agent decides every
                             action_repeat steps, a reference policy every step) taken
                             with its centre within 1.5 m of the world's invisible
                             barrier (the inner faces at +-world_size / 2).

An agent checkpoint is measured twice in the same worlds: sampling its actions as in
training (seeded per world with the world's seed, so a run is reproducible; the
headline, as the README's CT figures are sampled) and with the policy's mean. The
reference policies follower and follow-and-remember are measured beside every policy
in the same worlds, so a broken measurement shows itself (follower about 0, remember
well above 10 at full size).

The setting is the one the agent trained in: for a checkpoint its run's task and task
overrides (agent_mpo.held_out_ct.evaluation_setting, its "own setting"); for a reference
policy the shipped agents' four_goals in a 16 m world. Episodes are two trials
(2 x trial_steps: 1800 steps) and the switch comes at half a trial (450), unless a
MemoryConfig says otherwise. World k's seed is seed_base + 700_000 + k.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any, Mapping, Sequence

import numpy as np

from goalcycle_suite import dimensions, suite

from eval.common import (SEED_OFFSETS, PolicySpec, SectionResult, Settings, episode_length,
                         eval_seed, file_tag)
from eval.episodes import EpisodeObserver, run_episode
from eval.parallel import run_jobs

NAME = "memory"
TITLE = "Memory: what is kept of a shown order (Delta_mem)"
SEED_OFFSET = SEED_OFFSETS["memory"]  # world k: seed_base + 700_000 + k (the others use < 700_000)
MAX_WORLDS = 300_000       # keeps every world below seed_base + 1_000_000 (eval's seed room)
DEFAULT_WORLDS = 48
QUICK_WORLDS = 3
DEFAULT_TASK = "four_goals"
DEFAULT_TASK_KWARGS = (("world_size", 16.0),)  # the shipped agents' task_overrides
CONDITIONS = ("shown", "never_shown", "wrong", "relocated")
CONDITION_TITLES = {"shown": "expert shown, then gone",
                    "never_shown": "expert never shown",
                    "wrong": "wrong cycle shown (control)",
                    "relocated": "shown, colours permuted at the switch (control)"}
# The summary's names for each condition's mean score after the switch (the issue's).
AFTER_NAMES = {"shown": "half_after", "never_shown": "full_after", "wrong": "wrong_after",
               "relocated": "relocated_after"}
REFERENCES = ("follower", "remember")
MODES = ("sampled", "mean", "reference")
MODE_TITLES = {"sampled": "sampled actions", "mean": "mean action", "reference": None}
NEAR_BARRIER_METRES = 1.5
STEPS_PER_30_SECONDS = round(30.0 / dimensions.CONTROL_TIMESTEP)
# What the reference policies must show at full size (1350 steps after the switch);
# scaled by the steps after the switch for shorter episodes.
FOLLOWER_LIMIT = 1.0
REMEMBER_FLOOR_AT_FULL_SIZE = 10.0
FULL_SIZE_AFTER_STEPS = 1350


@dataclasses.dataclass(frozen=True)
class MemoryConfig:
    """The section's worlds: how many, the task and its parameters, the episode's length
    and the switch (the last step the expert can be visible; the goals move after it in
    `relocated`). task_kwargs: the TaskParams fields of the setting (world_size, ...);
    the section sets the co-player, dropout, roles and relocation of each condition."""

    worlds: int = DEFAULT_WORLDS
    episode_length: int = 1800
    switch_step: int = 450
    task: str = DEFAULT_TASK
    task_kwargs: tuple[tuple[str, Any], ...] = DEFAULT_TASK_KWARGS

    def __post_init__(self):
        if isinstance(self.worlds, bool) or not isinstance(self.worlds, int) \
                or not 1 <= self.worlds <= MAX_WORLDS:
            raise ValueError(f"worlds={self.worlds!r}: --worlds takes an integer in "
                             f"[1, {MAX_WORLDS}]")
        if isinstance(self.episode_length, bool) or not isinstance(self.episode_length, int) \
                or self.episode_length < 2:
            raise ValueError(f"episode_length={self.episode_length!r} must be an integer >= 2 "
                             "(steps before and after the switch)")
        if isinstance(self.switch_step, bool) or not isinstance(self.switch_step, int) \
                or not 1 <= self.switch_step < self.episode_length:
            raise ValueError(f"switch_step={self.switch_step!r} must be an integer in "
                             f"[1, episode_length - 1 = {self.episode_length - 1}]")
        if self.task not in suite.TASKS:
            raise ValueError(f"task={self.task!r}: --task takes one of {sorted(suite.TASKS)}")
        items = dict(self.task_kwargs)
        owned = sorted(set(items) & set(_CONDITION_FIELDS))
        if owned:
            raise ValueError(f"task_kwargs {owned}: the memory section sets these itself "
                             "(per condition)")
        object.__setattr__(self, "task_kwargs", tuple(sorted(items.items())))
        params = self.params("shown")  # every field and condition checked now, not in a worker
        if not params.has_coplayers or params.coplayer != "bot" or params.num_coplayers != 1:
            raise ValueError(f"task_kwargs {dict(self.task_kwargs)}: the memory section needs "
                             "one bot co-player (coplayer='bot', num_coplayers=1)")
        if params.num_goals < 4:
            raise ValueError(f"task {self.task!r} with num_goals={params.num_goals}: the "
                             "wrong-demonstrator control needs >= 4 goals (no incorrect full "
                             "cycle otherwise)")
        for condition in CONDITIONS[1:]:
            self.params(condition)

    def kwargs(self, condition: str) -> dict[str, Any]:
        """The task_kwargs of `condition` (without the world seed)."""
        if condition not in CONDITIONS:
            raise ValueError(f"condition {condition!r} is not one of {CONDITIONS}")
        shown = {"dropout": "half", "dropout_step": self.switch_step}
        kwargs = {**dict(self.task_kwargs), "coplayer": self.coplayer,
                  "episode_length": self.episode_length, "coplayer_roles": None,
                  "relocation": "none", "relocation_step": None}
        kwargs.update({"shown": shown, "never_shown": {"dropout": "full"},
                       "wrong": {**shown, "coplayer_roles": ("wrong",)},
                       "relocated": {**shown, "relocation": "permuted_colours",
                                     "relocation_step": self.switch_step}}[condition])
        return kwargs

    @property
    def coplayer(self) -> str:
        return dict(self.task_kwargs).get("coplayer", "bot")

    def params(self, condition: str):
        return suite.task_params(self.task, **self.kwargs(condition))

    @property
    def after_steps(self) -> int:
        return self.episode_length - self.switch_step


# Fields the section sets per condition (a run's own values for them are replaced).
_CONDITION_FIELDS = ("dropout", "dropout_step", "episode_length", "coplayer_roles",
                     "relocation", "relocation_step")


def own_setting(policy: PolicySpec, task: str | None = None,
                world_size: float | None = None) -> tuple[str, dict[str, Any]]:
    """(task, task_kwargs) measured for `policy`: a checkpoint's run's own task and task
    overrides (agent_mpo.held_out_ct.evaluation_setting), else four_goals in a 16 m
    world; `task` and `world_size` replace them where given."""
    if policy.kind == "checkpoint":
        from agent_mpo.held_out_ct import evaluation_setting
        settings = [] if world_size is None else [f"task.world_size={float(world_size)}"]
        _, run_task, kwargs = evaluation_setting(policy.source, task, settings)
    else:
        run_task, kwargs = task or DEFAULT_TASK, dict(DEFAULT_TASK_KWARGS)
        if world_size is not None:
            kwargs["world_size"] = float(world_size)
    kwargs = {k: v for k, v in kwargs.items() if k not in _CONDITION_FIELDS}
    kwargs.setdefault("coplayer", "bot")
    return run_task, kwargs


def config_for(policy: PolicySpec, settings: Settings, worlds: int | None = None,
               task: str | None = None, world_size: float | None = None) -> MemoryConfig:
    """The section's MemoryConfig for `policy` under `settings`: its own setting, two
    trials of settings.trial_steps with the switch at half a trial, `worlds` worlds
    (default 48, quick 3)."""
    run_task, kwargs = own_setting(policy, task, world_size)
    if worlds is None:
        worlds = QUICK_WORLDS if settings.quick else DEFAULT_WORLDS
    trial = int(settings.trial_steps)
    return MemoryConfig(worlds=worlds, episode_length=episode_length(settings),
                        switch_step=max(1, trial // 2), task=run_task,
                        task_kwargs=tuple(kwargs.items()))


def world_seeds(config: MemoryConfig, seed_base: int) -> list[int]:
    return [eval_seed(int(seed_base), SEED_OFFSET + k) for k in range(config.worlds)]


# ------------------------------------------------------------------ one episode
def _containing(position, goals: np.ndarray, radius: float) -> int:
    """The goal whose sphere holds the player's centre, or -1 (as the task's
    goalcycle_suite.rules.geometry.goals_containing decides an entry)."""
    d2 = np.square(np.asarray(goals, dtype=float) - np.asarray(position, dtype=float)).sum(1)
    inside = np.flatnonzero(d2 < radius * radius)
    return int(inside[0]) if len(inside) else -1


class _MemoryReader(EpisodeObserver):
    """After the switch: the focal player's goal entries (step, goal, reward), its
    decisions and how many of them were near the barrier; the scores at the switch."""

    def __init__(self, switch_step: int):
        self.switch_step = switch_step

    def reset(self, env, timestep) -> None:
        snapshot = env.task.snapshot(env.physics)
        self.world_size = float(snapshot.world_size)
        self.radius = float(snapshot.goal_radius)
        self.goals = np.array(snapshot.goal_positions)
        self.position = np.array(snapshot.players[0].position)
        self.inside = _containing(self.position, self.goals, self.radius)
        self.entries: list[tuple[int, int, float]] = []
        self.decisions = self.near_barrier = 0
        self.metres = 0.0  # travelled over the ground after the switch
        self.scores_at_switch = [float(p.score) for p in snapshot.players]

    def acted(self, env, actor, step: int) -> None:
        # An action chosen in state `step` >= switch leads into the steps scored after it.
        if step < self.switch_step or not getattr(actor, "decided", True):
            return
        self.decisions += 1
        to_barrier = self.world_size / 2 - float(np.max(np.abs(self.position[:2])))
        if to_barrier < NEAR_BARRIER_METRES:
            self.near_barrier += 1

    def stepped(self, env, timestep, step: int) -> None:
        snapshot = env.task.snapshot(env.physics)
        position = np.array(snapshot.players[0].position)
        if step > self.switch_step:
            self.metres += float(np.hypot(*(position[:2] - self.position[:2])))
        self.position = position
        reward = float(timestep.reward or 0.0)
        goals = np.asarray(snapshot.goal_positions)
        current = _containing(self.position, goals, self.radius)
        if not np.array_equal(goals, self.goals):
            # The goals moved this step: the task counts a goal that now covers a player
            # as already entered (TaskParams.relocation), so no entry here.
            self.goals = np.array(goals)
            entered = False
        else:
            entered = current >= 0 and current != self.inside
        self.inside = current
        if reward != 0.0 and not entered:
            raise RuntimeError(f"step {step}: the focal player was paid {reward} without "
                               "entering a goal by the memory section's reckoning; its entry "
                               "test no longer matches the task's")
        if entered and step > self.switch_step:
            self.entries.append((step, current, reward))
        if step == self.switch_step:
            self.scores_at_switch = [float(p.score) for p in snapshot.players]


def entry_counts(entries: Sequence[tuple[int, int, float]]) -> dict[str, int]:
    """visits (entries paying +1 or -1), reentries (paying 0), and over the visits after
    the first one: correct (+1) and wrong (-1)."""
    visits = [r for _, _, r in entries if r != 0.0]
    later = visits[1:]
    return {"visits": len(visits), "reentries": len(entries) - len(visits),
            "correct_after_first": sum(1 for r in later if r > 0),
            "wrong_after_first": sum(1 for r in later if r < 0)}


def play_world(policy: PolicySpec, mode: str, config: MemoryConfig, seed: int,
               condition: str, record: str | None = None) -> dict[str, Any]:
    """One episode (module level and picklable, for run_jobs): `policy` in world `seed`
    under `condition`, acting in `mode` ("sampled": actions sampled, seeded with the
    world's seed; "mean": the policy's mean; "reference": a reference policy)."""
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is not one of {MODES}")
    if (mode == "reference") != (policy.kind == "reference"):
        raise ValueError(f"mode={mode!r} does not fit policy kind {policy.kind!r}: reference "
                         "policies act in mode 'reference', checkpoints 'sampled' or 'mean'")
    params = config.params(condition)
    env = suite.build_environment(params, np.random.RandomState(eval_seed(seed)))
    reader = _MemoryReader(config.switch_step)
    played = run_episode(policy, env, reader, record=record,
                         source=f"eval memory: {policy.label}",
                         metadata={"condition": condition, "mode": mode, "task": config.task,
                                   "seed": str(seed)},
                         sample_seed=seed if mode == "sampled" else None)
    final = [float(p.score) for p in played.snapshot.players]
    before = reader.scores_at_switch
    after = final[0] - before[0]
    paid = sum(r for _, _, r in reader.entries)
    if not math.isclose(paid, after, abs_tol=1e-9):
        raise RuntimeError(f"seed {seed} {condition}: the entries after the switch paid {paid}, "
                           f"the score rose by {after}")
    return {"seed": seed, "condition": condition, "mode": mode, "before": before[0],
            "after": after, "expert_after": final[1] - before[1],
            **entry_counts(reader.entries), "decisions": reader.decisions,
            "near_barrier_decisions": reader.near_barrier, "metres": reader.metres,
            "recording": played.recording}


# ------------------------------------------------------------------ statistics
def paired_difference(a: Sequence[float], b: Sequence[float]) -> dict[str, Any]:
    """mean(a - b) over paired worlds with its standard error std(a - b, ddof=1) /
    sqrt(n) (None for n < 2), and n."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 1 or len(a) == 0:
        raise ValueError(f"paired_difference: expected two equally long non-empty "
                         f"sequences, got {a.shape} and {b.shape}")
    d = a - b
    se = float(np.std(d, ddof=1) / math.sqrt(len(d))) if len(d) > 1 else None
    return {"mean": float(d.mean()), "se": se, "n": int(len(d))}


def _share(numerator: int, denominator: int) -> float | None:
    return numerator / denominator if denominator else None


def behind_it(rows: Sequence[Mapping[str, Any]], after_steps: int) -> dict[str, Any]:
    """entries_per_30s (mean over worlds), correct_share_after_first and
    near_barrier_share (pooled over the worlds' visits and decisions) of one condition."""
    per_30s = after_steps / STEPS_PER_30_SECONDS
    correct = sum(r["correct_after_first"] for r in rows)
    wrong = sum(r["wrong_after_first"] for r in rows)
    return {"entries_per_30s": float(np.mean([r["visits"] for r in rows])) / per_30s,
            "reentries_per_30s": float(np.mean([r["reentries"] for r in rows])) / per_30s,
            "correct_share_after_first": _share(correct, correct + wrong),
            "visits_after_first": correct + wrong,
            "near_barrier_share": _share(sum(r["near_barrier_decisions"] for r in rows),
                                         sum(r["decisions"] for r in rows)),
            "decisions": sum(r["decisions"] for r in rows),
            "metres_per_30s": float(np.mean([r["metres"] for r in rows])) / per_30s}


def summarise(rows: Sequence[Mapping[str, Any]], config: MemoryConfig) -> dict[str, Any]:
    """One measurement's (one policy, one mode) per-world rows and summary."""
    by = {c: sorted((r for r in rows if r["condition"] == c), key=lambda r: r["seed"])
          for c in CONDITIONS}
    seeds = [r["seed"] for r in by["shown"]]
    for condition, cell in by.items():
        if [r["seed"] for r in cell] != seeds:
            raise ValueError(f"condition {condition!r} was played in other worlds than "
                             "'shown'; the differences are paired by world")
    after = {c: [r["after"] for r in by[c]] for c in CONDITIONS}
    worlds = []
    for k, seed in enumerate(seeds):
        row = {"seed": seed, "half_before": by["shown"][k]["before"],
               **{AFTER_NAMES[c]: after[c][k] for c in CONDITIONS},
               "delta_mem": after["shown"][k] - after["never_shown"][k]}
        for c in CONDITIONS:
            cell = by[c][k]
            row[c] = {key: cell[key] for key in ("visits", "reentries", "correct_after_first",
                                                 "wrong_after_first", "decisions",
                                                 "near_barrier_decisions", "metres",
                                                 "expert_after")}
        worlds.append(row)
    shown = behind_it(by["shown"], config.after_steps)
    summary = {
        "n": len(seeds),
        "delta_mem": paired_difference(after["shown"], after["never_shown"]),
        **{AFTER_NAMES[c]: float(np.mean(after[c])) for c in CONDITIONS},
        "half_before": float(np.mean([r["before"] for r in by["shown"]])),
        "wrong_minus_full": paired_difference(after["wrong"], after["never_shown"]),
        # With 4 goals every incorrect full cycle pays 0 per lap (two of its four moves
        # are edges of the rewarding cycle), so a rememberer of the wrong cycle scores
        # about what it scores never shown; it loses what being shown the right one gave.
        "wrong_minus_half": paired_difference(after["wrong"], after["shown"]),
        "relocated_minus_full": paired_difference(after["relocated"], after["never_shown"]),
        "relocated_minus_half": paired_difference(after["relocated"], after["shown"]),
        "entries_per_30s": shown["entries_per_30s"],
        "correct_share_after_first": shown["correct_share_after_first"],
        "near_barrier_share": shown["near_barrier_share"],
        "behind_it": {c: behind_it(by[c], config.after_steps) for c in CONDITIONS},
        "expert_after": {c: float(np.mean([r["expert_after"] for r in by[c]]))
                         for c in CONDITIONS},
    }
    return {"summary": summary, "worlds": worlds}


# ------------------------------------------------------------------ the measurements
def measurements(policy: PolicySpec) -> list[tuple[str, PolicySpec, str]]:
    """[(label, policy, mode)] measured: the policy (a checkpoint sampled, then with its
    mean), then the reference policies follower and remember (unless it is one)."""
    from eval.report import reference_spec
    if policy.kind == "checkpoint":
        out = [(f"{policy.label}, {MODE_TITLES[m]}", policy, m) for m in ("sampled", "mean")]
    else:
        out = [(policy.label, policy, "reference")]
    for name in REFERENCES:
        if not (policy.kind == "reference" and policy.source == name):
            spec = reference_spec(name)
            out.append((spec.label, spec, "reference"))
    return out


def evaluate(policy: PolicySpec, config: MemoryConfig, seed_base: int, workers: int = 1,
             progress: bool = False) -> dict[str, Any]:
    """Every measurement of the section in the same worlds; what memory.json holds."""
    seeds = world_seeds(config, seed_base)
    plan = measurements(policy)
    jobs = [(spec, mode, config, seed, condition)
            for _, spec, mode in plan for seed in seeds for condition in CONDITIONS]
    rows = run_jobs(play_world, jobs, workers, progress, "memory episodes")
    results: dict[str, Any] = {}
    for label, spec, mode in plan:
        mine = [r for (s, m, *_), r in zip(jobs, rows) if s == spec and m == mode]
        results[label] = {"policy": dataclasses.asdict(spec), "mode": mode,
                          **summarise(mine, config)}
    headline = plan[0][0]
    provenance = {}
    if policy.kind == "checkpoint":  # which file a folder meant, and its training
        from agent_mpo import export
        agent_file, meta = export.resolve(policy.source)
        provenance = {"checkpoint": os.path.basename(agent_file), "export": meta["export"],
                      "source": meta.get("source"),
                      "env_steps": meta["counters"]["env_steps"]}
    references = {spec.source: results[label] for label, spec, _ in plan
                  if spec.kind == "reference" and spec.source in REFERENCES}
    return {"section": NAME, **provenance, "config": dataclasses.asdict(config),
            "switch_step": config.switch_step, "after_steps": config.after_steps,
            "scored_steps": [config.switch_step + 1, config.episode_length],
            "seeds": seeds, "headline": headline, "measurements": results,
            "reference_check": reference_check(references, config),
            "definitions": DEFINITIONS}


def reference_check(references: Mapping[str, Mapping[str, Any]],
                    config: MemoryConfig) -> dict[str, Any]:
    """Whether follower's Delta_mem is about 0 (|mean| < 1) and remember's well above 10
    (scaled by the steps after the switch for shorter episodes): a broken measurement
    fails it."""
    floor = REMEMBER_FLOOR_AT_FULL_SIZE * config.after_steps / FULL_SIZE_AFTER_STEPS
    check: dict[str, Any] = {"follower_limit": FOLLOWER_LIMIT, "remember_floor": floor}
    ok = True
    for name in REFERENCES:
        delta = references[name]["summary"]["delta_mem"]["mean"] if name in references else None
        check[f"{name}_delta_mem"] = delta
        if delta is not None:
            ok = ok and (abs(delta) < FOLLOWER_LIMIT if name == "follower" else delta > floor)
    check["as_expected"] = ok
    return check


DEFINITIONS = {
    "delta_mem": "mean over worlds of (score over the steps after the switch with the expert "
                 "shown until the switch) - (the same world's score over the same steps with "
                 "the expert never shown); se: std of the per-world differences (ddof 1) / "
                 "sqrt(n)",
    "half_after": "mean score after the switch, expert shown until the switch (dropout half)",
    "full_after": "mean score after the switch, expert never shown (dropout full)",
    "wrong_after": "mean score after the switch, a wrong full cycle shown until the switch",
    "relocated_after": "mean score after the switch, expert shown, the goals (colours) "
                       "permuted among their positions at the switch",
    "entries_per_30s": "goal visits (entries paying +1 or -1; re-entries of the goal just "
                       "left pay 0 and are not visits) after the switch per 30 s, mean over "
                       "worlds",
    "correct_share_after_first": "of the visits after the switch but the first, the share "
                                 "paying +1 (pooled over worlds; re-entries excluded)",
    "near_barrier_share": "share of the decisions after the switch taken within 1.5 m of "
                          "the world's invisible barrier (pooled over worlds)",
    "wrong_minus_full": "paired wrong_after - full_after (with 4 goals an incorrect full "
                        "cycle pays 0 per lap, so a rememberer scores about 0 here)",
    "wrong_minus_half": "paired wrong_after - half_after: what showing a wrong cycle instead "
                        "of the right one costs",
    "relocated_minus_full": "paired relocated_after - full_after",
    "metres_per_30s": "ground distance travelled after the switch per 30 s",
}


# ------------------------------------------------------------------ output
def _value(value: float | None, digits: int = 1) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _pm(cell: Mapping[str, Any], digits: int = 1) -> str:
    se = cell["se"]
    return f"{cell['mean']:+.{digits}f}" + ("" if se is None else f" ± {se:.{digits}f}")


def _percent(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.0f}%"


def table_markdown(results: Mapping[str, Mapping[str, Any]]) -> str:
    """One row per measurement: Delta_mem ± paired SE, the scores after the switch, the
    controls' paired differences from never-shown, and what is behind it."""
    lines = ["| policy | Delta_mem ± SE | shown | never shown | wrong − never shown ± SE | "
             "wrong − shown ± SE | relocated − never shown ± SE | score while shown | "
             "visits / 30 s | correct after the first | decisions near the barrier |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for label, result in results.items():
        s = result["summary"]
        lines.append(
            f"| {label} | {_pm(s['delta_mem'])} | {_value(s['half_after'])} | "
            f"{_value(s['full_after'])} | {_pm(s['wrong_minus_full'])} | "
            f"{_pm(s['wrong_minus_half'])} | {_pm(s['relocated_minus_full'])} | "
            f"{_value(s['half_before'])} | "
            f"{_value(s['entries_per_30s'])} | {_percent(s['correct_share_after_first'])} | "
            f"{_percent(s['near_barrier_share'])} |")
    return "\n".join(lines)


def conditions_markdown(results: Mapping[str, Mapping[str, Any]]) -> str:
    """Per condition: the mean score after the switch and visits / 30 s, correct after
    the first, decisions near the barrier."""
    lines = ["| policy | condition | score after the switch | visits / 30 s | correct after "
             "the first | decisions near the barrier | metres / 30 s | the bot after the "
             "switch (hidden) |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for label, result in results.items():
        s = result["summary"]
        for c in CONDITIONS:
            b = s["behind_it"][c]
            lines.append(f"| {label} | {CONDITION_TITLES[c]} | {_value(s[AFTER_NAMES[c]])} | "
                         f"{_value(b['entries_per_30s'])} | "
                         f"{_percent(b['correct_share_after_first'])} | "
                         f"{_percent(b['near_barrier_share'])} | "
                         f"{_value(b['metres_per_30s'])} | {_value(s['expert_after'][c])} |")
    return "\n".join(lines)


def markdown(numbers: Mapping[str, Any]) -> str:
    config = numbers["config"]
    check = numbers["reference_check"]
    seeds = numbers["seeds"]
    verdict = ("as expected" if check["as_expected"] else
               "**not as expected**: the measurement or its setting is off (too few steps "
               "shown for a full cycle, say); read no other row before that is understood")
    world = ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                      for k, v in config["task_kwargs"] if k != "coplayer")
    count = f"{len(seeds)} held-out world" + ("s" if len(seeds) > 1 else "")
    return "\n\n".join([
        f"Each world is played four times with the same seed: the expert bot shown for the "
        f"first {numbers['switch_step']} steps (dropout \"half\"), never shown (dropout "
        f"\"full\"), a wrong full cycle shown (control), and shown with the goals' colours "
        f"permuted among their positions at the switch (control). Delta_mem: the score over "
        f"steps {numbers['scored_steps'][0]}–{numbers['scored_steps'][1]} shown minus never "
        f"shown, world by world, ± the paired standard error. {count} "
        f"(seeds {seeds[0]}..{seeds[-1]}) of `{config['task']}` ({world}), "
        f"{config['episode_length']}-step episodes. Following "
        f"alone gives about 0, exploring alone about 0; only remembering what was shown "
        f"scores.",
        table_markdown(numbers["measurements"]),
        f"Reference check: follower Delta_mem {_value(check['follower_delta_mem'], 2)} "
        f"(|·| < {check['follower_limit']:g} expected), follow-and-remember "
        f"{_value(check['remember_delta_mem'], 2)} (> {check['remember_floor']:.1f} "
        f"expected): {verdict}.",
        "Per condition, over the steps after the switch:",
        conditions_markdown(numbers["measurements"]),
        "Visits: entries into a goal other than the one last entered (re-entries pay 0 and "
        "are left out); \"correct after the first\": the share of the visits after the "
        "switch, its first excluded, that paid +1; near the barrier: within "
        f"{NEAR_BARRIER_METRES} m of the world's invisible wall. Every number is in "
        "memory.json."])


def write(numbers: Mapping[str, Any], out_dir: str) -> tuple[str, str]:
    """memory.json and memory.md in `out_dir` (written whole or not at all)."""
    from eval.report import jsonable
    os.makedirs(out_dir, exist_ok=True)
    paths = (os.path.join(out_dir, "memory.json"), os.path.join(out_dir, "memory.md"))
    texts = (json.dumps(jsonable(numbers), indent=1, allow_nan=False) + "\n",
             f"# {TITLE}\n\n{markdown(numbers)}\n")
    for path, text in zip(paths, texts):
        with open(path + ".tmp", "w") as f:
            f.write(text)
        os.replace(path + ".tmp", path)
    return paths


def run(policy: PolicySpec, settings: Settings, out_dir: str, *,
        config: MemoryConfig | None = None, worlds: int | None = None,
        task: str | None = None, world_size: float | None = None) -> SectionResult:
    """The section: `config` (default config_for(policy, settings, worlds, task,
    world_size): the policy's own setting) measured for the policy and the references;
    writes memory.json and memory.md into `out_dir`; records up to
    settings.recordings_per_section episodes of the first world (headline mode)."""
    if config is None:
        config = config_for(policy, settings, worlds, task, world_size)
    started = time.perf_counter()
    numbers = evaluate(policy, config, settings.seed_base, settings.workers, settings.progress)
    numbers["seconds"] = time.perf_counter() - started  # the episodes' wall time
    numbers["workers"] = settings.workers
    write(numbers, out_dir)
    recordings = []
    if settings.recordings_per_section > 0:
        tag = file_tag(policy.label)
        mode = measurements(policy)[0][2]
        jobs = [(policy, mode, config, numbers["seeds"][0], c,
                 os.path.join(out_dir, "recordings", f"memory_{tag}_{c}.mcap"))
                for c in CONDITIONS[:settings.recordings_per_section]]
        recorded = run_jobs(play_world, jobs, settings.workers, settings.progress,
                            "memory recordings")
        recordings = [os.path.relpath(r["recording"], out_dir) for r in recorded]
    headline = numbers["measurements"][numbers["headline"]]["summary"]
    numbers = {**numbers, "summary": {
        "Delta_mem": headline["delta_mem"]["mean"], "Delta_mem SE": headline["delta_mem"]["se"],
        "wrong - never shown": headline["wrong_minus_full"]["mean"],
        "relocated - never shown": headline["relocated_minus_full"]["mean"],
        "visits / 30 s after the switch": headline["entries_per_30s"],
        "correct share after the first": headline["correct_share_after_first"],
        "near-barrier share": headline["near_barrier_share"]},
        "files": {"json": "memory.json", "markdown": "memory.md"}}
    return SectionResult(NAME, TITLE, numbers, markdown(numbers), [], recordings)


def compare(results: Mapping[str, SectionResult], out_dir: str) -> tuple[str, list[str]]:
    """Each policy's headline measurement side by side (the references are in each
    policy's own table)."""
    rows = {label: r.numbers["measurements"][r.numbers["headline"]]
            for label, r in results.items()}
    return table_markdown(rows), []
