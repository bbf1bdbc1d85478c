"""How often the follower reference policy has the expert in its LIDAR, by distance.

    python benchmarks/coplayer_visibility.py [--task four_goals] [--world-size 16]
        [--seeds 8] [--first-seed 0] [--episode-length 1800]

The follower (`goalcycle_suite.bots.baselines.follower`) drives the focal player behind
the expert bot (coplayer="bot", dropout="no"). Each step's reading counts as seeing the
expert when LIDAR channel 3 (avatar) is hot in at least one of the 196 rays; the step is
binned by the distance between the two avatars' centres. Prints, per bin, the share of
all steps that fall in it and the share of those steps with the expert in the LIDAR,
then the same for 3-6 m (the trailing distances that matter) and overall. The default
setting (four_goals in a 16 m world) is the agent's training setting; `--world-size 0`
keeps the task's own size (23 m for five_goals).
"""

from __future__ import annotations

import argparse

import numpy as np

from following import trace  # benchmarks/following.py: the same episode, any policy
from goalcycle_suite.bots.baselines import follower

BINS = ((0.0, 2.0, "0-2 m"), (2.0, 3.0, "2-3 m"), (3.0, 4.0, "3-4 m"), (4.0, 6.0, "4-6 m"),
        (6.0, 8.0, "6-8 m"), (8.0, np.inf, ">8 m"))


def follower_episode(task: str, seed: int, world_size: float | None = None,
                     episode_length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One follower episode: per step, the focal-expert distance and whether the LIDAR
    saw the expert (the reading after each step, and the positions in that state)."""
    kwargs = {"coplayer": "bot", "dropout": "no"}
    if world_size:
        kwargs["world_size"] = world_size
    if episode_length:
        kwargs["episode_length"] = episode_length
    distances, seen, _ = trace(follower, task, seed, kwargs)
    return distances, seen


def table(distances: np.ndarray, seen: np.ndarray) -> list[tuple[str, float, float, int]]:
    """(bin, share of steps, share seen, steps) per bin, then 3-6 m and all."""
    rows = []
    for lo, hi, name in BINS + ((3.0, 6.0, "3-6 m"), (0.0, np.inf, "all")):
        mask = (distances >= lo) & (distances < hi)
        n = int(mask.sum())
        rows.append((name, n / len(distances), float(seen[mask].mean()) if n else float("nan"), n))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="four_goals")
    parser.add_argument("--world-size", type=float, default=16.0,
                        help="world side in m (the training setting: 16); 0 keeps the task's")
    parser.add_argument("--seeds", type=int, default=8, help="episodes, one world per seed")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--episode-length", type=int, default=0, help="0 keeps the task's")
    args = parser.parse_args()
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    distances, seen = [], []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        d, s = follower_episode(args.task, seed, args.world_size or None,
                                args.episode_length or None)
        distances.append(d)
        seen.append(s)
    distances, seen = np.concatenate(distances), np.concatenate(seen)
    size = f"{args.world_size:g} m" if args.world_size else "its own size"
    print(f"follower behind the expert, {args.task} at {size}, seeds "
          f"{args.first_seed}-{args.first_seed + args.seeds - 1}, {len(distances)} steps, "
          f"median distance {np.median(distances):.1f} m")
    print("| distance | share of steps | expert in the LIDAR |")
    print("|---|---|---|")
    for name, share, visible, _ in table(distances, seen):
        print(f"| {name} | {share:.2f} | {visible:.2f} |")


if __name__ == "__main__":
    main()
