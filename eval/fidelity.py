"""Section "fidelity": the two-option test and the paper's four trajectory conditions
(paper: "Analysis" -> Fidelity; appendix "Analysis in detail" -> Fidelity).

Two-option test. Every GoalCycle3D game has two equally rewarding options, the cyclic
order sigma and its reverse sigma^-1 (goalcycle_suite.rules.game pays both). A trial is
one episode in which the expert bot demonstrates one of them; trials come in pairs in the
same world (same seed), the expert showing sigma in the first and sigma^-1 in the second,
so neither option is favoured. The worlds are the game space's (flat, empty, 23 m; 4, 5
and 6 goals in turn, every crossing count equally likely). The expert drops out halfway
(dropout "half": visible for steps 1..L/2 of an L-step episode), so one episode measures

    preference = (completed correct cycles in the expert's direction) / (completed correct cycles)

both while the expert is present (cycles completed at steps <= L/2) and after it has
dropped out (steps > L/2). A completed correct cycle is n consecutive moves between
goals along one rewarding order, n the number of goals (the player is back at the goal
the cycle started from); re-entering the goal just left is no move, and a move that
follows neither order, or turns back against the direction the run has fixed, pays -1
in the game and starts a new run from the goal entered (`completed_cycles`).

Trajectory plots: one world, four episodes (recorded as MCAP): no bot (the bot is hidden
all episode: dropout "full", seen by no sensor and touching no player, so the world and
spawn points are those of the other three); the bot correct,
then incorrect from halfway (ExpertBot incorrect_from_step = L/2); the bot correct, then
dropped out (dropout "half"); the bot incorrect (a full cycle that is neither order,
ExpertBot incorrect_from_step = 0), then dropped out. For these the section also reports
how many of the agent's moves between goals were moves the expert demonstrated
(`demonstrated_share`), before and after halfway.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from typing import Any, Mapping, Sequence

import numpy as np

from goalcycle_suite import suite
from goalcycle_suite.rules import game

from eval.common import (SEED_OFFSETS, PolicySpec, SectionResult, Settings, episode_length,
                         eval_seed, file_tag)
from eval.episodes import EpisodeObserver, run_episode
from eval.parallel import run_jobs
from eval.plotting import color, pyplot, save

NAME = "fidelity"
TITLE = "Fidelity: the two-option test"
SEED_OFFSET = SEED_OFFSETS["fidelity"]  # trial pair k plays in world seed_base + 300_000 + k
CONDITION_SEED_OFFSET = SEED_OFFSETS["fidelity/conditions"]  # the trajectory conditions' world
GAME_SPACE_TASKS = ("four_goals", "five_goals", "six_goals")  # pair k: GAME_SPACE_TASKS[k % 3]
CONDITION_TASK = "five_goals"
DEFAULT_TRIALS = 1000
QUICK_TRIALS = 10
DIRECTION_NAMES = ("sigma", "sigma^-1")

CONDITIONS = ("no_bot", "incorrect_from_half", "correct_then_dropout",
              "incorrect_then_dropout")
CONDITION_TITLES = {
    "no_bot": "The bot is absent for the whole episode",
    "incorrect_from_half": "The bot is correct, then incorrect from halfway",
    "correct_then_dropout": "The bot is correct in the first half, then drops out",
    "incorrect_then_dropout": "The bot is incorrect in the first half, then drops out",
}
TRIAL = "two_option"


# ------------------------------------------------------------------ pure core
@dataclasses.dataclass(frozen=True)
class Cycle:
    """A completed correct cycle: its last entry happened after `step` steps, along
    `direction` (0: sigma = orders[0], 1: sigma^-1 = orders[1])."""

    step: int
    direction: int


@dataclasses.dataclass(frozen=True)
class Preference:
    """`matching` of `cycles` completed correct cycles went the expert's way."""

    matching: int
    cycles: int

    @property
    def share(self) -> float | None:
        """matching / cycles, None without a completed cycle (undefined, not 0)."""
        return None if self.cycles == 0 else self.matching / self.cycles

    def __add__(self, other: "Preference") -> "Preference":
        return Preference(self.matching + other.matching, self.cycles + other.cycles)


def _validated_orders(orders: Sequence[Sequence[int]]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    if len(orders) != 2:
        raise ValueError(f"orders must be the pair (sigma, sigma^-1), got {len(orders)} orders")
    forward = game.canonical_order(orders[0])
    if game.canonical_order(orders[1]) != game.reverse_order(forward):
        raise ValueError(f"orders={tuple(map(tuple, orders))!r}: the second order must be the "
                         "reverse of the first (sigma, sigma^-1)")
    if len(forward) < 3:
        raise ValueError(f"orders={tuple(map(tuple, orders))!r}: with {len(forward)} goals "
                         "sigma and sigma^-1 are the same moves; the two-option test needs "
                         ">= 3 goals")
    return forward, game.reverse_order(forward)


def completed_cycles(entries: Sequence[tuple[int, int]],
                     orders: Sequence[Sequence[int]]) -> list[Cycle]:
    """The completed correct cycles of one player's goal entries.

    entries: (step, goal) in time order, every entry of a goal (consecutive entries of
      the same goal are allowed and are no move).
    orders: (sigma, sigma^-1), e.g. the snapshot's `orders`.

    A move from goal a to goal b continues the current run when b follows a in a
    rewarding order and, once the run has a direction, in that direction; n moves (n the
    number of goals) complete a cycle, after which the next cycle starts from the goal
    just entered in the same direction. Any other move (b follows a in neither order, or
    turns back) starts a new run from b, as the game's -1 does.
    """
    forward, backward = _validated_orders(orders)
    n = len(forward)
    successor = [{a: forward[(i + 1) % n] for i, a in enumerate(forward)},
                 {a: backward[(i + 1) % n] for i, a in enumerate(backward)}]
    cycles: list[Cycle] = []
    previous, direction, moves, last_step = None, None, 0, None
    for step, goal in entries:
        step, goal = int(step), int(goal)
        if not 0 <= goal < n:
            raise ValueError(f"entry ({step}, {goal}): goal must be in [0, {n - 1}]")
        if last_step is not None and step < last_step:
            raise ValueError(f"entry ({step}, {goal}) comes after step {last_step}: entries "
                             "must be in time order")
        last_step = step
        if previous is None or goal == previous:
            previous = goal
            continue
        along = next((k for k in (0, 1) if successor[k][previous] == goal), None)
        if along is not None and direction in (None, along):
            direction, moves = along, moves + 1
            if moves == n:
                cycles.append(Cycle(step, direction))
                moves = 0
        else:
            direction, moves = None, 0
        previous = goal
    return cycles


def preference(cycles: Sequence[Cycle], expert_direction: int, first_step: int = 0,
               last_step: int | None = None) -> Preference:
    """How many of the cycles completed at steps in [first_step, last_step] (None: no
    upper bound) went in `expert_direction` (0: sigma, 1: sigma^-1)."""
    if expert_direction not in (0, 1):
        raise ValueError(f"expert_direction={expert_direction!r} must be 0 (sigma) or 1 "
                         "(sigma^-1)")
    chosen = [c for c in cycles
              if c.step >= first_step and (last_step is None or c.step <= last_step)]
    return Preference(sum(c.direction == expert_direction for c in chosen), len(chosen))


def moves(entries: Sequence[tuple[int, int]], first_step: int = 0,
          last_step: int | None = None) -> list[tuple[int, int]]:
    """The moves (a, b), a != b, between consecutive distinct goals entered, for moves
    whose arrival step lies in [first_step, last_step]."""
    result, previous = [], None
    for step, goal in entries:
        if previous is not None and goal != previous and step >= first_step and (
                last_step is None or step <= last_step):
            result.append((int(previous), int(goal)))
        previous = goal
    return result


def demonstrated_share(agent_moves: Sequence[tuple[int, int]],
                       demonstrated: Sequence[tuple[int, int]]) -> float | None:
    """The share of `agent_moves` that are among the `demonstrated` moves (None if none)."""
    if not agent_moves:
        return None
    shown = set(map(tuple, demonstrated))
    return sum(tuple(m) in shown for m in agent_moves) / len(agent_moves)


# ------------------------------------------------------------------ episodes
def _environment(task: str, seed: int, length: int, condition: str, direction: int | None):
    from goalcycle_suite.bots.expert import ExpertBot
    if condition not in (TRIAL,) + CONDITIONS:
        raise ValueError(f"condition={condition!r} is not one of {(TRIAL,) + CONDITIONS}")
    # "no_bot": the bot never appears (dropout "full": hidden from every sensor and
    # touching no player), so the world and the spawn points are the other conditions'.
    dropout = {"no_bot": "full", "incorrect_from_half": "no"}.get(condition, "half")
    params = suite.task_params(task, coplayer="bot", dropout=dropout, episode_length=length,
                               bot_noise=0.0)
    incorrect_from = {"incorrect_from_half": length // 2, "incorrect_then_dropout": 0}.get(
        condition)
    bot = ExpertBot(speed=params.bot_speed, noise=0.0, direction=direction,
                    incorrect_from_step=incorrect_from)
    env = suite.build_environment(params, np.random.RandomState(seed),
                                  coplayer_controllers=[bot])
    return env, bot


class _EntryReader(EpisodeObserver):
    """Every player's goal entries [(step, goal)] and the expert's last visible step."""

    def reset(self, env, timestep) -> None:
        snapshot = env.task.snapshot(env.physics)
        self.players = len(snapshot.players)
        self.last = [p.last_goal for p in snapshot.players]
        self.entries: list[list[tuple[int, int]]] = [[] for _ in range(self.players)]
        self.last_visible = 0

    def stepped(self, env, timestep, step: int) -> None:
        snapshot = env.task.snapshot(env.physics)
        for p, state in enumerate(snapshot.players):
            if state.last_goal is not None and state.last_goal != self.last[p]:
                self.entries[p].append((int(snapshot.step), int(state.last_goal)))
            self.last[p] = state.last_goal
        if self.players > 1 and snapshot.players[1].visible:
            self.last_visible = int(snapshot.step)


def play_episode(policy: PolicySpec, task: str, seed: int, length: int, condition: str,
                 direction: int | None = 0, record: str | None = None) -> dict[str, Any]:
    """One episode of `policy` (module level and picklable, for run_jobs).

    condition: TRIAL ("two_option": the expert shows `direction` and drops out halfway)
    or one of CONDITIONS. Returns every player's goal entries [(step, goal)], the game,
    the scores, the expert's direction and last visible step, and the recording's path.
    """
    env, bot = _environment(task, eval_seed(seed), length, condition, direction)
    reader = _EntryReader()
    played = run_episode(policy, env, reader, record=record,
                         source=f"eval fidelity: {policy.label}",
                         metadata={"condition": condition, "task": task, "seed": str(seed)})
    snapshot = played.snapshot
    result = {
        "task": task, "seed": seed, "condition": condition, "length": length,
        "num_goals": len(snapshot.goal_positions), "crossings": int(snapshot.crossings),
        "orders": tuple(tuple(int(g) for g in o) for o in snapshot.orders),
        "entries": reader.entries, "scores": [float(p.score) for p in snapshot.players],
        "expert_direction": None if bot is None else bot.direction,
        "last_visible_step": reader.last_visible if reader.players > 1 else None,
    }
    if played.recording is not None:
        result["recording"] = played.recording
    return result


def trial_jobs(policy: PolicySpec, settings: Settings, trials: int) -> list[tuple]:
    """The (policy, task, seed, length, condition, direction) of every trial, in order:
    trial 2k shows sigma and 2k + 1 shows sigma^-1 in world seed_base + SEED_OFFSET + k."""
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 2 or trials % 2:
        raise ValueError(f"trials={trials!r} must be an even integer >= 2 (pairs of episodes "
                         "showing sigma and sigma^-1 in the same world)")
    length = episode_length(settings)
    jobs = []
    for k in range(trials // 2):
        seed = eval_seed(settings.seed_base, SEED_OFFSET + k)
        task = GAME_SPACE_TASKS[k % len(GAME_SPACE_TASKS)]
        for direction in (0, 1):
            jobs.append((policy, task, seed, length, TRIAL, direction))
    return jobs


# ------------------------------------------------------------------ summaries
def _preference_numbers(p: Preference) -> dict[str, Any]:
    return {"matching": p.matching, "cycles": p.cycles, "preference": p.share}


def summarise_trials(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The two-option numbers over trial results (play_episode's dicts)."""
    present, after = Preference(0, 0), Preference(0, 0)
    by_demo = {name: [Preference(0, 0), Preference(0, 0)] for name in DIRECTION_NAMES}
    per_trial_present, per_trial_after = [], []
    with_cycles = [0, 0]
    all_matching = [0, 0]
    agent_scores, expert_scores = [], []
    for r in results:
        d, boundary = r["expert_direction"], r["last_visible_step"]
        cycles = completed_cycles(r["entries"][0], r["orders"])
        phases = (preference(cycles, d, 0, boundary), preference(cycles, d, boundary + 1))
        present, after = present + phases[0], after + phases[1]
        name = DIRECTION_NAMES[d]
        by_demo[name] = [by_demo[name][0] + phases[0], by_demo[name][1] + phases[1]]
        for i, (phase, per_trial) in enumerate(zip(phases, (per_trial_present, per_trial_after))):
            if phase.cycles:
                with_cycles[i] += 1
                all_matching[i] += phase.matching == phase.cycles
                per_trial.append(phase.share)
        agent_scores.append(r["scores"][0])
        expert_scores.append(r["scores"][1])

    def phase(total: Preference, per_trial, i):
        out = _preference_numbers(total)
        out.update({"trials_with_cycles": with_cycles[i], "trials_all_matching": all_matching[i],
                    "mean_trial_preference": float(np.mean(per_trial)) if per_trial else None})
        return out

    return {
        "trials": len(results), "pairs": len(results) // 2,
        "expert_present": phase(present, per_trial_present, 0),
        "after_dropout": phase(after, per_trial_after, 1),
        "by_demonstration": {name: {"expert_present": _preference_numbers(p[0]),
                                    "after_dropout": _preference_numbers(p[1])}
                             for name, p in by_demo.items()},
        "agent_score_mean": float(np.mean(agent_scores)),
        "expert_score_mean": float(np.mean(expert_scores)),
        "games": sorted({(r["num_goals"], r["crossings"]) for r in results}),
    }


def summarise_condition(r: Mapping[str, Any]) -> dict[str, Any]:
    """Scores, wrong goals, correct cycles and demonstrated moves, first vs second half."""
    half = r["length"] // 2
    agent = r["entries"][0]
    cycles = completed_cycles(agent, r["orders"])
    absent = r["condition"] == "no_bot"
    out: dict[str, Any] = {
        "agent_score": r["scores"][0],
        "expert_score": None if absent else r["scores"][1],
        "agent_entries": len(agent),
        "agent_cycles_first_half": sum(c.step <= half for c in cycles),
        "agent_cycles_second_half": sum(c.step > half for c in cycles),
        "recording": r.get("recording"),
    }
    if not absent:
        shown = moves(r["entries"][1], 0, half)
        out["demonstrated_share_first_half"] = demonstrated_share(moves(agent, 0, half), shown)
        out["demonstrated_share_second_half"] = demonstrated_share(moves(agent, half + 1),
                                                                   shown)
        if r["condition"] == "incorrect_from_half":  # the expert stays: does the agent follow?
            out["expert_second_half_share_second_half"] = demonstrated_share(
                moves(agent, half + 1), moves(r["entries"][1], half + 1))
    return out


# ------------------------------------------------------------------ figures

_PER_STATE = ("steps", "times", "positions", "yaws", "scores", "visible", "crouched",
              "last_goal", "goal_entered")
_PER_STEP = ("rewards", "player_rewards", "actions")


def truncated(trajectory, last_step: int):
    """The recording up to state `last_step` (a copy; what a player did until then)."""
    k = int(np.clip(last_step, 0, trajectory.num_steps))
    changes = {name: getattr(trajectory, name)[:k + 1] for name in _PER_STATE}
    changes.update({name: getattr(trajectory, name)[:k] for name in _PER_STEP})
    return dataclasses.replace(trajectory, **changes)


def condition_players(condition: str, num_players: int) -> list[int]:
    """Who a condition's plots show: not the never-visible bot of "no_bot"."""
    return [0] if condition == "no_bot" else list(range(num_players))


def _expert_shown(trajectory):
    """The expert's part of the recording: until its last visible state."""
    visible = np.flatnonzero(np.asarray(trajectory.visible[:, 1], dtype=bool))
    return truncated(trajectory, int(visible[-1]) if len(visible) else 0)


def _draw_map(ax, trajectory, condition: str) -> None:
    """The world from above; the agent's path all episode, the expert's while visible
    (paths coloured by the goal last entered, crosses at wrong goals)."""
    from matplotlib.lines import Line2D
    from goalcycle_suite.viewing.plots import PLAYER_COLORS, draw_paths, draw_world
    draw_world(ax, trajectory)
    players = condition_players(condition, trajectory.num_players)
    draw_paths(ax, trajectory, [0], color_by="goal")
    labels = [f"agent ({trajectory.scores[-1, 0]:+g})"]
    if 1 in players:
        shown = _expert_shown(trajectory)
        draw_paths(ax, shown, [1], color_by="goal")
        labels.append(f"expert ({shown.scores[-1, 1]:+g} while visible)")
    handles = [Line2D([], [], color=PLAYER_COLORS[p], linewidth=2, label=text)
               for p, text in zip(players, labels)]
    handles += [Line2D([], [], linestyle="none", marker="o", markerfacecolor="white",
                       markeredgecolor="black", label="start"),
                Line2D([], [], linestyle="none", marker="s", color="black", markersize=5,
                       label="end"),
                Line2D([], [], linestyle="none", marker="X", color="black", markersize=9,
                       label="wrong goal")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7,
              frameon=False)


def _draw_timeline(ax, trajectory, condition: str) -> None:
    """Goal entries over time: agent (blue) and expert while visible (red), dots in the
    goal's colour, crosses at wrong goals; the dropout or the expert's switch marked."""
    from goalcycle_suite.viewing.plots import PLAYER_COLORS, PLAYER_NAMES, goal_events
    n = len(trajectory.goal_positions)
    half = trajectory.num_steps // 2
    players = condition_players(condition, trajectory.num_players)
    for p in players:
        source = trajectory if p == 0 else _expert_shown(trajectory)
        events = goal_events(source, p)
        offset = 0.12 if p else -0.12
        ax.plot([e.step for e in events], [e.goal + offset for e in events],
                color=PLAYER_COLORS[p], linewidth=0.8, alpha=0.6, label=PLAYER_NAMES[p])
        for e in events:
            if e.kind == "wrong":
                ax.plot(e.step, e.goal + offset, marker="X", color="black", markersize=8,
                        zorder=4)
            else:
                ax.plot(e.step, e.goal + offset, marker="o", markersize=5, zorder=3,
                        markerfacecolor=tuple(trajectory.goal_colors[e.goal]),
                        markeredgecolor=PLAYER_COLORS[p])
    if 1 in players:
        hidden = ~np.asarray(trajectory.visible[:, 1], dtype=bool)
        if hidden.any():
            start = int(trajectory.steps[np.flatnonzero(hidden)[0]])
            ax.axvspan(start, trajectory.num_steps, color="#dddddd", alpha=0.5, zorder=0,
                       label="expert dropped out")
    text = {"incorrect_from_half": "expert turns incorrect",
            "correct_then_dropout": "expert drops out",
            "incorrect_then_dropout": "expert drops out"}.get(condition)
    if text:
        ax.axvline(half, color="black", linestyle="--", linewidth=1)
        ax.text(half, n - 0.5, f" {text}", fontsize=7, va="top")
    ax.set_xlim(0, trajectory.num_steps)
    ax.set_ylim(-0.6, n - 0.4)
    ax.set_yticks(range(n))
    ax.set_xlabel("step")
    ax.set_ylabel("goal entered")
    ax.legend(fontsize=7, loc="lower right")


def condition_figure(recordings: Mapping[str, str], out_png: str, label: str) -> str:
    """The conditions in `recordings` (condition -> MCAP path), one row each: the world
    from above and the goal entries over time."""
    from goalcycle_suite.recording import read_trajectory
    plt = pyplot()
    names = [c for c in CONDITIONS if c in recordings]
    if not names:
        raise ValueError(f"recordings={dict(recordings)!r} names none of {CONDITIONS}")
    fig, axes = plt.subplots(len(names), 2, figsize=(13, 4.6 * len(names)),
                             gridspec_kw={"width_ratios": [1.15, 1.6]}, squeeze=False)
    for row, name in zip(axes, names):
        trajectory = read_trajectory(recordings[name])
        _draw_map(row[0], trajectory, name)
        row[0].set_title(f"{label}: {CONDITION_TITLES[name].lower()}", fontsize=9)
        _draw_timeline(row[1], trajectory, name)
        row[1].set_title("goal entries (x: wrong goal, -1)", fontsize=9)
    fig.tight_layout()
    return save(fig, out_png)


def preference_figure(numbers: Mapping[str, Any], out_png: str, label: str) -> str:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    groups = [("expert present", "expert_present"), ("after dropout", "after_dropout")]
    width = 0.35
    for k, name in enumerate(DIRECTION_NAMES):
        values, counts = [], []
        for _, key in groups:
            entry = numbers["by_demonstration"][name][key]
            values.append(np.nan if entry["preference"] is None else 100 * entry["preference"])
            counts.append(entry["cycles"])
        x = np.arange(len(groups)) + (k - 0.5) * width
        ax.bar(x, np.nan_to_num(values), width, color=color(k), edgecolor="black",
               linewidth=0.5, label=f"expert shows {name}")
        for xi, v, c in zip(x, values, counts):
            ax.text(xi, (0 if np.isnan(v) else v) + 2, "n/a" if np.isnan(v) else f"{c} cycles",
                    ha="center", fontsize=7)
    ax.axhline(50, color="grey", linestyle=":", linewidth=1, label="no preference")
    ax.set_xticks(range(len(groups)), [g for g, _ in groups])
    ax.set_ylim(0, 112)
    ax.set_ylabel("cycles in the expert's direction (%)")
    ax.set_title(f"{label}: two-option test, {numbers['trials']} trials", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save(fig, out_png)
    return out_png


# ------------------------------------------------------------------ the section
def _percent(value: float | None) -> str:
    return "n/a (no completed cycle)" if value is None else f"{100 * value:.1f}%"


def _markdown(numbers: Mapping[str, Any]) -> str:
    lines = [
        f"Two-option test: {numbers['trials']} trials ({numbers['pairs']} worlds, each "
        f"played twice: the expert shows sigma, then sigma^-1), game-space worlds "
        f"({', '.join(GAME_SPACE_TASKS)}), {numbers['episode_length']} steps, the expert "
        f"present for the first {numbers['episode_length'] // 2}. World seeds "
        f"{numbers['seeds'][0]}..{numbers['seeds'][1]}.",
        "",
        "Preference = completed correct cycles in the expert's direction / completed "
        "correct cycles (a cycle: as many consecutive correct moves as there are goals).",
        "",
        "| phase | preference | cycles | trials with a cycle | trials with every cycle matching |",
        "|---|---|---|---|---|",
    ]
    for title, key in (("expert present", "expert_present"), ("after dropout", "after_dropout")):
        p = numbers[key]
        lines.append(f"| {title} | {_percent(p['preference'])} | {p['cycles']} | "
                     f"{p['trials_with_cycles']} | {p['trials_all_matching']} |")
    lines += ["", "| expert shows | present | after dropout |", "|---|---|---|"]
    for name in DIRECTION_NAMES:
        entry = numbers["by_demonstration"][name]
        lines.append(f"| {name} | {_percent(entry['expert_present']['preference'])} "
                     f"({entry['expert_present']['cycles']}) | "
                     f"{_percent(entry['after_dropout']['preference'])} "
                     f"({entry['after_dropout']['cycles']}) |")
    lines += ["", f"Mean score over the episode: agent {numbers['agent_score_mean']:.2f}, expert "
              f"{numbers['expert_score_mean']:.2f}.", "",
              f"Trajectory conditions (one {CONDITION_TASK} world, seed "
              f"{numbers['condition_seed']}):", "",
              "| condition | agent score | expert score | agent cycles 1st / 2nd half | "
              "agent moves the expert showed, 1st / 2nd half |", "|---|---|---|---|---|"]

    def share(v):
        return "n/a" if v is None else f"{100 * v:.0f}%"

    follow = numbers["conditions"]["incorrect_from_half"].get(
        "expert_second_half_share_second_half")

    for name in CONDITIONS:
        c = numbers["conditions"][name]
        expert = "-" if c["expert_score"] is None else f"{c['expert_score']:+g}"
        shown = ("-" if "demonstrated_share_first_half" not in c else
                 f"{share(c['demonstrated_share_first_half'])} / "
                 f"{share(c['demonstrated_share_second_half'])}")
        lines.append(f"| {CONDITION_TITLES[name]} | {c['agent_score']:+g} | {expert} | "
                     f"{c['agent_cycles_first_half']} / {c['agent_cycles_second_half']} | "
                     f"{shown} |")
    lines += ["", "Moves: the share of the agent's moves between goals, in each half, that "
              "the expert made while visible in the first half. The expert's score counts the "
              "whole episode (a dropped-out expert goes on playing unseen). In the second "
              "condition the expert turns incorrect at halfway: "
              f"{share(follow)} of the agent's second-half moves were the expert's "
              "second-half (incorrect) moves."]
    return "\n".join(lines)


def run(policy: PolicySpec, settings: Settings, out_dir: str, *,
        trials: int | None = None) -> SectionResult:
    """The section: `trials` two-option episodes (default 1000, quick 10; even), then the
    four trajectory conditions, recorded to out_dir/recordings (all four, unless
    settings.recordings_per_section is 0) and plotted to out_dir/figures."""
    if trials is None:
        trials = QUICK_TRIALS if settings.quick else DEFAULT_TRIALS
    jobs = trial_jobs(policy, settings, trials)
    results = run_jobs(play_episode, jobs, settings.workers, settings.progress,
                       "fidelity trials")
    numbers = summarise_trials(results)
    length = episode_length(settings)
    numbers.update({"episode_length": length, "tasks": list(GAME_SPACE_TASKS),
                    "seeds": [jobs[0][2], jobs[-1][2]],
                    "definitions": {
                        "preference": "completed correct cycles in the expert's direction / "
                                      "completed correct cycles",
                        "cycle": "n consecutive moves between goals along sigma or sigma^-1 "
                                 "(n goals); a wrong move starts a new run",
                        "expert_present": f"cycles completed at steps <= {length // 2}",
                        "after_dropout": f"cycles completed at steps > {length // 2}"}})

    seed = eval_seed(settings.seed_base, CONDITION_SEED_OFFSET)
    tag = file_tag(policy.label)
    # The four condition episodes are the trajectory figures' source; with
    # recordings_per_section = 0 (the report's baselines) they are recorded to a
    # temporary folder and not kept.
    keep = settings.recordings_per_section > 0
    with tempfile.TemporaryDirectory(prefix="fidelity_") as scratch:
        folder = os.path.join(out_dir, "recordings") if keep else scratch
        record = {name: os.path.join(folder, f"fidelity_{tag}_{name}.mcap")
                  for name in CONDITIONS}
        condition_jobs = [(policy, CONDITION_TASK, seed, length, name, 0, record[name])
                          for name in CONDITIONS]
        condition_results = run_jobs(play_episode, condition_jobs, settings.workers,
                                     settings.progress, "fidelity conditions")
        numbers["condition_seed"] = seed
        numbers["conditions"] = {}
        for name, r in zip(CONDITIONS, condition_results):
            summary = summarise_condition(r)
            summary["recording"] = (os.path.relpath(summary["recording"], out_dir) if keep
                                    else None)
            numbers["conditions"][name] = summary
        figures = [os.path.join("figures", f"fidelity_{tag}_preference.png"),
                   os.path.join("figures", f"fidelity_{tag}_trajectories.png")]
        preference_figure(numbers, os.path.join(out_dir, figures[0]), policy.label)
        condition_figure(record, os.path.join(out_dir, figures[1]), policy.label)
        for name in CONDITIONS:
            figure = os.path.join("figures", f"fidelity_{tag}_{name}.png")
            condition_figure({name: record[name]}, os.path.join(out_dir, figure), policy.label)
            figures.append(figure)
    recordings = ([os.path.relpath(record[name], out_dir) for name in CONDITIONS] if keep
                  else [])
    return SectionResult(NAME, TITLE, numbers, _markdown(numbers), figures, recordings)


def compare(results: Mapping[str, SectionResult], out_dir: str) -> tuple[str, list[str]]:
    """One table of the preferences of several policies (labels -> their results)."""
    lines = ["| policy | preference, expert present | after dropout | cycles present / after |",
             "|---|---|---|---|"]
    for label, result in results.items():
        n = result.numbers
        lines.append(f"| {label} | {_percent(n['expert_present']['preference'])} | "
                     f"{_percent(n['after_dropout']['preference'])} | "
                     f"{n['expert_present']['cycles']} / {n['after_dropout']['cycles']} |")
    return "\n".join(lines), []
