"""goalcycle_suite.pettingzoo: every avatar an agent of a PettingZoo ParallelEnv.

The API test, each agent's observations from its own viewpoint, each agent's rewards by
the game's rules, episode ends, dropout, seeds, bots, and the errors bad input raises.
"""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test  # the test extra installs pettingzoo

from goalcycle_suite import suite
from goalcycle_suite.bots.expert import ExpertBot
from goalcycle_suite.pettingzoo import parallel_env
from goalcycle_suite.rules import game


def _random_actions(env, rng):
    return {agent: rng.uniform(-1.2, 1.2, 5) for agent in env.agents}


def _world(yaw, offset):
    """An egocentric (x forward, y left) offset turned into the world frame."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1], offset[2]])


@pytest.mark.parametrize("kwargs", [
    {"num_coplayers": 2},
    {"num_coplayers": 3, "dropout": "probabilistic", "dropout_probability": 0.05,
     "bots": (2,)},
    {"coplayer": "none"},
    {"num_coplayers": 2, "privileged": True},
])
def test_passes_the_parallel_api_test(kwargs):
    env = parallel_env("five_goals", seed=0, episode_length=60, **kwargs)
    parallel_api_test(env, num_cycles=100)


def test_agents_observe_only_the_networks_inputs_unless_asked_for_the_privileged_ones():
    plain = parallel_env("five_goals", seed=1, num_coplayers=2, episode_length=20)
    privileged = parallel_env("five_goals", seed=1, num_coplayers=2, episode_length=20,
                              privileged=True)
    for agent in plain.possible_agents:
        assert set(plain.observation_space(agent).spaces) == {"lidar", "prev_reward"}
        assert set(privileged.observation_space(agent).spaces) == {
            "lidar", "prev_reward", "avatar", "avatar_visible"}
    a, _ = plain.reset()
    b, _ = privileged.reset()
    rng = np.random.default_rng(5)
    while plain.agents:
        for agent in plain.agents:
            assert set(a[agent]) == {"lidar", "prev_reward"}
            assert plain.observation_space(agent).contains(a[agent])
            assert privileged.observation_space(agent).contains(b[agent])
            for name in ("lidar", "prev_reward"):  # the same world, the same readings
                np.testing.assert_array_equal(a[agent][name], b[agent][name])
        actions = _random_actions(plain, rng)
        a, *_ = plain.step(actions)
        b, *_ = privileged.step(actions)
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match=r"privileged=.*expected True .* or False"):
            parallel_env("five_goals", privileged=bad)


def test_agents_observations_and_spaces():
    env = parallel_env("five_goals", seed=1, num_coplayers=3, bots=(2,), episode_length=50)
    assert env.possible_agents == ["player_0", "player_1", "player_3"]
    assert [env.player(a) for a in env.possible_agents] == [0, 1, 3]
    observations, infos = env.reset()
    rng = np.random.default_rng(0)
    while env.agents:
        for agent in env.agents:
            assert env.observation_space(agent).contains(observations[agent]), agent
            assert infos[agent]["player"] == env.player(agent)
        observations, rewards, _, _, infos = env.step(_random_actions(env, rng))
        assert all(isinstance(r, float) for r in rewards.values())
    assert env.action_space("player_1").shape == (5,)


def test_each_agent_observes_from_its_own_viewpoint():
    env = parallel_env("five_goals", seed=2, num_coplayers=1, episode_length=200,
                       privileged=True)
    observations, _ = env.reset()
    rng = np.random.default_rng(1)
    task = env.task
    for _ in range(40):
        observations, *_ = env.step(_random_actions(env, rng))
        physics = env.physics
        focal, other = observations["player_0"], observations["player_1"]
        assert not np.array_equal(focal["lidar"], other["lidar"])
        np.testing.assert_array_equal(other["lidar"], task.cast_lidar(physics, 1))
        np.testing.assert_array_equal(focal["lidar"], task.cast_lidar(physics, 0))
        # With two players each one's nearest other is the other: the same offset,
        # seen from both ends.
        snapshot = env.snapshot()
        yaw0, yaw1 = snapshot.players[0].yaw, snapshot.players[1].yaw
        np.testing.assert_allclose(_world(yaw0, focal["avatar"]), -_world(yaw1, other["avatar"]),
                                   atol=1e-4)
        np.testing.assert_allclose(_world(yaw1, other["avatar"]),
                                   snapshot.players[0].position - snapshot.players[1].position,
                                   atol=1e-4)
        assert focal["avatar_visible"] == other["avatar_visible"] == 1.0


def test_each_agents_reward_follows_the_rules_when_it_enters_goals():
    """Agents driven by expert bots from outside: their rewards are those the game's rules
    give each player for the goals its own centre enters, and they add up to its score."""
    env = parallel_env("five_goals", seed=3, num_coplayers=2, episode_length=900, bot_speed=14.0)
    observations, _ = env.reset()
    snapshot = env.snapshot()
    drivers = {agent: ExpertBot(speed=14.0) for agent in env.agents}
    random_state = np.random.RandomState(0)
    for agent, bot in drivers.items():
        bot.initialize_episode(snapshot, env.player(agent), random_state)
    radius2 = snapshot.goal_radius ** 2
    states = {agent: game.PlayerGameState() for agent in env.agents}
    inside = dict.fromkeys(env.agents, -1)
    totals = dict.fromkeys(env.agents, 0.0)
    entered, rewarded = dict.fromkeys(env.agents, 0), dict.fromkeys(env.agents, 0)
    while env.agents:
        actions = {a: bot.act(snapshot, env.player(a)) for a, bot in drivers.items()}
        observations, rewards, _, _, _ = env.step(actions)
        snapshot = env.snapshot()
        for agent, reward in rewards.items():
            position = snapshot.players[env.player(agent)].position
            d2 = ((snapshot.goal_positions - position) ** 2).sum(axis=1)
            goal = int(np.argmax(d2 < radius2)) if (d2 < radius2).any() else -1
            expected = 0.0
            if goal >= 0 and goal != inside[agent]:
                expected, states[agent] = game.enter_goal(states[agent], goal, snapshot.orders)
                entered[agent] += 1
            inside[agent] = goal
            assert reward == expected, (agent, snapshot.step)
            assert observations[agent]["prev_reward"] == np.float32(reward)
            totals[agent] += reward
            rewarded[agent] += reward > 0
    for agent in drivers:
        assert totals[agent] == snapshot.players[env.player(agent)].score
        assert entered[agent] >= 5 and rewarded[agent] >= 3, (agent, entered, rewarded)


def test_the_time_limit_truncates_every_agent():
    env = parallel_env("four_goals", seed=0, num_coplayers=2, episode_length=25)
    env.reset()
    rng = np.random.default_rng(2)
    for step in range(1, 26):
        _, _, terminations, truncations, _ = env.step(_random_actions(env, rng))
        assert not any(terminations.values())
        assert all(truncations.values()) == (step == 25)
        assert set(truncations) == {"player_0", "player_1", "player_2"}
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


def test_dropout_hides_coplayers_from_the_others_but_they_stay_agents():
    env = parallel_env("five_goals", seed=4, num_coplayers=2, dropout="full", episode_length=30,
                       privileged=True)
    observations, infos = env.reset()
    rng = np.random.default_rng(3)
    while env.agents:
        assert observations["player_0"]["avatar_visible"] == 0.0
        assert not observations["player_0"]["avatar"].any()
        for agent in ("player_1", "player_2"):
            assert not infos[agent]["visible"]
            # The focal player is never hidden: a hidden co-player still senses it.
            assert observations[agent]["avatar_visible"] == 1.0
        assert infos["player_0"]["visible"]
        observations, _, _, _, infos = env.step(_random_actions(env, rng))


def _episode(env, seed, steps=120, reset_seed=None):
    observations, _ = env.reset(seed=reset_seed)
    rng = np.random.default_rng(seed)
    out = [observations]
    for _ in range(steps):
        if not env.agents:
            break
        out.append(env.step(_random_actions(env, rng)))
    return out, env.snapshot()


def _assert_same(a, b):
    (steps_a, snap_a), (steps_b, snap_b) = a, b
    assert len(steps_a) == len(steps_b)
    for x, y in zip(steps_a, steps_b):
        np.testing.assert_equal(x, y)
    assert [p.position.tolist() for p in snap_a.players] == \
        [p.position.tolist() for p in snap_b.players]
    assert [p.score for p in snap_a.players] == [p.score for p in snap_b.players]


def test_the_same_seed_gives_the_same_episode():
    kwargs = dict(num_coplayers=2, bots=(2,), dropout="probabilistic",
                  dropout_probability=0.05, episode_length=100)
    first = _episode(parallel_env("five_goals", seed=5, **kwargs), seed=9)
    other = parallel_env("five_goals", seed=6, **kwargs)
    _episode(other, seed=1)  # another episode first
    _assert_same(first, _episode(other, seed=9, reset_seed=5))
    different = _episode(parallel_env("five_goals", seed=6, **kwargs), seed=9)
    assert [p.position.tolist() for p in different[1].players] != \
        [p.position.tolist() for p in first[1].players]


def test_with_every_coplayer_a_bot_the_focal_agent_plays_suite_loads_episode():
    env = parallel_env("complex_four_goals", seed=7, num_coplayers=2, bots=(1, 2),
                       episode_length=80, privileged=True)
    assert env.possible_agents == ["player_0"]
    single = suite.load("goalcycle", "complex_four_goals",
                        task_kwargs={"random": 7, "num_coplayers": 2, "episode_length": 80})
    observations, _ = env.reset()
    timestep = single.reset()
    rng = np.random.default_rng(4)
    while True:
        np.testing.assert_equal(observations["player_0"], dict(timestep.observation))
        if timestep.last():
            break
        action = rng.uniform(-1, 1, 5)
        observations, rewards, _, truncations, _ = env.step({"player_0": action})
        timestep = single.step(action)
        assert rewards["player_0"] == timestep.reward
        assert truncations["player_0"] == timestep.last()
    assert env.agents == []


@pytest.mark.parametrize("call, match", [
    (lambda: parallel_env("seven_goals"), r"unknown task 'seven_goals'.*five_goals"),
    (lambda: parallel_env(3), r"task=3 .*task name"),
    (lambda: parallel_env(num_coplayers=2, bots=(0,)), r"bots: player 0 .*\[1, 2\]"),
    (lambda: parallel_env(num_coplayers=2, bots=(3,)), r"bots: player 3 .*\[1, 2\]"),
    (lambda: parallel_env(num_coplayers=2, bots=(1, 1)), r"bots=\(1, 1\) names a player twice"),
    (lambda: parallel_env(num_coplayers=7), r"num_coplayers=7 .*\[1, 4\]"),
    (lambda: parallel_env(random=0), r"task_kwargs\['random'\].*seed="),
    (lambda: parallel_env(coplayer="replay", replay_path="x.mcap"),
     r"coplayer='replay' .*allowed: 'bot'.*'none'"),
    (lambda: parallel_env(render_mode="human"), r"render_mode='human' .*rgb_array"),
])
def test_bad_arguments_raise_valueerror_naming_parameter_value_and_allowed(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_bad_actions_and_agents_raise_valueerror_naming_them():
    env = parallel_env("five_goals", seed=0, num_coplayers=1, episode_length=20)
    env.reset()
    good = np.zeros(5)
    with pytest.raises(ValueError, match=r"missing for \['player_1'\]"):
        env.step({"player_0": good})
    with pytest.raises(ValueError, match=r"not live \['player_7'\]"):
        env.step({"player_0": good, "player_1": good, "player_7": good})
    with pytest.raises(ValueError, match=r"actions\['player_1'\]: action has shape \(4,\)"):
        env.step({"player_0": good, "player_1": np.zeros(4)})
    with pytest.raises(ValueError, match=r"actions\['player_0'\]: non-finite .*forward"):
        env.step({"player_0": [np.nan, 0, 0, 0, 0], "player_1": good})
    with pytest.raises(ValueError, match=r"agent='player_2' is not one of"):
        env.observation_space("player_2")
    # Nothing was applied by the refused steps.
    assert env.snapshot().step == 0


def test_a_taskparams_world_and_an_rgb_array_render():
    from goalcycle_suite.params import TaskParams
    params = TaskParams(world_size=20.0, num_goals=4, num_coplayers=1)
    env = parallel_env(params, seed=0, render_mode="rgb_array", episode_length=10)
    assert env.params == params.replace(episode_length=10)
    env.reset()
    image = env.render()
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8 and image.std() > 0
    assert parallel_env(params).render() is None
    env.close()
