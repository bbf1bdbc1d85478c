"""The Gymnasium interface: registration of every task, `make` with a seed and task
parameters (the same episodes as `suite.load`), Gymnasium's own checker, rendering,
`make_vec` through VectorEnv with next-step autoreset, and clear errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import gymnasium
from gymnasium.utils.env_checker import check_env

import goalcycle_suite.gym as gc_gym  # registers the ids
from goalcycle_suite import suite
from goalcycle_suite.vector import VectorEnv

ID = "GoalCycle3D/five_goals-v0"


def _same_obs(a, b, names=("lidar", "prev_reward")):
    """a (the Gymnasium observation) holds exactly `names`, each equal to b's."""
    assert set(a) == set(names)
    for name in names:
        assert np.array_equal(a[name], b[name]), name


def test_every_task_is_registered():
    for _, task in suite.ALL_TASKS:
        spec = gymnasium.spec(f"GoalCycle3D/{task}-v0")
        assert spec.kwargs == {"task": task}
        assert spec.vector_entry_point is not None


def test_spaces():
    env = gymnasium.make(ID, seed=0)
    space = env.observation_space
    assert isinstance(space, gymnasium.spaces.Dict)
    # By default a policy gets what the agent's network takes, not the privileged AVATAR.
    assert set(space.spaces) == {"lidar", "prev_reward"}
    assert space["lidar"].shape == (14, 14, 9) and space["lidar"].dtype == np.float32
    assert space["lidar"].low.min() == 0.0 and space["lidar"].high.max() == 1.0
    assert gymnasium.spaces.flatdim(space) == 14 * 14 * 9 + 1
    assert isinstance(env.action_space, gymnasium.spaces.Box)
    assert env.action_space.shape == (5,)
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    obs, info = env.reset()
    assert space.contains(obs)
    env.close()


def test_privileged_readings_only_when_asked_for():
    env = gymnasium.make(ID, seed=0, privileged=True)
    space = env.observation_space
    assert set(space.spaces) == {"lidar", "prev_reward", "avatar", "avatar_visible"}
    assert space["avatar"].shape == (3,) and space["avatar_visible"].high == 1.0
    single = suite.load("goalcycle", "five_goals", task_kwargs={"random": 0})
    obs, _ = env.reset()
    assert space.contains(obs)
    _same_obs(obs, single.reset().observation, names=tuple(space.spaces))
    action = np.full(5, 0.3)
    obs, *_ = env.step(action)
    _same_obs(obs, single.step(action).observation, names=tuple(space.spaces))
    env.close()
    plain = gymnasium.make(ID, seed=0)
    obs, _ = plain.reset()
    assert set(obs) == {"lidar", "prev_reward"}
    plain.close()
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match=r"privileged=.*expected True .* or False"):
            gymnasium.make(ID, privileged=bad)
    with pytest.raises(ValueError, match=r"privileged="):
        gymnasium.make_vec(ID, num_envs=2, vectorization_mode="vector_entry_point",
                           privileged="no")
    envs = gymnasium.make_vec(ID, num_envs=2, vectorization_mode="vector_entry_point",
                              privileged=True)
    obs, _ = envs.reset(seed=0)
    assert set(obs) == {"lidar", "prev_reward", "avatar", "avatar_visible"}
    assert obs["avatar"].shape == (2, 3) and envs.observation_space.contains(obs)
    envs.close()


@pytest.mark.parametrize("privileged", [False, True])
def test_passes_gymnasium_env_checker(privileged):
    env = gymnasium.make(ID, seed=0, episode_length=30, privileged=privileged)
    with warnings.catch_warnings():
        # The AVATAR offset and the reward are unbounded Boxes, which the checker notes.
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_same_episodes_as_suite_load_and_truncation():
    """make(seed=s, **task_kwargs) plays suite.load's episodes; the episode's end by its
    length is `truncated`, not `terminated`; reset(seed=s) starts s's episodes again."""
    kwargs = {"episode_length": 12, "world_size": 16.0}
    env = gymnasium.make("GoalCycle3D/four_goals-v0", seed=4, **kwargs)
    single = suite.load("goalcycle", "four_goals", task_kwargs=dict(kwargs, random=4))
    actions = np.random.default_rng(1).uniform(-1, 1, size=(30, 5))
    for episode in range(2):
        obs, _ = env.reset()
        _same_obs(obs, single.reset().observation)
        for t in range(12):
            obs, reward, terminated, truncated, _ = env.step(actions[t])
            timestep = single.step(actions[t])
            _same_obs(obs, timestep.observation)
            assert reward == timestep.reward
            assert not terminated and truncated == (t == 11), (episode, t)
    first, _ = env.reset(seed=4)
    _same_obs(first, suite.load("goalcycle", "four_goals",
                                task_kwargs=dict(kwargs, random=4)).reset().observation)
    again, _ = env.reset(seed=4)
    _same_obs(first, again)
    other, _ = env.reset(seed=5)
    assert not np.array_equal(other["lidar"], first["lidar"])
    env.close()


def test_render_rgb_array():
    env = gymnasium.make(ID, seed=0, render_mode="rgb_array",
                         render_kwargs={"height": 48, "width": 64})
    env.reset()
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 0  # a scene, not a blank frame
    env.close()
    env.close()  # a second close is allowed


def test_bad_arguments_raise_value_error():
    # ("human" is Gymnasium's HumanRendering wrapper around "rgb_array".)
    with pytest.raises(ValueError, match=r"render_mode='depth_array': expected None or one "
                                         r"of \('rgb_array',\)"):
        gymnasium.make(ID, render_mode="depth_array")
    with pytest.raises(ValueError, match=r"episode_length"):
        gymnasium.make(ID, episode_length=0)
    with pytest.raises(ValueError, match=r"pass seed= instead"):
        gymnasium.make(ID, random=3)


def test_make_vec_is_vector_env_with_next_step_autoreset():
    envs = gymnasium.make_vec(ID, num_envs=3, vectorization_mode="vector_entry_point",
                              episode_length=6)
    assert isinstance(envs.unwrapped, gc_gym.GoalCycleVectorEnv)
    assert envs.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    assert envs.observation_space["lidar"].shape == (3, 14, 14, 9)
    assert envs.action_space.shape == (3, 5)
    obs, _ = envs.reset(seed=7)
    assert envs.observation_space.contains(obs)
    reference = VectorEnv("five_goals", num_envs=3, seeds=[7, 8, 9],
                          task_kwargs={"episode_length": 6})
    batch = reference.reset()
    _same_obs(obs, batch.observation)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(8, 3, 5))
    for t in range(8):
        obs, reward, terminated, truncated, _ = envs.step(actions[t])
        batch = reference.step(actions[t])
        _same_obs(obs, batch.observation)
        assert np.array_equal(reward, batch.reward)
        assert not terminated.any()
        assert truncated.tolist() == [t == 5] * 3, t
        if t == 6:  # the step after the last: reset observations, reward 0
            assert reward.tolist() == [0.0] * 3
            fresh = suite.load("goalcycle", "five_goals",
                               task_kwargs={"episode_length": 6, "random": 8})
            fresh.reset()  # seed 8's first episode with world 1's actions, then its second
            for a in actions[:6, 1]:
                fresh.step(a)
            second = fresh.step(actions[6, 1])
            assert second.first()
            assert np.array_equal(obs["lidar"][1], second.observation["lidar"])
    envs.close()


def test_make_vec_seed_and_per_world_seeds():
    envs = gymnasium.make_vec(ID, num_envs=2, vectorization_mode="vector_entry_point", seed=3)
    assert envs.unwrapped.vector.seeds == (3, 4)
    obs, _ = envs.reset(seed=[11, 2])
    assert envs.unwrapped.vector.seeds == (11, 2)
    single = suite.load("goalcycle", "five_goals", task_kwargs={"random": 2})
    assert np.array_equal(obs["lidar"][1], single.reset().observation["lidar"])
    with pytest.raises(ValueError, match=r"seeds has 3 entries .* expected num_envs=2"):
        envs.reset(seed=[1, 2, 3])
    envs.close()
