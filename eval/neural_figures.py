"""The neural section's figures: the attention map, the probe's accuracies, a social
neuron and the goal neuron over an episode."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from eval.attention_probe import INTERVENTIONS, Probe
from eval.plotting import pyplot, save


def _save(fig, path: str) -> str:
    fig.tight_layout()
    save(fig, path)
    return path


def attention_figure(probe: Probe, path: str, label: str) -> str:
    """The learned attention map: one bar per unit, social neurons highlighted, and the
    threshold; right, the weights sorted (log scale) with the mass they cover."""
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 3.8),
                                      gridspec_kw={"width_ratios": [1.6, 1]})
    a = probe.attention
    social = set(probe.social)
    colours = ["#d62020" if u in social else "#1f4fe0" for u in range(len(a))]
    left.bar(np.arange(len(a)), a, width=1.0, color=colours)
    left.axhline(probe.threshold, color="black", linestyle="--", linewidth=1,
                 label=f"threshold {probe.threshold:g}")
    for u in probe.social[:8]:
        left.annotate(str(u), (u, a[u]), textcoords="offset points", xytext=(0, 3),
                      ha="center", fontsize=7)
    left.set_xlim(-1, len(a))
    left.set_xlabel("belief unit")
    left.set_ylabel("attention weight")
    left.set_title(f"{label}: attention map ({len(social)} social neurons)", fontsize=9)
    left.legend(fontsize=8)
    order = np.argsort(-a, kind="stable")
    right.semilogy(np.arange(1, len(a) + 1), a[order], marker=".", color="#1f4fe0",
                   label="attention (sorted)")
    right.axhline(probe.threshold, color="black", linestyle="--", linewidth=1)
    right.axhline(1.0 / len(a), color="grey", linestyle=":", linewidth=1, label="uniform 1/D")
    twin = right.twinx()
    twin.plot(np.arange(1, len(a) + 1), np.cumsum(a[order]), color="#e08a00",
              label="cumulative mass")
    twin.set_ylim(0, 1.05)
    twin.set_ylabel("cumulative probability mass")
    right.set_xlabel("units by attention")
    right.set_title(f"social neurons hold {probe.social_mass:.0%} of the mass", fontsize=9)
    lines = right.get_legend_handles_labels()
    more = twin.get_legend_handles_labels()
    right.legend(lines[0] + more[0], lines[1] + more[1], fontsize=7, loc="center right")
    return _save(fig, path)


def accuracy_figure(summary: Mapping[str, Any], path: str, label: str) -> str:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    colours = ["#e8c12c", "#2ca02c", "#7a2ad6", "#d62020"]  # the paper's yellow/green/purple/red
    for k, name in enumerate(INTERVENTIONS):
        entry = summary["accuracy"][name]
        ax.bar(k, 100 * entry["mean"], yerr=100 * entry["std"], capsize=4, color=colours[k],
               edgecolor="black", linewidth=0.5)
        ax.text(k, 100 * entry["mean"] + 3, f"{100 * entry['mean']:.1f}", ha="center",
                fontsize=8)
    ax.axhline(100 * summary["chance"], color="grey", linestyle=":", label="majority class")
    ax.set_xticks(range(len(INTERVENTIONS)),
                  ["test", "social\nreplaced", "others\nreplaced", "all\nreplaced"])
    ax.set_ylim(0, 110)
    ax.set_ylabel("accuracy (%)")
    ax.set_title(f"{label}: expert-presence probe, {len(summary['seeds'])} seeds", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path)


def social_neuron_figure(episode: Mapping[str, Any], unit: int, path: str, label: str,
                         social: bool) -> str:
    """One unit's activation over one episode; the expert's presence shaded, the dropout
    step marked."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.2))
    values = episode["beliefs"][:, unit]
    steps = np.arange(len(values))
    ax.axvspan(0, episode["dropout_step"], color="#d62020", alpha=0.08, label="expert visible")
    ax.axvline(episode["dropout_step"], color="#d62020", linestyle="--", linewidth=1,
               label=f"dropout (step {episode['dropout_step']})")
    ax.plot(steps, values, color="#1f4fe0", linewidth=1)
    ax.set_xlim(0, len(values))
    ax.set_xlabel("step")
    ax.set_ylabel("activation")
    kind = "social neuron" if social else "most attended unit (no social neuron)"
    ax.set_title(f"{label}: {kind} {unit}, episode seed {episode['seed']}", fontsize=9)
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def goal_neuron_figure(episode: Mapping[str, Any], unit: int, path: str, label: str) -> str:
    """One unit's activation over one episode; the steps inside a goal shaded in the
    goal's colour, entries marked."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.2))
    values = episode["beliefs"][:, unit]
    inside = np.asarray(episode["inside"])
    steps = np.arange(len(values))
    start = None
    for t in range(len(inside) + 1):
        current = inside[t] if t < len(inside) else -1
        previous = inside[t - 1] if t > 0 else -1
        if current != previous:
            if previous >= 0:
                ax.axvspan(start, t, color=tuple(episode["goal_colors"][previous]), alpha=0.35,
                           linewidth=0)
            if current >= 0:
                start = t
                ax.axvline(t, color="black", linewidth=0.5, alpha=0.6)
    ax.plot(steps, values, color="#1f4fe0", linewidth=1)
    ax.set_xlim(0, len(values))
    ax.set_xlabel("step")
    ax.set_ylabel("activation")
    ax.set_title(f"{label}: goal neuron {unit} (shaded: inside a goal, lines: entries), "
                 f"episode seed {episode['seed']}", fontsize=9)
    return _save(fig, path)
