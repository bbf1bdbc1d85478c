"""benchmarks/following.py measures what it says: a player that stays on the expert's heels
is near it and sees it far more often than one that stands still at its spawn point."""

from __future__ import annotations

import importlib.util
import pathlib

import numpy as np

from goalcycle_suite.bots.baselines import random_policy

PATH = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "following.py"
spec = importlib.util.spec_from_file_location("following_benchmark", PATH)
following = importlib.util.module_from_spec(spec)
spec.loader.exec_module(following)

KWARGS = {"coplayer": "bot", "dropout": "no", "world_size": 16.0, "episode_length": 300}


class Chaser:
    """Turns towards the expert and runs at it (privileged: reads the snapshot)."""

    def __init__(self, env):
        self._env = env

    def observe_first(self, timestep):
        pass

    def observe(self, action, timestep):
        pass

    def select_action(self, observation):
        players = self._env.task.snapshot(self._env.physics).players
        offset = players[1].position[:2] - players[0].position[:2]
        bearing = np.arctan2(offset[1], offset[0]) - players[0].yaw
        bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
        return np.array([1.0, 0.0, np.clip(2.0 * bearing, -1, 1), 0.0, 0.0])


class StandStill:
    def observe_first(self, timestep):
        pass

    def observe(self, action, timestep):
        pass

    def select_action(self, observation):
        return np.zeros(5)


def test_a_chaser_is_measured_near_the_expert_and_a_statue_is_not():
    chaser = [following.episode(Chaser, "four_goals", s, KWARGS) for s in (900000000, 900000001)]
    statue = [following.episode(lambda env: StandStill(), "four_goals", s, KWARGS)
              for s in (900000000, 900000001)]
    chased = following.summarise(chaser)
    still = following.summarise(statue)
    assert chased["median_distance"] < 0.5 * still["median_distance"]
    assert chased["near"] > still["near"] + 0.3
    assert chased["seen"] > still["seen"]
    assert still["score"] == 0.0 and still["score_std"] == 0.0
    for row in (chased, still):
        assert 0.0 <= row["near"] <= 1.0 and 0.0 <= row["seen"] <= 1.0
    # Random play is a valid policy for it too (the benchmark's first reference row).
    row = following.episode(random_policy, "four_goals", 900000002, KWARGS)
    assert set(row) == {"score", "median_distance", "near", "seen"}
