"""The baselines' learning curves beside MEDAL's, per environment step and per hour of
training on this machine:

    python benchmarks/baseline_curves.py results/baselines/ppo_stage_b.json \\
        results/baselines/sac_stage_a.json [--medal-dir results/ladder] \\
        [--out results/baselines/curves.png]

Reads the runs' curves that benchmarks/baselines.py writes into its JSON (`curve`: the
mean score of the last 20 training episodes against environment steps and training wall
seconds) and MEDAL's ladder logs (MEDAL_DIR/<stage>/log.jsonl, the same score), and draws
one column per stage found: the score against environment steps above, against training
wall hours below. A result whose JSON has no curve (its run's log was not kept) is named
on standard output and left out of the figure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Mapping, Sequence

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from agent_mpo.plots import read_log  # noqa: E402
from baselines import STAGE_NAMES, agent_name  # noqa: E402
COLOURS = {"ppo": "tab:blue", "sac": "tab:orange"}


def read_results(paths: Sequence[str]) -> list[dict]:
    """Every result of benchmarks/baselines.py's JSON files, in the order given."""
    results = []
    for path in paths:
        with open(path) as f:
            report = json.load(f)
        if not isinstance(report, dict) or "results" not in report:
            raise ValueError(f"{path}: not a benchmarks/baselines.py report (no 'results')")
        results += [dict(r, source=path) for r in report["results"]]
    return results


def medal_curve(medal_dir: str, stage: str) -> list[dict]:
    """MEDAL's ladder stage's score per log row ([] where its log is missing)."""
    folder = os.path.join(medal_dir, stage)
    if not os.path.exists(os.path.join(folder, "log.jsonl")):
        return []
    return [{"env_steps": r["env_steps"], "wall_seconds": r["wall_seconds"],
             "score_last_20": r.get("score")} for r in read_log(folder)]


def curve_series(curve: Sequence[Mapping[str, Any]]) -> tuple[list, list, list]:
    """(environment steps, training hours, score) of the rows that have a score."""
    rows = [r for r in curve if r.get("score_last_20") is not None]
    return ([r["env_steps"] for r in rows], [r["wall_seconds"] / 3600.0 for r in rows],
            [r["score_last_20"] for r in rows])


def label(result: Mapping[str, Any]) -> str:
    return f"{agent_name(result)}, {result['env_steps'] / 1e6:.2f} M steps"


def plot_curves(results: Sequence[Mapping[str, Any]], medal_dir: str, out_png: str) -> list[str]:
    """Draws the figure; returns the labels of the results left out for want of a curve."""
    import matplotlib.pyplot as plt

    stages = [s for s in STAGE_NAMES if any(r["stage"] == s for r in results)]
    if not stages:
        raise ValueError("no baseline results to draw")
    left_out = [f"{label(r)} ({r['source']})" for r in results if not r.get("curve")]
    fig, axes = plt.subplots(2, len(stages), figsize=(5.5 * len(stages), 6.4), squeeze=False)
    for column, stage in enumerate(stages):
        top, bottom = axes[0][column], axes[1][column]
        lines = [("MEDAL (ladder)", "black", medal_curve(medal_dir, stage))]
        lines += [(label(r), COLOURS.get(r["algo"], "tab:gray"), r["curve"])
                  for r in results if r["stage"] == stage and r.get("curve")]
        for name, colour, curve in lines:
            steps, hours, score = curve_series(curve)
            top.plot(steps, score, color=colour, lw=1, label=name)
            bottom.plot(hours, score, color=colour, lw=1, label=name)
        top.set_title(f"({stage}) {STAGE_NAMES[stage]}: training score (last 20 episodes)",
                      fontsize=9)
        top.set_xlabel("environment steps")
        bottom.set_xlabel("training wall hours (this 2-core machine)")
        for ax in (top, bottom):
            ax.set_ylabel("score per episode")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out_png)), exist_ok=True)
    tmp = out_png + ".tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, out_png)
    return left_out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="+", help="benchmarks/baselines.py JSON files")
    parser.add_argument("--medal-dir", default="results/ladder",
                        help="MEDAL's ladder runs (<stage>/log.jsonl)")
    parser.add_argument("--out", default="results/baselines/curves.png")
    args = parser.parse_args(argv)
    missing = [p for p in args.results if not os.path.exists(p)]
    if missing:
        parser.error(f"results {missing}: no such file")
    try:
        left_out = plot_curves(read_results(args.results), args.medal_dir, args.out)
    except ValueError as error:
        parser.error(str(error))
    for name in left_out:
        print(f"no curve (its run's log was not kept): {name}")
    print(args.out)
    return 0


if __name__ == "__main__":
    import matplotlib
    matplotlib.use("Agg")   # a script's own choice: it only writes files
    sys.exit(main())
