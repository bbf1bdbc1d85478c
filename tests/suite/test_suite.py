"""dm_control-style conformance over every registered task (after dm_control's suite_test)."""

import unittest

import dm_env
import numpy as np
import pytest
from dm_env import test_utils

from goalcycle_suite import suite
from goalcycle_suite.params import TaskParams

SHORT = 60  # steps per episode in these tests


def make(task, seed=0, **kwargs):
    return suite.load("goalcycle", task, task_kwargs={"random": seed, "episode_length": SHORT, **kwargs})


def random_actions(n, seed=0):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 5))


@pytest.fixture(scope="module", params=[name for _, name in suite.ALL_TASKS])
def task_name(request):
    return request.param


def test_registry_has_the_required_tasks():
    names = {name for _, name in suite.ALL_TASKS}
    assert {"four_goals", "five_goals", "six_goals", "complex_four_goals",
            "complex_five_goals"} <= names
    assert all(domain == "goalcycle" for domain, _ in suite.ALL_TASKS)
    assert suite.TASKS["five_goals"].world_size == 23.0
    assert suite.TASKS["five_goals"].flat and not suite.TASKS["complex_five_goals"].flat


def test_specs_match_returned_values(task_name):
    env = make(task_name)
    obs_spec = env.observation_spec()
    assert set(obs_spec) == {"lidar", "avatar", "avatar_visible", "prev_reward"}
    assert obs_spec["lidar"].shape == (14, 14, 9)
    action_spec = env.action_spec()
    assert action_spec.shape == (5,)
    np.testing.assert_array_equal(action_spec.minimum, -1.0)
    np.testing.assert_array_equal(action_spec.maximum, 1.0)
    timestep = env.reset()
    assert timestep.first()
    for action in random_actions(SHORT + 2):
        for key, spec in obs_spec.items():
            spec.validate(timestep.observation[key])
            assert np.all(np.isfinite(timestep.observation[key])), key
        if not timestep.first():
            env.reward_spec().validate(np.asarray(timestep.reward))
            env.discount_spec().validate(np.asarray(timestep.discount))
        timestep = env.step(action)


def test_episode_ends_after_episode_length_then_restarts(task_name):
    env = make(task_name)
    env.reset()
    steps = [env.step(a) for a in random_actions(SHORT)]
    assert [t.step_type for t in steps[:-1]] == [dm_env.StepType.MID] * (SHORT - 1)
    assert steps[-1].last() and steps[-1].discount == 1.0
    assert env.step(np.zeros(5)).first()


def run_episode(env, actions):
    timestep = env.reset()
    record = [timestep.observation]
    rewards = []
    for a in actions:
        timestep = env.step(a)
        record.append(timestep.observation)
        rewards.append(timestep.reward)
    return record, rewards, env.task.snapshot(env.physics)


def test_same_seed_same_episode(task_name):
    actions = random_actions(40, seed=3)
    obs_a, rewards_a, snap_a = run_episode(make(task_name, seed=7), actions)
    obs_b, rewards_b, snap_b = run_episode(make(task_name, seed=7), actions)
    assert rewards_a == rewards_b
    for a, b in zip(obs_a, obs_b):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_array_equal(snap_a.goal_positions, snap_b.goal_positions)
    for pa, pb in zip(snap_a.players, snap_b.players):
        np.testing.assert_array_equal(pa.position, pb.position)


def test_different_seeds_give_different_worlds(task_name):
    positions = []
    for seed in range(3):
        env = make(task_name, seed=seed)
        env.reset()
        positions.append(env.task.snapshot(env.physics).goal_positions)
    assert not np.allclose(positions[0], positions[1])
    assert not np.allclose(positions[1], positions[2])


def test_successive_episodes_differ():
    env = make("complex_five_goals")
    env.reset()
    first = env.task.layout
    env.reset()
    second = env.task.layout
    assert not np.allclose(first.goal_positions, second.goal_positions)
    assert not np.allclose(first.terrain.heights, second.terrain.heights)


def test_observations_are_copies():
    env = make("five_goals")
    timestep = env.reset()
    first = {k: np.array(v, copy=True) for k, v in timestep.observation.items()}
    for value in timestep.observation.values():
        value[...] = 123.0
    # The environment's own state is untouched by what a caller does to its arrays...
    again = make("five_goals")
    np.testing.assert_array_equal(again.reset().observation["lidar"], first["lidar"])
    # ...and later observations are new arrays.
    nxt = env.step(np.zeros(5)).observation
    assert not np.shares_memory(nxt["lidar"], timestep.observation["lidar"])
    assert not np.any(nxt["lidar"] == 123.0)


class DmEnvConformanceTest(test_utils.EnvironmentTestMixin, unittest.TestCase):
    """dm_env's own checks: reset/step types, specs, a longer random sequence."""

    def make_object_under_test(self):
        return make("four_goals")

    def make_action_sequence(self):
        return random_actions(100, seed=1)


def test_unknown_task_lists_valid_ones():
    with pytest.raises(ValueError, match="five_goals"):
        suite.load("goalcycle", "seven_goals")
    with pytest.raises(ValueError, match="goalcycle"):
        suite.load("cartpole", "five_goals")


@pytest.mark.parametrize("field, value, fragment", [
    ("world_size", 40.0, r"world_size=40.0 is outside the valid range \[16.0, 37.0\]"),
    ("num_goals", 9, r"num_goals=9 is outside the valid range \[2, 8\]"),
    ("terrain_amplitude", -1.0, r"terrain_amplitude=-1.0"),
    ("vertical_obstacle_density", 0.5, r"vertical_obstacle_density=0.5"),
    ("dropout", "sometimes", r"dropout='sometimes' is not one of"),
    ("coplayer", "human", r"coplayer='human' is not one of"),
    ("episode_length", 10.5, r"episode_length=10.5 must be an integer"),
])
def test_invalid_task_parameters_are_named(field, value, fragment):
    with pytest.raises(ValueError, match=fragment):
        make("five_goals", **{field: value})


def test_unknown_task_kwarg_is_named():
    with pytest.raises(ValueError, match="world_sise"):
        make("five_goals", world_sise=20.0)


def test_task_kwargs_reach_the_params():
    env = make("five_goals", world_size=30.0, num_goals=6, coplayer="none")
    env.reset()
    snapshot = env.task.snapshot(env.physics)
    assert snapshot.world_size == 30.0
    assert snapshot.goal_positions.shape == (6, 3)
    assert snapshot.goal_radius == pytest.approx((30.0 / 8 + 2) / 2)
    assert len(snapshot.players) == 1
    assert env.task.params == TaskParams(world_size=30.0, num_goals=6, coplayer="none",
                                         episode_length=SHORT)


def test_snapshot_is_frozen_and_read_only():
    env = make("five_goals")
    env.reset()
    env.step(np.array([1.0, 0, 0.5, 0, 0]))
    snap = env.task.snapshot(env.physics)
    with pytest.raises(ValueError):
        snap.goal_positions[0, 0] = 1.0
    with pytest.raises(ValueError):
        snap.players[0].position[0] = 1.0
    with pytest.raises(AttributeError):
        snap.step = 3
    assert snap.step == 1
    assert -np.pi <= snap.players[0].yaw <= np.pi
    sigma, inverse = snap.orders
    assert sorted(sigma) == list(range(5)) and inverse == (sigma[0],) + tuple(reversed(sigma[1:]))
    position_before = snap.players[0].position.copy()
    env.step(np.array([1.0, 0, 0, 0, 0]))
    np.testing.assert_array_equal(snap.players[0].position, position_before)
