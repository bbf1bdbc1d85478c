"""Tests of eval/fidelity.py: the cycle and preference functions on hand-made goal
sequences, and the two-option test on the reference policies (follower: ~100% while the
expert is present, nothing after; follow-and-remember: 100% after dropout too)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from eval import fidelity
from eval.common import PolicySpec, Settings
from eval.fidelity import Cycle, Preference, completed_cycles, preference
from goalcycle_suite.rules import game

SIGMA = (0, 1, 2, 3)
ORDERS = game.rewarding_orders(SIGMA)  # ((0, 1, 2, 3), (0, 3, 2, 1))


def entries(goals, start=10, gap=10):
    return [(start + gap * i, g) for i, g in enumerate(goals)]


# ------------------------------------------------------------------ completed_cycles
def test_a_cycle_is_n_moves_along_one_order():
    assert completed_cycles(entries([0, 1, 2, 3, 0]), ORDERS) == [Cycle(50, 0)]
    assert completed_cycles(entries([2, 1, 0, 3, 2]), ORDERS) == [Cycle(50, 1)]
    # n entries visit every goal but make only n - 1 moves: not yet a cycle.
    assert completed_cycles(entries([0, 1, 2, 3]), ORDERS) == []
    # Any starting goal: 3 -> 0 -> 1 -> 2 -> 3 follows sigma.
    assert completed_cycles(entries([3, 0, 1, 2, 3]), ORDERS) == [Cycle(50, 0)]


def test_consecutive_cycles_and_reentries():
    goals = [0, 1, 2, 3, 0, 1, 2, 3, 0]
    assert completed_cycles(entries(goals), ORDERS) == [Cycle(50, 0), Cycle(90, 0)]
    # Re-entering the goal just left is no move (the game pays 0 and forgets nothing).
    assert completed_cycles(entries([0, 1, 1, 2, 2, 2, 3, 0]), ORDERS) == [Cycle(80, 0)]


def test_a_wrong_goal_or_turning_back_starts_a_new_run_from_the_goal_entered():
    # 1 -> 3 follows neither order: the run restarts at 3 (3 0 1 2 3 is then a cycle).
    assert completed_cycles(entries([0, 1, 3, 0, 1, 2, 3]), ORDERS) == [Cycle(70, 0)]
    assert completed_cycles(entries([0, 1, 3, 0, 1, 2]), ORDERS) == []
    # 0 1 2 then back to 1: the turn is not the first move of a reverse run (the game
    # pays -1 for it); 1 0 3 2 1 after it is a sigma^-1 cycle.
    goals = [0, 1, 2, 1, 0, 3, 2, 1]
    assert completed_cycles(entries(goals), ORDERS) == [Cycle(80, 1)]
    assert completed_cycles(entries(goals[:-1]), ORDERS) == []


def test_every_move_of_a_completed_cycle_is_one_the_game_pays_for():
    rng = np.random.default_rng(0)
    for n in (3, 4, 5, 6):
        orders = game.rewarding_orders(tuple(int(g) for g in rng.permutation(n)))
        found = 0
        for _ in range(300):
            # Mostly correct moves in a random direction, with wrong goals and turns.
            direction, goal, goals = int(rng.integers(2)), int(rng.integers(n)), []
            for _ in range(int(rng.integers(2, 30))):
                goals.append(goal)
                r = rng.random()
                if r < 0.1:
                    direction = 1 - direction
                order = orders[direction]
                goal = (order[(order.index(goal) + 1) % n] if r < 0.85
                        else int(rng.integers(n)))
            sequence = entries(goals)
            _, rewards = game.score_route(goals, orders)
            step_index = {step: i for i, (step, _) in enumerate(sequence)}
            for cycle in completed_cycles(sequence, orders):
                found += 1
                end = step_index[cycle.step]
                # The cycle's n moves: the last n entries that changed goal, all paid +1.
                moved = [i for i in range(1, end + 1) if goals[i] != goals[i - 1]][-n:]
                assert len(moved) == n
                assert all(rewards[i] == 1.0 for i in moved), (goals, cycle)
                order = orders[cycle.direction]
                assert all(order[(order.index(goals[i - 1]) + 1) % n] == goals[i]
                           for i in moved)
        assert found > 50  # the property was exercised


def test_cycle_arguments_are_checked():
    with pytest.raises(ValueError, match="reverse of the first"):
        completed_cycles([], ((0, 1, 2, 3), (0, 2, 1, 3)))
    with pytest.raises(ValueError, match=">= 3 goals"):
        completed_cycles([], ((0, 1), (0, 1)))
    with pytest.raises(ValueError, match=r"goal must be in \[0, 3\]"):
        completed_cycles([(1, 0), (2, 4)], ORDERS)
    with pytest.raises(ValueError, match="time order"):
        completed_cycles([(5, 0), (2, 1)], ORDERS)


# ------------------------------------------------------------------ preference
def test_preference_counts_cycles_in_the_experts_direction_within_a_window():
    cycles = [Cycle(100, 0), Cycle(400, 0), Cycle(800, 1), Cycle(1200, 0)]
    assert preference(cycles, 0) == Preference(3, 4)
    assert preference(cycles, 1) == Preference(1, 4)
    assert preference(cycles, 0, 0, 900) == Preference(2, 3)
    assert preference(cycles, 0, 901) == Preference(1, 1)
    assert preference(cycles, 0, 0, 900).share == pytest.approx(2 / 3)
    assert preference([], 0).share is None  # undefined without a cycle, not 0%
    assert Preference(1, 2) + Preference(2, 2) == Preference(3, 4)
    with pytest.raises(ValueError, match="expert_direction=2"):
        preference(cycles, 2)


def test_moves_and_demonstrated_share():
    agent = [(10, 0), (20, 1), (25, 1), (30, 3), (40, 2)]
    assert fidelity.moves(agent) == [(0, 1), (1, 3), (3, 2)]
    assert fidelity.moves(agent, 25) == [(1, 3), (3, 2)]
    assert fidelity.demonstrated_share([(0, 1), (1, 3)], [(0, 1), (1, 2)]) == 0.5
    assert fidelity.demonstrated_share([], [(0, 1)]) is None


def test_trials_come_in_pairs_in_the_same_world():
    spec = PolicySpec("reference", "follower", "follower")
    jobs = fidelity.trial_jobs(spec, Settings(), 6)
    assert [j[5] for j in jobs] == [0, 1] * 3
    assert [j[2] for j in jobs[::2]] == [j[2] for j in jobs[1::2]]
    assert len({j[2] for j in jobs}) == 3
    assert jobs[0][2] == Settings().seed_base + fidelity.SEED_OFFSET
    for bad in (3, 0, True, 4.0):
        with pytest.raises(ValueError, match="even integer"):
            fidelity.trial_jobs(spec, Settings(), bad)


# ------------------------------------------------------------------ reference policies
def test_follower_prefers_the_demonstrated_option_while_the_expert_is_present(tmp_path):
    spec = PolicySpec("reference", "follower", "follower")
    result = fidelity.run(spec, Settings(workers=1, progress=False), str(tmp_path), trials=4)
    n = result.numbers
    present = n["expert_present"]
    assert present["cycles"] >= 4 and present["trials_with_cycles"] == 4
    assert present["preference"] == 1.0  # every cycle went the expert's way
    for name in fidelity.DIRECTION_NAMES:  # both options were shown and followed
        assert n["by_demonstration"][name]["expert_present"]["preference"] == 1.0
    # A pure follower stops when the expert is gone: no cycle after dropout.
    assert n["after_dropout"]["cycles"] == 0 and n["after_dropout"]["preference"] is None
    json.dumps(n)  # every number is JSON-able

    conditions = n["conditions"]
    assert conditions["no_bot"]["agent_score"] == 0 and conditions["no_bot"]["agent_entries"] == 0
    for name in ("incorrect_from_half", "correct_then_dropout", "incorrect_then_dropout"):
        assert conditions[name]["demonstrated_share_first_half"] == 1.0  # copies the expert
    assert conditions["incorrect_then_dropout"]["agent_cycles_first_half"] == 0
    assert conditions["correct_then_dropout"]["agent_cycles_second_half"] == 0
    assert conditions["incorrect_from_half"]["expert_second_half_share_second_half"] > 0.8

    assert len(result.figures) == 6 and len(result.recordings) == 4
    for path in result.figures + result.recordings:
        assert os.path.getsize(tmp_path / path) > 1000, path
    from goalcycle_suite.recording import read_trajectory
    trajectory = read_trajectory(str(tmp_path / conditions["correct_then_dropout"]["recording"]))
    assert trajectory.complete and trajectory.num_steps == n["episode_length"]
    visible = np.asarray(trajectory.visible[:, 1], dtype=bool)
    assert visible[: n["episode_length"] // 2 + 1].all() and not visible[-1]
    assert "100.0%" in result.markdown and "n/a (no completed cycle)" in result.markdown


def test_follow_and_remember_keeps_the_option_after_dropout():
    spec = PolicySpec("reference", "remember", "follow-and-remember")
    jobs = fidelity.trial_jobs(spec, Settings(), 2)
    results = [fidelity.play_episode(*job) for job in jobs]
    assert [r["expert_direction"] for r in results] == [0, 1]
    assert results[0]["orders"] == results[1]["orders"]  # the same world twice
    n = fidelity.summarise_trials(results)
    assert n["after_dropout"]["cycles"] >= 2 and n["after_dropout"]["preference"] == 1.0
    assert n["expert_present"]["preference"] == 1.0
