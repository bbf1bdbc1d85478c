"""Section "ct": the cultural transmission metric on the probe sets (paper: "Probe tasks",
Figure "CT on probe tasks").

    CT = 1/2 (A_full - A_solo) / E + 1/2 (A_half - A_solo) / E

(goalcycle_suite.metrics.cultural_transmission) for each probe world, three episodes
each: the expert present all episode (dropout "no": A_full, and E = the expert's score
in it), never ("full": A_solo) and for the first half ("half": A_half). Three probe sets
(goalcycle_suite.probes): empty 4-goal, empty 5-goal and complex worlds. Three experts:

  human proxy            the probe's recorded demonstration as a kinematic replay
                         co-player (data/probes/*.mcap), E = the demonstrator's score;
  bot, probe worlds      the expert bot in the same probe worlds;
  bot, held-out worlds   the expert bot in fresh worlds of each set's kind (32 m, the
                         probes' parameters) from held-out seeds (Settings.seed_base);
  agent expert, held-out worlds  (only with Settings.expert_checkpoint) the same worlds,
                         a trained agent as the expert (agent_mpo.expert_coplayer).

A world whose expert scores nothing (E = 0) has no CT; the tables say how many did.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping, Sequence

import numpy as np

from goalcycle_suite import probes, seeds
from goalcycle_suite.metrics import cultural_transmission

from eval import plotting
from eval.common import (SEED_OFFSETS, PolicySpec, SectionResult, Settings, episode_length,
                         eval_seed)
from eval.episodes import EpisodeSpec, play, record_path
from eval.parallel import run_jobs

NAME = "ct"
TITLE = "Cultural transmission on the probe tasks"
SEED_OFFSET = SEED_OFFSETS["ct"]  # held-out worlds: seed_base + SEED_OFFSET + 1000 * set + k
DROPOUTS = ("no", "full", "half")
CONDITIONS = ("human proxy", "bot, probe worlds", "bot, held-out worlds")
# With Settings.expert_checkpoint (`python -m eval report --expert-checkpoint PATH`): the
# held-out bot worlds again, the agent of that checkpoint as the expert.
AGENT_EXPERT = "agent expert, held-out worlds"
ALL_CONDITIONS = CONDITIONS + (AGENT_EXPERT,)
PROBE_SETS = ("empty 4-goal", "empty 5-goal", "complex")


def probe_set(probe: probes.Probe) -> str:
    if probe.complex:
        return "complex"
    return f"empty {probe.num_goals}-goal"


def probe_names(set_name: str) -> list[str]:
    """The registered probes of one set, in registry order."""
    if set_name not in PROBE_SETS:
        raise ValueError(f"probe set {set_name!r} is not one of {PROBE_SETS}")
    return [p.name for p in probes.PROBES.values() if probe_set(p) == set_name]


@dataclasses.dataclass(frozen=True)
class CTConfig:
    """Which worlds: probes per set (None: all), held-out bot worlds per set."""

    conditions: tuple[str, ...] = CONDITIONS
    sets: tuple[str, ...] = PROBE_SETS
    probes_per_set: int | None = None
    heldout_per_set: int = 8
    expert_checkpoint: str | None = None   # AGENT_EXPERT's expert

    def __post_init__(self):
        for name in self.conditions:
            if name not in ALL_CONDITIONS:
                raise ValueError(f"condition {name!r} is not one of {ALL_CONDITIONS}")
        if (AGENT_EXPERT in self.conditions) != (self.expert_checkpoint is not None):
            raise ValueError(f"condition {AGENT_EXPERT!r} needs expert_checkpoint, and "
                             f"expert_checkpoint={self.expert_checkpoint!r} needs it")
        for name in self.sets:
            if name not in PROBE_SETS:
                raise ValueError(f"probe set {name!r} is not one of {PROBE_SETS}")
        if self.probes_per_set is not None and self.probes_per_set < 1:
            raise ValueError(f"probes_per_set={self.probes_per_set!r} must be None or >= 1")
        if self.heldout_per_set < 1:
            raise ValueError(f"heldout_per_set={self.heldout_per_set!r} must be >= 1")

    @classmethod
    def for_settings(cls, settings: Settings) -> "CTConfig":
        expert = getattr(settings, "expert_checkpoint", None)
        extra = {} if expert is None else {"conditions": ALL_CONDITIONS,
                                           "expert_checkpoint": expert}
        if settings.quick:
            return cls(probes_per_set=1, heldout_per_set=1, **extra)
        return cls(**extra)


@dataclasses.dataclass(frozen=True)
class World:
    """One world of a condition: the three episodes differ only in dropout."""

    condition: str
    set: str
    name: str            # the probe's name, or "seed <n>"
    task: str
    task_kwargs: tuple[tuple[str, Any], ...]
    expert: str | None = None  # an agent checkpoint driving the expert (AGENT_EXPERT)

    def spec(self, dropout: str, episode_length: int, record: str | None = None) -> EpisodeSpec:
        return EpisodeSpec(self.task, {**dict(self.task_kwargs), "dropout": dropout,
                                       "episode_length": episode_length}, record=record,
                           expert=self.expert)


def _heldout_world(set_name: str, index: int, seed: int) -> World:
    """A fresh world of the set's kind: the probes' own task parameters, another seed."""
    names = probe_names(set_name)
    probe = probes.get_probe(names[index % len(names)])  # complex: alternate 4 and 5 goals
    kwargs = {**dict(probe.overrides), "random": seed, "coplayer": "bot"}
    return World("bot, held-out worlds", set_name, f"seed {seed}", probe.task,
                 tuple(sorted(kwargs.items())))


def worlds(config: CTConfig, settings: Settings) -> list[World]:
    out = []
    for condition in config.conditions:
        for set_index, set_name in enumerate(config.sets):
            if condition in ("bot, held-out worlds", AGENT_EXPERT):
                for k in range(config.heldout_per_set):
                    seed = eval_seed(settings.seed_base,
                                     SEED_OFFSET + 1000 * PROBE_SETS.index(set_name) + k)
                    world = _heldout_world(set_name, k, seed)
                    if condition == AGENT_EXPERT:  # the same worlds, the agent as expert
                        world = dataclasses.replace(world, condition=AGENT_EXPERT,
                                                    expert=config.expert_checkpoint)
                    out.append(world)
                continue
            names = probe_names(set_name)[:config.probes_per_set]
            for name in names:
                probe = probes.get_probe(name)
                if condition == "human proxy":
                    kwargs = probe.task_kwargs(coplayer="replay",
                                               replay_path=str(probe.demonstration_path),
                                               replay_player=0)
                else:
                    kwargs = probe.task_kwargs(coplayer="bot")
                out.append(World(condition, set_name, name, probe.task,
                                 tuple(sorted(kwargs.items()))))
    return out


def _mean_std(values: Sequence[float]) -> dict[str, float | int]:
    values = [float(v) for v in values if v is not None and np.isfinite(v)]
    if not values:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "n": len(values)}


def world_numbers(world: World, results: Mapping[str, Any]) -> dict[str, Any]:
    """E, A_full, A_solo, A_half and CT of one world from its three episodes."""
    no, full, half = results["no"], results["full"], results["half"]
    expert = no.final[1]
    row = {"condition": world.condition, "set": world.set, "world": world.name,
           "seed": int(dict(world.task_kwargs)["random"]), "crossings": no.crossings,
           "E": expert, "A_full": no.final[0], "A_solo": full.final[0], "A_half": half.final[0]}
    row["CT"] = (cultural_transmission(expert, row["A_full"], row["A_solo"], row["A_half"])
                 if expert > 0 else None)
    return row


def aggregate(rows: Sequence[Mapping[str, Any]], conditions: Sequence[str],
              sets: Sequence[str]) -> dict[str, dict[str, dict[str, Any]]]:
    """{condition: {set or "all": {quantity: {mean, std, n}}, worlds, undefined}}."""
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for condition in conditions:
        table[condition] = {}
        for set_name in list(sets) + ["all"]:
            chosen = [r for r in rows if r["condition"] == condition
                      and (set_name == "all" or r["set"] == set_name)]
            if not chosen:
                continue
            cell = {q: _mean_std([r[q] for r in chosen])
                    for q in ("E", "A_full", "A_solo", "A_half", "CT")}
            cell["worlds"] = len(chosen)
            cell["undefined"] = sum(r["CT"] is None for r in chosen)
            table[condition][set_name] = cell
    return table


def evaluate(policy: PolicySpec, settings: Settings, config: CTConfig | None = None,
             out_dir: str | None = None) -> dict[str, Any]:
    """Every episode of the section; the numbers (per world and aggregated)."""
    config = config or CTConfig.for_settings(settings)
    length = episode_length(settings)
    chosen = worlds(config, settings)
    jobs = [(policy, w.spec(d, length)) for w in chosen for d in DROPOUTS]
    results = run_jobs(play, jobs, settings.workers, settings.progress, "ct episodes")
    rows = []
    for i, world in enumerate(chosen):
        rows.append(world_numbers(world, dict(zip(DROPOUTS, results[3 * i:3 * i + 3]))))
    recordings = []
    if out_dir is not None and settings.recordings_per_section:
        recordings = _record(policy, settings, config, chosen, out_dir)
    return {"config": dataclasses.asdict(config), "episode_length": length,
            "worlds": rows, "table": aggregate(rows, config.conditions, config.sets),
            "seeds": sorted({r["seed"] for r in rows if not seeds.is_probe_seed(r["seed"])}),
            "probe_seeds": sorted({r["seed"] for r in rows if seeds.is_probe_seed(r["seed"])}),
            "recordings": recordings}


def _record(policy, settings, config, chosen, out_dir) -> list[str]:
    """Recorded "half" episodes, one per condition (quick: shortened to 300 steps)."""
    picks, seen = [], set()
    for world in chosen:
        if world.condition not in seen:
            seen.add(world.condition)
            picks.append(world)
    picks = picks[:settings.recordings_per_section]
    length = min(episode_length(settings), 300) if settings.quick else episode_length(settings)
    jobs = [(policy, w.spec("half", length, record_path(
        out_dir, f"ct_{w.condition.replace(', ', '_').replace(' ', '_')}_{w.name}_half")))
        for w in picks]
    results = run_jobs(play, jobs, settings.workers, settings.progress, "ct recordings")
    return [os.path.relpath(r.recording, out_dir) for r in results]


# ---- presentation ---------------------------------------------------------------------


def _fmt(cell: Mapping[str, Any], digits: int = 2) -> str:
    if cell["n"] == 0:
        return "n/a"
    if cell["n"] == 1:
        return f"{cell['mean']:.{digits}f}"
    return f"{cell['mean']:.{digits}f} ± {cell['std']:.{digits}f}"


def table_markdown(table: Mapping[str, Any]) -> str:
    lines = ["| expert | probe set | worlds | E | A_full | A_solo | A_half | CT |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for condition, sets in table.items():
        for set_name, cell in sets.items():
            ct = _fmt(cell["CT"])
            if cell["undefined"]:
                ct += f" ({cell['undefined']} with E = 0)"
            label = "**all**" if set_name == "all" else set_name
            lines.append(f"| {condition} | {label} | {cell['worlds']} | {_fmt(cell['E'], 1)} | "
                         f"{_fmt(cell['A_full'], 1)} | {_fmt(cell['A_solo'], 1)} | "
                         f"{_fmt(cell['A_half'], 1)} | {ct} |")
    return "\n".join(lines)


def summary(numbers: Mapping[str, Any]) -> dict[str, float]:
    """Headline numbers for the report's comparison table: mean CT per expert and set."""
    out = {}
    for condition, sets in numbers["table"].items():
        for set_name, cell in sets.items():
            out[f"CT {condition}: {set_name}"] = cell["CT"]["mean"]
    return out


def figure(tables: Mapping[str, Mapping[str, Any]], path: str) -> None:
    """Bars of mean CT (± std) per probe set, one panel per expert, one bar per policy;
    dashed lines at the follower's 0.75 and the follow-and-remember 1."""
    plt = plotting.pyplot()
    conditions = [c for c in ALL_CONDITIONS if any(c in t for t in tables.values())]
    fig, axes = plt.subplots(1, len(conditions), figsize=(4.2 * len(conditions), 3.6),
                             squeeze=False, sharey=True)
    labels = list(tables)
    width = 0.8 / max(1, len(labels))
    for ax, condition in zip(axes[0], conditions):
        sets = [s for s in PROBE_SETS
                if any(s in t.get(condition, {}) for t in tables.values())]
        x = np.arange(len(sets))
        for k, label in enumerate(labels):
            cells = [tables[label].get(condition, {}).get(s) for s in sets]
            means = [c["CT"]["mean"] if c else np.nan for c in cells]
            stds = [c["CT"]["std"] if c and c["CT"]["n"] > 1 else 0.0 for c in cells]
            ax.bar(x + (k - (len(labels) - 1) / 2) * width, means, width, yerr=stds,
                   capsize=3, color=plotting.color(k), label=label, edgecolor="black",
                   linewidth=0.5)
        for level, text in ((0.75, "follower"), (1.0, "follow & remember")):
            ax.axhline(level, color="grey", linestyle="--", linewidth=0.8)
            ax.text(len(sets) - 0.5, level, text, fontsize=7, color="grey", ha="right",
                    va="bottom")
        ax.axhline(0.0, color="black", linewidth=0.6)
        ax.set_xticks(x, sets)
        ax.set_title(condition)
        ax.set_ylim(min(-0.25, ax.get_ylim()[0]), max(1.25, ax.get_ylim()[1]))
    axes[0][0].set_ylabel("cultural transmission (CT)")
    if len(labels) > 1:
        axes[0][-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    plotting.save(fig, path)


def run(policy: PolicySpec, settings: Settings, out_dir: str) -> SectionResult:
    numbers = evaluate(policy, settings, out_dir=out_dir)
    recordings = numbers.pop("recordings")
    numbers["summary"] = summary(numbers)
    fig = os.path.join("figures", "ct_probes.png")
    figure({policy.label: numbers["table"]}, os.path.join(out_dir, fig))
    probes_used = sorted({r["world"] for r in numbers["worlds"] if not r["world"].startswith("seed")})
    markdown = "\n\n".join([
        f"CT = ½ (A_full − A_solo)/E + ½ (A_half − A_solo)/E per world, from three "
        f"{numbers['episode_length']}-step episodes (dropout no / full / half); mean ± std "
        f"over worlds. An independent policy scores about 0, a pure follower about 0.75, "
        f"follow-and-remember about 1.",
        table_markdown(numbers["table"]),
        f"Probe worlds: {', '.join(probes_used)} (reserved probe seeds, never drawn in "
        f"training). Held-out bot worlds: seeds {_seed_text(numbers)}."
        + ("" if not numbers["config"].get("expert_checkpoint") else
           f" In the condition \"{AGENT_EXPERT}\" the agent of "
           f"`{numbers['config']['expert_checkpoint']}` is the expert (acting with its "
           f"policy's mean on its own observations, agent_mpo.expert_coplayer) in the same "
           f"held-out worlds; E is its score."),
        f"![CT on the probe sets]({fig})"])
    return SectionResult(NAME, TITLE, numbers, markdown, [fig], recordings)


def _seed_text(numbers) -> str:
    held_out = sorted({r["seed"] for r in numbers["worlds"]
                       if r["condition"] in ("bot, held-out worlds", AGENT_EXPERT)})
    return ", ".join(str(s) for s in held_out) if held_out else "none"


def compare(results: Mapping[str, SectionResult], out_dir: str) -> tuple[str, list[str]]:
    """The policies side by side: mean CT per expert and probe set, and one figure."""
    labels = list(results)
    first = results[labels[0]].numbers["table"]
    lines = ["| expert | probe set | " + " | ".join(labels) + " |",
             "|---|---|" + "---:|" * len(labels)]
    for condition, sets in first.items():
        for set_name in sets:
            cells = [results[l].numbers["table"].get(condition, {}).get(set_name) for l in labels]
            lines.append(f"| {condition} | {set_name} | " + " | ".join(
                _fmt(c["CT"]) if c else "–" for c in cells) + " |")
    fig = os.path.join("figures", "ct_probes_compared.png")
    figure({l: results[l].numbers["table"] for l in labels}, os.path.join(out_dir, fig))
    return "CT (mean ± std over worlds):\n\n" + "\n".join(lines) + \
        f"\n\n![CT compared]({fig})", [fig]
