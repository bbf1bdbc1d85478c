"""The probe tasks: registry, reserved seeds, shipped demonstrations and the replay env."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from goalcycle_suite import dimensions as dims
from goalcycle_suite import probes, suite
from goalcycle_suite.bots.humanlike import SOURCE, HumanlikeDemonstrator
from goalcycle_suite.params import TaskParams
from goalcycle_suite.recording import read_trajectory


def test_registry_covers_the_paper_probe_kinds():
    assert len(probes.PROBES) >= 12
    kinds = {(p.num_goals, p.complex) for p in probes.PROBES.values()}
    assert kinds == {(4, False), (5, False), (4, True), (5, True)}
    empty = [p for p in probes.PROBES.values() if not p.complex]
    assert sum(p.num_goals == 4 for p in empty) >= 4 and sum(p.num_goals == 5 for p in empty) >= 4
    assert sum(p.complex for p in probes.PROBES.values()) >= 4
    crossings4 = {p.crossings for p in probes.PROBES.values() if p.num_goals == 4}
    crossings5 = {p.crossings for p in probes.PROBES.values() if p.num_goals == 5}
    assert crossings4 == {0, 1} and len(crossings5) >= 4
    color_sets = [frozenset(p.colors) for p in probes.PROBES.values()]
    assert len(set(color_sets)) == len(color_sets)
    assert set().union(*color_sets) == set(dims.GOAL_PALETTE_NAMES)
    for p in probes.PROBES.values():
        params = p.params
        assert params.world_size == 32.0
        if p.complex:  # inside the paper's in-distribution ranges
            assert 0 < params.vertical_obstacle_density <= 0.05
            assert 0 < params.horizontal_obstacle_density <= 0.007
            assert params.terrain_amplitude > 0 and params.terrain_frequency > 0
        else:
            assert params.flat and params.vertical_obstacle_density == 0 \
                and params.horizontal_obstacle_density == 0


def test_seeds_are_reserved_and_distinct():
    seeds = [p.seed for p in probes.PROBES.values()]
    assert len(set(seeds)) == len(seeds)
    assert all(probes.PROBE_SEED_MIN <= s <= probes.PROBE_SEED_MAX for s in seeds)
    assert probes.PROBE_SEED_MIN == 10**9
    assert probes.check_training_seed(probes.PROBE_SEED_MIN - 1) == probes.PROBE_SEED_MIN - 1
    with pytest.raises(ValueError, match="reserved for the probe tasks"):
        probes.check_training_seed(seeds[0])
    with pytest.raises(ValueError, match="unknown probe"):
        probes.load_probe("no_such_probe")


def test_registry_matches_the_worlds_its_seeds_draw():
    for p in probes.PROBES.values():
        layout = probes.probe_layout(p)
        assert layout.crossings == p.crossings, p.name
        assert tuple(dims.GOAL_PALETTE_NAMES[i] for i in layout.goal_color_ids) == p.colors
        if p.complex:  # its cycle takes a jump and a way around a pillar
            legs = probes.obstacle_legs(layout)
            assert legs["log_legs"] >= 1 and legs["pillar_legs"] >= 1, (p.name, legs)


def test_episode_seed_is_what_the_environment_draws():
    p = probes.PROBES["complex_4goal_c0"]
    env = probes.load_probe_world(p.name, episode_length=2)
    env.reset()
    assert env.task.episode_seed == probes.episode_seed(p.seed)
    np.testing.assert_array_equal(env.task.snapshot(env.physics).goal_positions,
                                  probes.probe_layout(p).goal_positions)


@pytest.mark.parametrize("name", sorted(probes.PROBES))
def test_shipped_demonstration(name):
    p = probes.PROBES[name]
    assert p.demonstration_path.is_file(), f"missing {p.demonstration_path}: run python -m " \
        "goalcycle_suite.probes --regenerate"
    trajectory = read_trajectory(p.demonstration_path)
    assert trajectory.complete and trajectory.num_steps == 1800
    assert trajectory.num_players == 1  # the demonstrator alone, as the focal player
    assert trajectory.episode_seed == probes.episode_seed(p.seed)
    for field in TaskParams.WORLD_AND_GAME_FIELDS:
        assert getattr(trajectory.params, field) == getattr(p.params, field)
    np.testing.assert_allclose(trajectory.world_layout().goal_positions,
                               trajectory.goal_positions)
    if trajectory.source != "human":  # a person's recording may replace a synthetic one
        assert trajectory.source == SOURCE and "synthetic" in trajectory.source
        assert trajectory.metadata["synthetic"] == "true"
        assert trajectory.metadata["probe"] == name
        ok, why = probes.demonstration_ok(trajectory, p.complex)
        assert ok, why
        # The correct cycle: no wrong goal.
        assert (trajectory.player_rewards[:, 0] >= 0).all()
        assert trajectory.scores[-1, 0] >= 8


def test_shipped_files_stay_small():
    total = sum(p.demonstration_path.stat().st_size for p in probes.PROBES.values())
    assert total < 40e6


def test_load_probe_replays_the_demonstration_with_its_score():
    name = "empty_4goal_c1_a"
    demo = probes.load_demonstration(name)
    env = probes.load_probe(name)
    assert env.task.params.coplayer == "replay"
    timestep = env.reset()
    positions = [env.task.snapshot(env.physics).players[1].position.copy()]
    while not timestep.last():
        timestep = env.step(np.zeros(5))
        positions.append(env.task.snapshot(env.physics).players[1].position.copy())
    snapshot = env.task.snapshot(env.physics)
    assert snapshot.step == 1800
    assert snapshot.players[1].score == demo.scores[-1, 0]
    np.testing.assert_allclose(positions, demo.positions[:, 0], atol=1e-9, rtol=0)
    # task_kwargs reach the task.
    assert probes.load_probe(name, dropout="half").task.params.dropout == "half"


def test_regenerate_writes_a_usable_demonstration(tmp_path):
    paths = probes.regenerate(["complex_4goal_c1"], out_dir=tmp_path, verbose=False)
    trajectory = read_trajectory(paths["complex_4goal_c1"])
    assert probes.demonstration_ok(trajectory, True) == (True, "ok")
    assert trajectory.source == SOURCE


def test_humanlike_demonstrator_is_not_the_expert_bot():
    """It looks around first, turns smoothly and takes a different line each cycle."""
    p = probes.PROBES["empty_4goal_c0_b"]
    trajectory = read_trajectory(p.demonstration_path)
    actions = trajectory.actions
    # Oriented first: turning on the spot (no forward motion) for over a second.
    still = np.flatnonzero(np.abs(actions[:, 0]) > 0)[0]
    assert still >= 45 and np.abs(actions[:still, 2]).max() > 0.3
    # The turn command is smooth: small changes from step to step.
    assert np.abs(np.diff(actions[still:, 2])).max() <= 0.31 * 2
    # Different paths on repeated cycles: the same leg's midpoint differs between cycles.
    events = [(t, g) for t, g in enumerate(trajectory.goal_entered[:, 0]) if g >= 0]
    legs: dict = {}
    for (t0, g0), (t1, g1) in zip(events, events[1:]):
        legs.setdefault((g0, g1), []).append(trajectory.positions[(t0 + t1) // 2, 0, :2])
    spreads = [np.ptp(np.asarray(m), axis=0).max() for m in legs.values() if len(m) >= 3]
    assert spreads and max(spreads) > 1.0


def test_humanlike_demonstrator_validates_its_arguments():
    with pytest.raises(ValueError, match="speed"):
        HumanlikeDemonstrator(speed=0)
    with pytest.raises(ValueError, match="direction"):
        HumanlikeDemonstrator(direction=2)
