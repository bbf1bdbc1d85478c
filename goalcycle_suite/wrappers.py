"""`EnvironmentWrapper`: a dm_env.Environment that forwards everything to another one.

Subclasses override what they change (the recorder, the human-play session); anything
else (specs, `task`, `physics`, ...) reaches the wrapped environment.
"""

from __future__ import annotations

import dm_env
import numpy as np
from dm_env import specs


class EnvironmentWrapper(dm_env.Environment):

    def __init__(self, env):
        self._env = env

    def reset(self):
        return self._env.reset()

    def step(self, action):
        return self._env.step(action)

    def observation_spec(self):
        return self._env.observation_spec()

    def action_spec(self):
        return self._env.action_spec()

    def reward_spec(self):
        return self._env.reward_spec()

    def discount_spec(self):
        return self._env.discount_spec()

    def close(self):
        self._env.close()

    def __getattr__(self, name):
        # Only called for names not found on the wrapper: task, physics, random_state, ...
        if name.startswith("__") or name == "_env":
            raise AttributeError(name)
        return getattr(self._env, name)


# The observations GoalSensor adds: privileged readings of the hidden order, for training
# targets and shaping (never a network input, never an evaluation's).
GOAL_SENSOR_KEYS = ("next_goal", "next_goal_known", "next_goal_colour", "paying_goal_distance",
                    "recent_goal_colours")
RECENT_GOALS = 3  # entries "recent_goal_colours" names: in 4-goal games they fix the next


class GoalSensor(EnvironmentWrapper):
    """Adds the focal player's privileged goal readings (GoalCycleTask.goal_sensor) to
    every observation: "next_goal" (3,) float32, the goal that pays next in the player's
    frame (zeros until the direction is fixed), "next_goal_known" () float32 (1 once it
    is), "next_goal_colour" () int32, that goal's index in dimensions.GOAL_PALETTE (-1
    until the direction is fixed), and "paying_goal_distance" () float32, metres to the
    nearest goal whose entry would pay now. Like the AVATAR sensor they read the game's hidden state: loss
    targets and shaping only. Beside them "recent_goal_colours" (RECENT_GOALS,) int32:
    the colours (palette indices) of the player's own last RECENT_GOALS entries, most
    recent first, -1 for entries not yet made (GoalCycleTask.recent_goal_colours): what the
    player saw itself, read from the game's state, also a loss target only."""

    def _with_goals(self, timestep):
        offset, known, distance = self._env.task.goal_sensor(self._env.physics)
        observation = {**timestep.observation, "next_goal": offset,
                       "next_goal_known": np.float32(known),
                       "next_goal_colour": np.int32(self._env.task.next_goal_colour()),
                       "paying_goal_distance": np.float32(distance),
                       "recent_goal_colours": self._env.task.recent_goal_colours(
                           count=RECENT_GOALS)}
        return timestep._replace(observation=observation)

    def reset(self):
        return self._with_goals(self._env.reset())

    def step(self, action):
        return self._with_goals(self._env.step(action))

    def observation_spec(self):
        return {**self._env.observation_spec(),
                "next_goal": specs.Array((3,), np.float32, "next_goal"),
                "next_goal_known": specs.Array((), np.float32, "next_goal_known"),
                "next_goal_colour": specs.Array((), np.int32, "next_goal_colour"),
                "paying_goal_distance": specs.Array((), np.float32, "paying_goal_distance"),
                "recent_goal_colours": specs.Array((RECENT_GOALS,), np.int32,
                                                   "recent_goal_colours")}
