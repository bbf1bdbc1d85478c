"""PRIVILEGED training shaping towards the goal that pays next (config.shaping_scale).

Potential-based (Ng, Harada and Russell 1999): F = k (gamma phi(s') - phi(s)) with
gamma the per-step discount, so that the game's optimal policy is unchanged, and
phi(s) = -(metres to the nearest goal whose entry would pay now) while no co-player is
visible (after the expert has gone, and in worlds without one), 0 while one is. phi
reads the game's hidden order (wrappers.GoalSensor), so the bonus travels beside the
reward as the observation "shaping_bonus": the actor adds it to the return it stores
(agent_mpo.actor.Actor.observe), never to the previous-reward input, and the episode's
score, the training CT and every evaluation never see it. Summed over a decision of
action_repeat steps with the per-step discount, it telescopes to
gamma^repeat phi(s_next decision) - phi(s): potential-based at the decision level too.
"""

from __future__ import annotations

import numpy as np

from goalcycle_suite.wrappers import EnvironmentWrapper

SHAPING_BONUS = "shaping_bonus"


def potential(paying_goal_distance: float, coplayer_visible: float) -> float:
    """phi(s): minus the distance to the nearest paying goal once no co-player is
    visible, 0 while one is."""
    return 0.0 if coplayer_visible >= 0.5 else -float(paying_goal_distance)


def shaping_bonus(scale: float, gamma: float, phi: float, next_phi: float) -> float:
    """F = scale (gamma phi(s') - phi(s))."""
    return scale * (gamma * next_phi - phi)


class PotentialShaping(EnvironmentWrapper):
    """Adds "shaping_bonus", F = scale (gamma phi(s') - phi(s)) of the step that led
    here (0 after a reset), to the observations; subclasses give `potential(observation)`.
    A potential of None (undefined in that state) gives no bonus on either transition
    that touches it."""

    def __init__(self, env, scale: float, gamma: float):
        super().__init__(env)
        if not scale > 0:
            raise ValueError(f"scale={scale!r} must be > 0 (reward per metre)")
        self._scale, self._gamma = float(scale), float(gamma)
        self._phi = None

    def potential(self, observation) -> float | None:
        raise NotImplementedError

    def reset(self):
        timestep = self._env.reset()
        self._phi = self.potential(timestep.observation)
        return timestep._replace(observation={**timestep.observation,
                                              SHAPING_BONUS: np.float32(0.0)})

    def step(self, action):
        timestep = self._env.step(action)
        phi = self.potential(timestep.observation)
        bonus = (0.0 if phi is None or self._phi is None
                 else shaping_bonus(self._scale, self._gamma, self._phi, phi))
        self._phi = phi
        # Beside the reward, not in it: the previous-reward input never sees the shaping.
        return timestep._replace(observation={**timestep.observation,
                                              SHAPING_BONUS: np.float32(bonus)})

    def observation_spec(self):
        from dm_env import specs
        return {**self._env.observation_spec(),
                SHAPING_BONUS: specs.Array((), np.float32, SHAPING_BONUS)}


class ShapedTowardsNextGoal(PotentialShaping):
    """The memory shaping, for an environment wrapped in goalcycle_suite.wrappers.GoalSensor."""

    def potential(self, observation) -> float:
        return potential(observation["paying_goal_distance"], observation["avatar_visible"])
