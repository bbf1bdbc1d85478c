"""`EnvironmentWrapper`: a dm_env.Environment that forwards everything to another one.

Subclasses override what they change (the recorder, the human-play session); anything
else (specs, `task`, `physics`, ...) reaches the wrapped environment.
"""

from __future__ import annotations

import dm_env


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
