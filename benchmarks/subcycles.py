"""The paper's subcycle table: the expert bot following subcycles of each length.

    python benchmarks/subcycles.py [--samples 20] [--seed 0]

Flat, empty 32 m world, one representative game per goal count (as in the paper), and
`--samples` episodes of 1800 steps per row. A subcycle of length L is L consecutive
goals of a rewarding order (each goal correctly follows the one before; the disconnect
is only between the end and the start), chosen at random per sample, visited cyclically.
"""

from __future__ import annotations

import argparse

import numpy as np

from goalcycle_suite import suite
from goalcycle_suite.bots.expert import ExpertBot
from goalcycle_suite.coplayers import PrivilegedActor

PAPER = {4: {2: "1.2 ± 1", 3: "8.6 ± 1", 4: "20.4 ± 2"},
         5: {2: "1.2 ± 1", 3: "8.3 ± 2", 4: "12.6 ± 2", 5: "23.5 ± 3"}}


def subcycle_scores(num_goals: int, length: int, samples: int, seed: int) -> list[float]:
    rng = np.random.default_rng([seed, num_goals, length])
    scores = []
    for sample in range(samples):
        # One world and game per goal count; the bot's spawn and subcycle vary per sample.
        env = suite.load("goalcycle", f"{['four', 'five'][num_goals - 4]}_goals", task_kwargs={
            "random": seed, "world_size": 32.0, "coplayer": "none"})
        timestep = env.reset()
        order = env.task.snapshot(env.physics).orders[int(rng.integers(2))]
        start = int(rng.integers(num_goals))
        route = tuple(order[(start + k) % num_goals] for k in range(length))
        actor = PrivilegedActor(env, ExpertBot(route=route), seed=sample)
        actor.observe_first(timestep)
        while not timestep.last():
            timestep = env.step(actor.select_action(timestep.observation))
        scores.append(env.task.snapshot(env.physics).players[0].score)
    return scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print("| game | subcycle length | paper | ours (mean ± std) |")
    print("|---|---|---|---|")
    for num_goals, rows in PAPER.items():
        for length, paper in rows.items():
            scores = subcycle_scores(num_goals, length, args.samples, args.seed)
            print(f"| {num_goals}-goal | {length} | {paper} | {np.mean(scores):.1f} ± {np.std(scores):.1f} |",
                  flush=True)


if __name__ == "__main__":
    main()
