"""A training run's CT on held-out worlds of its own setting:

    python -m agent_mpo.held_out_ct LOGDIR [--seeds 8] [--first-seed 900000000] [--out FILE]
                                           [--task TASK] [--set task.NAME=VALUE ...]
                                           [--dropout half|probabilistic]

Loads the newest good checkpoint in LOGDIR (or the checkpoint file, or the exported agent:
agent_mpo.export, its file or a folder holding it) and runs
goalcycle_suite.metrics.measure_ct on the run's task and task overrides (or, for a
transfer test, another task and task parameters given by --task and --set) with the bot as
expert (measure_ct sets each of its three episodes' dropout), one world per seed, acting
twice: sampling actions as in training, and with the policy's mean. World seeds start at
9e8, above every training world (< 8e8, agent_mpo.adr). Writes a JSON file (default
LOGDIR/ct.json) with both results, their per-seed parts, the scores over the steps after
the half episode's switch, the retention (goalcycle_suite.metrics.CTResult.retention: how
much of the expert's gain the agent keeps once the expert has gone), the checkpoint's
environment steps, whether this is the run's own setting (not a transfer test) and the
command, and prints one line per mode. `python -m agent_mpo.plots` draws a run's
own-setting results (its ct.json and held_out/*.json) beside its training CT.

`--dropout probabilistic` measures CT in the paper's probabilistic setting instead (the
third episode's expert flips between visible and hidden at every step with the task's
`dropout_probability`, 20/1800 unless --set changes it: measure_ct's `dropout`), written
to LOGDIR/ct_probabilistic.json by default; it is not the training CT metric, so its file
is never an own-setting one, and it has no retention (the expert is never gone for good).
The setting flips all episode, so a run's own `dropout_step` (the step its expert left in
training) is left out of it. The file's `transfer` says whether --task or a --set other
than task.dropout_probability changed the run's setting (the shipped cards report only
one that did not).
For the paper's full evaluation (probe tasks, recall, fidelity) use `python -m eval`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from typing import Sequence

import numpy as np

from goalcycle_suite.seeds import HELD_OUT_SEED_MIN as FIRST_HELD_OUT_SEED


def evaluation_setting(path: str, task: str | None = None, task_settings: Sequence[str] = (),
                       dropout: str = "half"):
    """(agent file, task, task_kwargs) that held_out_ct evaluates: the agent at `path` (an
    exported agent or its folder, a checkpoint file, or a logdir's newest good checkpoint:
    agent_mpo.export.resolve) on the run's own task and task parameters, or on `task` with the
    parameters changed by `task_settings` (["task.world_size=20", ...], as run.py's --set
    takes them); the bot is the expert, and measure_ct sets each episode's dropout. For
    `dropout="probabilistic"` the run's own dropout_step is left out (that expert flips all
    episode). A bad task or parameter raises ValueError or TypeError here, before any
    episode."""
    from agent_mpo import export
    from agent_mpo.config import parse_overrides
    from goalcycle_suite import suite

    for item in task_settings:
        if not item.startswith("task."):
            raise ValueError(f"--set {item!r}: only task parameters (task.NAME=VALUE) "
                             "change where a checkpoint is evaluated")
    if task is not None and task not in suite.TASKS:
        raise ValueError(f"--task {task!r} is not a GoalCycle3D task; valid tasks are "
                         f"{sorted(suite.TASKS)}")
    checkpoint_file, meta = export.resolve(path)
    config = meta["config"]
    config = config.replace(task=task or config.task,
                            **parse_overrides(list(task_settings), config))
    task_kwargs = {**config.task_kwargs(), "coplayer": "bot"}
    task_kwargs.pop("dropout", None)  # measure_ct's three episodes set it
    if dropout == "probabilistic":
        asked = [item for item in task_settings if item.startswith("task.dropout_step=")]
        if asked:
            raise ValueError(f"--set {asked[0]} with --dropout probabilistic: that setting's "
                             "expert flips all episode, and a dropout_step would hide it for "
                             "good after that step; leave the --set out")
        task_kwargs.pop("dropout_step", None)  # the step the run's expert left in training
    suite.task_params(config.task, **task_kwargs)
    return checkpoint_file, config.task, task_kwargs


def held_out_ct(path: str, seeds: int = 8, first_seed: int = FIRST_HELD_OUT_SEED,
                task: str | None = None, task_settings: Sequence[str] = (),
                dropout: str = "half") -> dict:
    """{"sampled_actions": ..., "mean_action": ..., "seeds", "checkpoint", "env_steps",
    "task", "task_kwargs", "dropout", "own_setting"}: measure_ct's results for the newest
    good checkpoint at `path` (trained for `env_steps`) in `evaluation_setting(path, task,
    task_settings)`, the third episode's expert following `dropout` (measure_ct's);
    `transfer` is true when `task` or a setting other than task.dropout_probability is
    given; `own_setting` is false for a transfer test and for the probabilistic setting
    (which leaves out the run's dropout_step: its expert flips all episode)."""
    from agent_mpo import actor_factory
    from goalcycle_suite import metrics, suite

    if seeds < 1:
        raise ValueError(f"seeds={seeds!r} must be >= 1")
    if first_seed < 0:
        raise ValueError(f"first_seed={first_seed!r} must be >= 0")
    if dropout not in metrics.CT_DROPOUTS:
        raise ValueError(f"dropout={dropout!r}: CT's third episode is one of "
                         f"{metrics.CT_DROPOUTS}")
    # A transfer test changes where the run is measured; the probabilistic setting's own
    # parameter, its flip probability, does not.
    transfer = task is not None or any(
        not item.startswith("task.dropout_probability=") for item in task_settings)
    # Own setting: the training CT metric on the run's worlds (what agent_mpo.plots and
    # the shipped index read), not a transfer test.
    own_setting = task is None and not task_settings and dropout == "half"
    checkpoint_file, task, task_kwargs = evaluation_setting(path, task, task_settings, dropout)
    world_seeds = range(first_seed, first_seed + seeds)
    from agent_mpo import export
    meta = export.resolve(checkpoint_file)[1]
    counters = meta["counters"]
    # "checkpoint": the training checkpoint the parameters come from (an export's source).
    out = {"checkpoint": meta["source"] or os.path.basename(checkpoint_file),
           **({"agent": os.path.basename(checkpoint_file)} if meta["export"] else {}),
           "env_steps": counters["env_steps"], "task": task, "task_kwargs": task_kwargs,
           "dropout": dropout, "own_setting": own_setting,  # what agent_mpo.plots draws
           "transfer": transfer,
           "seeds": [first_seed, first_seed + seeds - 1]}
    if dropout == "probabilistic":  # the per-step flip probability the episodes used
        out["dropout_probability"] = suite.task_params(task, **task_kwargs).dropout_probability
    for mode, deterministic in (("sampled_actions", False), ("mean_action", True)):
        result = metrics.measure_ct(actor_factory(checkpoint_file, deterministic=deterministic),
                                    task, seeds=world_seeds, task_kwargs=task_kwargs,
                                    dropout=dropout)
        retention = result.retention
        out[mode] = {"ct": result.ct, "ct_std": result.ct_std, "expert": result.expert,
                     "full": result.full, "solo": result.solo, "half": result.half,
                     # JSON has no NaN: null where the expert gained nothing after the
                     # switch, and in the probabilistic setting (the expert never leaves)
                     "retention": retention if np.isfinite(retention) else None,
                     "full_after": result.full_after, "solo_after": result.solo_after,
                     "half_after": result.half_after,
                     "per_seed": [dataclasses.asdict(s) for s in result.per_seed]}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", help="a run's logdir (its newest good checkpoint), a "
                                     "checkpoint file, or an exported agent (its file or "
                                     "folder)")
    parser.add_argument("--seeds", type=int, default=8, help="held-out worlds (default 8)")
    parser.add_argument("--first-seed", type=int, default=FIRST_HELD_OUT_SEED,
                        help="the first world's seed (default 900000000)")
    parser.add_argument("--out", help="JSON file to write (default PATH/ct.json for a logdir, "
                                      "else beside the checkpoint)")
    parser.add_argument("--task", default=None,
                        help="evaluate on this task instead of the run's (a transfer test)")
    parser.add_argument("--set", dest="task_settings", action="append", default=[],
                        metavar="task.NAME=VALUE",
                        help="changes one of the run's task parameters for the evaluation "
                             "(repeatable; e.g. --set task.world_size=20)")
    parser.add_argument("--dropout", default="half", choices=["half", "probabilistic"],
                        help="the third episode's expert: gone after the half (the paper's "
                             "CT, default) or flipping with task.dropout_probability (the "
                             "paper's probabilistic setting; default file "
                             "ct_probabilistic.json)")
    args = parser.parse_args(argv)
    from agent_mpo.process_settings import limit_blas_threads
    limit_blas_threads()  # this process acts one observation at a time
    if args.seeds < 1:
        parser.error(f"--seeds={args.seeds} must be >= 1")
    if args.first_seed < 0:
        parser.error(f"--first-seed={args.first_seed} must be >= 0")
    try:
        evaluation_setting(args.path, args.task, args.task_settings, args.dropout)
    except (ValueError, TypeError) as error:  # a bad --task or --set
        parser.error(str(error))
    result = held_out_ct(args.path, args.seeds, args.first_seed, args.task,
                         args.task_settings, args.dropout)
    result["command"] = "python -m agent_mpo.held_out_ct " + " ".join(
        argv if argv is not None else sys.argv[1:])
    directory = args.path if os.path.isdir(args.path) else os.path.dirname(args.path)
    out = args.out or os.path.join(directory, "ct.json" if args.dropout == "half"
                                   else "ct_probabilistic.json")
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f, indent=1)
    os.replace(tmp, out)  # a crash leaves the previous file whole
    for mode in ("sampled_actions", "mean_action"):
        r = result[mode]
        if args.dropout == "half":
            print(f"{mode}: CT {r['ct']:.3f} +- {r['ct_std']:.3f} (E {r['expert']:.1f}, "
                  f"A_full {r['full']:.2f}, A_solo {r['solo']:.2f}, A_half {r['half']:.2f}); "
                  f"after the half switch A_full {r['full_after']:.2f}, A_solo "
                  f"{r['solo_after']:.2f}, A_half {r['half_after']:.2f}: retention "
                  f"{float('nan') if r['retention'] is None else r['retention']:.2f}")
        else:
            print(f"{mode}: CT (probabilistic) {r['ct']:.3f} +- {r['ct_std']:.3f} "
                  f"(E {r['expert']:.1f}, A_full {r['full']:.2f}, A_solo {r['solo']:.2f}, "
                  f"A_probabilistic {r['half']:.2f})")
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
