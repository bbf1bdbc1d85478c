"""The learning ladder: does the agent learn, from scratch, on this machine?

    python benchmarks/learning_ladder.py [--stages a,b,c] [--steps 2000000] [--logdir runs/ladder] [--set KEY=VALUE]

Three stages, each a `cpu`-preset run of agent_mpo/run.py's embedded trainer in its own
logdir (a stage that was interrupted, or is asked for more steps, resumes from its newest
checkpoint), then measured on held-out worlds (seeds from 900000000, never trained on):

  a  solo navigation: 2 goals in a 16 m world, no co-player (ablation M----). Figure: the
     agent's score per episode against the expert bot's alone in the same worlds.
  b  following: four_goals at 16 m with the bot always visible (ablation ME-AL). Figure:
     A_full / E, the agent's score beside the expert over the expert's.
  c  transmission: the paper's no-ADR setting (four_goals at 16 m, probabilistic dropout,
     MEDAL). Figure: held-out CT on --eval-seeds worlds, mean +- std over worlds, and
     the retention (goalcycle_suite.metrics.CTResult.retention).

Each stage prints one line (its figure, environment steps and training wall time) and
draws its curves (LOGDIR/<stage>/training.png and diagnostics.png). --eval-only measures
the stages' newest checkpoints without training. Every stage acts with its policy's
samples, as in training; stage c also reports the mean action.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from goalcycle_suite.seeds import HELD_OUT_SEED_MIN  # noqa: E402

STAGES = {
    "a": ("solo navigation", "M----", (("world_size", 16.0), ("num_goals", 2),
                                       ("dropout", "no"))),
    "b": ("following", "ME-AL", (("world_size", 16.0), ("dropout", "no"))),
    "c": ("transmission", "MEDAL", (("world_size", 16.0), ("dropout", "probabilistic"))),
}


def stage_config(stage: str, overrides: tuple[str, ...] = ()):
    """The stage's `cpu` configuration, with `--set KEY=VALUE` overrides (run.py's)."""
    from agent_mpo.config import get_config, parse_overrides
    _, ablation, task_overrides = STAGES[stage]
    config = get_config("cpu", ablation, task="four_goals", task_overrides=task_overrides)
    return config.replace(**parse_overrides(list(overrides), config))


def train(stage: str, logdir: str, steps: int, seed: int, overrides: tuple[str, ...] = ()) -> None:
    from agent_mpo import run
    config = run.prepare_logdir(stage_config(stage, overrides), logdir, list(overrides))
    run.train_embedded(config, logdir, steps, seed=seed, log_every=30.0, checkpoint_every=300.0)


def solo_scores(logdir: str, seeds: list[int]) -> tuple[float, float]:
    """(the agent's mean score, the bot's) alone in the stage's held-out worlds."""
    import numpy as np

    from agent_mpo import actor_factory, export
    from goalcycle_suite.bots.baselines import PrivilegedActor
    from goalcycle_suite.bots.expert import ExpertBot
    from goalcycle_suite.metrics import run_episode

    # A stage's logdir (its newest good checkpoint) or a shipped stage's exported agent.
    config = export.resolve(logdir)[1]["config"]
    kwargs = {**config.task_kwargs(), "coplayer": "none"}
    make_agent = actor_factory(logdir, deterministic=False)
    agent = [run_episode(make_agent, config.task, s, kwargs)[0] for s in seeds]
    bot = [run_episode(lambda env: PrivilegedActor(env, ExpertBot()), config.task, s, kwargs)[0]
           for s in seeds]
    return float(np.mean(agent)), float(np.mean(bot))


def evaluate(stage: str, logdir: str, eval_seeds: int) -> dict:
    from agent_mpo import held_out_ct, plots
    rows = plots.read_log(logdir)
    last = rows[-1]
    out = {"stage": stage, "name": STAGES[stage][0], "env_steps": last["env_steps"],
           "wall_hours": last.get("wall_seconds", float("nan")) / 3600.0}
    seeds = list(range(HELD_OUT_SEED_MIN, HELD_OUT_SEED_MIN + eval_seeds))
    if stage == "a":
        agent, bot = solo_scores(logdir, seeds)
        out.update(agent_score=agent, bot_score=bot, figure=f"score {agent:.2f} vs bot {bot:.2f}")
    else:
        result = held_out_ct.held_out_ct(logdir, seeds=eval_seeds)
        sampled = result["sampled_actions"]
        if stage == "b":
            ratio = sampled["full"] / sampled["expert"]
            out.update(a_full=sampled["full"], expert=sampled["expert"], a_full_over_e=ratio,
                       figure=f"A_full/E {ratio:.2f} ({sampled['full']:.2f} / "
                              f"{sampled['expert']:.2f})")
        else:
            mean = result["mean_action"]
            retention = sampled["retention"]
            out.update(ct=sampled["ct"], ct_std=sampled["ct_std"], ct_mean_action=mean["ct"],
                       ct_mean_action_std=mean["ct_std"], retention=retention,
                       retention_mean_action=mean["retention"],
                       figure=f"CT {sampled['ct']:.2f} +- {sampled['ct_std']:.2f} "
                              f"(mean action {mean['ct']:.2f} +- {mean['ct_std']:.2f}), "
                              f"retention {float('nan') if retention is None else retention:.2f}")
    plots.plot_training(logdir)
    plots.plot_diagnostics(logdir)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stages", default="a,b,c", help="comma-separated: a, b, c")
    parser.add_argument("--steps", type=int, default=2_000_000,
                        help="environment steps per stage, in all (resumed stages count "
                             "their earlier steps)")
    parser.add_argument("--logdir", default="runs/ladder", help="one folder per stage below it")
    parser.add_argument("--eval-seeds", type=int, default=16, help="held-out worlds per stage")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="overrides a field of every stage's configuration, as in run.py")
    parser.add_argument("--eval-only", action="store_true",
                        help="measure the stages' newest checkpoints without training")
    args = parser.parse_args(argv)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        parser.error(f"--stages={args.stages!r}: unknown {unknown}; allowed: a, b, c")
    if args.steps < 1 or args.eval_seeds < 1:
        parser.error(f"--steps={args.steps} and --eval-seeds={args.eval_seeds} must be >= 1")
    try:
        for stage in stages:
            stage_config(stage, tuple(args.overrides))
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    from agent_mpo.process_settings import apply_xla_flags, limit_blas_threads
    from agent_mpo.run import stop_on_sigterm
    apply_xla_flags()
    limit_blas_threads()
    stop_on_sigterm()  # `kill` stops a stage's training with a checkpoint, as Ctrl-C does
    results = []
    for stage in stages:
        logdir = os.path.join(args.logdir, stage)
        if not args.eval_only:
            train(stage, logdir, args.steps, args.seed, tuple(args.overrides))
        result = evaluate(stage, logdir, args.eval_seeds)
        results.append(result)
        print(f"{stage} {result['name']:<16} {result['figure']:<44} "
              f"{result['env_steps']:>11,} steps {result['wall_hours']:6.2f} h", flush=True)
    with open(os.path.join(args.logdir, "ladder.json"), "w") as f:
        json.dump({"command": " ".join(sys.argv), "results": results}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
