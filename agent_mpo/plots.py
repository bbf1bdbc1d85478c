"""Training curves from a run's log.jsonl: `python -m agent_mpo.plots LOGDIR [OUT.png]`.

`plot_training` draws the score, the training CT and the losses; `plot_diagnostics`
(diagnostics.png) whether the learning signal is alive: the share of saturated states per
action dimension, the Q spread over policy samples against the TD error, how often a
co-player is in the LIDAR, and the gradient norm of each loss; `plot_adr_ranges` (written
as adr_ranges.png beside training.png for an ADR run) the randomisation ranges over
training, one panel per parameter, as in the paper's Figure "Expansion of parameter
randomisation ranges over time". Where a resumed run changed its learner's schedule
(config_changes.jsonl, written by run.py), training.png and diagnostics.png mark the step
with a dashed line. A warm-started run (warm_start.json, run.py --warm-start) is drawn
after its source run's log up to the warm start, which a dotted line marks. The CT panel
also draws the held-out CT of the run's checkpoints (`read_held_out`: what
agent_mpo.held_out_ct wrote into the run's folder), the paper's evaluation CT beside its
training CT.
"""

from __future__ import annotations

import glob
import json
import os
import sys

import numpy as np

from agent_mpo.config import CONFIG_CHANGES, WARM_START


def read_log(logdir: str) -> list[dict]:
    with open(os.path.join(logdir, "log.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def read_warm_start(logdir: str) -> dict | None:
    """warm_start.json of a run started from another run's checkpoint; None otherwise."""
    path = os.path.join(logdir, WARM_START)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def read_history(logdir: str) -> tuple[list[dict], list[dict], dict | None]:
    """(rows, config changes, warm start record) of the run in `logdir`, after those of
    the run it was warm-started from up to the warm start, where that run's log.jsonl is
    found (in the source checkpoint's folder: its path as recorded, or relative to
    `logdir`)."""
    rows, changes = read_log(logdir), read_config_changes(logdir)
    record = read_warm_start(logdir)
    folder = _source_folder(logdir, record)
    if folder is None:
        return rows, changes, record
    before = lambda items: [r for r in items if r["env_steps"] <= record["env_steps"]]
    return (before(read_log(folder)) + rows,
            before(read_config_changes(folder)) + changes, record)


def _source_folder(logdir: str, record: dict | None) -> str | None:
    """The folder of a warm start's source checkpoint, if its log.jsonl is there (the
    path as recorded, or relative to `logdir`)."""
    if record is None:
        return None
    source = os.path.dirname(record["checkpoint"])
    for folder in (source, os.path.join(logdir, source)):
        if os.path.exists(os.path.join(folder, "log.jsonl")):
            return folder
    return None


def read_held_out(logdir: str) -> list[dict]:
    """The held-out CT of the run's checkpoints on its own setting, oldest first, after
    its warm start's source run's up to the warm start: one entry per checkpoint,
    {"env_steps", "worlds", "ct", "ct_se", "mean_action_ct", "mean_action_ct_se"}, the
    per-world CTs pooled over every file that measured it (`ct*.json` and
    `held_out/*.json` as agent_mpo.held_out_ct writes them; transfer tests, `own_setting` false, are left
    out, and so are files without `env_steps`). The source run's points are on its own
    setting, as its log is."""
    measured: dict[int, dict[str, dict[int, float]]] = {}
    paths = sorted(glob.glob(os.path.join(logdir, "ct*.json"))) + sorted(
        glob.glob(os.path.join(logdir, "held_out", "*.json")))
    for path in paths:
        with open(path) as f:
            result = json.load(f)
        if (not isinstance(result, dict) or not result.get("own_setting")
                or "env_steps" not in result):
            continue
        worlds = measured.setdefault(int(result["env_steps"]), {})
        for mode in ("sampled_actions", "mean_action"):
            worlds.setdefault(mode, {}).update(
                {s["seed"]: s["ct"] for s in result[mode]["per_seed"]})
    entries = []
    for env_steps, worlds in sorted(measured.items()):
        entry = {"env_steps": env_steps, "worlds": len(worlds["sampled_actions"])}
        for mode, key in (("sampled_actions", "ct"), ("mean_action", "mean_action_ct")):
            values = np.array(list(worlds[mode].values()))
            entry[key] = float(values.mean())
            entry[key + "_se"] = float(values.std() / np.sqrt(len(values)))
        entries.append(entry)
    record = read_warm_start(logdir)
    folder = _source_folder(logdir, record)
    if folder is not None:
        entries = [e for e in read_held_out(folder)
                   if e["env_steps"] <= record["env_steps"]] + entries
    return entries


def _mark_warm_start(ax, record: dict | None) -> None:
    if record is not None:
        ax.axvline(record["env_steps"], color="grey", ls=":", lw=1.5,
                   label=f"warm start from {record['task']}")


def read_config_changes(logdir: str) -> list[dict]:
    """The resumes that changed the configuration: [{"env_steps", "changes"}], oldest
    first; none for a run that never changed."""
    path = os.path.join(logdir, CONFIG_CHANGES)
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _mark_config_changes(ax, changes: list[dict]) -> None:
    for change in changes:
        label = ", ".join(f"{key} {old}->{new}" for key, (old, new) in change["changes"].items())
        ax.axvline(change["env_steps"], color="grey", ls="--", lw=1, label=label)


PHASES = ("1 startup and exploration", "2 learning to follow", "3 learning to remember",
          "4 independent of the expert")
PHASE_COLOURS = ("tab:red", "tab:blue", "gold", "tab:purple")


def training_phases(rows: list[dict], follow: float = 0.5, remember: float = 0.85
                    ) -> list[tuple[int, int, int]]:
    """The paper's four phases of training without ADR (its Figure "Training cultural
    transmission metric and agent score"), read off the training CT: phase 2 from the
    first row whose training CT reaches `follow`, phase 3 from the first that reaches
    `remember`, phase 4 from the first after that back below `follow`. Returns
    (phase, first step, last step) for the phases that appear, in order."""
    steps = [r["env_steps"] for r in rows]
    if not steps:
        return []
    ct = [r.get("training_ct", float("nan")) for r in rows]
    phase, starts = 1, [(1, steps[0])]
    for step, value in zip(steps, ct):
        if value != value:  # no training CT yet
            continue
        if (phase == 1 and value >= follow) or (phase == 2 and value >= remember) or (
                phase == 3 and value < follow):
            phase += 1
            starts.append((phase, step))
    return [(p, start, starts[i + 1][1] if i + 1 < len(starts) else steps[-1])
            for i, (p, start) in enumerate(starts)]


def plot_training(logdir: str, out_png: str | None = None) -> str:
    """Score (mean of the last 20 episodes) and the main losses against environment steps,
    the panels shaded by the paper's training phases that appear (`training_phases`)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, changes, warm_start = read_history(logdir)
    steps = [r["env_steps"] for r in rows]
    panels = [("score", "score (last 20 episodes)"), ("critic_loss", "critic loss"),
              ("policy_loss", "policy loss"), ("attention_loss", "attention loss")]
    held_out = read_held_out(logdir)
    if held_out or any("training_ct" in r for r in rows):
        panels.insert(1, ("training_ct", "CT: training (last 5 sets), held-out"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.2))
    phases = training_phases(rows)
    for ax, (key, title) in zip(axes, panels):
        _mark_config_changes(ax, changes)
        _mark_warm_start(ax, warm_start)
        for phase, start, end in phases:
            ax.axvspan(start, end, color=PHASE_COLOURS[phase - 1], alpha=0.12, lw=0,
                       label=f"phase {PHASES[phase - 1]}")
        ax.plot(steps, [r.get(key, float("nan")) for r in rows], color="black", lw=1)
        if key == "training_ct" and held_out:
            points = ax.errorbar(
                [e["env_steps"] for e in held_out], [e["ct"] for e in held_out],
                yerr=[e["ct_se"] for e in held_out], fmt="o", ms=4, capsize=2,
                color="tab:green", label="held-out CT (mean, standard error)")
            ax.legend(handles=[points], fontsize=7, loc="lower right")
        ax.set_title(title)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    out_png = out_png or os.path.join(logdir, "training.png")
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


DIAGNOSTIC_PANELS = (
    ("saturated states (|tanh(mean)| > 0.99)",
     ("saturation/forward", "saturation/strafe", "saturation/turn", "saturation/look",
      "saturation/jump"), False),
    ("Q spread over samples vs TD error", ("q_spread", "td_error"), True),
    ("co-player in the LIDAR (share of steps)",
     ("coplayer_in_lidar", "acting_coplayer_in_lidar"), False),
    ("gradient norm per loss",
     ("grad_norm/policy", "grad_norm/critic", "grad_norm/attention"), True),
    ("exploration", ("action_spread", "weights_ess_frac"), False),
    # The next-goal head (a PRIVILEGED target): with the colour target its accuracy is a
    # direct reading of what the belief keeps of the order.
    ("next-goal head: accuracy, share known", ("next_goal_accuracy", "next_goal_known"), False),
    # The recent-goals head: how much of its own last 3 entries the belief keeps.
    ("recent-goals head: accuracy over entries made", ("recent_goals_accuracy",), False),
)


def diagnostic_panels(rows: list[dict]) -> list[tuple]:
    """The DIAGNOSTIC_PANELS that the log rows have something for."""
    return [p for p in DIAGNOSTIC_PANELS if any(k in r for r in rows for k in p[1])]


def plot_diagnostics(logdir: str, out_png: str | None = None) -> str:
    """The learning-signal diagnostics of every log row against environment steps."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, changes, warm_start = read_history(logdir)
    panels = diagnostic_panels(rows)
    if not panels:
        raise ValueError(f"{logdir}/log.jsonl records no learning-signal diagnostics")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (title, keys, log_scale) in zip(axes[0], panels):
        _mark_config_changes(ax, changes)
        _mark_warm_start(ax, warm_start)
        for key in keys:
            kept = [r for r in rows if key in r]
            if kept:
                ax.plot([r["env_steps"] for r in kept], [r[key] for r in kept],
                        label=key.split("/")[-1], lw=1)
        if log_scale:
            ax.set_yscale("log")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("environment steps", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out_png = out_png or os.path.join(logdir, "diagnostics.png")
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def adr_parameters(rows: list[dict]) -> list[str]:
    """The parameters whose ranges a log records, in the order they first appear."""
    names: list[str] = []
    for row in rows:
        for key in row:
            if key.startswith("adr/") and key.endswith("/low") and key[4:-4] not in names:
                names.append(key[4:-4])
    return names


def plot_adr_ranges(logdir: str, out_png: str | None = None) -> str:
    """Each ADR parameter's range [low, high] against environment steps."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_log(logdir)
    names = adr_parameters(rows)
    if not names:
        raise ValueError(f"{logdir}/log.jsonl records no ADR ranges (was it an ADR run?)")
    columns = min(4, len(names))
    lines = (len(names) + columns - 1) // columns
    fig, axes = plt.subplots(lines, columns, figsize=(3.6 * columns, 2.6 * lines), squeeze=False)
    for ax, name in zip(axes.flat, names):
        kept = [r for r in rows if f"adr/{name}/low" in r]
        steps = [r["env_steps"] for r in kept]
        low = [r[f"adr/{name}/low"] for r in kept]
        high = [r[f"adr/{name}/high"] for r in kept]
        ax.fill_between(steps, low, high, step="post", color="tab:blue", alpha=0.3, lw=0)
        ax.step(steps, low, where="post", color="tab:blue", lw=1)
        ax.step(steps, high, where="post", color="tab:blue", lw=1)
        ax.set_title(name.replace("_", " "), fontsize=9)
        ax.set_xlabel("environment steps", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    out_png = out_png or os.path.join(logdir, "adr_ranges.png")
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        raise SystemExit("usage: python -m agent_mpo.plots LOGDIR [OUT.png]")
    print(plot_training(*sys.argv[1:]))
    rows = read_log(sys.argv[1])
    if any(key in row for row in rows for panel in DIAGNOSTIC_PANELS for key in panel[1]):
        print(plot_diagnostics(sys.argv[1]))
    if adr_parameters(read_log(sys.argv[1])):
        print(plot_adr_ranges(sys.argv[1]))
