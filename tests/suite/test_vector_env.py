"""VectorEnv: B worlds play the same episodes as B single environments, auto-reset per
world (LAST kept in its batch, FIRST at the next call), stacked shapes and dtypes, and
bad input refused with a ValueError that names the parameter and the value."""

from __future__ import annotations

import numpy as np
import pytest

from goalcycle_suite import suite
from goalcycle_suite.vector import FIRST, LAST, MID, VectorEnv

SHORT = {"episode_length": 40}


def _actions(steps: int, worlds: int, seed: int = 0) -> np.ndarray:
    """Held random actions, some outside [-1, 1], with jumps and crouches."""
    rng = np.random.default_rng(seed)
    actions = np.empty((steps, worlds, 5))
    t = 0
    while t < steps:
        hold = int(rng.integers(1, 12))
        actions[t:t + hold] = rng.uniform(-1.3, 1.3, size=(worlds, 5))
        t += hold
    return actions


def _assert_same(batch, b, timestep, where):
    for name, value in timestep.observation.items():
        got = batch.observation[name][b]
        assert got.dtype == np.asarray(value).dtype, (where, name)
        assert np.array_equal(got, value), (where, name)  # bit for bit (no NaNs here)
    assert batch.step_type[b] == int(timestep.step_type), where
    if timestep.first():
        assert batch.reward[b] == 0.0 and batch.discount[b] == 1.0, where
    else:
        assert batch.reward[b] == timestep.reward, where
        assert batch.discount[b] == timestep.discount, where


@pytest.mark.parametrize("task,kwargs", [
    ("five_goals", SHORT),
    ("four_goals", dict(SHORT, world_size=16.0, dropout="probabilistic")),
    ("complex_four_goals", dict(SHORT, episode_length=25)),
])
def test_same_episodes_as_single_environments(task, kwargs):
    """Every world, through several auto-resets, is its single environment stepped
    (dm_env resets on the call after LAST) with the same actions: observations, rewards,
    discounts and step types bit for bit."""
    seeds = [3, 17, 3]  # the same seed twice: worlds 0 and 2 are one world
    steps = 2 * kwargs["episode_length"] + 15
    actions = _actions(steps, len(seeds))
    actions[:, 2] = actions[:, 0]  # and the same actions
    vector = VectorEnv(task, num_envs=len(seeds), seeds=seeds, task_kwargs=kwargs)
    singles = [suite.load("goalcycle", task, task_kwargs=dict(kwargs, random=s)) for s in seeds]
    batch = vector.reset()
    timesteps = [env.reset() for env in singles]
    for t in range(steps):
        for b, timestep in enumerate(timesteps):
            _assert_same(batch, b, timestep, (t, b))
        batch = vector.step(actions[t])
        timesteps = [env.step(a) for env, a in zip(singles, actions[t])]
    assert np.array_equal(batch.observation["lidar"][0], batch.observation["lidar"][2])
    assert vector.seeds == tuple(seeds)


def test_auto_reset_keeps_last_then_first():
    """A world's LAST step is in the batch that ends its episode, with its final
    observation and reward; the next step resets it (its action ignored, even NaN) while
    the other worlds step on."""
    vector = VectorEnv("five_goals", num_envs=2, seeds=[0, 1],
                       task_kwargs={"episode_length": 5})
    first = vector.reset()
    assert first.step_type.tolist() == [FIRST, FIRST]
    assert first.reward.tolist() == [0.0, 0.0] and first.discount.tolist() == [1.0, 1.0]
    single = suite.load("goalcycle", "five_goals", task_kwargs={"episode_length": 5, "random": 0})
    single.reset()
    actions = np.full((2, 5), 0.3)
    for t in range(1, 5):
        batch = vector.step(actions)
        single.step(actions[0])
        assert batch.step_type.tolist() == [MID, MID], t
    batch = vector.step(actions)
    last = single.step(actions[0])
    assert batch.step_type.tolist() == [LAST, LAST] and batch.last().all()
    assert np.array_equal(batch.observation["lidar"][0], last.observation["lidar"])
    assert batch.reward[0] == last.reward
    actions_with_nan = actions.copy()
    actions_with_nan[:, 0] = np.nan  # both worlds reset: their actions are not even read
    batch = vector.step(actions_with_nan)
    reset = single.step(actions[0])  # dm_env: the call after LAST resets
    assert reset.first() and batch.first().all()
    assert batch.reward.tolist() == [0.0, 0.0] and batch.discount.tolist() == [1.0, 1.0]
    assert np.array_equal(batch.observation["lidar"][0], reset.observation["lidar"])
    assert vector.step(actions).step_type.tolist() == [MID, MID]


def test_step_before_reset_resets_every_world():
    vector = VectorEnv("five_goals", num_envs=2, seeds=5)
    batch = vector.step(np.full((2, 5), np.inf))  # ignored: every world is reset
    assert batch.first().all()
    assert vector.seeds == (5, 6)  # an int seeds world b with seeds + b
    single = suite.load("goalcycle", "five_goals", task_kwargs={"random": 6})
    assert np.array_equal(batch.observation["lidar"][1], single.reset().observation["lidar"])


def test_shapes_dtypes_and_ownership():
    vector = VectorEnv("five_goals", num_envs=4, seeds=range(4))
    batch = vector.reset()
    spec = vector.observation_spec()
    assert set(batch.observation) == set(spec) >= {"lidar", "avatar", "avatar_visible",
                                                   "prev_reward"}
    assert batch.observation["lidar"].shape == (4, 14, 14, 9)
    assert batch.observation["avatar"].shape == (4, 3)
    assert batch.observation["avatar_visible"].shape == (4,)
    for name, value in batch.observation.items():
        assert value.shape == (4, *spec[name].shape) and value.dtype == spec[name].dtype, name
    assert batch.step_type.shape == (4,) and batch.step_type.dtype == np.int8
    assert batch.reward.shape == batch.discount.shape == (4,)
    assert batch.reward.dtype == batch.discount.dtype == np.float64
    assert vector.action_spec().shape == (5,)
    kept = batch.observation["lidar"].copy()
    vector.step(np.ones((4, 5)))
    # The returned arrays belong to the caller: the next step does not overwrite them.
    assert np.array_equal(batch.observation["lidar"], kept)


def test_non_finite_action_raises_before_any_world_moves():
    vector = VectorEnv("five_goals", num_envs=3, seeds=[0, 1, 2])
    vector.reset()
    before = [env.physics.data.qpos.copy() for env in vector.envs]
    actions = np.zeros((3, 5))
    actions[2, 4] = np.nan
    with pytest.raises(ValueError, match=r"actions\[2, 4\]=nan"):
        vector.step(actions)
    for env, qpos in zip(vector.envs, before):
        assert np.array_equal(env.physics.data.qpos, qpos)
    assert vector.step(np.zeros((3, 5))).mid().all()  # still usable


@pytest.mark.parametrize("kwargs,pattern", [
    ({"num_envs": 0}, r"num_envs=0: expected an int >= 1"),
    ({"num_envs": 2.5}, r"num_envs=2.5: expected an int >= 1"),
    ({"num_envs": True}, r"num_envs=True"),
    ({"num_envs": 2, "seeds": [1, 2, 3]}, r"seeds has 3 entries .* expected num_envs=2"),
    ({"num_envs": 2, "seeds": [1, "x"]}, r"seeds\[1\]='x' is not an int"),
    ({"num_envs": 2, "seeds": 1.5}, r"seeds=1.5: expected None, an int"),
    ({"num_envs": 2, "task_kwargs": {"random": 3}}, r"task_kwargs\['random'\] .* seeds"),
    ({"num_envs": 2, "task_kwargs": {"num_goals": 99}}, r"num_goals"),
])
def test_bad_construction_raises_value_error(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        VectorEnv("five_goals", **kwargs)


def test_unknown_task_names_the_valid_ones():
    with pytest.raises(ValueError, match=r"task='five' .* valid tasks are .*five_goals"):
        VectorEnv("five", num_envs=1)


def test_bad_action_shape_names_the_expected_one():
    vector = VectorEnv("five_goals", num_envs=2, seeds=[0, 1])
    vector.reset()
    with pytest.raises(ValueError, match=r"actions has shape \(5,\); expected \(2, 5\)"):
        vector.step(np.zeros(5))


def test_reset_with_seeds_reseeds_every_world():
    vector = VectorEnv("five_goals", num_envs=2, seeds=[0, 1])
    vector.reset()
    vector.step(np.zeros((2, 5)))
    batch = vector.reset(seeds=[9, 4])
    assert vector.seeds == (9, 4)
    for b, seed in enumerate((9, 4)):
        single = suite.load("goalcycle", "five_goals", task_kwargs={"random": seed})
        assert np.array_equal(batch.observation["lidar"][b], single.reset().observation["lidar"])
    with pytest.raises(ValueError, match=r"seeds has 1 entries"):
        vector.reset(seeds=[1])
