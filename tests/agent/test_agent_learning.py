"""Learning sanity: the Actor + Learner loop (no threads) improves the return on a tiny task.

The task is a one-dimensional continuous bandit with the suite's observation keys:
episodes of 10 steps, reward 1 - |action[0] - 0.7| per step (the other four action
dimensions do nothing), so a return of 10 is optimal. The agent starts from the
initial policy u ~ N(~0, 0.5), a = tanh(u), whose expected return is
10 * (1 - E|tanh(u) - 0.7|) = 2.94 (Monte Carlo, 1e6 samples). Over seeds 0-3 the smoke
preset, with one learner step per environment step, reached a mean return of 7.3-9.4 over
episodes 150-200 (2000 environment steps; the first 10 episodes: 2.2-2.5). The test
asks for 6.0 with seed 0 (it got 8.2).

When this test was written the critic read the belief through a stop-gradient, and a
contextual variant (the best action written into the LIDAR) was not learned in this
budget; with the critic's loss training the torso (the current design) that variant
reached ~8.5-9 of 10.
"""

from __future__ import annotations


import dm_env
import jax
import numpy as np
from dm_env import specs

from tests.agent import learning_loop
from agent_mpo.config import get_config

jax.config.update("jax_platform_name", "cpu")

TARGET = 0.7
EPISODE = 10
INITIAL_RETURN = 2.94   # the initial policy's expected return (see above)
THRESHOLD = 6.0






class Bandit(dm_env.Environment):
    """Episodes of EPISODE steps; reward 1 - |a[0] - TARGET|; suite-shaped observations."""

    def __init__(self, seed: int):
        self._rng = np.random.default_rng(seed)
        self._t = 0

    def _observation(self, prev_reward):
        lidar = np.zeros((14, 14, 9), np.float32)
        lidar[7:, :, 4] = 1.0                     # "terrain" below the horizon
        lidar[..., 5] = self._rng.uniform(0.4, 0.6)  # distances: noise the agent must ignore
        return {"lidar": lidar, "prev_reward": np.float32(prev_reward),
                "avatar": np.zeros(3, np.float32), "avatar_visible": np.float32(0.0)}

    def reset(self):
        self._t = 0
        return dm_env.restart(self._observation(0.0))

    def step(self, action):
        reward = 1.0 - abs(float(action[0]) - TARGET)
        self._t += 1
        observation = self._observation(reward)
        if self._t >= EPISODE:
            return dm_env.truncation(reward, observation)
        return dm_env.transition(reward, observation)

    def observation_spec(self):
        return {"lidar": specs.Array((14, 14, 9), np.float32, "lidar"),
                "prev_reward": specs.Array((), np.float32, "prev_reward"),
                "avatar": specs.Array((3,), np.float32, "avatar"),
                "avatar_visible": specs.Array((), np.float32, "avatar_visible")}

    def action_spec(self):
        return specs.BoundedArray((5,), np.float64, -1.0, 1.0)


def train(seed: int, env_steps: int):
    returns, _, learner = learning_loop.train(get_config("smoke"), Bandit(seed), seed, env_steps)
    return returns, learner


def test_return_rises_past_threshold_on_a_tiny_continuous_task():
    returns, learner = train(seed=0, env_steps=2000)
    assert len(returns) == 200
    early, late = returns[:10].mean(), returns[-50:].mean()
    assert early < INITIAL_RETURN + 1.5, early   # it did start from the initial policy
    assert late > THRESHOLD, (early, late)
    assert learner.steps > 1900
    metrics = {k: float(v) for k, v in learner.last_metrics.items()}
    assert all(np.isfinite(v) for v in metrics.values()), metrics
