"""`GoalCycleEnvironment`: a composer.Environment with a lean control step.

Composer's generic step runs hooks and an observation update around every physics
substep. GoalCycle3D's task has no substep hooks and reads its observations once per
control step, so this step advances all substeps in one `mj_step` call and updates the
observations once; episodes, specs and observables are otherwise composer's own.
"""

from __future__ import annotations

import dm_env
import mujoco
from dm_control import composer
from dm_control.rl import control

_BAD_QACC = int(mujoco.mjtWarning.mjWARN_BADQACC)


class GoalCycleEnvironment(composer.Environment):

    def step(self, action):
        if self._reset_next_step:
            return self.reset()
        physics = self._physics
        # Validation happens first: a bad action raises before anything has changed.
        self._hooks.before_step(self._physics_proxy, action, self._random_state)
        self._observation_updater.prepare_for_next_control_step()
        model, data = physics.model.ptr, physics.data.ptr
        warnings_before = data.warning[_BAD_QACC].number
        mujoco.mj_step(model, data, nstep=self._n_sub_steps)
        if data.warning[_BAD_QACC].number > warnings_before:
            raise control.PhysicsError(f"physics diverged at time {data.time:.3f} s")
        self._hooks.after_step(self._physics_proxy, self._random_state)
        # The updater counts physics steps and schedules each observation for the last
        # one: tick it once per substep; only the final tick reads the observables.
        for _ in range(self._n_sub_steps):
            self._observation_updater.update()
        reward = self._task.get_reward(self._physics_proxy)
        discount = self._task.get_discount(self._physics_proxy)
        obs = self._observation_updater.get_observation()
        if self._task.should_terminate_episode(self._physics_proxy):
            self._reset_next_step = True
            return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, obs)
        return dm_env.TimeStep(dm_env.StepType.MID, reward, discount, obs)
