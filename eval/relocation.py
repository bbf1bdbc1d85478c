"""Section "relocation": path or order? (the paper's open question; issue 15 item 1).

After the expert drops out, the goals move. An agent that remembered the *order* of the
goals (their colours) keeps scoring; one that remembered a *path* (the places the
expert went to) does not. Three conditions, each played in the same worlds (same seed:
the same world, game, expert and, up to the move, the same episode):

  none              nothing moves (the reference);
  new_positions     every goal, with its colour and its place in the rewarding order,
                    moves to a fresh position clear of the old goals (TaskParams
                    relocation="new_positions");
  permuted_colours  the control: the same positions, the goals (colours) permuted among
                    them, so that the old path now visits the colours in a wrong order
                    (relocation="permuted_colours").

Worlds: game space (flat, empty 23 m; 4, 5 and 6 goals in turn), the expert bot
present for the first trial (dropout "half") and the goals moving as it drops out.
Reported per condition: the agent's score after dropout (second trial), and that score
relative to the no-relocation condition's (ratio of the means over the same worlds;
undefined where the agent scores nothing after dropout without relocation, as a pure
follower does). The reference policies' answers are known: follow-and-remember (which
stores goal indices, i.e. the order) keeps about its score (relative ~ 1); the path
replayer (`--policy path`, goalcycle_suite.bots.baselines.PathReplayer) scores like it
without relocation and about nothing or less with it.
"""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import numpy as np

from goalcycle_suite import suite

from eval.common import (SEED_OFFSETS, PolicySpec, SectionResult, Settings, episode_length,
                         eval_seed, file_tag)
from eval.episodes import EpisodeObserver, run_episode
from eval.parallel import run_jobs
from eval.plotting import color, pyplot, save

NAME = "relocation"
TITLE = "Path or order? Goals relocated after the expert drops out"
SEED_OFFSET = SEED_OFFSETS["relocation"]  # world k: seed_base + 500_000 + k
TASKS = ("four_goals", "five_goals", "six_goals")  # world k: TASKS[k % 3]
CONDITIONS = ("none", "new_positions", "permuted_colours")
CONDITION_TITLES = {"none": "no relocation",
                    "new_positions": "same colours, new positions",
                    "permuted_colours": "same positions, colours permuted (control)"}
DEFAULT_WORLDS = 30
QUICK_WORLDS = 3
MIN_REFERENCE = 1.0   # points after dropout without relocation, for a relative score


class _PathReader(EpisodeObserver):
    """Every player's (x, y) per state, the goals before and after the move, the focal
    player's goal entries (step, goal, reward) and its score at the move."""

    def __init__(self, move_step: int):
        self.move_step = move_step

    def reset(self, env, timestep) -> None:
        snapshot = env.task.snapshot(env.physics)
        self.paths = [[p.position[:2].tolist() for p in snapshot.players]]
        self.goals_before = np.asarray(snapshot.goal_positions).tolist()
        self.goals_after = self.goals_before
        self.colors = np.asarray(snapshot.goal_colors).tolist()
        self.visible = [bool(snapshot.players[1].visible)] if len(snapshot.players) > 1 else []
        self.entries: list[tuple[int, int, float]] = []
        self.last = snapshot.players[0].last_goal
        self.scores_at_move = [0.0] * len(snapshot.players)

    def stepped(self, env, timestep, step: int) -> None:
        snapshot = env.task.snapshot(env.physics)
        self.paths.append([p.position[:2].tolist() for p in snapshot.players])
        if len(snapshot.players) > 1:
            self.visible.append(bool(snapshot.players[1].visible))
        me = snapshot.players[0]
        if me.last_goal is not None and (me.last_goal != self.last or timestep.reward):
            self.entries.append((step, int(me.last_goal), float(timestep.reward or 0.0)))
        self.last = me.last_goal
        if step == self.move_step - 1:  # the last state before the move
            self.scores_at_move = [float(p.score) for p in snapshot.players]
        if step == self.move_step:
            self.goals_after = np.asarray(snapshot.goal_positions).tolist()


def play_world(policy: PolicySpec, task: str, seed: int, length: int, relocation: str,
               record: str | None = None) -> dict[str, Any]:
    """One episode (module level and picklable, for run_jobs): the expert bot for the
    first half, then dropout and, unless `relocation` is "none", the goals moving."""
    if relocation not in CONDITIONS:
        raise ValueError(f"relocation={relocation!r} is not one of {CONDITIONS}")
    params = suite.task_params(task, coplayer="bot", dropout="half", episode_length=length,
                               relocation=relocation)
    move = length // 2 + 1  # TaskParams.relocation_at with the default relocation_step
    env = suite.build_environment(params, np.random.RandomState(eval_seed(seed)))
    reader = _PathReader(move)
    played = run_episode(policy, env, reader, record=record,
                         source=f"eval relocation: {policy.label}",
                         metadata={"relocation": relocation, "task": task, "seed": str(seed)})
    snapshot = played.snapshot
    final = [float(p.score) for p in snapshot.players]
    result = {"task": task, "seed": seed, "relocation": relocation, "length": length,
              "move_step": move, "num_goals": len(snapshot.goal_positions),
              "scores": final, "before": reader.scores_at_move[0],
              "after": final[0] - reader.scores_at_move[0],
              "expert_after": final[1] - reader.scores_at_move[1], "paths": reader.paths, "visible": reader.visible,
              "goals_before": reader.goals_before, "goals_after": reader.goals_after,
              "goal_colors": reader.colors, "goal_radius": float(snapshot.goal_radius),
              "world_size": float(snapshot.world_size), "entries": reader.entries,
              "recording": played.recording}
    return result


def jobs(policy: PolicySpec, settings: Settings, worlds: int) -> list[tuple]:
    if isinstance(worlds, bool) or not isinstance(worlds, int) or worlds < 1:
        raise ValueError(f"worlds={worlds!r} must be an integer >= 1")
    length = episode_length(settings)
    out = []
    for k in range(worlds):
        seed = eval_seed(settings.seed_base, SEED_OFFSET + k)
        for condition in CONDITIONS:
            out.append((policy, TASKS[k % len(TASKS)], seed, length, condition))
    return out


def _mean_std(values: Sequence[float]) -> dict[str, float | int]:
    values = [float(v) for v in values]
    if not values:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "n": len(values)}


def summarise(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per condition: the score before the move and after it, and the after-score
    relative to no relocation's (ratio of the means over the same worlds)."""
    by = {c: [r for r in results if r["relocation"] == c] for c in CONDITIONS}
    table = {}
    reference = float(np.mean([r["after"] for r in by["none"]])) if by["none"] else float("nan")
    for condition, rows in by.items():
        after = _mean_std([r["after"] for r in rows])
        # Undefined where the agent scores (almost) nothing after dropout anyway.
        relative = (after["mean"] / reference if rows and np.isfinite(reference)
                    and reference >= MIN_REFERENCE else None)
        table[condition] = {"before": _mean_std([r["before"] for r in rows]), "after": after,
                            "expert_after": _mean_std([r["expert_after"] for r in rows]),
                            "relative": relative, "worlds": len(rows)}
    worlds = sorted({r["seed"] for r in results})
    per_world = [{"seed": r["seed"], "task": r["task"], "relocation": r["relocation"],
                  "before": r["before"], "after": r["after"], "final": r["scores"]}
                 for r in results]
    return {"table": table, "worlds": per_world, "seeds": worlds,
            "reference_after": reference}


# ------------------------------------------------------------------ figures
def trajectory_figure(result: Mapping[str, Any], out_png: str, label: str, ax=None) -> str | None:
    """The world from above: the goals before the move (dashed rings) and after (filled),
    the expert's path while visible (red), the agent's before the move (light blue) and
    after it (dark blue, crosses at wrong goals)."""
    from matplotlib.patches import Circle
    plt = pyplot()
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(5.2, 5.2))
    w, r = result["world_size"], result["goal_radius"]
    before, after = np.asarray(result["goals_before"]), np.asarray(result["goals_after"])
    colors = [tuple(c) for c in result["goal_colors"]]
    moved = not np.allclose(before, after)
    for g, (centre, c) in enumerate(zip(after, colors)):
        ax.add_patch(Circle(centre[:2], r, facecolor=(*c, 0.45), edgecolor="black", lw=0.8))
        ax.text(centre[0], centre[1], str(g), ha="center", va="center", fontsize=8)
    if moved:
        for centre, c in zip(before, colors):
            ax.add_patch(Circle(centre[:2], r, facecolor="none", edgecolor=c, lw=1.4,
                                linestyle="--"))
    paths = np.asarray(result["paths"])  # (T + 1, players, 2)
    move = result["move_step"]
    ax.plot(paths[:move, 0, 0], paths[:move, 0, 1], color="#8fb8e8", lw=1.0,
            label="agent, expert present")
    ax.plot(paths[move - 1:, 0, 0], paths[move - 1:, 0, 1], color="#1f4e9c", lw=1.6,
            label=f"agent after dropout ({result['after']:+g})")
    if paths.shape[1] > 1 and result["visible"]:
        visible = np.flatnonzero(result["visible"])
        if len(visible):
            last = int(visible[-1]) + 1
            ax.plot(paths[:last, 1, 0], paths[:last, 1, 1], color="#d62728", lw=1.0,
                    alpha=0.8, label="expert while visible")
    for step, goal, reward in result["entries"]:
        if step >= move and reward < 0:
            ax.plot(*paths[step, 0], marker="X", color="black", markersize=7, zorder=4)
    ax.set_xlim(-w / 2, w / 2)
    ax.set_ylim(-w / 2, w / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"{label}: {CONDITION_TITLES[result['relocation']]}\n"
                 f"{result['task']}, seed {result['seed']}; dashed: goals before the move",
                 fontsize=8)
    ax.legend(fontsize=6, loc="lower left", framealpha=0.7)
    if own:
        fig.tight_layout(rect=(0, 0, 1, 0.96))
        return save(fig, out_png)
    return None


def trajectories_figure(results: Sequence[Mapping[str, Any]], out_png: str, label: str) -> str:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(results), figsize=(5.0 * len(results), 5.2), squeeze=False)
    for ax, result in zip(axes[0], results):
        trajectory_figure(result, "", label, ax=ax)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return save(fig, out_png)


def scores_figure(tables: Mapping[str, Mapping[str, Any]], out_png: str) -> str:
    """Mean score after dropout (± std over worlds) per condition, one bar per policy;
    the relative score above each bar."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.6, 4.6))
    labels = list(tables)
    width = 0.8 / max(1, len(labels))
    x = np.arange(len(CONDITIONS))
    for k, label in enumerate(labels):
        cells = [tables[label][c] for c in CONDITIONS]
        means = [c["after"]["mean"] for c in cells]
        stds = [c["after"]["std"] for c in cells]
        xs = x + (k - (len(labels) - 1) / 2) * width
        ax.bar(xs, means, width, yerr=stds, capsize=3, color=color(k), label=label,
               edgecolor="black", linewidth=0.5)
        for xi, m, c in zip(xs, means, cells):
            text = "n/a" if c["relative"] is None else f"{c['relative']:.2f}"
            ax.text(xi, max(m, 0) + 0.3, text, ha="center", fontsize=7)
    ax.axhline(0, color="black", linewidth=0.6)
    ax.set_xticks(x, [CONDITION_TITLES[c].replace(" (control)", "\n(control)") for c in CONDITIONS],
                  fontsize=8)
    ax.set_ylabel("score after dropout (2nd trial)")
    ax.set_title("Goals relocated after dropout: score, and relative to no relocation",
                 fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, out_png)


# ------------------------------------------------------------------ the section
def _tag(policy: PolicySpec) -> str:
    return file_tag(policy.label)


def _fmt(cell: Mapping[str, Any], digits: int = 1) -> str:
    if cell["n"] == 0:
        return "n/a"
    return f"{cell['mean']:.{digits}f} ± {cell['std']:.{digits}f}"


def table_markdown(table: Mapping[str, Any]) -> str:
    lines = ["| condition | worlds | score, expert present | score after dropout | "
             "relative to no relocation | expert after dropout (hidden) |",
             "|---|---:|---:|---:|---:|---:|"]
    for condition in CONDITIONS:
        c = table[condition]
        relative = "n/a" if c["relative"] is None else f"{c['relative']:.2f}"
        lines.append(f"| {CONDITION_TITLES[condition]} | {c['worlds']} | {_fmt(c['before'])} | "
                     f"{_fmt(c['after'])} | {relative} | {_fmt(c['expert_after'])} |")
    return "\n".join(lines)


def run(policy: PolicySpec, settings: Settings, out_dir: str, *,
        worlds: int | None = None) -> SectionResult:
    """The section: `worlds` worlds (default 30, quick 3), each played in the three
    conditions; a scores figure and one trajectory figure per condition (world 0)."""
    if worlds is None:
        worlds = QUICK_WORLDS if settings.quick else DEFAULT_WORLDS
    job_list = jobs(policy, settings, worlds)
    results = run_jobs(play_world, job_list, settings.workers, settings.progress,
                       "relocation episodes")
    numbers = summarise(results)
    numbers.update({"episode_length": episode_length(settings), "tasks": list(TASKS),
                    "conditions": list(CONDITIONS),
                    "definitions": {
                        "after": "the agent's score gained after the move (the second "
                                 "trial, the expert hidden)",
                        "relative": "mean after-score of the condition / mean after-score "
                                    "without relocation, over the same worlds"}})
    numbers["summary"] = {
        "score after dropout, no relocation": numbers["table"]["none"]["after"]["mean"],
        **{f"relative score: {c}": numbers["table"][c]["relative"] for c in CONDITIONS[1:]}}
    tag = _tag(policy)
    example = [r for r in results if r["seed"] == numbers["seeds"][0]]
    figures = [os.path.join("figures", f"relocation_{tag}_scores.png"),
               os.path.join("figures", f"relocation_{tag}_trajectories.png")]
    scores_figure({policy.label: numbers["table"]}, os.path.join(out_dir, figures[0]))
    trajectories_figure(example, os.path.join(out_dir, figures[1]), policy.label)
    for result in example:
        figure = os.path.join("figures", f"relocation_{tag}_{result['relocation']}.png")
        trajectory_figure(result, os.path.join(out_dir, figure), policy.label)
        figures.append(figure)
    recordings = []
    if settings.recordings_per_section > 0:
        seed, task = example[0]["seed"], example[0]["task"]
        record_jobs = [(policy, task, seed, episode_length(settings), c,
                        os.path.join(out_dir, "recordings", f"relocation_{tag}_{c}.mcap"))
                       for c in CONDITIONS[:max(1, settings.recordings_per_section)]]
        recorded = run_jobs(play_world, record_jobs, settings.workers, settings.progress,
                            "relocation recordings")
        recordings = [os.path.relpath(r["recording"], out_dir) for r in recorded]
    markdown = "\n\n".join([
        f"After the expert drops out (dropout \"half\", {numbers['episode_length']}-step "
        f"episodes) the goals move: the same colours at new positions, or (the control) "
        f"the same positions with the colours permuted. An agent that remembered the order "
        f"of colours keeps scoring, one that remembered a path does not. {worlds} "
        f"game-space worlds ({', '.join(TASKS)} in turn), seeds {numbers['seeds'][0]}.."
        f"{numbers['seeds'][-1]}, each played in all three conditions; mean ± std over worlds.",
        table_markdown(numbers["table"]),
        "The relative score is the condition's mean score after dropout over the "
        "no-relocation condition's (n/a where the latter is under 1 point, as a pure follower's is). The expert goes "
        "on playing unseen after it drops out and replans to the moved goals: its score "
        "shows the moved world is as playable.",
        f"![scores]({figures[0]})", f"![trajectories]({figures[1]})"])
    return SectionResult(NAME, TITLE, numbers, markdown, figures, recordings)


def compare(results: Mapping[str, SectionResult], out_dir: str) -> tuple[str, list[str]]:
    """The policies side by side: score after dropout and relative score per condition."""
    labels = list(results)
    lines = ["| policy | " + " | ".join(CONDITION_TITLES[c] for c in CONDITIONS) + " |",
             "|---|" + "---:|" * len(CONDITIONS)]
    for label in labels:
        table = results[label].numbers["table"]
        cells = []
        for c in CONDITIONS:
            relative = table[c]["relative"]
            cells.append(f"{table[c]['after']['mean']:.1f}"
                         + ("" if c == "none" else
                            f" ({'n/a' if relative is None else f'{relative:.2f}'})"))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    fig = os.path.join("figures", "relocation_compared.png")
    scores_figure({l: results[l].numbers["table"] for l in labels}, os.path.join(out_dir, fig))
    return ("Score after dropout (relative to no relocation):\n\n" + "\n".join(lines)
            + f"\n\n![relocation compared]({fig})", [fig])
