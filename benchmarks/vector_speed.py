"""World steps per second per core: VectorEnv of B worlds against single environments.

    python benchmarks/vector_speed.py [--task five_goals] [--sizes 1 4 16] [--steps 1200]
                                      [--repeats 5] [--chunk 50] [--clock cpu] [--gym]
                                      [--rollout] [--mujoco-share] [--profile]

In one process pinned to one core, with the task's default co-player (the bot) and
random focal actions:
  single:     one `suite.load` environment, `env.step` (dm_env, auto-reset on the call
              after LAST), the reference;
  vector B:   `VectorEnv(task, B)`, one `step` for B worlds; steps/s counts world steps
              (B per call);
  singles B:  the largest B's worlds as B single environments, `env.step` each in turn;
  raw B:      the floor: the same B worlds' MuJoCo work alone (4 substeps of mj_step
              and one mj_multiRay of the LIDAR's 196 rays per world step), which
              bounds what any batching that keeps each world's own MjData can reach;
  gym:        (--gym) one world through `gymnasium.make("GoalCycle3D/<task>-v0")`
              (Shimmy's dm_control conversion, the passive checker and order
              enforcing wrappers, reset on terminated or truncated), and
  gym vec 16: (--gym) `gymnasium.make_vec(..., num_envs=16,
              vectorization_mode="vector_entry_point")`.
Each repeat interleaves the variants in chunks of --chunk world steps per world, so that
a load that comes and goes weighs on all alike, and times them with this thread's CPU
time (--clock wall: elapsed time). Prints each variant's median steps/s over repeats and
the median of its per-repeat ratio to the single environment.

--rollout: the physics alone, B worlds' 4 substeps with `mujoco.mj_step` each against
one `mujoco.rollout.rollout` call for the B worlds (one thread), and whether the two
give the same bits over 50 control steps (rollout restarts every call from a state
without the solver's warm start unless it is passed, and returns no warm start).
--mujoco-share: the time spent inside MuJoCo's own calls (mj_step, the LIDAR's
mj_multiRay, the avatars' mj_ray and mj_geomDistance, mj_kinematics, ...) per world
step, each call timed on its own, in the single environment, VectorEnv(16) and its 16
worlds as single environments; its share of each one's step (timed without the
wrappers just before); and the ceiling it sets: the world steps/s per core if
everything around those calls took no time, against the single environment's rate of
the table above. Batching that keeps each world's MuJoCo calls (as bit-identical worlds
must) cannot pass it.
--profile: a cProfile of VectorEnv(16) steps, the top entries by own time.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import time

import mujoco
import numpy as np

from goalcycle_suite import suite
from goalcycle_suite.lidar import NUM_RAYS, local_ray_directions
from goalcycle_suite.vector import VectorEnv

CLOCKS = {"cpu": time.thread_time, "wall": time.perf_counter}


class _OneEnv:
    """Steps `self.env` (one environment or one batched one) through its actions."""

    def run(self, steps):
        env, chunk = self.env, self.actions[self.next:self.next + steps]
        start = self.clock()
        for action in chunk:
            env.step(action)  # dm_env resets on the call after LAST
        self.next += len(chunk)
        return self.clock() - start


class Single(_OneEnv):
    def __init__(self, task, actions, clock):
        self.env = suite.load("goalcycle", task, task_kwargs={"random": 1})
        self.env.reset()
        self.actions, self.next, self.clock, self.worlds = actions[:, 0], 0, clock, 1


class Vector(_OneEnv):
    def __init__(self, task, actions, clock, worlds):
        self.env = VectorEnv(task, worlds, seeds=1)
        self.env.reset()
        self.actions, self.next, self.clock, self.worlds = actions[:, :worlds], 0, clock, worlds


class Singles:
    """B single environments (seeds 1..B, VectorEnv's worlds) stepped one after another."""

    def __init__(self, task, actions, clock, worlds):
        self.envs = [suite.load("goalcycle", task, task_kwargs={"random": 1 + b})
                     for b in range(worlds)]
        for env in self.envs:
            env.reset()
        self.actions, self.next, self.clock, self.worlds = actions[:, :worlds], 0, clock, worlds

    def run(self, steps):
        envs, chunk = self.envs, self.actions[self.next:self.next + steps]
        start = self.clock()
        for actions in chunk:
            for env, action in zip(envs, actions):
                env.step(action)
        self.next += len(chunk)
        return self.clock() - start


class Raw:
    """The floor: the B worlds' MuJoCo work alone (4 substeps of mj_step and one
    mj_multiRay of 196 rays from the focal avatar per world step), on copies of their
    data, from the state VectorEnv's worlds start in."""

    def __init__(self, task, actions, clock, worlds):
        envs = VectorEnv(task, worlds, seeds=1)
        envs.reset()
        self.models = [env.physics.model.ptr for env in envs.envs]
        self.datas = []
        for env, model in zip(envs.envs, self.models):
            data = mujoco.MjData(model)
            mujoco.mj_copyData(data, model, env.physics.data.ptr)
            self.datas.append(data)
        model = self.models[0]
        self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "focal/body")
        self.adr = int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT,
                                                           "focal/x")])
        self.substeps = envs.envs[0].task.physics_steps_per_control_step
        self.dirs = local_ray_directions().ravel().copy()
        self.geomid = np.empty(NUM_RAYS, dtype=np.int32)
        self.dist = np.empty(NUM_RAYS)
        self.clock, self.worlds = clock, worlds

    def run(self, steps):
        a, n, body, dirs = self.adr, self.substeps, self.body, self.dirs
        geomid, dist = self.geomid, self.dist
        start = self.clock()
        for _ in range(steps):
            for model, data in zip(self.models, self.datas):
                mujoco.mj_step(model, data, n)
                mujoco.mj_multiRay(model, data, data.qpos[a:a + 3].copy(), dirs, None, 1, body,
                                   geomid, dist, None, NUM_RAYS, 128.0)
        return self.clock() - start


class Gym:
    def __init__(self, task, actions, clock):
        import gymnasium
        import goalcycle_suite.gym  # noqa: F401  (registers the ids)
        self.env = gymnasium.make(f"GoalCycle3D/{task}-v0", seed=1)
        self.env.reset()
        self.actions, self.next, self.clock, self.worlds = actions[:, 0], 0, clock, 1

    def run(self, steps):
        env, chunk = self.env, self.actions[self.next:self.next + steps]
        start = self.clock()
        for action in chunk:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        self.next += len(chunk)
        return self.clock() - start


class GymVec(_OneEnv):
    def __init__(self, task, actions, clock, worlds=16):
        import gymnasium
        import goalcycle_suite.gym  # noqa: F401
        self.env = gymnasium.make_vec(f"GoalCycle3D/{task}-v0", num_envs=worlds,
                                      vectorization_mode="vector_entry_point")
        self.env.reset(seed=1)
        self.actions, self.next, self.clock, self.worlds = actions[:, :worlds], 0, clock, worlds



def rollout_check(task: str, worlds: int, steps: int, clock) -> None:
    """The physics alone: per-world mj_step against one rollout call per control step."""
    from mujoco import rollout
    envs = [suite.load("goalcycle", task, task_kwargs={"random": 1 + b}) for b in range(worlds)]
    for env in envs:
        env.reset()
    models = [env.physics.model.ptr for env in envs]
    substeps = envs[0].task.physics_steps_per_control_step
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    ref = [mujoco.MjData(m) for m in models]
    for m, d, env in zip(models, ref, envs):
        mujoco.mj_copyData(d, m, env.physics.data.ptr)
    trial = [mujoco.MjData(m) for m in models]
    for m, d, env in zip(models, trial, envs):
        mujoco.mj_copyData(d, m, env.physics.data.ptr)
    nstate = mujoco.mj_stateSize(models[0], spec)
    nv, nu = models[0].nv, models[0].nu
    state = np.empty((worlds, nstate))
    warm = np.empty((worlds, nv))
    control = np.empty((worlds, substeps, nu))
    out = np.empty((worlds, substeps, nstate))
    scratch = mujoco.MjData(models[0])

    def stepped():
        for m, d in zip(models, ref):
            mujoco.mj_step(m, d, substeps)

    def rolled():
        for b, (m, d) in enumerate(zip(models, trial)):
            mujoco.mj_getState(m, d, state[b], spec)
            warm[b] = d.qacc_warmstart
            control[b] = d.ctrl
        rollout.rollout(models, scratch, state, control, nstep=substeps, initial_warmstart=warm,
                        state=out, skip_checks=True)
        for b, (m, d) in enumerate(zip(models, trial)):
            mujoco.mj_setState(m, d, out[b, -1], spec)

    same = True
    for _ in range(50):
        stepped()
        rolled()
        same = same and all(np.array_equal(a.qpos, b.qpos) and np.array_equal(a.qvel, b.qvel)
                            for a, b in zip(ref, trial))
    times = {"mj_step": [], "rollout": []}
    for _ in range(5):
        for name, fn in (("mj_step", stepped), ("rollout", rolled)):
            start = clock()
            for _ in range(steps):
                fn()
            times[name].append((clock() - start) / (steps * worlds))
    t = {k: statistics.median(v) for k, v in times.items()}
    print(f"physics of {worlds} worlds, per world step: mj_step {t['mj_step'] * 1e6:.1f} us, "
          f"rollout (incl. state in and out) {t['rollout'] * 1e6:.1f} us; same bits over 50 "
          f"control steps: {same} (rollout returns no warm start: each call's worlds restart "
          f"from the one mj_getState can't hand back)")


class _TimedMujoco:
    """Replaces every `mujoco.mj_*` function with one that adds its thread CPU time to
    `self.seconds` (the suite looks them up on the module at each call); restores them
    on exit."""

    def __enter__(self):
        self.seconds, self._saved = 0.0, {}
        for name in dir(mujoco):
            fn = getattr(mujoco, name)
            if name.startswith("mj_") and callable(fn):
                self._saved[name] = fn
                setattr(mujoco, name, self._timed(fn))
        return self

    def _timed(self, fn):
        clock = time.thread_time

        def timed(*args, **kwargs):
            start = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += clock() - start
        return timed

    def __exit__(self, *exc):
        for name, fn in self._saved.items():
            setattr(mujoco, name, fn)


def mujoco_share(task: str, actions, single_rate: float, steps: int, repeats: int) -> None:
    """MuJoCo's own time per world step in the single environment, VectorEnv(16) and the
    same 16 worlds as single environments, and the steps/s ceiling it sets (see
    --mujoco-share)."""
    for name, variant in (("single", Single(task, actions, time.thread_time)),
                          ("vector 16", Vector(task, actions, time.thread_time, 16)),
                          ("singles 16", Singles(task, actions, time.thread_time, 16))):
        variant.run(100)
        inside, whole = [], []
        for _ in range(repeats):
            whole.append(variant.run(steps) / (steps * variant.worlds))
            with _TimedMujoco() as timer:
                variant.run(steps)
            inside.append(timer.seconds / (steps * variant.worlds))
        inside, whole = statistics.median(inside), statistics.median(whole)
        ceiling = 1.0 / inside
        print(f"{name}: MuJoCo's own calls {inside * 1e6:.1f} us per world step, {inside / whole:.0%} "
              f"of its step ({whole * 1e6:.1f} us); ceiling {ceiling:,.0f} world steps/s = "
              f"{ceiling / single_rate:.2f}x single")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="five_goals")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--steps", type=int, default=1200, help="control steps per world per repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--chunk", type=int, default=50)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="cpu")
    parser.add_argument("--gym", action="store_true")
    parser.add_argument("--rollout", action="store_true")
    parser.add_argument("--mujoco-share", action="store_true")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    clock = CLOCKS[args.clock]
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    biggest = max(args.sizes + ([16] if args.gym else []))
    total = max(args.steps, 600) * args.repeats + 200  # --mujoco-share: 2 x 300 a repeat
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(total, biggest, 5))
    variants = {"single": Single(args.task, actions, clock)}
    for b in args.sizes:
        variants[f"vector {b}"] = Vector(args.task, actions, clock, b)
    variants[f"singles {biggest}"] = Singles(args.task, actions, clock, biggest)
    variants[f"raw {biggest}"] = Raw(args.task, actions, clock, biggest)
    if args.gym:
        variants["gym"] = Gym(args.task, actions, clock)
        variants["gym vec 16"] = GymVec(args.task, actions, clock)
    for v in variants.values():
        v.run(200)  # compile and warm up
    rates = {name: [] for name in variants}
    ratios = {name: [] for name in variants}
    for _ in range(args.repeats):
        seconds = dict.fromkeys(variants, 0.0)
        for start in range(0, args.steps, args.chunk):
            n = min(args.chunk, args.steps - start)
            for name, v in variants.items():
                seconds[name] += v.run(n)
        for name, v in variants.items():
            rates[name].append(args.steps * v.worlds / seconds[name])
        for name in variants:
            ratios[name].append(rates[name][-1] / rates["single"][-1])
    print(f"{args.task}, one core, {args.clock} time, medians of {args.repeats} repeats of "
          f"{args.steps} steps per world")
    print(f"{'variant':<14}{'world steps/s':>15}{'x single':>10}")
    for name in variants:
        print(f"{name:<14}{statistics.median(rates[name]):>15,.0f}"
              f"{statistics.median(ratios[name]):>10.2f}")
    if args.rollout:
        rollout_check(args.task, 16, 200, clock)
    if args.mujoco_share:
        mujoco_share(args.task, actions, statistics.median(rates["single"]), 300,
                     args.repeats)
    if args.profile:
        v = Vector(args.task, actions, clock, 16)
        v.run(100)
        profiler = cProfile.Profile()
        profiler.enable()
        v.run(600)
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(18)


if __name__ == "__main__":
    main()
