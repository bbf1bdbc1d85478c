"""Expert dropout: each scheme against its equation, step by step, in the schedule and the task."""

import numpy as np
import pytest

from goalcycle_suite import suite
from goalcycle_suite.params import TaskParams
from goalcycle_suite.rules.dropout import DropoutSchedule


def states(scheme, n=50, p=0.0, seed=0):
    schedule = DropoutSchedule(scheme, n, p, np.random.default_rng(seed))
    return [schedule.initial_visible()] + [schedule.next_visible(t) for t in range(1, n + 1)]


def test_no_and_full():
    assert all(states("no"))
    assert not any(states("full"))


@pytest.mark.parametrize("n", [50, 51, 1800])
def test_half_is_visible_up_to_floor_half(n):
    visible = states("half", n)
    assert visible == [t <= n // 2 for t in range(n + 1)]


def test_probabilistic_flips_with_the_given_probability():
    n, p = 20000, 0.05
    visible = np.array(states("probabilistic", n, p, seed=3))
    assert visible[0]
    flips = np.count_nonzero(visible[1:] != visible[:-1])
    # Binomial(n, p): mean 1000, std ~31.
    assert abs(flips - n * p) < 4 * np.sqrt(n * p * (1 - p))
    assert states("probabilistic", 200, 0.0) == [True] * 201
    assert states("probabilistic", 10, 1.0) == [t % 2 == 0 for t in range(11)]


def test_probabilistic_is_seeded():
    assert states("probabilistic", 300, 0.1, seed=5) == states("probabilistic", 300, 0.1, seed=5)
    assert states("probabilistic", 300, 0.1, seed=5) != states("probabilistic", 300, 0.1, seed=6)


def test_unknown_scheme_is_named():
    with pytest.raises(ValueError, match="dropout='sometimes'"):
        DropoutSchedule("sometimes", 10, 0.0, np.random.default_rng(0))


def visibility_in_task(scheme, n=40, **kwargs):
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 1, "dropout": scheme, "episode_length": n, **kwargs})
    timestep = env.reset()
    seen = [(env.task.snapshot(env.physics).players[1].visible, timestep.observation["avatar_visible"])]
    while not timestep.last():
        timestep = env.step(np.zeros(5))
        seen.append((env.task.snapshot(env.physics).players[1].visible,
                     timestep.observation["avatar_visible"]))
    return seen


@pytest.mark.parametrize("scheme", ["no", "full", "half"])
def test_task_follows_the_schedule_step_by_step(scheme):
    n = 40
    seen = visibility_in_task(scheme, n)
    expected = {"no": [True] * (n + 1), "full": [False] * (n + 1),
                "half": [t <= n // 2 for t in range(n + 1)]}[scheme]
    assert [v for v, _ in seen] == expected
    # The AVATAR sensor's mask agrees with visibility at every step.
    assert [bool(a) for _, a in seen] == expected


def test_task_probabilistic_matches_its_schedule():
    params = TaskParams(num_goals=4, world_size=23.0, dropout="probabilistic",
                        dropout_probability=0.2, episode_length=60)
    seen = visibility_in_task("probabilistic", 60, dropout_probability=0.2)
    flips = sum(a != b for (a, _), (b, _) in zip(seen, seen[1:]))
    assert 3 <= flips <= 30  # Binomial(60, 0.2) ~ 12 +- 3
    assert params.dropout_probability == 0.2


def test_hidden_expert_keeps_playing_and_scoring():
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 2, "dropout": "full", "episode_length": 900})
    timestep = env.reset()
    while not timestep.last():
        timestep = env.step(np.zeros(5))
        assert timestep.observation["avatar_visible"] == 0
        np.testing.assert_array_equal(timestep.observation["avatar"], 0)
    assert env.task.snapshot(env.physics).players[1].score > 3


@pytest.mark.parametrize("last", [0, 1, 900])
def test_half_with_a_dropout_step_drops_out_after_it(last):
    schedule = DropoutSchedule("half", 3600, 0.0, np.random.default_rng(0), last_visible_step=last)
    visible = [schedule.initial_visible()] + [schedule.next_visible(t) for t in range(1, 3601)]
    assert visible == [t <= last for t in range(3601)]


def test_dropout_step_is_checked_against_the_episode_length():
    with pytest.raises(ValueError, match="dropout_step=1801"):
        TaskParams(dropout="half", dropout_step=1801)
    with pytest.raises(ValueError, match="dropout_step=1.5"):
        TaskParams(dropout="half", dropout_step=1.5)
    assert TaskParams(dropout="half", episode_length=3600, dropout_step=900).dropout_step == 900


def test_probabilistic_with_a_dropout_step_flips_then_hides_for_good():
    n, last, p = 2000, 700, 0.05
    plain = DropoutSchedule("probabilistic", n, p, np.random.default_rng(5))
    ended = DropoutSchedule("probabilistic", n, p, np.random.default_rng(5), last_visible_step=last)
    a = [plain.next_visible(t) for t in range(1, n + 1)]
    b = [ended.next_visible(t) for t in range(1, n + 1)]
    assert b[:last] == a[:last]           # the same flips up to the dropout step
    assert not any(b[last:]) and any(a[last:])
    assert 0 < sum(b[:last]) < last       # it did flip before
