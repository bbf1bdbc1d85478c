"""Section "neural": social neurons and goal neurons in the agent's belief (paper:
"Analysis" -> Neural activations; appendix "Neural activations").

Data. The agent plays `episodes` episodes (200 by default) in game-space worlds with
the expert bot and "half" dropout at a random time: the expert is visible for steps
0..dropout_step, dropout_step drawn uniformly from [1, L - 1] per episode. At every step
t the section records the belief that chose the action at t (the LSTM's output,
agent_mpo.actor.Actor.belief), the label "expert visible in state t" (the snapshot's
players[1].visible, what the agent's observation at t showed) and whether the focal
player is inside a goal in state t: its centre strictly within a goal sphere's radius
(|p - g|^2 < r^2 in 3D, the test the game scores entries with).

The analyses have modules of their own: the attention-map probe that finds social
neurons (eval.attention_probe), the goal-neuron search (eval.goal_neurons) and the
figures (eval.neural_figures). This module records the beliefs and assembles the
section.

Reference policies have no belief: the section reports "not applicable (no belief
state)" and measures nothing.
"""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import numpy as np

from goalcycle_suite import suite

from eval.attention_probe import (INTERVENTIONS, THRESHOLD, TRAIN_FRACTION, fit_probes,
                                  summarise_probes)
from eval.common import (SEED_OFFSETS, PolicySpec, SectionResult, Settings, eval_seed,
                         file_tag)
from eval.common import episode_length as full_episode_length
from eval.episodes import EpisodeObserver, run_episode
from eval.goal_neurons import goal_neuron_search
from eval.neural_figures import (accuracy_figure, attention_figure, goal_neuron_figure,
                                 social_neuron_figure)
from eval.parallel import run_jobs

NAME = "neural"
TITLE = "Neural probes: social and goal neurons"
SEED_OFFSET = SEED_OFFSETS["neural"]  # episode i plays in world seed_base + 400_000 + i
TASKS = ("four_goals", "five_goals", "six_goals")  # game space, episode i: TASKS[i % 3]
DEFAULT_EPISODES = 200
QUICK_EPISODES = 4
QUICK_EPISODE_LENGTH = 200
DEFAULT_PROBE_SEEDS = 10
QUICK_PROBE_SEEDS = 3
NOT_APPLICABLE = "not applicable (no belief state)"
INTERVENTION_TITLES = {
    "test": "test set",
    "social_replaced": "social neurons replaced",
    "others_replaced": "all other neurons replaced",
    "all_replaced": "all neurons replaced (random baseline)",
}


# ------------------------------------------------------------------ recording beliefs
def dropout_step_for(seed: int, length: int) -> int:
    """The episode's last visible step, uniform in [1, length - 1], fixed by its seed."""
    if length < 2:
        raise ValueError(f"episode_length={length!r} must be >= 2 for a dropout inside it")
    return int(np.random.default_rng([int(seed), 7]).integers(1, length))


class _BeliefReader(EpisodeObserver):
    """Per state t: the belief that chose action t, the expert's visibility, the goal
    containing the focal player's centre (-1 for none)."""

    def __init__(self, policy: PolicySpec):
        self.policy = policy
        self.beliefs, self.visible, self.inside = [], [], []

    def started(self, env, actor) -> None:
        if not hasattr(actor, "belief"):
            raise ValueError(f"policy {self.policy.label!r} ({type(actor).__name__}) has no "
                             f"belief state: the neural probes are {NOT_APPLICABLE}")

    def acted(self, env, actor, step: int) -> None:
        snapshot = env.task.snapshot(env.physics)
        offsets = snapshot.goal_positions - snapshot.players[0].position
        containing = np.flatnonzero((offsets ** 2).sum(axis=1) < snapshot.goal_radius ** 2)
        self.inside.append(int(containing[0]) if len(containing) else -1)
        self.visible.append(bool(snapshot.players[1].visible))
        self.beliefs.append(np.array(actor.belief, dtype=np.float32))


def record_episode(policy: PolicySpec, task: str, seed: int, length: int,
                   dropout_step: int, record: str | None = None) -> dict[str, Any]:
    """One episode's beliefs and labels (module level and picklable, for run_jobs).

    Row t of every array belongs to state t (t = 0..length-1), the state whose
    observation the actor acted on: beliefs (T, D) float32, visible (T,) bool, inside
    (T,) int8 (the goal containing the focal player's centre, -1 for none).
    """
    params = suite.task_params(task, coplayer="bot", dropout="half",
                               dropout_step=int(dropout_step), episode_length=int(length),
                               bot_noise=0.0)
    env = suite.build_environment(params, np.random.RandomState(eval_seed(seed)))
    reader = _BeliefReader(policy)
    played = run_episode(policy, env, reader, record=record,
                         source=f"eval neural: {policy.label}",
                         metadata={"task": task, "seed": str(seed),
                                   "dropout_step": str(dropout_step)})
    snapshot = played.snapshot
    result = {"task": task, "seed": seed, "length": int(length),
              "dropout_step": int(dropout_step),
              "beliefs": np.stack(reader.beliefs),
              "visible": np.array(reader.visible, dtype=bool),
              "inside": np.array(reader.inside, dtype=np.int8),
              "goal_colors": np.array(snapshot.goal_colors, dtype=np.float32),
              "score": float(snapshot.players[0].score)}
    if played.recording is not None:
        result["recording"] = played.recording
    return result


def episode_jobs(policy: PolicySpec, settings: Settings, episodes: int, length: int,
                 out_dir: str | None = None) -> list[tuple]:
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes={episodes!r} must be an integer >= 1")
    if isinstance(length, bool) or not isinstance(length, int) or length < 2:
        raise ValueError(f"episode_length={length!r} must be an integer >= 2")
    tag = _tag(policy)
    jobs = []
    for i in range(episodes):
        seed = eval_seed(settings.seed_base, SEED_OFFSET + i)
        record = None
        if out_dir is not None and i < settings.recordings_per_section:
            record = os.path.join(out_dir, "recordings", f"neural_{tag}_episode{i}.mcap")
        jobs.append((policy, TASKS[i % len(TASKS)], seed, length,
                     dropout_step_for(seed, length), record))
    return jobs


def dataset(episodes: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """All episodes' steps stacked: features, labels (1: expert visible), inside, episode."""
    return {"features": np.concatenate([e["beliefs"] for e in episodes]),
            "labels": np.concatenate([e["visible"] for e in episodes]).astype(np.int8),
            "inside": np.concatenate([e["inside"] >= 0 for e in episodes]),
            "episode": np.concatenate([np.full(len(e["visible"]), i)
                                       for i, e in enumerate(episodes)])}


# ------------------------------------------------------------------ the section
def _tag(policy: PolicySpec) -> str:
    return file_tag(policy.label)


def not_applicable(policy: PolicySpec) -> SectionResult:
    numbers = {"applicable": False, "reason": NOT_APPLICABLE, "policy": policy.label}
    markdown = (f"**{NOT_APPLICABLE}**: {policy.label} is a reference policy, a scripted "
                "controller with no belief to probe; no episodes were run.")
    return SectionResult(NAME, TITLE, numbers, markdown)


def _format(entry) -> str:
    return f"{100 * entry['mean']:.1f}% +- {100 * entry['std']:.1f}"


def _markdown(numbers: Mapping[str, Any]) -> str:
    p, g = numbers["probe"], numbers["goal_neurons"]
    lines = [
        f"{numbers['episodes']} episodes of {numbers['episode_length']} steps "
        f"(world seeds {numbers['seeds'][0]}..{numbers['seeds'][1]}; game-space worlds), "
        f"the expert dropped out at a random step: {numbers['steps']} steps, "
        f"{p['units']} belief units. Probe: a {TRAIN_FRACTION:.0%}/{1 - TRAIN_FRACTION:.0%} "
        f"split, fitted on {p['train_size']} training steps, tested on {p['test_size']}; "
        f"{len(p['seeds'])} probe seeds. The expert was visible in "
        f"{100 * numbers['visible_share']:.0f}% of the steps.", "",
        "| test set | accuracy (mean +- std over seeds) |", "|---|---|"]
    for name in INTERVENTIONS:
        lines.append(f"| {INTERVENTION_TITLES[name]} | {_format(p['accuracy'][name])} |")
    lines += ["", f"Majority class: {100 * p['chance']:.1f}%. Social neurons (attention > "
              f"{p['threshold']:g}) of seed {p['seeds'][0]}: "
              f"{', '.join(map(str, p['social_neurons'])) or 'none'}; they hold "
              f"{100 * p['social_mass']['per_seed'][0]:.0f}% of the attention "
              f"(mean over seeds {100 * p['social_mass']['mean']:.0f}%). Largest attention "
              f"weight over all seeds: {p['max_attention']:.3f} (uniform: "
              f"{p['uniform_attention']:.4f})."]
    if p["social_neuron_counts"]:
        counts = ", ".join(f"{u} ({c}/{len(p['seeds'])})"
                           for u, c in sorted(p["social_neuron_counts"].items(),
                                              key=lambda item: -item[1]))
        lines.append(f"Units social in any seed (seeds): {counts}.")
    if not p["threshold_above_uniform"]:
        lines.append(f"Note: with {p['units']} units the uniform weight 1/D = "
                     f"{p['uniform_attention']:.3f} is not below the threshold "
                     f"{p['threshold']:g}, so the threshold does not single units out.")
    lines.append("")
    if g["goal_neuron"] is None:
        lines.append("Goal neuron: none (the agent was never inside a goal, or every unit "
                     "was constant).")
    else:
        lines.append(f"Goal neuron (largest |correlation| with being inside a goal, "
                     f"{100 * g['inside_share']:.0f}% of the steps): unit {g['goal_neuron']}, "
                     f"r = {g['goal_neuron_correlation']:+.2f}, variance rank "
                     f"{g['goal_neuron_variance_rank']} of {p['units']}.")
    lines += ["", "| top units by variance | variance | r with inside a goal |", "|---|---|---|"]
    for entry in g["top_by_variance"]:
        r = "n/a" if entry["correlation"] is None else f"{entry['correlation']:+.2f}"
        lines.append(f"| {entry['unit']} | {entry['variance']:.4f} | {r} |")
    return "\n".join(lines)


def run(policy: PolicySpec, settings: Settings, out_dir: str, *,
        episodes: int | None = None, episode_length: int | None = None,
        probe_seeds: int | None = None, threshold: float = THRESHOLD) -> SectionResult:
    """The section: record beliefs, fit the probes, search goal neurons, plot.

    Defaults: 200 episodes of two trials (1800 steps), 10 probe seeds; quick: 4 episodes
    of 200 steps, 3 probe seeds.
    """
    if policy.kind == "reference":
        return not_applicable(policy)
    if episodes is None:
        episodes = QUICK_EPISODES if settings.quick else DEFAULT_EPISODES
    full_length = full_episode_length(settings)
    if episode_length is None:
        episode_length = min(QUICK_EPISODE_LENGTH, full_length) if settings.quick else full_length
    if probe_seeds is None:
        probe_seeds = QUICK_PROBE_SEEDS if settings.quick else DEFAULT_PROBE_SEEDS
    if isinstance(probe_seeds, bool) or not isinstance(probe_seeds, int) or probe_seeds < 1:
        raise ValueError(f"probe_seeds={probe_seeds!r} must be an integer >= 1")
    jobs = episode_jobs(policy, settings, episodes, episode_length, out_dir)
    recorded = run_jobs(record_episode, jobs, settings.workers, settings.progress,
                        "neural episodes")
    data = dataset(recorded)
    labels = data["labels"]
    if labels.min() == labels.max():
        raise ValueError(f"all {len(labels)} steps have the same label; the probe needs "
                         "steps with and without the expert (episode_length >= 2)")
    fitted = fit_probes(data["features"], labels, range(probe_seeds), threshold=threshold)
    summary = summarise_probes(fitted)
    goals = goal_neuron_search(data["features"], data["inside"], data["episode"])
    numbers: dict[str, Any] = {
        "applicable": True, "episodes": episodes, "episode_length": episode_length,
        "steps": int(len(labels)),
        "tasks": list(TASKS), "seeds": [jobs[0][2], jobs[-1][2]],
        "dropout_steps": [j[4] for j in jobs], "visible_share": float(labels.mean()),
        "agent_score_mean": float(np.mean([e["score"] for e in recorded])),
        "probe": summary,
        "attention": fitted[0].attention.tolist(),
        "goal_neurons": {k: v for k, v in goals.items() if k not in ("variance", "correlation")},
        "definitions": {
            "label": "1 when the expert is visible in the state the belief acted on",
            "inside_goal": "the focal player's centre strictly within a goal sphere's "
                           "radius (3D), the game's entry test",
            "social_neuron": f"attention weight > {threshold:g}",
            "replaced": "drawn from N(training mean, training std) of the unit"},
    }
    tag = _tag(policy)
    figures = {name: os.path.join("figures", f"neural_{tag}_{name}.png")
               for name in ("attention", "accuracy", "social_neuron", "goal_neuron")}
    attention_figure(fitted[0], os.path.join(out_dir, figures["attention"]), policy.label)
    accuracy_figure(summary, os.path.join(out_dir, figures["accuracy"]), policy.label)
    # The episode whose dropout is nearest the middle shows both phases best.
    middle = int(np.argmin([abs(e["dropout_step"] - e["length"] / 2) for e in recorded]))
    unit = fitted[0].social[0] if fitted[0].social else int(np.argmax(fitted[0].attention))
    numbers["plotted"] = {"social_episode_seed": recorded[middle]["seed"], "social_unit": unit}
    social_neuron_figure(recorded[middle], unit, os.path.join(out_dir, figures["social_neuron"]),
                         policy.label, bool(fitted[0].social))
    if goals["goal_neuron"] is not None:
        busiest = int(np.argmax([np.count_nonzero(np.diff(e["inside"].astype(int)) != 0)
                                 for e in recorded]))
        numbers["plotted"]["goal_episode_seed"] = recorded[busiest]["seed"]
        goal_neuron_figure(recorded[busiest], goals["goal_neuron"],
                           os.path.join(out_dir, figures["goal_neuron"]), policy.label)
    else:
        figures.pop("goal_neuron")
    recordings = [os.path.relpath(e["recording"], out_dir) for e in recorded if "recording" in e]
    return SectionResult(NAME, TITLE, numbers, _markdown(numbers), list(figures.values()),
                         recordings)


def compare(results: Mapping[str, SectionResult], out_dir: str) -> tuple[str, list[str]]:
    """One table of the probes of several policies (labels -> their results)."""
    lines = ["| policy | test | social replaced | others replaced | all replaced | "
             "social neurons |",
             "|---|---|---|---|---|---|"]
    for label, result in results.items():
        n = result.numbers
        if not n.get("applicable"):
            lines.append(f"| {label} | {NOT_APPLICABLE} | | | | |")
            continue
        acc = n["probe"]["accuracy"]
        lines.append(f"| {label} | " + " | ".join(_format(acc[k]) for k in INTERVENTIONS)
                     + f" | {len(n['probe']['social_neurons'])} |")
    return "\n".join(lines), []
