"""Training curves from a run's log.jsonl: `python -m agent_mpo.plots LOGDIR [OUT.png]`."""

from __future__ import annotations

import json
import os
import sys


def read_log(logdir: str) -> list[dict]:
    with open(os.path.join(logdir, "log.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def plot_training(logdir: str, out_png: str | None = None) -> str:
    """Score (mean of the last 20 episodes) and the main losses against environment steps."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_log(logdir)
    steps = [r["env_steps"] for r in rows]
    panels = [("score", "score (last 20 episodes)"), ("critic_loss", "critic loss"),
              ("policy_loss", "policy loss"), ("attention_loss", "attention loss")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.2))
    for ax, (key, title) in zip(axes, panels):
        ax.plot(steps, [r.get(key, float("nan")) for r in rows], color="tab:blue")
        ax.set_title(title)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out_png = out_png or os.path.join(logdir, "training.png")
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        raise SystemExit("usage: python -m agent_mpo.plots LOGDIR [OUT.png]")
    print(plot_training(*sys.argv[1:]))
