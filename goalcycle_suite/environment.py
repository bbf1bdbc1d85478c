"""`GoalCycleEnvironment`: a composer.Environment with a lean control step.

Composer's generic step runs the substep hooks and ticks the observation updater around
every physics substep, and buffers every observation. GoalCycle3D's task has no substep
hooks and reads its observations once per control step. When that holds (no substep
hooks; every enabled observable plain: no delay, update interval, buffer or aggregator,
as all of the task's are; `legacy_step=False`, this environment's default), this step
advances all substeps in one `mj_step(model, data, n)` (what dm_control's
`Physics.step(n)` runs, with the same check of MuJoCo's warning counts, without the
cost of its context manager) and calls each observable once, after the `after_step`
hooks, copying its value unless the task says the value is a new array: what
composer's updater returns for such observables. Otherwise it is composer's step.
Resets, specs, hooks and observables are composer's own.

`tests/suite/test_trajectory_composer_step.py` checks that this step returns the same time
steps and MuJoCo states, bit for bit, as `composer.Environment.step`. One difference
is left: after a physics error (a MuJoCo warning, upon which MuJoCo also resets the
state) composer stops at the failing substep and this step after the last one.

The step reads and sets composer's private state (its hooks, substep count, time limit,
reset flag, ...). Those reads live in one adapter, `ComposerStep`, written against
dm_control's releases `COMPOSER_RELEASES`; another release makes it raise a clear error
at construction rather than step differently.
"""

from __future__ import annotations

import functools
from importlib import metadata

import dm_env
import mujoco
import numpy as np
from absl import logging
from dm_control import composer
from dm_control.composer.observation import updater as obs_updater
from dm_control.rl import control


def _is_plain(observable) -> bool:
    """True when composer's updater would return the observable's value as it is, taken
    at the end of the control step (the updater reads each setting as `x or default`)."""
    return (observable.aggregator is None
            and (observable.update_interval or obs_updater.DEFAULT_UPDATE_INTERVAL) == 1
            and (observable.delay or obs_updater.DEFAULT_DELAY) == 0
            and (observable.buffer_size or obs_updater.DEFAULT_BUFFER_SIZE) == 1)


_SUBSTEP_HOOKS = ("before_substep", "after_substep")


def _has_substep_hooks(task) -> bool:
    """True when the task or one of its entities overrides a substep hook."""
    for name in _SUBSTEP_HOOKS:
        if getattr(type(task), name) is not getattr(composer.Task, name):
            return True
        for entity in task.root_entity.iter_entities():
            if getattr(type(entity), name) is not getattr(composer.Entity, name):
                return True
    return False


# The dm_control releases whose composer.Environment ComposerStep was written against
# (setup.cfg's range): the private attributes below are those of their
# `_CommonEnvironment` and `Environment`.
COMPOSER_RELEASES = ("1.0.52", "1.0.53")


@functools.lru_cache(maxsize=1)
def _dm_control_release() -> str | None:
    try:
        return metadata.version("dm-control")
    except metadata.PackageNotFoundError:
        return None


class ComposerStep:
    """Composer's private step contract, in one place: what `GoalCycleEnvironment`'s step
    reads and sets of a `composer.Environment` beyond its public API (`physics`, `task`,
    `random_state`). Besides these, the environment overrides composer's private
    `_make_observation_updater` (to learn which observables its updater serves).

    Built against the dm_control releases in COMPOSER_RELEASES: any other release (or an
    environment that lacks one of the attributes) raises RuntimeError naming it, since
    composer's private state may then mean something else.
    """

    # composer.Environment's private attributes this adapter reads (or sets: the flag).
    ATTRIBUTES = ("_hooks", "_reset_next_step", "_n_sub_steps", "_time_limit",
                  "_raise_exception_on_physics_error", "_strip_singleton_obs_buffer_dim",
                  "_physics")

    __slots__ = ("_env",)

    @staticmethod
    def check_release() -> None:
        """Raises RuntimeError unless the installed dm_control is one of COMPOSER_RELEASES."""
        release = _dm_control_release()
        if release not in COMPOSER_RELEASES:
            raise RuntimeError(
                f"goalcycle_suite.environment.GoalCycleEnvironment reads composer's private "
                f"step state as of dm_control {' and '.join(COMPOSER_RELEASES)}; the installed "
                f"dm_control is {release or 'unknown'}. Install dm-control "
                f"{COMPOSER_RELEASES[-1]} (setup.cfg), or check ComposerStep against the new "
                "release and add it to COMPOSER_RELEASES")

    def __init__(self, env: composer.Environment):
        self.check_release()
        missing = [name for name in self.ATTRIBUTES if not hasattr(env, name)]
        if missing:
            raise RuntimeError(f"dm_control's composer.Environment has no {', '.join(missing)}: "
                               "ComposerStep does not fit this release")
        self._env = env

    @property
    def hooks(self):
        """The environment's hooks (`before_step`, `after_step`, ...)."""
        return self._env._hooks

    @property
    def reset_next_step(self) -> bool:
        """True when the next `step` must reset (composer's step does it)."""
        return self._env._reset_next_step

    def end_episode(self) -> None:
        """Marks the episode ended: the next `step` resets."""
        self._env._reset_next_step = True

    @property
    def n_sub_steps(self) -> int:
        """Physics steps per control step, as of the last compile."""
        return self._env._n_sub_steps

    @property
    def time_limit(self) -> float:
        return self._env._time_limit

    @property
    def raise_on_physics_error(self) -> bool:
        return self._env._raise_exception_on_physics_error

    @property
    def strips_buffer_dim(self) -> bool:
        """True when observations with a buffer of 1 have no leading buffer dimension."""
        return self._env._strip_singleton_obs_buffer_dim

    @property
    def physics(self):
        """The environment's own `mjcf.Physics` (not the weak proxy `env.physics`)."""
        return self._env._physics

    def warnings_raise(self) -> bool:
        """True when a MuJoCo warning is to raise PhysicsError (dm_control's Physics
        turns it off inside `suppress_physics_errors`)."""
        return getattr(self._env._physics, "_warnings_cause_exception", True)


class GoalCycleEnvironment(composer.Environment):

    def __init__(self, task, *args, legacy_step: bool = False, **kwargs):
        ComposerStep.check_release()
        self._plain_observables = None
        self._substep_extra_hooks = False
        super().__init__(task, *args, legacy_step=legacy_step, **kwargs)
        self._composer = ComposerStep(self)

    def _make_observation_updater(self):  # composer's private hook (see ComposerStep)
        # The observables the updater serves: the task's as of this compile.
        self._updater_observables = self.task.observables
        return super()._make_observation_updater()

    def add_extra_hook(self, hook_name, hook_callable):
        super().add_extra_hook(hook_name, hook_callable)
        if hook_name in _SUBSTEP_HOOKS:
            self._substep_extra_hooks = True
            self._plain_observables = None  # composer's step from now on

    def reset(self):
        timestep = super().reset()
        # Decided, like composer's updater, once per episode from the enabled observables.
        self._plain_observables = self._plain_plan()
        return timestep

    def _plain_plan(self):
        """[(name, bound callable, returns a new array)] of the enabled observables when
        this step can read them once per control step; None when composer's step must
        run."""
        contract = self._composer
        if (not contract.strips_buffer_dim or contract.physics.legacy_step
                or self._substep_extra_hooks or _has_substep_hooks(self.task)):
            return None
        observables = self._updater_observables
        enabled = [(name, obs) for name, obs in observables.items() if obs.enabled]
        if not all(_is_plain(obs) for _, obs in enabled):
            return None
        # The updater's output mapping is of the observables' own mapping type.
        self._observation_type = type(observables)
        # The updater copies every value; a task's own observable that returns a new
        # array at every call (and has no corruptor) needs no second copy.
        task_observables = self.task.task_observables
        fresh = {name for name in getattr(self.task, "fresh_observables", ())
                 if name in task_observables and observables.get(name) is task_observables[name]
                 and task_observables[name].corruptor is None}
        # This episode's MuJoCo structures, hooks and settings (a reset may recompile
        # the physics; the rest is fixed when the environment is built).
        physics, proxy, random_state = contract.physics, self.physics, self.random_state
        self._mj_model, self._mj_data = physics.model.ptr, physics.data.ptr
        self._warning_counts = self._mj_data.warning.number  # a view of the live counts
        self._step_context = (proxy, random_state, contract.hooks, contract.n_sub_steps,
                         contract.time_limit, contract.raise_on_physics_error)
        return [(name, obs.observation_callable(proxy, random_state), name in fresh)
                for name, obs in enabled]

    def _step_physics(self) -> None:
        """`Physics.step(n)` without its context manager: the same `mj_step`s, and the same
        PhysicsError when some MuJoCo warning's count rose (dm_control's check)."""
        counts = self._warning_counts
        before = counts.tolist()
        mujoco.mj_step(self._mj_model, self._mj_data, self._step_context[3])
        after = counts.tolist()
        if after != before:
            names = [name for name, b, a in zip(mujoco.mjtWarning.__members__, before, after)
                     if a > b]
            message = f"Physics state is invalid. Warning(s) raised: {', '.join(names)}"
            if self._composer.warnings_raise():
                raise control.PhysicsError(message)
            logging.warning(message)

    def step(self, action):
        plain = self._plain_observables
        if plain is None or self._composer.reset_next_step:
            return super().step(action)
        divergent = self._advance(action)
        obs = self._observation_type([(name, read() if fresh else np.array(read()))
                                      for name, read, fresh in plain])
        step_type, reward, discount = self._outcome(divergent)
        return dm_env.TimeStep(step_type, reward, discount, obs)

    def step_into(self, action, out) -> tuple[dm_env.StepType, float, float]:
        """`step(action)` with the observation written into `out` (a mapping from each
        observation's name to an array of its shape, e.g. one row of a batch) instead of
        a new mapping; returns (step_type, reward, discount), with reward 0.0 and discount
        1.0 for a FIRST step (dm_env's None). The same steps, bit for bit, as `step`."""
        plain = self._plain_observables
        if plain is None or self._composer.reset_next_step:
            timestep = super().step(action)
            for name, value in timestep.observation.items():
                out[name][...] = value
            if timestep.first():
                return timestep.step_type, 0.0, 1.0
            return timestep.step_type, timestep.reward, timestep.discount
        divergent = self._advance(action)
        for name, read, _ in plain:
            out[name][...] = read()
        return self._outcome(divergent)

    def _advance(self, action) -> bool:
        """The plain control step up to the observations; True when the physics diverged."""
        physics, random_state, hooks, _, _, raise_on_error = self._step_context
        # Validation happens first: a bad action raises before anything has changed.
        hooks.before_step(physics, action, random_state)
        try:
            self._step_physics()
            divergent = False
        except control.PhysicsError as error:
            if raise_on_error:
                raise
            logging.warning(error)
            divergent = True
        hooks.after_step(physics, random_state)
        return divergent

    def _outcome(self, divergent: bool) -> tuple[dm_env.StepType, float, float]:
        """The step type, reward and discount after `_advance` (and its observations)."""
        if divergent:
            self._composer.end_episode()
            return dm_env.StepType.LAST, 0.0, 0.0
        physics, time_limit, task = self._step_context[0], self._step_context[4], self.task
        reward = task.get_reward(physics)
        discount = task.get_discount(physics)
        if task.should_terminate_episode(physics) or self._mj_data.time >= time_limit:
            self._composer.end_episode()
            return dm_env.StepType.LAST, reward, discount
        return dm_env.StepType.MID, reward, discount
