"""Does the agent follow? Its distance to the expert, beside random play and the follower.

    python benchmarks/following.py LOGDIR_OR_CHECKPOINT [MORE ...] [--seeds 8]
        [--first-seed 900000000] [--out FILE.json]

In held-out worlds of each run's own setting (its task and task overrides, seeds from 9e8,
never trained on) with the expert bot always visible (dropout "no"), plays every given
checkpoint (sampling actions, as in training) and two reference policies, `random`
(uniform actions) and `follower` (steers behind the expert: goalcycle_suite.bots.baselines),
one episode per world each, and prints a Markdown table per setting: the focal player's
score, the median distance between the focal player and the expert, the share of steps
within 4 m of it, and the share with the expert in the focal player's LIDAR. An agent that
has learnt to follow moves from random's row towards the follower's; one that scores
without following does not. Several checkpoints of one run (its logdir's
checkpoint_*.safetensors files) give the trend.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from goalcycle_suite.seeds import HELD_OUT_SEED_MIN  # noqa: E402

AVATAR_CHANNEL = 3  # the LIDAR's one-hot channel for an avatar
NEAR_METRES = 4.0


def trace(make_actor, task: str, seed: int, task_kwargs: dict):
    """One episode of `make_actor(env)` as the focal player: per step, the distance between
    the focal player's and the expert's centres and whether the focal LIDAR saw the expert
    (the reading after each step, the positions in that state); and the final score."""
    import numpy as np

    from goalcycle_suite import suite
    env = suite.load("goalcycle", task, task_kwargs={**task_kwargs, "random": seed})
    try:
        actor = make_actor(env)
        timestep = env.reset()
        actor.observe_first(timestep)
        distances, seen = [], []
        while not timestep.last():
            action = actor.select_action(timestep.observation)
            timestep = env.step(action)
            actor.observe(action, timestep)
            players = env.task.snapshot(env.physics).players
            distances.append(float(np.linalg.norm(players[1].position - players[0].position)))
            seen.append(bool(timestep.observation["lidar"][..., AVATAR_CHANNEL].max() > 0.5))
        score = float(players[0].score)
    finally:
        env.close()
    return np.asarray(distances), np.asarray(seen), score


def episode(make_actor, task: str, seed: int, task_kwargs: dict) -> dict:
    """One episode's score and following figures (trace's, summarised)."""
    import numpy as np
    distances, seen, score = trace(make_actor, task, seed, task_kwargs)
    return {"score": score, "median_distance": float(np.median(distances)),
            "near": float(np.mean(distances < NEAR_METRES)), "seen": float(np.mean(seen))}


def summarise(episodes: list[dict]) -> dict:
    import numpy as np
    return {key: float(np.mean([e[key] for e in episodes])) for key in episodes[0]} | {
        "score_std": float(np.std([e["score"] for e in episodes]))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", help="logdirs (their newest good checkpoint), "
                                                 "checkpoint files or exported agents, all "
                                                 "of one setting")
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--first-seed", type=int, default=HELD_OUT_SEED_MIN)
    parser.add_argument("--out", default=None, help="also write the figures as JSON")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds={args.seeds} must be >= 1")
    missing = [p for p in args.paths if not os.path.exists(p)]
    if missing:
        parser.error(f"no such checkpoint, logdir or exported agent: {missing}")
    from agent_mpo import actor_factory, checkpoint, export
    from agent_mpo.process_settings import one_blas_thread
    from goalcycle_suite.bots.baselines import BASELINES

    def config_of(path):
        try:  # a logdir's newest good checkpoint, a checkpoint file or an exported agent
            return export.resolve(path)[1]["config"]
        except (checkpoint.CheckpointError, FileNotFoundError) as error:
            raise SystemExit(f"{path}: not an agent ({error})")

    config = config_of(args.paths[0])
    kwargs = {**config.task_kwargs(), "coplayer": "bot", "dropout": "no"}
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    policies = {"random": BASELINES["random"], "follower": BASELINES["follower"]}
    for path in args.paths:
        if config_of(path).task_kwargs() != config.task_kwargs():
            parser.error(f"{path}: another setting than {args.paths[0]}")
        policies[os.path.relpath(path)] = actor_factory(path, deterministic=False)
    rows = {}
    with one_blas_thread():
        for name, make_actor in policies.items():
            rows[name] = summarise([episode(make_actor, config.task, s, kwargs) for s in seeds])
    print(f"{config.task} {dict(kwargs)}, {args.seeds} held-out worlds from {args.first_seed}, "
          "the expert always visible\n")
    print(f"| policy | score | median distance to the expert (m) | steps within "
          f"{NEAR_METRES:.0f} m | steps with the expert in the LIDAR |")
    print("|---|---|---|---|---|")
    for name, row in rows.items():
        print(f"| {name} | {row['score']:.1f} ± {row['score_std']:.1f} | "
              f"{row['median_distance']:.1f} | {row['near']:.0%} | {row['seen']:.0%} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"command": " ".join(sys.argv), "task": config.task,
                       "task_kwargs": kwargs, "seeds": list(seeds), "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
