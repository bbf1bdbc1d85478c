"""Environment steps per second against the raw MuJoCo cost of the same work.

    python benchmarks/env_speed.py [--steps 3000] [--repeats 5] [--chunk 100] [--clock cpu]

For each task (one co-player, random focal actions, one process pinned to one core):
  ours: env.step through dm_env, LIDAR, game rules and the co-player's controller;
  raw:  the same compiled model stepped with mujoco.mj_step for the same substeps plus
        one mj_multiRay of 196 rays from the avatar (all geoms, heightfield included),
        from the state the "ours" environment starts the repeat in;
  idle co-player: the same co-player avatar driven by a controller that does nothing;
  no co-player: the same task with coplayer="none".
Each repeat interleaves the variants in chunks of --chunk steps (ours, raw, idle, none,
ours, raw, ...), so that a load that comes and goes on a shared machine weighs on all
of them alike, and times them with this thread's CPU time (--clock wall: elapsed
time). Prints medians over repeats of the steps/s, of the ratio ours/raw time per step
(each repeat's interleaved pair), of the steps/s with the bot as a share of those with
an idle co-player (what the bot's planning costs) and of those with no co-player at all
(what a co-player costs), and resident memory.

What raw leaves out: our LIDAR casts the rays that meet a goal a second time, without
the goals, when they may meet a co-player behind it (goalcycle_suite.lidar); raw casts
once. The "re-cast" column is what that second cast costs in our step (timed around it
in another copy of the environment: microseconds per step, and the share of raw's
step). Only rays that may meet a co-player are cast again, and the second cast costs
about 2 us per flat five_goals step, 5% of raw's step (so ours against raw plus the
re-cast would read about 0.1 lower); 1.3 us and 0% in complex_five_goals. Before that
culling every goal ray was cast again: 13-16 us, 30% of raw's flat step.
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
CLOCKS = {"cpu": time.thread_time, "wall": time.perf_counter}
CLOCK = CLOCKS["cpu"]


class IdleCoPlayer(CoPlayer):
    """Stands still: the cost of a co-player's avatar without any of the bot's thinking."""

    def act(self, snapshot, player):
        return np.zeros(5)


class EnvClock:
    """Plays `actions` in `env` from a reset (untimed), a chunk per call; returns seconds."""

    def __init__(self, env, actions: np.ndarray):
        self._env, self._actions, self._next = env, actions, 0
        env.reset()

    def run(self, steps: int) -> float:
        env = self._env
        chunk = self._actions[self._next:self._next + steps]
        start = CLOCK()
        for action in chunk:
            if env.step(action).last():
                env.reset()
        elapsed = CLOCK() - start
        self._next += len(chunk)
        return elapsed


class RawClock:
    """The raw MuJoCo work of `env`'s model from its current state, a chunk per call."""

    def __init__(self, env):
        self._model = model = env.physics.model.ptr
        self._data = mujoco.MjData(model)
        mujoco.mj_copyData(self._data, model, env.physics.data.ptr)
        self._substeps = env.task.physics_steps_per_control_step
        self._body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "focal/body")
        self._qpos = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "focal/x")]
        self._dirs = local_ray_directions().ravel().copy()
        self._geomid = np.empty(NUM_RAYS, dtype=np.int32)
        self._dist = np.empty(NUM_RAYS)

    def run(self, steps: int) -> float:
        model, data, substeps, body = self._model, self._data, self._substeps, self._body
        a, dirs, geomid, dist = self._qpos, self._dirs, self._geomid, self._dist
        start = CLOCK()
        for _ in range(steps):
            mujoco.mj_step(model, data, nstep=substeps)
            origin = data.qpos[a:a + 3].copy()
            mujoco.mj_multiRay(model, data, origin, dirs, None, 1, body, geomid, dist, None,
                               NUM_RAYS, 128.0)
        return CLOCK() - start


def time_env(env, actions: np.ndarray) -> float:
    """Seconds per step of `actions` in `env` from a reset."""
    return EnvClock(env, actions).run(len(actions)) / len(actions)


def resident_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class RecastClock:
    """Times the LIDAR's second cast (through goals) of `env`: seconds spent, in total."""

    def __init__(self, env):
        self.seconds = 0.0
        lidar = env.task.lidar_sensor
        recast = lidar.see_avatars_through_goals

        def timed(*args):
            start = CLOCK()
            try:
                return recast(*args)
            finally:
                self.seconds += CLOCK() - start

        lidar.see_avatars_through_goals = timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--chunk", type=int, default=100,
                        help="steps each variant runs before the next one's turn")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="cpu",
                        help="cpu: this thread's CPU time (what the work costs, also on a "
                             "shared machine); wall: elapsed time")
    args = parser.parse_args()
    global CLOCK
    CLOCK = CLOCKS[args.clock]
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, size=(args.steps, 5))
    print(f"{'task':<20}{'ours':>8}{'raw':>8}{'ratio':>7}{'idle co-player':>16}"
          f"{'none':>8}{'bot/idle':>10}{'bot/none':>10}{'re-cast':>16}   (steps/s)")
    for task in TASKS:
        envs = {
            "bot": suite.load("goalcycle", task, task_kwargs={"random": 1}),
            "idle": suite.load("goalcycle", task, task_kwargs={
                "random": 1, "coplayer_controllers": [IdleCoPlayer()]}),
            "none": suite.load("goalcycle", task, task_kwargs={"random": 1, "coplayer": "none"}),
        }
        recast_env = suite.load("goalcycle", task, task_kwargs={"random": 1})
        for env in envs.values():
            time_env(env, actions[:200])  # compile and warm up
        time_env(recast_env, actions[:200])
        recast_clock = RecastClock(recast_env)  # after the first reset has built the LIDAR
        times = {name: [] for name in [*envs, "raw", "re-cast"]}
        for _ in range(args.repeats):
            clocks = {name: EnvClock(env, actions) for name, env in envs.items()}
            clocks["raw"] = RawClock(envs["bot"])
            clocks["re-cast env"] = EnvClock(recast_env, actions)
            recast_clock.seconds = 0.0
            seconds = dict.fromkeys(clocks, 0.0)
            # Chunks of every variant in turn: a passing load weighs on all alike.
            for start in range(0, args.steps, args.chunk):
                chunk = min(args.chunk, args.steps - start)
                for name, clock in clocks.items():
                    seconds[name] += clock.run(chunk)
            for name in [*envs, "raw"]:
                times[name].append(seconds[name] / args.steps)
            times["re-cast"].append(recast_clock.seconds / args.steps)
        t = {name: statistics.median(values) for name, values in times.items()}
        raw = t["raw"]
        recast = t["re-cast"]
        # Each repeat's ours and raw ran interleaved: the median of their ratios.
        ratio = statistics.median(a / b for a, b in zip(times["bot"], times["raw"]))
        print(f"{task:<20}{1 / t['bot']:>8,.0f}{1 / raw:>8,.0f}{ratio:>7.2f}"
              f"{1 / t['idle']:>16,.0f}{1 / t['none']:>8,.0f}"
              f"{t['idle'] / t['bot']:>10.0%}{t['none'] / t['bot']:>10.0%}"
              f"{recast * 1e6:>8.1f} us {recast / raw:>4.0%}")
    print(f"peak resident memory: {resident_mb():.0f} MB (this process, all environments)")


if __name__ == "__main__":
    main()
