"""Section "recall": score per contiguous trial after the expert has gone (paper: "Recall",
Figure recall_analysis).

One episode of K trials of `trial_steps` (900) steps each (the paper: 4 trials, 3600
steps); the world, the players and the game are not reset between trials. The expert is
present in the first trial only (dropout "half" with `dropout_step` = one trial), and
each player's score is bucketed per trial from the task's snapshot at the trial ends.
Two experts, both in the 4-goal probe tasks' worlds (flat, empty, 32 m):

  bot          the expert bot, in fresh worlds from held-out seeds;
  human proxy  the empty 4-goal probes, their recorded demonstrations replayed.

A demonstration is 1800 steps long; past its end a replay co-player holds its last
pose (goalcycle_suite.bots.replay) and scores no more. It has dropped out after the
first trial anyway, so the agent never sees it then; the section checks that the
expert was visible for exactly the first trial of every episode.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping

import numpy as np

from goalcycle_suite import probes, seeds

from eval import plotting
from eval.common import (SEED_OFFSETS, PolicySpec, SectionResult, Settings, episode_length,
                         eval_seed)
from eval.episodes import EpisodeSpec, play, record_path
from eval.parallel import run_jobs

NAME = "recall"
TITLE = "Recall"
SEED_OFFSET = SEED_OFFSETS["recall"]  # bot world k: seed_base + SEED_OFFSET + k
EXPERTS = ("bot", "human proxy")
HUMAN_PROBES = tuple(p.name for p in probes.PROBES.values()
                     if not p.complex and p.num_goals == 4)


@dataclasses.dataclass(frozen=True)
class RecallConfig:
    trials: int = 4
    bot_seeds: int = 8
    human_probes: int = len(HUMAN_PROBES)
    experts: tuple[str, ...] = EXPERTS

    def __post_init__(self):
        if not 2 <= self.trials <= 100:
            raise ValueError(f"trials={self.trials!r} must be in [2, 100] (the expert is "
                             "present in the first only)")
        if self.bot_seeds < 1:
            raise ValueError(f"bot_seeds={self.bot_seeds!r} must be >= 1")
        if not 1 <= self.human_probes <= len(HUMAN_PROBES):
            raise ValueError(f"human_probes={self.human_probes!r} must be in "
                             f"[1, {len(HUMAN_PROBES)}] (the empty 4-goal probes)")
        for expert in self.experts:
            if expert not in EXPERTS:
                raise ValueError(f"expert {expert!r} is not one of {EXPERTS}")

    @classmethod
    def for_settings(cls, settings: Settings) -> "RecallConfig":
        return cls(bot_seeds=1, human_probes=1) if settings.quick else cls()


def episode_specs(config: RecallConfig, settings: Settings) -> list[tuple[str, str, EpisodeSpec]]:
    """[(expert, world name, spec)] of the section's episodes."""
    trial = settings.trial_steps
    timing = {"episode_length": episode_length(settings, config.trials), "dropout": "half",
              "dropout_step": trial}
    marks = [trial * (k + 1) for k in range(config.trials)]
    out = []
    if "bot" in config.experts:
        reference = probes.get_probe(HUMAN_PROBES[0])
        for k in range(config.bot_seeds):
            seed = eval_seed(settings.seed_base, SEED_OFFSET + k)
            kwargs = {**dict(reference.overrides), "random": seed, "coplayer": "bot", **timing}
            out.append(("bot", f"seed {seed}", EpisodeSpec(reference.task, kwargs, marks)))
    if "human proxy" in config.experts:
        for name in HUMAN_PROBES[:config.human_probes]:
            probe = probes.get_probe(name)
            if trial > probes.DEMONSTRATION_STEPS:
                raise ValueError(f"trial_steps={trial} exceeds the demonstrations' "
                                 f"{probes.DEMONSTRATION_STEPS} steps")
            kwargs = probe.task_kwargs(coplayer="replay", replay_path=str(probe.demonstration_path),
                                       replay_player=0, **timing)
            out.append(("human proxy", name, EpisodeSpec(probe.task, kwargs, marks)))
    return out


def per_trial(result, trials: int, trial: int, player: int = 0) -> list[float]:
    """A player's score in each trial: differences of the cumulative score at trial ends."""
    cumulative = [0.0] + [result.score(trial * (k + 1), player) for k in range(trials)]
    return [cumulative[k + 1] - cumulative[k] for k in range(trials)]


def evaluate(policy: PolicySpec, settings: Settings, config: RecallConfig | None = None,
             out_dir: str | None = None) -> dict[str, Any]:
    config = config or RecallConfig.for_settings(settings)
    trial = settings.trial_steps
    specs = episode_specs(config, settings)
    results = run_jobs(play, [(policy, s) for _, _, s in specs], settings.workers,
                       settings.progress, "recall episodes")
    episodes = []
    for (expert, name, spec), result in zip(specs, results):
        if result.visible_steps != trial or result.last_visible_step != trial:
            raise RuntimeError(f"recall episode {name}: the expert was visible for "
                               f"{result.visible_steps} steps (last at step "
                               f"{result.last_visible_step}); expected the first trial, "
                               f"{trial} steps")
        episodes.append({"expert": expert, "world": name, "seed": spec.seed,
                         "crossings": result.crossings,
                         "agent": per_trial(result, config.trials, trial, 0),
                         "expert_score": per_trial(result, config.trials, trial, 1)})
    table = {}
    for expert in config.experts:
        rows = [e for e in episodes if e["expert"] == expert]
        agent = np.array([e["agent"] for e in rows], dtype=float)
        first = agent[:, 0]
        table[expert] = {
            "episodes": len(rows),
            "agent_mean": agent.mean(axis=0).tolist(), "agent_std": agent.std(axis=0).tolist(),
            "expert_trial1_mean": float(np.mean([e["expert_score"][0] for e in rows])),
            "expert_trial1_std": float(np.std([e["expert_score"][0] for e in rows])),
            # Score after the expert has gone, per trial, relative to the first trial's.
            "retention": (float(agent[:, 1:].mean() / first.mean()) if first.mean() > 0
                          else None),
        }
    recordings = []
    if out_dir is not None and settings.recordings_per_section:
        recordings = _record(policy, settings, specs, out_dir)
    return {"config": dataclasses.asdict(config), "trial_steps": trial,
            "episode_length": config.trials * trial, "episodes": episodes, "table": table,
            "seeds": sorted({e["seed"] for e in episodes if not seeds.is_probe_seed(e["seed"])}),
            "probe_seeds": sorted({e["seed"] for e in episodes if seeds.is_probe_seed(e["seed"])}),
            "recordings": recordings}


def _record(policy, settings, specs, out_dir) -> list[str]:
    """One recorded episode per expert (quick: two shortened trials of 150 steps)."""
    picks, seen = [], set()
    for expert, name, spec in specs:
        if expert not in seen:
            seen.add(expert)
            picks.append((expert, name, spec))
    jobs = []
    for expert, name, spec in picks[:settings.recordings_per_section]:
        if settings.quick:
            short = min(settings.trial_steps, 150)
            spec = spec.replace(episode_length=2 * short, dropout_step=short, marks=())
        jobs.append((policy, spec.replace(record=record_path(
            out_dir, f"recall_{expert.replace(' ', '_')}_{name.replace(' ', '_')}"))))
    results = run_jobs(play, jobs, settings.workers, settings.progress, "recall recordings")
    return [os.path.relpath(r.recording, out_dir) for r in results]


# ---- presentation ---------------------------------------------------------------------


def summary(numbers: Mapping[str, Any]) -> dict[str, float]:
    out = {}
    for expert, row in numbers["table"].items():
        for k, mean in enumerate(row["agent_mean"]):
            out[f"{expert}: trial {k + 1}"] = mean
        out[f"{expert}: retention"] = row["retention"]
    return out


def table_markdown(table: Mapping[str, Any], trials: int) -> str:
    head = " | ".join(f"trial {k + 1}" for k in range(trials))
    lines = [f"| expert | episodes | expert, trial 1 | {head} | retention |",
             "|---|---:|---:|" + "---:|" * trials + "---:|"]
    for expert, row in table.items():
        cells = " | ".join(f"{m:.1f} ± {s:.1f}" for m, s in zip(row["agent_mean"], row["agent_std"]))
        retention = "n/a" if row["retention"] is None else f"{row['retention']:.2f}"
        lines.append(f"| {expert} | {row['episodes']} | {row['expert_trial1_mean']:.1f} | "
                     f"{cells} | {retention} |")
    return "\n".join(lines)


def figure(tables: Mapping[str, Mapping[str, Any]], trials: int, path: str,
           trial_steps: int = 900) -> None:
    """Score per trial, one panel per expert: bars (one policy) or lines (several); the
    first trial (expert present) shaded, the expert's own first-trial score dotted."""
    plt = plotting.pyplot()
    experts = [e for e in EXPERTS if any(e in t for t in tables.values())]
    fig, axes = plt.subplots(1, len(experts), figsize=(4.5 * len(experts), 3.6), squeeze=False,
                             sharey=True)
    x = np.arange(1, trials + 1)
    for ax, expert in zip(axes[0], experts):
        ax.axvspan(0.5, 1.5, color="gold", alpha=0.15, label="expert present")
        for k, (label, table) in enumerate(tables.items()):
            row = table.get(expert)
            if row is None:
                continue
            if len(tables) == 1:
                ax.bar(x, row["agent_mean"], 0.6, yerr=row["agent_std"], capsize=3,
                       color=plotting.color(0), edgecolor="black", linewidth=0.5, label=label)
            else:
                ax.errorbar(x, row["agent_mean"], yerr=row["agent_std"], marker="o", capsize=3,
                            color=plotting.color(k), label=label)
        expert_score = next(iter(t[expert]["expert_trial1_mean"] for t in tables.values()
                                 if expert in t))
        ax.axhline(expert_score, color="black", linestyle=":", linewidth=1.0,
                   label="expert, trial 1")
        ax.set_xticks(x, [str(k) for k in x])
        ax.set_xlabel(f"trial ({trial_steps} steps each)")
        ax.set_title(f"expert: {expert}")
    axes[0][0].set_ylabel("score per trial")
    axes[0][-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    plotting.save(fig, path)


def run(policy: PolicySpec, settings: Settings, out_dir: str) -> SectionResult:
    numbers = evaluate(policy, settings, out_dir=out_dir)
    recordings = numbers.pop("recordings")
    numbers["summary"] = summary(numbers)
    trials = numbers["config"]["trials"]
    fig = os.path.join("figures", "recall.png")
    figure({policy.label: numbers["table"]}, trials, os.path.join(out_dir, fig),
           numbers["trial_steps"])
    bot_seeds = [e["seed"] for e in numbers["episodes"] if e["expert"] == "bot"]
    human = [e["world"] for e in numbers["episodes"] if e["expert"] == "human proxy"]
    markdown = "\n\n".join([
        f"{trials} contiguous trials of {numbers['trial_steps']} steps in one "
        f"{numbers['episode_length']}-step episode; the expert is present in trial 1 only. "
        f"Score per trial, mean ± std over episodes; retention = the mean score per trial "
        f"after dropout over the trial-1 score (a follower ≈ 0, perfect recall ≈ 1).",
        table_markdown(numbers["table"], trials),
        f"Bot worlds (4-goal probe parameters): seeds {', '.join(map(str, bot_seeds)) or 'none'}. "
        f"Human-proxy demonstrations: {', '.join(human) or 'none'}.",
        f"![Score per trial]({fig})"])
    return SectionResult(NAME, TITLE, numbers, markdown, [fig], recordings)


def compare(results: Mapping[str, SectionResult], out_dir: str) -> tuple[str, list[str]]:
    labels = list(results)
    trials = results[labels[0]].numbers["config"]["trials"]
    lines = ["| expert | trial | " + " | ".join(labels) + " |",
             "|---|---:|" + "---:|" * len(labels)]
    for expert in results[labels[0]].numbers["table"]:
        for k in range(trials):
            cells = []
            for label in labels:
                row = results[label].numbers["table"].get(expert)
                cells.append("–" if row is None else
                             f"{row['agent_mean'][k]:.1f} ± {row['agent_std'][k]:.1f}")
            lines.append(f"| {expert} | {k + 1} | " + " | ".join(cells) + " |")
    fig = os.path.join("figures", "recall_compared.png")
    figure({l: results[l].numbers["table"] for l in labels}, trials, os.path.join(out_dir, fig),
           results[labels[0]].numbers["trial_steps"])
    return "Score per trial (mean ± std):\n\n" + "\n".join(lines) + \
        f"\n\n![Recall compared]({fig})", [fig]
