"""`GoalCycleEnvironment.step` returns what composer's own `Environment.step` returns.

The environment overrides composer's step (one `Physics.step` for all substeps, and the
task's plain observables read once per control step instead of through the updater's
buffers). Here two environments built alike play the same actions, one through the
override and one through `composer.Environment.step`, over an episode end and the
automatic reset, and every time step (step type, reward, discount, the observation
mapping's type, keys, and each value's type, dtype, shape and bits) and the MuJoCo
state after it must be equal, also for an episode ended by composer's time limit. Off
the plain path (an observable with a delay, no stripped buffer dimension, a substep
hook) the override hands the step to composer.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from dm_control import composer
from dm_control.composer.observation import observable

from goalcycle_suite import suite
from goalcycle_suite.environment import GoalCycleEnvironment
from goalcycle_suite.tasks.goalcycle import GoalCycleTask

from tests.suite.test_trajectory_identity import fixed_actions

LENGTH = 90  # steps per episode: the run crosses an episode end and a reset


def _build(task, kwargs, extra_observable=False, environment_kwargs=None):
    kwargs = dict(kwargs)
    seed = kwargs.pop("random")
    params = suite.task_params(task, episode_length=LENGTH, **kwargs)
    env_kwargs = {"time_limit": float("inf"), "recompile_mjcf_every_episode": False,
                  "strip_singleton_obs_buffer_dim": True, **(environment_kwargs or {})}
    game = GoalCycleTask(params)
    if extra_observable:  # a delayed reading: composer's updater must buffer it
        delayed = observable.Generic(lambda physics: np.array([physics.data.time]), delay=2)
        delayed.enabled = True
        game.task_observables["delayed_time"] = delayed
    return GoalCycleEnvironment(game, random_state=seed, **env_kwargs)


def _play(env, step, actions):
    model, data = env.physics.model.ptr, env.physics.data.ptr
    state = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
    out = []
    timestep = env.reset()
    for action in [None, *actions]:
        if action is not None:
            timestep = step(env, action)
        data = env.physics.data.ptr
        mujoco.mj_getState(env.physics.model.ptr, data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        out.append((timestep, state.copy()))
    return out


def _describe(value):
    return type(value), getattr(value, "dtype", None), np.shape(value)


def _assert_same(ours, theirs):
    for t, ((a, state_a), (b, state_b)) in enumerate(zip(ours, theirs)):
        where = f"at time step {t}"
        assert a.step_type == b.step_type, where
        assert type(a.reward) is type(b.reward) and type(a.discount) is type(b.discount), where
        np.testing.assert_array_equal(a.reward, b.reward, err_msg=where)
        np.testing.assert_array_equal(a.discount, b.discount, err_msg=where)
        assert type(a.observation) is type(b.observation), where
        assert list(a.observation) == list(b.observation), where
        for key, value in a.observation.items():
            other = b.observation[key]
            assert _describe(value) == _describe(other), (where, key)
            assert np.asarray(value).tobytes() == np.asarray(other).tobytes(), (where, key)
        assert state_a.tobytes() == state_b.tobytes(), f"MuJoCo state {where}"


CASES = [
    ("five_goals", {"random": 0}),
    ("complex_five_goals", {"random": 1}),
    ("four_goals", {"random": 2, "world_size": 16.0, "dropout": "probabilistic",
                    "dropout_probability": 0.05}),
]


def _compare(task, kwargs, **build):
    actions = fixed_actions(2 * LENGTH + 10, seed=5)
    ours = _play(_build(task, kwargs, **build), GoalCycleEnvironment.step, actions)
    theirs = _play(_build(task, kwargs, **build), composer.Environment.step, actions)
    _assert_same(ours, theirs)
    return ours


@pytest.mark.parametrize("task,kwargs", CASES, ids=[c[0] for c in CASES])
def test_step_matches_composers_step(task, kwargs):
    ours = _compare(task, kwargs)
    assert sum(t.last() for t, _ in ours) == 2 and ours[LENGTH + 1][0].first()


def test_plain_path_is_taken_for_the_tasks_observables():
    env = _build("five_goals", {"random": 0})
    env.reset()
    assert [name for name, _, _ in env._plain_observables] == [
        "lidar", "avatar", "avatar_visible", "prev_reward"]


def test_step_matches_composers_step_with_a_delayed_observable():
    env = _build("five_goals", {"random": 0}, extra_observable=True)
    env.reset()
    assert env._plain_observables is None
    ours = _compare("five_goals", {"random": 0}, extra_observable=True)
    assert ours[5][0].observation["delayed_time"].shape == (1,)


def test_step_matches_composers_step_with_buffer_dimensions():
    ours = _compare("five_goals", {"random": 3},
                    environment_kwargs={"strip_singleton_obs_buffer_dim": False})
    assert ours[1][0].observation["lidar"].shape == (1, 14, 14, 9)


def test_a_substep_hook_hands_the_step_to_composer():
    env = _build("five_goals", {"random": 0})
    calls = []
    env.add_extra_hook("after_substep", lambda physics, random_state: calls.append(1))
    env.reset()
    env.step(np.zeros(5))
    assert env._plain_observables is None and len(calls) == 4


def test_step_matches_composers_step_at_the_time_limit():
    ours = _compare("five_goals", {"random": 4}, environment_kwargs={"time_limit": 1.0})
    # 1 s is 30 control steps: the time limit ends episodes before the task does.
    assert [t for t, (timestep, _) in enumerate(ours) if timestep.last()][0] <= 31


def test_another_dm_control_release_is_refused_by_name(monkeypatch):
    """The step reads composer's private state only through ComposerStep, which knows the
    releases it was written against and names the installed one when it is not one."""
    from goalcycle_suite import environment
    monkeypatch.setattr(environment, "_dm_control_release", lambda: "9.9.9")
    with pytest.raises(RuntimeError, match=r"dm_control 1\.0\.52 and 1\.0\.53.*is 9\.9\.9"):
        _build("five_goals", {"random": 0})
