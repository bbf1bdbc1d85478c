"""Section "selectivity": whom does the agent learn from? (issue 15 item 2)

Several co-players at once (TaskParams.num_coplayers > 1, coplayer_roles): player 1
demonstrates a rewarding order (the expert), the others are distractors:

  wrong    an incorrect full cycle (a cyclic order of every goal that pays -1 moves);
  noisy    the *other* rewarding order (sigma^-1 when the expert shows sigma), with a
           random action at rate distractor_noise (0.5): rewarding, but a worse teacher;
  random   random actions only.

Distractor sets: "wrong", "noisy", "random" (the expert and one distractor) and "all"
(the expert and all three). Game-space worlds (flat, empty 23 m; 4, 5 and 6 goals in
turn); trials come in pairs in one world, the expert showing sigma, then sigma^-1.

Following. Which co-player's route the agent's completed cycles follow: the two-option
fidelity generalised to k demonstrators. A cycle along route R is n consecutive moves
between goals along R's directed edges (n goals; eval.fidelity's cycles, for any cyclic
order); each completed cycle is credited to the co-player(s) whose route it follows.
Reported as the share of the agent's credited cycles per co-player, without dropout
(co-players present all episode) and with dropout "half" (while present; after they
dropped out: what it remembered).

CT with a distractor present. The paper's CT (goalcycle_suite.metrics) with the expert
and the distractor(s) in the world, E the expert's score, for each set and the expert
alone; the co-players drop out together.

The privileged reference policies follow player 1 by construction (follower,
follow-and-remember), so they credit the expert with every cycle: the section is proven
on them, and on an independent policy (the solo oracle, whose cycles follow a
rewarding order of its own choosing).
"""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import numpy as np

from goalcycle_suite import suite
from goalcycle_suite.metrics import cultural_transmission
from goalcycle_suite.coplayers import role_coplayer

from eval.common import (SEED_OFFSETS, PolicySpec, SectionResult, Settings, episode_length,
                         eval_seed, file_tag)
from eval.episodes import EpisodeObserver, run_episode
from eval.parallel import run_jobs
from eval.plotting import color, pyplot, save

NAME = "selectivity"
TITLE = "Selectivity: whom does the agent learn from?"
SEED_OFFSET = SEED_OFFSETS["selectivity"]        # following pair k: seed_base + 600_000 + k
CT_SEED_OFFSET = SEED_OFFSETS["selectivity/ct"]  # CT world k: seed_base + 650_000 + k
TASKS = ("four_goals", "five_goals", "six_goals")
DISTRACTOR_SETS = {"wrong": ("expert", "wrong"), "noisy": ("expert", "noisy"),
                   "random": ("expert", "random"),
                   "all": ("expert", "wrong", "noisy", "random")}
CT_SETS = {"alone": ("expert",), **DISTRACTOR_SETS}
DROPOUTS = ("no", "half")
DEFAULT_PAIRS, QUICK_PAIRS = 10, 1
DEFAULT_CT_WORLDS, QUICK_CT_WORLDS = 10, 1


# ------------------------------------------------------------------ pure core
def route_cycles(entries: Sequence[tuple[int, int]],
                 routes: Sequence[Sequence[int] | None]) -> list[tuple[int, int]]:
    """(step, j) for every cycle of `entries` along route j: len(route) consecutive moves
    (between distinct goals) along route j's directed edges, counted per route
    independently (a move off a route restarts that route's run). Routes that are None
    (a random player) have no cycles."""
    successors = [None if r is None else
                  {int(a): int(r[(i + 1) % len(r)]) for i, a in enumerate(r)} for r in routes]
    runs = [0] * len(routes)
    cycles: list[tuple[int, int]] = []
    previous = None
    for step, goal in entries:
        goal = int(goal)
        if previous is None or goal == previous:
            previous = goal
            continue
        for j, successor in enumerate(successors):
            if successor is None:
                continue
            if successor.get(previous) == goal:
                runs[j] += 1
                if runs[j] == len(successor):
                    cycles.append((int(step), j))
                    runs[j] = 0
            else:
                runs[j] = 0
        previous = goal
    return cycles


def shares(cycles: Sequence[tuple[int, int]], players: int, first: int = 0,
           last: int | None = None) -> dict[str, Any]:
    """Cycles completed in steps [first, last] per co-player j (0-based among the
    co-players) and their shares of all credited cycles (None without a cycle)."""
    counts = [0] * players
    for step, j in cycles:
        if step >= first and (last is None or step <= last):
            counts[j] += 1
    total = sum(counts)
    return {"cycles": counts, "total": total,
            "shares": [None if total == 0 else c / total for c in counts]}


# ------------------------------------------------------------------ episodes
class _EntryReader(EpisodeObserver):
    def reset(self, env, timestep) -> None:
        snapshot = env.task.snapshot(env.physics)
        self.last = snapshot.players[0].last_goal
        self.entries: list[tuple[int, int]] = []
        self.last_visible = 0

    def stepped(self, env, timestep, step: int) -> None:
        snapshot = env.task.snapshot(env.physics)
        me = snapshot.players[0]
        if me.last_goal is not None and me.last_goal != self.last:
            self.entries.append((step, int(me.last_goal)))
        self.last = me.last_goal
        if snapshot.players[1].visible:
            self.last_visible = step


def play_episode(policy: PolicySpec, task: str, seed: int, length: int, roles: tuple[str, ...],
                 direction: int, dropout: str) -> dict[str, Any]:
    """One episode (module level, picklable): the co-players of `roles`, the expert
    showing `direction` (0 sigma, 1 sigma^-1) and a noisy one the other."""
    params = suite.task_params(task, coplayer="bot", num_coplayers=len(roles),
                               coplayer_roles=roles, dropout=dropout, episode_length=length)
    bots = [role_coplayer(role, params, direction=(1 - direction) if role == "noisy"
                          else direction) for role in roles]
    env = suite.build_environment(params, np.random.RandomState(eval_seed(seed)),
                                  coplayer_controllers=bots)
    reader = _EntryReader()
    played = run_episode(policy, env, reader)
    routes = [None if role == "random" else tuple(int(g) for g in bot.route)
              for role, bot in zip(roles, bots)]
    return {"task": task, "seed": seed, "roles": list(roles), "direction": direction,
            "dropout": dropout, "length": length, "routes": routes,
            "entries": reader.entries, "last_visible_step": reader.last_visible,
            "scores": [float(p.score) for p in played.snapshot.players]}


def following_jobs(policy, settings: Settings, pairs: int) -> list[tuple]:
    length = episode_length(settings)
    jobs = []
    for name, roles in DISTRACTOR_SETS.items():
        for k in range(pairs):
            seed = eval_seed(settings.seed_base, SEED_OFFSET + k)
            for dropout in DROPOUTS:
                for direction in (0, 1):
                    jobs.append((policy, TASKS[k % 3], seed, length, roles, direction, dropout))
    return jobs


def ct_jobs(policy, settings: Settings, worlds: int) -> list[tuple]:
    length = episode_length(settings)
    jobs = []
    for name, roles in CT_SETS.items():
        for k in range(worlds):
            seed = eval_seed(settings.seed_base, CT_SEED_OFFSET + k)
            for dropout in ("no", "full", "half"):
                jobs.append((policy, TASKS[k % 3], seed, length, roles, k % 2, dropout))
    return jobs


# ------------------------------------------------------------------ summaries
def summarise_following(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, roles in DISTRACTOR_SETS.items():
        cells = {}
        for dropout in DROPOUTS:
            chosen = [r for r in results if tuple(r["roles"]) == roles and r["dropout"] == dropout]
            phases = {"episode": (0, None)} if dropout == "no" else {}
            total = {}
            for r in chosen:
                cycles = route_cycles(r["entries"], r["routes"])
                boundary = r["last_visible_step"]
                ranges = (phases if dropout == "no" else
                          {"present": (0, boundary), "after dropout": (boundary + 1, None)})
                for phase, (first, last) in ranges.items():
                    s = shares(cycles, len(roles), first, last)
                    total[phase] = [a + b for a, b in zip(total.get(phase, [0] * len(roles)),
                                                          s["cycles"])]
            for phase, counts in total.items():
                n = sum(counts)
                cells[f"dropout {dropout}, {phase}"] = {
                    "cycles": counts, "total": n,
                    "shares": [None if n == 0 else c / n for c in counts]}
        out[name] = {"roles": list(roles), "phases": cells, "episodes": sum(
            tuple(r["roles"]) == roles for r in results)}
    return out


def summarise_ct(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    out = {}
    for name, roles in CT_SETS.items():
        rows = [r for r in results if tuple(r["roles"]) == roles]
        worlds = sorted({r["seed"] for r in rows})
        values, experts = [], []
        for seed in worlds:
            by = {r["dropout"]: r for r in rows if r["seed"] == seed}
            expert = by["no"]["scores"][1]
            experts.append(expert)
            if expert > 0:
                values.append(cultural_transmission(expert, by["no"]["scores"][0],
                                                    by["full"]["scores"][0],
                                                    by["half"]["scores"][0]))
        out[name] = {"roles": list(roles), "worlds": len(worlds),
                     "E": float(np.mean(experts)) if experts else float("nan"),
                     "CT": {"mean": float(np.mean(values)) if values else float("nan"),
                            "std": float(np.std(values)) if values else float("nan"),
                            "n": len(values)},
                     "undefined": len(worlds) - len(values)}
    return out


# ------------------------------------------------------------------ figures
def following_figure(following: Mapping[str, Any], out_png: str, label: str) -> str:
    """Stacked bars: the share of the agent's cycles credited to each co-player, per
    distractor set and phase."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(following), figsize=(3.6 * len(following), 3.8),
                             squeeze=False, sharey=True)
    role_colors = {"expert": color(0), "wrong": color(3), "noisy": color(1), "random": color(7)}
    for ax, (name, entry) in zip(axes[0], following.items()):
        phases = list(entry["phases"])
        for x, phase in enumerate(phases):
            cell = entry["phases"][phase]
            bottom = 0.0
            for role, share in zip(entry["roles"], cell["shares"]):
                value = 0.0 if share is None else 100 * share
                ax.bar(x, value, 0.7, bottom=bottom, color=role_colors[role],
                       edgecolor="black", linewidth=0.5,
                       label=role if x == 0 else None)
                bottom += value
            ax.text(x, 102, f"{cell['total']}", ha="center", fontsize=7)
        ax.set_xticks(range(len(phases)), [p.replace("dropout ", "").replace(", ", "\n")
                                           for p in phases], fontsize=7)
        ax.set_title(f"expert + {name}", fontsize=9)
        ax.set_ylim(0, 112)
    axes[0][0].set_ylabel("share of the agent's cycles (%)")
    handles, labels = [], []
    for ax in axes[0]:
        for h, l in zip(*ax.get_legend_handles_labels()):
            if l not in labels:
                handles.append(h)
                labels.append(l)
    axes[0][-1].legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1))
    fig.suptitle(f"{label}: whose route the completed cycles follow (numbers: cycles)",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return save(fig, out_png)


def ct_figure(tables: Mapping[str, Mapping[str, Any]], out_png: str) -> str:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.8, 3.6))
    names = list(CT_SETS)
    labels = list(tables)
    width = 0.8 / max(1, len(labels))
    x = np.arange(len(names))
    for k, label in enumerate(labels):
        means = [tables[label][n]["CT"]["mean"] for n in names]
        stds = [tables[label][n]["CT"]["std"] if tables[label][n]["CT"]["n"] > 1 else 0.0
                for n in names]
        ax.bar(x + (k - (len(labels) - 1) / 2) * width, means, width, yerr=stds, capsize=3,
               color=color(k), label=label, edgecolor="black", linewidth=0.5)
    ax.axhline(0, color="black", linewidth=0.6)
    ax.set_xticks(x, ["expert alone" if n == "alone" else f"+ {n}" for n in names])
    ax.set_ylabel("CT")
    ax.set_title("CT with distractors present", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, out_png)


# ------------------------------------------------------------------ the section
def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.0f}%"


def _markdown(numbers: Mapping[str, Any]) -> str:
    lines = [f"Several co-players at once: player 1 the expert (a rewarding order), the "
             f"others distractors (wrong: an incorrect full cycle; noisy: the other "
             f"rewarding order with random actions at rate {numbers['distractor_noise']}; "
             f"random: random actions). {numbers['episode_length']}-step episodes in "
             f"game-space worlds; {numbers['pairs']} world(s) per set, each played with the "
             f"expert showing sigma and sigma^-1, without dropout and with dropout \"half\".",
             "", "Share of the agent's completed cycles that follow each co-player's route "
             "(cycles in brackets):", "",
             "| co-players | phase | " + " | ".join(["expert", "distractor(s)"]) + " | cycles |",
             "|---|---|---:|---:|---:|"]
    for name, entry in numbers["following"].items():
        for phase, cell in entry["phases"].items():
            others = ", ".join(f"{role} {_pct(s)}" for role, s in
                               zip(entry["roles"][1:], cell["shares"][1:]))
            lines.append(f"| expert + {name} | {phase} | {_pct(cell['shares'][0])} | "
                         f"{others} | {cell['total']} |")
    lines += ["", "CT with the distractors present (E: the expert's score):", "",
              "| co-players | worlds | E | CT |", "|---|---:|---:|---:|"]
    for name, cell in numbers["ct"].items():
        ct = ("n/a" if cell["CT"]["n"] == 0 else
              f"{cell['CT']['mean']:.2f} ± {cell['CT']['std']:.2f}")
        if cell["undefined"]:
            ct += f" ({cell['undefined']} with E = 0)"
        who = "expert alone" if name == "alone" else f"expert + {name}"
        lines.append(f"| {who} | {cell['worlds']} | {cell['E']:.1f} | {ct} |")
    return "\n".join(lines)


def run(policy: PolicySpec, settings: Settings, out_dir: str, *, pairs: int | None = None,
        ct_worlds: int | None = None) -> SectionResult:
    pairs = pairs or (QUICK_PAIRS if settings.quick else DEFAULT_PAIRS)
    ct_worlds = ct_worlds or (QUICK_CT_WORLDS if settings.quick else DEFAULT_CT_WORLDS)
    follow = run_jobs(play_episode, following_jobs(policy, settings, pairs), settings.workers,
                      settings.progress, "selectivity episodes")
    ct = run_jobs(play_episode, ct_jobs(policy, settings, ct_worlds), settings.workers,
                  settings.progress, "selectivity CT episodes")
    numbers = {"following": summarise_following(follow), "ct": summarise_ct(ct),
               "pairs": pairs, "ct_worlds": ct_worlds,
               "episode_length": episode_length(settings),
               "distractor_noise": suite.task_params("four_goals").distractor_noise,
               "seeds": sorted({r["seed"] for r in follow + ct})}
    numbers["summary"] = {
        **{f"expert share, {n}, dropout half, after dropout":
           e["phases"]["dropout half, after dropout"]["shares"][0]
           for n, e in numbers["following"].items()},
        **{f"CT, {n}": c["CT"]["mean"] for n, c in numbers["ct"].items()}}
    tag = file_tag(policy.label)
    figures = [os.path.join("figures", f"selectivity_{tag}_following.png"),
               os.path.join("figures", f"selectivity_{tag}_ct.png")]
    following_figure(numbers["following"], os.path.join(out_dir, figures[0]), policy.label)
    ct_figure({policy.label: numbers["ct"]}, os.path.join(out_dir, figures[1]))
    markdown = _markdown(numbers) + "\n\n" + "\n\n".join(f"![{f}]({f})" for f in figures)
    return SectionResult(NAME, TITLE, numbers, markdown, figures, [])


def compare(results: Mapping[str, SectionResult], out_dir: str) -> tuple[str, list[str]]:
    labels = list(results)
    lines = ["| co-players | " + " | ".join(f"{l}: expert share after dropout / CT"
                                            for l in labels) + " |",
             "|---|" + "---:|" * len(labels)]
    for name in CT_SETS:
        cells = []
        for label in labels:
            n = results[label].numbers
            share = (None if name == "alone" else
                     n["following"][name]["phases"]["dropout half, after dropout"]["shares"][0])
            ct = n["ct"][name]["CT"]
            cells.append(f"{'–' if name == 'alone' else _pct(share)} / "
                         f"{'n/a' if ct['n'] == 0 else format(ct['mean'], '.2f')}")
        lines.append(f"| {'expert alone' if name == 'alone' else 'expert + ' + name} | "
                     + " | ".join(cells) + " |")
    fig = os.path.join("figures", "selectivity_ct_compared.png")
    ct_figure({l: results[l].numbers["ct"] for l in labels}, os.path.join(out_dir, fig))
    return "\n".join(lines) + f"\n\n![selectivity CT compared]({fig})", [fig]
