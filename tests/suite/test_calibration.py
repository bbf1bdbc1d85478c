"""Speed calibration: expert play enters about 20 goals per episode (the paper: 20.4 +- 2)."""

import numpy as np
import pytest

from goalcycle_suite import suite
from goalcycle_suite.coplayers import PrivilegedActor, StraightLineExpert


def expert_score(seed: int) -> tuple[float, int]:
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": seed, "world_size": 32.0, "coplayer": "none"})
    actor = PrivilegedActor(env, StraightLineExpert(speed=11.0), seed=seed)
    timestep = env.reset()
    actor.observe_first(timestep)
    mistakes = 0
    while not timestep.last():
        timestep = env.step(actor.select_action(timestep.observation))
        mistakes += timestep.reward < 0
    return env.task.snapshot(env.physics).players[0].score, mistakes


@pytest.mark.slow  # calibration episodes
def test_straight_line_expert_scores_about_twenty_in_a_flat_32m_four_goal_world():
    results = [expert_score(seed) for seed in range(8)]
    scores = np.array([s for s, _ in results])
    # Over 20 seeds we measured 20.9 +- 4.1 (layouts vary; the paper's +-2 is one game).
    # 8 seeds put the mean's standard error near 1.5: +-3.5 is over two of them.
    assert 17.0 <= scores.mean() <= 24.0, scores
    assert sum(m for _, m in results) <= 2 * len(results)  # it rarely enters a wrong goal
