"""The task's public API for tools: the avatar entities (which own their handles, state
and action), `cast_lidar` and `avatar_sensor` for any player's viewpoint, and
`player_rewards`. Each must agree with what the environment itself observes."""

from __future__ import annotations

import numpy as np
import pytest

from goalcycle_suite import dimensions as dims
from goalcycle_suite import suite
from goalcycle_suite.avatar import Avatar, AvatarHandles, AvatarState
from goalcycle_suite.tasks.goalcycle import GoalCycleTask


def _env(**kwargs):
    kwargs = {"random": 0, "num_coplayers": 2, "episode_length": 300, **kwargs}
    return suite.load("goalcycle", "five_goals", task_kwargs=kwargs)


def _play(env, steps: int, seed: int = 1):
    """Yields every time step of `steps` held random actions from a reset."""
    rng = np.random.default_rng(seed)
    timestep = env.reset()
    yield timestep
    action = rng.uniform(-1, 1, 5)
    for t in range(steps):
        if t % 10 == 0:
            action = rng.uniform(-1, 1, 5)
        timestep = env.step(action)
        yield timestep
        if timestep.last():
            return


def test_the_avatars_are_entities_that_own_their_handles_and_state():
    env = _env()
    task = env.task
    assert len(task.avatars) == task.num_players == 3
    assert all(isinstance(a, Avatar) for a in task.avatars)
    assert all(isinstance(a.handles, AvatarHandles) for a in task.avatars)
    assert all(isinstance(a.state, AvatarState) for a in task.avatars)
    env.reset()
    for avatar in task.avatars:
        np.testing.assert_array_equal(avatar.position(env.physics),
                                      env.physics.data.qpos[avatar.handles.qpos[:3]])
    with pytest.raises(RuntimeError, match="not bound"):
        GoalCycleTask(task.params).avatars[0].handles


def test_cast_lidar_and_avatar_sensor_of_the_focal_player_are_its_observations():
    env = _env(dropout="probabilistic", dropout_probability=0.05)
    task, hidden = env.task, 0
    for timestep in _play(env, 200):
        physics = env.physics
        obs = timestep.observation
        np.testing.assert_array_equal(task.cast_lidar(physics, 0), obs["lidar"])
        out = np.empty((dims.LIDAR_ROWS, dims.LIDAR_COLS, dims.LIDAR_CHANNELS), np.float32)
        assert task.cast_lidar(physics, 0, out=out) is out
        np.testing.assert_array_equal(out, obs["lidar"])
        avatar, seen = task.avatar_sensor(physics, 0)
        np.testing.assert_array_equal(avatar, obs["avatar"])
        assert float(seen) == float(obs["avatar_visible"])
        hidden += not seen
    assert hidden > 0  # dropout hid the co-players for some steps


def test_each_player_sees_from_its_own_viewpoint():
    env = _env()
    task = env.task
    for timestep in _play(env, 20):
        physics = env.physics
        readings = [task.cast_lidar(physics, p) for p in range(task.num_players)]
        sensors = [task.avatar_sensor(physics, p) for p in range(task.num_players)]
    for p in range(1, task.num_players):
        assert not np.array_equal(readings[p], readings[0])
        # Player p's sensor is the one a focal player standing where p stands reports.
        me = task.avatars[p].position(physics)
        others = np.array([a.position(physics) for i, a in enumerate(task.avatars) if i != p])
        nearest = others[np.argmin(np.linalg.norm(others - me, axis=1))] - me
        yaw = task.avatars[p].yaw(physics)
        c, s = np.cos(yaw), np.sin(yaw)
        expected = [c * nearest[0] + s * nearest[1], -s * nearest[0] + c * nearest[1], nearest[2]]
        np.testing.assert_allclose(sensors[p][0], expected, rtol=1e-5, atol=1e-5)
        assert sensors[p][1]


def test_a_hidden_coplayer_still_senses_the_focal_player_and_is_not_sensed():
    env = _env(dropout="full")
    task = env.task
    env.reset()
    physics = env.physics
    assert not task.avatars[1].state.visible
    avatar, seen = task.avatar_sensor(physics, 0)
    assert not seen and not avatar.any()
    avatar, seen = task.avatar_sensor(physics, 1)
    assert seen and avatar.any()  # the focal player is never hidden


def test_player_rewards_add_up_to_every_players_score():
    env = suite.load("goalcycle", "five_goals",
                     task_kwargs={"random": 2, "num_coplayers": 2, "episode_length": 600})
    task = env.task
    totals = np.zeros(task.num_players)
    for timestep in _play(env, 600):
        rewards = task.player_rewards
        assert not rewards.flags.writeable
        assert rewards[0] == (timestep.reward or 0.0)
        totals += rewards
    scores = [p.score for p in task.snapshot(env.physics).players]
    np.testing.assert_array_equal(totals, scores)
    assert totals[1:].any()  # the bots entered rewarding goals


def test_bad_player_and_out_arguments_raise_valueerror_naming_them():
    env = _env()
    env.reset()
    with pytest.raises(ValueError, match=r"player=3 .*\[0, 2\]"):
        env.task.cast_lidar(env.physics, 3)
    with pytest.raises(ValueError, match=r"player=-1"):
        env.task.avatar_sensor(env.physics, -1)
    with pytest.raises(ValueError, match="out has shape"):
        env.task.cast_lidar(env.physics, 0, out=np.empty((14, 14, 9)))


def test_the_avatars_own_their_observables_and_action_spec():
    """As dm_control's walkers do: each avatar's observables (disabled, named after it)
    read its own sensors, the focal avatar's are the observation under the task's names,
    and the environment's action spec is the avatar's."""
    from goalcycle_suite.avatar import AvatarObservables
    from goalcycle_suite.environment import GoalCycleEnvironment
    params = suite.task_params("five_goals", num_coplayers=2, episode_length=300)
    task = GoalCycleTask(params)
    coplayer = task.avatars[1].observables
    assert isinstance(coplayer, AvatarObservables)
    coplayer.lidar.enabled = coplayer.avatar.enabled = True
    env = GoalCycleEnvironment(task, random_state=0, strip_singleton_obs_buffer_dim=True)
    assert env.action_spec() == task.avatars[0].action_spec
    names = [name for name, obs in task.observables.items() if obs.enabled]
    assert names == ["lidar", "avatar", "avatar_visible", "prev_reward",
                     "coplayer_0/avatar", "coplayer_0/lidar"]
    assert {"focal/lidar", "coplayer_1/avatar"} <= set(task.observables)
    for timestep in _play(env, 30):
        physics, obs = env.physics, timestep.observation
        np.testing.assert_array_equal(obs["coplayer_0/lidar"], task.cast_lidar(physics, 1))
        np.testing.assert_array_equal(obs["coplayer_0/avatar"], task.avatar_sensor(physics, 1)[0])
        np.testing.assert_array_equal(task.avatars[0].observables.read_lidar(physics),
                                      obs["lidar"])
