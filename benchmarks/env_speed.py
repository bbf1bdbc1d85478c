"""Environment steps per second against the raw MuJoCo cost of the same work.

    python benchmarks/env_speed.py [--steps 3000] [--repeats 5]

For each task (one co-player, random focal actions, one process pinned to one core):
  ours: env.step through dm_env, LIDAR, game rules and the co-player's controller;
  raw:  the same compiled model stepped with mujoco.mj_step for the same substeps plus
        one mj_multiRay of 196 rays from the avatar (all geoms, heightfield included).
  idle co-player: the same co-player avatar driven by a controller that does nothing;
  no co-player: the same task with coplayer="none".
Prints medians over repeats, the ratio ours/raw time per step, the steps/s with the bot
as a share of those with an idle co-player (what the bot's planning costs) and of those
with no co-player at all (what a co-player costs), and resident memory.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import mujoco
import numpy as np

from goalcycle_suite import suite
from goalcycle_suite.coplayers import CoPlayer
from goalcycle_suite.lidar import NUM_RAYS, local_ray_directions

TASKS = ("five_goals", "complex_five_goals")


class IdleCoPlayer(CoPlayer):
    """Stands still: the cost of a co-player's avatar without any of the bot's thinking."""

    def act(self, snapshot, player):
        return np.zeros(5)


def time_env(env, actions: np.ndarray) -> float:
    env.reset()
    start = time.perf_counter()
    for action in actions:
        if env.step(action).last():
            env.reset()
    return (time.perf_counter() - start) / len(actions)


def time_raw(env, steps: int) -> float:
    model = env.physics.model.ptr
    data = mujoco.MjData(model)
    mujoco.mj_copyData(data, model, env.physics.data.ptr)
    substeps = env.task.physics_steps_per_control_step
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "focal/body")
    focal_qpos = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "focal/x")]
    dirs = local_ray_directions().ravel().copy()
    geomid = np.empty(NUM_RAYS, dtype=np.int32)
    dist = np.empty(NUM_RAYS)
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data, nstep=substeps)
        origin = data.qpos[focal_qpos:focal_qpos + 3].copy()
        mujoco.mj_multiRay(model, data, origin, dirs, None, 1, body, geomid, dist, None,
                           NUM_RAYS, 128.0)
    return (time.perf_counter() - start) / steps


def resident_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, size=(args.steps, 5))
    print(f"{'task':<20}{'ours':>8}{'raw':>8}{'ratio':>7}{'idle co-player':>16}"
          f"{'none':>8}{'bot/idle':>10}{'bot/none':>10}   (steps/s)")
    for task in TASKS:
        envs = {
            "bot": suite.load("goalcycle", task, task_kwargs={"random": 1}),
            "idle": suite.load("goalcycle", task, task_kwargs={
                "random": 1, "coplayer_controllers": [IdleCoPlayer()]}),
            "none": suite.load("goalcycle", task, task_kwargs={"random": 1, "coplayer": "none"}),
        }
        for env in envs.values():
            time_env(env, actions[:200])  # compile and warm up
        t = {name: statistics.median(time_env(env, actions) for _ in range(args.repeats))
             for name, env in envs.items()}
        raw = statistics.median(time_raw(envs["bot"], args.steps) for _ in range(args.repeats))
        print(f"{task:<20}{1 / t['bot']:>8,.0f}{1 / raw:>8,.0f}{t['bot'] / raw:>7.2f}"
              f"{1 / t['idle']:>16,.0f}{1 / t['none']:>8,.0f}"
              f"{t['idle'] / t['bot']:>10.0%}{t['none'] / t['bot']:>10.0%}")
    print(f"peak resident memory: {resident_mb():.0f} MB (this process, all environments)")


if __name__ == "__main__":
    main()
