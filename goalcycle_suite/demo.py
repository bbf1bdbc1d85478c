"""A short demo: the straight-line expert plays the focal avatar beside a co-player.

    python -m goalcycle_suite.demo [--task five_goals] [--seed 0] [--steps 1800]
"""

from __future__ import annotations

import argparse
import time

from goalcycle_suite import suite
from goalcycle_suite.coplayers import PrivilegedActor, StraightLineExpert


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="five_goals", choices=[t for _, t in suite.ALL_TASKS])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=1800)
    args = parser.parse_args(argv)
    env = suite.load("goalcycle", args.task,
                     task_kwargs={"random": args.seed, "episode_length": args.steps})
    actor = PrivilegedActor(env, StraightLineExpert(speed=11.0), seed=args.seed)
    timestep = env.reset()
    actor.observe_first(timestep)
    snapshot = env.task.snapshot(env.physics)
    print(f"{args.task}: {len(snapshot.goal_positions)} goals, world {snapshot.world_size:g} m, "
          f"order {snapshot.orders[0]} ({snapshot.crossings} crossings)")
    start = time.perf_counter()
    while not timestep.last():
        action = actor.select_action(timestep.observation)
        timestep = env.step(action)
        actor.observe(action, timestep)
        if timestep.reward:
            snap = env.task.snapshot(env.physics)
            print(f"step {snap.step:5d}: focal entered goal {snap.players[0].last_goal} "
                  f"({timestep.reward:+.0f}), scores {[p.score for p in snap.players]}")
    elapsed = time.perf_counter() - start
    final = env.task.snapshot(env.physics)
    print(f"final scores: focal {final.players[0].score:g}, co-players "
          f"{[p.score for p in final.players[1:]]} ({args.steps / elapsed:,.0f} steps/s)")


if __name__ == "__main__":
    main()
