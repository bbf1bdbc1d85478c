"""What recording an agent's belief costs: ms per step of a recorded agent episode with
and without the belief topics (agent_mpo.belief_of + RecordingEnvironment.record_belief).

    python benchmarks/belief_recording_cost.py [--preset cpu] [--steps 900] [--repeats 3]

An untrained agent of the preset's network sizes (the cost does not depend on the
weights) acts deterministically with one BLAS thread in one five_goals world; each
repeat plays the same episode recorded without beliefs, then with them (the units
0..7 as neurons), and the medians are compared. Timing covers reset, acting and every
step (so it includes the episode's recording).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import jax
import numpy as np

import agent_mpo
from agent_mpo.actor import Actor
from agent_mpo.config import get_config
from agent_mpo import builder
from agent_mpo.process_settings import limit_blas_threads
from goalcycle_suite import suite
from goalcycle_suite.recording import RecordingEnvironment, read_trajectory


def play(recorder, env, actor, beliefs: bool) -> float:
    start = time.perf_counter()
    timestep = recorder.reset()
    actor.observe_first(timestep)
    while not timestep.last():
        action = actor.select_action(timestep.observation)
        if beliefs:
            belief = agent_mpo.belief_of(actor, env.task.snapshot(env.physics), range(8))
            if belief is not None:
                recorder.record_belief(belief)
        timestep = recorder.step(action)
        actor.observe(action, timestep)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--steps", type=int, default=900)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    limit_blas_threads()
    config = get_config(args.preset)
    networks = builder.make_networks(config)
    params = jax.device_get(networks.init(jax.random.PRNGKey(0)))
    actor = Actor(networks, params, deterministic=True)
    env = suite.load("goalcycle", "five_goals",
                     task_kwargs={"random": 0, "episode_length": args.steps})
    with tempfile.TemporaryDirectory() as folder:
        recorder = RecordingEnvironment(env, os.path.join(folder, "ep_{episode:03d}.mcap"))
        play(recorder, env, actor, False)  # warm up
        play(recorder, env, actor, True)
        plain, with_beliefs = [], []
        for _ in range(args.repeats):
            plain.append(play(recorder, env, actor, False))
            with_beliefs.append(play(recorder, env, actor, True))
        beliefs = read_trajectory(recorder.paths[-1]).beliefs
        size = (os.path.getsize(recorder.paths[-1]) - os.path.getsize(recorder.paths[-2])) / 1e3
        recorder.close()
    a = statistics.median(plain) / args.steps * 1e3
    b = statistics.median(with_beliefs) / args.steps * 1e3
    print(f"preset {args.preset} (core {config.core_size}, action_repeat "
          f"{config.action_repeat}), {args.steps}-step episodes, medians of {args.repeats}, "
          f"{len(beliefs)} beliefs per episode; {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}")
    print(f"recorded agent episode: {a:.3f} ms/step without beliefs, {b:.3f} ms/step with "
          f"them: +{b - a:.3f} ms/step (+{b / a - 1:.1%}), file +{size:.0f} kB")


if __name__ == "__main__":
    main()
