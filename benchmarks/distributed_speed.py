"""Environment steps per hour: the embedded mode against Ray with K environment workers.

    python benchmarks/distributed_speed.py [--preset cpu] [--workers 1 2] [--envs 1 4]
                                          [--seconds 75] [--repeats 1] [--set KEY=VALUE]

--envs B: each acting thread (embedded) or Ray worker steps B worlds together, their
decisions one batched network step (run.py --envs-per-actor); every mode is measured at
every B. --set passes configuration overrides to run.py (e.g. samples_per_insert=0 to
measure acting without the learner's rate limit).

Every configuration is a fresh `agent_mpo/run.py` process (the Ray ones start their own
local Ray session) training from scratch in a temporary logdir; configurations take turns
within each repeat. Its speed is measured from its log rows (one a second) over --seconds
of wall-clock time after warm-up, which ends at the first row with both environment and
learner steps (Ray started, actors up, everything compiled); then it is stopped with
SIGTERM. All runs share one JAX compilation cache, so only the first compiles. Prints a
Markdown table of medians over the repeats: environment steps per second and per hour,
learner updates per second, the environment-step ratio to the embedded mode, the CPU
cores the run's processes used (their CPU time over the window, Ray's included) and the
environment steps per CPU-second (which, unlike throughput, does not depend on how much
of a busy machine a configuration gets), with the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def read_rows(logdir: str) -> list[dict]:
    path = os.path.join(logdir, "log.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process and all its descendants (Ray's processes are)."""
    import psutil
    try:
        root = psutil.Process(pid)
        processes = [root] + root.children(recursive=True)
    except psutil.NoSuchProcess:
        return 0.0
    total = 0.0
    for process in processes:
        try:
            times = process.cpu_times()
            total += times.user + times.system
        except psutil.NoSuchProcess:
            pass
    return total


def measure(preset: str, workers: int | None, seconds: float, warmup_timeout: float,
            cache: str, seed: int, envs: int = 1, overrides: tuple[str, ...] = ()) -> dict:
    """One run: (environment steps/s, learner updates/s) over `seconds` after warm-up.
    workers=None: the embedded mode."""
    logdir = tempfile.mkdtemp(prefix="gc_bench_", dir="/tmp")  # short: Ray's socket paths
    command = [sys.executable, "agent_mpo/run.py", "--preset", preset, "--steps", "1000000000",
               "--logdir", logdir, "--log-every", "1", "--seed", str(seed),
               "--checkpoint-every", "1e9", "--envs-per-actor", str(envs)]
    for override in overrides:
        command += ["--set", override]
    if workers is not None:
        command += ["--distributed", "ray", "--num-actors", str(workers)]
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache,
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5",
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")}
    proc = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        seen = 0
        samples = []   # (time the row was seen, env_steps, learner_steps)
        start = time.monotonic()
        while proc.poll() is None:
            rows = read_rows(logdir)
            now = time.monotonic()
            for row in rows[seen:]:
                if row["env_steps"] > 0 and row["learner_steps"] > 0:
                    samples.append((now, row["env_steps"], row["learner_steps"],
                                    cpu_seconds(proc.pid)))
            seen = len(rows)
            if not samples and now - start > warmup_timeout:
                raise RuntimeError(f"{command}: not warmed up after {warmup_timeout:.0f} s")
            if samples and now - samples[0][0] >= seconds:
                break
            time.sleep(0.2)
        if proc.poll() is not None:
            raise RuntimeError(f"{command} exited with {proc.returncode}:\n"
                               f"{proc.stderr.read()[-3000:]}")
        (t0, env0, learn0, cpu0), (t1, env1, learn1, cpu1) = samples[0], samples[-1]
        return {"env": (env1 - env0) / (t1 - t0), "learner": (learn1 - learn0) / (t1 - t0),
                "cores": (cpu1 - cpu0) / (t1 - t0), "per_cpu": (env1 - env0) / (cpu1 - cpu0),
                "window": t1 - t0}
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
        shutil.rmtree(logdir, ignore_errors=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                        help="Ray environment workers (K) to measure beside the embedded mode "
                             "(0: the embedded mode only)")
    parser.add_argument("--seconds", type=float, default=75.0,
                        help="measured wall-clock seconds per run, after warm-up")
    parser.add_argument("--envs", type=int, nargs="+", default=[1],
                        help="worlds per acting thread / Ray worker (run.py --envs-per-actor)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="a run.py configuration override")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--warmup-timeout", type=float, default=400.0)
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.repeats < 1 or min(args.workers) < 0 or min(args.envs) < 1:
        parser.error(f"--seconds={args.seconds} must be > 0, --repeats={args.repeats} >= 1, "
                     f"--workers={args.workers} each >= 0 and --envs={args.envs} each >= 1")
    ray_workers = [k for k in args.workers if k > 0]
    configs = [(workers, envs) for envs in args.envs for workers in [None] + ray_workers]
    results: dict = {c: [] for c in configs}
    cache = tempfile.mkdtemp(prefix="gc_bench_jax_cache_")
    load_before = os.getloadavg()
    try:
        for repeat in range(args.repeats):
            for config in configs:
                workers, envs = config
                name = ("embedded" if workers is None else f"ray K={workers}") + f" B={envs}"
                result = measure(args.preset, workers, args.seconds, args.warmup_timeout,
                                 cache, seed=repeat, envs=envs, overrides=tuple(args.overrides))
                results[config].append(result)
                print(f"repeat {repeat + 1}/{args.repeats} {name}: {result['env']:.0f} env "
                      f"steps/s, {result['learner']:.1f} learner updates/s, "
                      f"{result['cores']:.2f} cores, {result['per_cpu']:.0f} env steps per "
                      f"CPU-second over {result['window']:.0f} s", file=sys.stderr)
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    load_after = os.getloadavg()

    median = lambda config, key: statistics.median(r[key] for r in results[config])
    base = median(configs[0], "env")
    overrides = f" with {' '.join(args.overrides)}" if args.overrides else ""
    print(f"preset {args.preset}{overrides}, {args.seconds:.0f} s per run after warm-up, medians of "
          f"{args.repeats} repeat(s); {os.cpu_count()} CPUs; load average (1 min) "
          f"{load_before[0]:.1f} before, {load_after[0]:.1f} after\n")
    print("| mode | env workers | worlds each (B) | env steps/s | env steps/hour "
          "| learner updates/s | vs embedded B=" f"{configs[0][1]} | cores used "
          "| env steps per CPU-second |")
    print("|---|---|---|---|---|---|---|---|---|")
    for config in configs:
        workers, envs = config
        env_rate = median(config, "env")
        print(f"| {'embedded' if workers is None else 'ray'} | {1 if workers is None else workers} "
              f"| {envs} | {env_rate:,.0f} | {env_rate * 3600:,.0f} "
              f"| {median(config, 'learner'):,.1f} "
              f"| {env_rate / base:.2f}x | {median(config, 'cores'):.2f} "
              f"| {median(config, 'per_cpu'):,.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
