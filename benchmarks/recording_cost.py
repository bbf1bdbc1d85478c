"""What recording costs: steps/s with and without MCAP recording, and file sizes.

    python benchmarks/recording_cost.py [--steps 1800] [--repeats 5] [--tasks ...]

For each task (one co-player, the expert bot; random focal actions), one environment
plays full episodes of `--steps` steps, alternately bare and wrapped in a
`RecordingEnvironment` (the same environment object, so both share every cache); the
repeats interleave the two and the medians are compared. Timing covers reset and every
step, so it includes writing the static world once per episode and finishing the file.
steps/s is wall-clock time; "cpu" is the process's CPU time (all threads: the recorder
compresses and writes on a background thread). Also prints the largest recorded
episode. The budget: at most 25% slower, at most 5 MB per 1800-step episode.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import numpy as np

from goalcycle_suite import suite
from goalcycle_suite.recording import RecordingEnvironment, read_trajectory

TASKS = ("five_goals", "complex_five_goals")
MAX_OVERHEAD = 0.25
MAX_MEGABYTES = 5.0


def play(env, actions: np.ndarray) -> tuple[float, float]:
    """Wall and CPU seconds for one episode: reset, then steps until the last."""
    start, cpu = time.perf_counter(), time.process_time()
    env.reset()
    for action in actions:
        if env.step(action).last():
            break
    return time.perf_counter() - start, time.process_time() - cpu


def measure(task: str, steps: int, repeats: int, folder: str) -> dict:
    env = suite.load("goalcycle", task, task_kwargs={"random": 0, "episode_length": steps})
    recorder = RecordingEnvironment(env, os.path.join(folder, task + "_{episode:03d}.mcap"))
    actions = np.random.default_rng(0).uniform(-1, 1, size=(steps, 5))
    play(env, actions[:50])  # warm up: compile kernels, fill caches
    play(recorder, actions[:50])
    bare, recorded = [], []
    for _ in range(repeats):
        bare.append(play(env, actions))
        recorded.append(play(recorder, actions))
    sizes = [os.path.getsize(p) / 1e6 for p in recorder.paths[1:]]
    trajectory = read_trajectory(recorder.paths[-1])
    assert trajectory.num_steps == steps and trajectory.complete
    recorder.close()
    bare_wall = statistics.median(t for t, _ in bare)
    recorded_wall = statistics.median(t for t, _ in recorded)
    bare_cpu = statistics.median(c for _, c in bare)
    recorded_cpu = statistics.median(c for _, c in recorded)
    return {"task": task, "bare": steps / bare_wall, "recorded": steps / recorded_wall,
            "overhead": recorded_wall / bare_wall - 1.0,
            "cpu_overhead": recorded_cpu / bare_cpu - 1.0, "megabytes": max(sizes)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1800)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    args = parser.parse_args()
    megabyte_budget = MAX_MEGABYTES * args.steps / 1800
    print(f"{args.steps}-step episodes, medians of {args.repeats} (bare and recorded "
          f"interleaved); budget: overhead <= {MAX_OVERHEAD:.0%}, file <= "
          f"{megabyte_budget:.2f} MB; {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}")
    print(f"{'task':<20} {'bare steps/s':>12} {'recorded':>10} {'overhead':>9} "
          f"{'cpu':>7} {'file MB':>8}  verdict")
    failed = False
    with tempfile.TemporaryDirectory() as folder:
        for task in args.tasks:
            r = measure(task, args.steps, args.repeats, folder)
            ok = r["overhead"] <= MAX_OVERHEAD and r["megabytes"] <= megabyte_budget
            failed |= not ok
            print(f"{r['task']:<20} {r['bare']:>12.0f} {r['recorded']:>10.0f} "
                  f"{r['overhead']:>8.1%} {r['cpu_overhead']:>7.1%} {r['megabytes']:>8.2f}  "
                  f"{'ok' if ok else 'OVER BUDGET'}")
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
