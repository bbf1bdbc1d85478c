"""The expert bot: completes cycles in every kind of world, fairly, through the action interface."""

import dataclasses

import numpy as np
import pytest

from goalcycle_suite import dimensions as dims
from goalcycle_suite import suite
from goalcycle_suite.bots.expert import ExpertBot
from goalcycle_suite.coplayers import PrivilegedActor
from goalcycle_suite.rules import game


def bot_episode(task, seed, steps=1800, **kwargs):
    """Plays one episode with the focal avatar idle; returns the bot's rewards."""
    env = suite.load("goalcycle", task, task_kwargs={"random": seed, "episode_length": steps, **kwargs})
    env.reset()
    scores = [0.0]
    for _ in range(steps):
        env.step(np.zeros(5))
        scores.append(env.task.snapshot(env.physics).players[1].score)
    return np.diff(scores), env


def test_bot_cycles_in_flat_worlds():
    for seed in range(3):
        rewards, _ = bot_episode("five_goals", seed, steps=900)
        assert rewards.sum() >= 6 and not np.any(rewards < 0)


def test_bot_cycles_in_complex_worlds_without_mistakes():
    # In-distribution obstacles and bumps (the paper's ranges), 20 seeds: over these we
    # measured 18 +- 4 goals per 1800 steps and no -1 at all; the issue asks for 95%.
    clean = 0
    for seed in range(20):
        rewards, _ = bot_episode("complex_five_goals", seed, steps=900,
                                 terrain_amplitude=3.4, terrain_frequency=0.1)
        clean += rewards.sum() > 0 and not np.any(rewards < 0)
    assert clean >= 19


def test_direction_is_a_fair_coin():
    env = suite.load("goalcycle", "four_goals", task_kwargs={"random": 0})
    env.reset()
    snapshot = env.task.snapshot(env.physics)
    directions = []
    for seed in range(200):
        bot = ExpertBot()
        bot.initialize_episode(snapshot, 1, np.random.RandomState(seed))
        directions.append(bot.direction)
        assert bot.route == snapshot.orders[bot.direction]
    # Binomial(200, 1/2): 100 +- 7; 3.5 standard deviations either side.
    assert 75 <= sum(directions) <= 125


def test_both_directions_score_alike():
    totals = []
    for direction in (0, 1):
        env = suite.load("goalcycle", "four_goals", task_kwargs={
            "random": 4, "coplayer": "none", "episode_length": 900})
        actor = PrivilegedActor(env, ExpertBot(direction=direction))
        timestep = env.reset()
        actor.observe_first(timestep)
        while not timestep.last():
            timestep = env.step(actor.select_action(timestep.observation))
        totals.append(env.task.snapshot(env.physics).players[0].score)
    assert min(totals) > 5 and abs(totals[0] - totals[1]) <= 0.25 * max(totals)


def walled_world(raised: bool):
    """A 16 m world cut in two by a log from barrier to barrier; goals on both sides."""
    env = suite.load("goalcycle", "four_goals", task_kwargs={
        "random": 0, "world_size": 16.0, "horizontal_obstacle_density": 0.002,
        "episode_length": 900, "uniform_topology": False})
    env.reset()
    layout = env.task.layout
    z = dims.log_radius(raised) + (dims.RAISED_LOG_CLEARANCE if raised else 0.0)
    logs = np.array([[0.0, 0.0, z, 0.0, 8.0, float(raised)]])
    goals = np.array([[-4.5, 4.5, 0.5], [4.5, 4.5, 0.5], [4.5, -4.5, 0.5], [-4.5, -4.5, 0.5]])
    layout = dataclasses.replace(
        layout, logs=logs, pillars=np.zeros((0, 4)), goal_positions=goals,
        orders=game.rewarding_orders((0, 1, 2, 3)), crossings=0,
        spawn_positions=np.array([[0.0, 5.0, 0.52], [0.0, -6.0, 0.52]]))
    env.task.use_layout(layout)
    return env


@pytest.mark.parametrize("raised", [False, True])
def test_bot_jumps_lying_logs_and_crouches_under_raised_ones(raised):
    env = walled_world(raised)
    env.reset()
    sides, crouched = set(), 0
    timestep = env.reset()
    while not timestep.last():
        timestep = env.step(np.zeros(5))
        bot = env.task.snapshot(env.physics).players[1]
        sides.add(bool(bot.position[1] > 0))
        crouched += bot.crouched
    bot = env.task.snapshot(env.physics).players[1]
    # Every cycle crosses the log twice; the bot can only do it by jumping or crouching.
    assert sides == {True, False}
    assert bot.score >= 6
    assert (crouched > 0) == raised


def test_route_override_and_incorrect_switch():
    env = suite.load("goalcycle", "four_goals", task_kwargs={
        "random": 3, "coplayer": "none", "episode_length": 1200})
    timestep = env.reset()
    sigma = env.task.snapshot(env.physics).orders[0]
    # A 2-goal subcycle earns almost nothing: each turnaround is a mistake.
    actor = PrivilegedActor(env, ExpertBot(route=sigma[:2]))
    actor.observe_first(timestep)
    rewards = []
    while not timestep.last():
        timestep = env.step(actor.select_action(timestep.observation))
        rewards.append(timestep.reward)
    assert rewards.count(-1.0) >= 5 and sum(rewards) <= 2

    # Correct, then an incorrect full cycle from step 600 on.
    actor = PrivilegedActor(env, ExpertBot(incorrect_from_step=600))
    timestep = env.reset()
    actor.observe_first(timestep)
    rewards = []
    while not timestep.last():
        timestep = env.step(actor.select_action(timestep.observation))
        rewards.append(timestep.reward)
    first, second = np.array(rewards[:600]), np.array(rewards[650:])
    assert first.sum() >= 5 and not np.any(first < 0)
    assert np.count_nonzero(second < 0) >= 3


def test_speed_and_noise_change_the_score():
    def score(**bot_kwargs):
        env = suite.load("goalcycle", "four_goals", task_kwargs={
            "random": 5, "coplayer": "none", "episode_length": 900})
        actor = PrivilegedActor(env, ExpertBot(direction=0, **bot_kwargs))
        timestep = env.reset()
        actor.observe_first(timestep)
        while not timestep.last():
            timestep = env.step(actor.select_action(timestep.observation))
        return env.task.snapshot(env.physics).players[0].score
    fast, slow, noisy = score(speed=14.0), score(speed=7.0), score(noise=0.9)
    assert fast > slow > 0
    assert noisy < score()


def test_bad_bot_parameters_are_named():
    with pytest.raises(ValueError, match="speed=15"):
        ExpertBot(speed=15)
    with pytest.raises(ValueError, match="noise=1.5"):
        ExpertBot(noise=1.5)
    env = suite.load("goalcycle", "four_goals", task_kwargs={"random": 0})
    env.reset()
    with pytest.raises(ValueError, match="route="):
        ExpertBot(route=(0, 7)).initialize_episode(env.task.snapshot(env.physics), 1,
                                                   np.random.RandomState(0))
