"""An upper bound before the long run: the same agent with privileged help.

    python benchmarks/upper_bound.py [--steps 1000000] [--logdir runs/upper_bound]

Trains the `cpu` preset in the shipped run's setting (four_goals at 16 m, the bot,
probabilistic dropout) with one change: a dense, potential-based shaping term towards the
expert is added to the training reward, F = SHAPING * (gamma * phi(s') - phi(s)) with
phi = -(distance to the co-player) while it is visible (the AVATAR reading, which the
agent never sees as an input). Potential-based shaping leaves the optimal policy of the
game unchanged (Ng et al. 1999), so it adds no new goal, only credit: if this run learns
to follow and the real one does not, the learning machinery works and perception or
credit assignment over sparse goal rewards is the gap; if this one fails too, the
machinery is at fault.

The bonus travels as the observation "shaping_bonus" (agent_mpo.shaping's channel): the
actor adds it to the return it stores, never to the network's previous-reward input.
(Until issue 24 it was added to the reward itself, and with action_repeat 4 the network's
previous-reward input is the summed step reward, so the shaping was an input of the
network in the runs of results/upper_bound; docs/training.md says what they measured.)

Kept out of every preset and of the evaluation report. Its log's `score` is the game's
return (unshaped); the figures that count come from held-out worlds without shaping:
A_full / E (the agent beside the expert over the expert) and CT, printed at the end and
written to LOGDIR/upper_bound.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from agent_mpo.shaping import PotentialShaping  # noqa: E402

SHAPING = 0.3  # reward per metre closed on the expert


class ShapedTowardsExpert(PotentialShaping):
    """A training world whose stored return also pays for closing in on the visible
    co-player: phi = -(its distance), undefined while it is hidden."""

    def __init__(self, env, gamma: float, scale: float = SHAPING):
        super().__init__(env, scale, gamma)

    def potential(self, observation):
        if float(observation["avatar_visible"]) < 0.5:
            return None
        return -float(np.linalg.norm(observation["avatar"]))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--logdir", default="runs/upper_bound")
    parser.add_argument("--eval-seeds", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-only", action="store_true")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.eval_seeds < 1:
        parser.error(f"--steps={args.steps} and --eval-seeds={args.eval_seeds} must be >= 1")
    from agent_mpo import held_out_ct, plots, run
    from agent_mpo.acting_loop import load_training_env
    from agent_mpo.config import get_config
    from agent_mpo.process_settings import apply_xla_flags, limit_blas_threads
    apply_xla_flags()
    limit_blas_threads()
    run.stop_on_sigterm()  # `kill` stops the training with a checkpoint, then it evaluates
    config = run.prepare_logdir(get_config("cpu"), args.logdir)
    if not args.eval_only:
        run.train_embedded(config, args.logdir, args.steps, seed=args.seed, log_every=30.0,
                           make_env=lambda c, a: ShapedTowardsExpert(load_training_env(c, a),
                                                                     c.discount))
    plots.plot_training(args.logdir)
    plots.plot_diagnostics(args.logdir)
    result = held_out_ct.held_out_ct(args.logdir, seeds=args.eval_seeds)
    sampled = result["sampled_actions"]
    rows = plots.read_log(args.logdir)
    out = {"command": " ".join(sys.argv), "env_steps": rows[-1]["env_steps"],
           "wall_hours": rows[-1].get("wall_seconds", float("nan")) / 3600,
           "a_full_over_e": sampled["full"] / sampled["expert"], **result}
    with open(os.path.join(args.logdir, "upper_bound.json"), "w") as f:
        json.dump(out, f, indent=2)
    print(f"upper bound (shaped towards the expert): A_full/E {out['a_full_over_e']:.2f}, "
          f"CT {sampled['ct']:.2f} +- {sampled['ct_std']:.2f} after {out['env_steps']:,} "
          f"steps ({out['wall_hours']:.2f} h)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
