"""The orchestrator (agent_mpo.adr): parameter sets per mode, training CT, ADR updates,
state through JSON; and the ADR ablations' configuration."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent_mpo.adr import WORLD_SEED_LIMIT, Orchestrator, training_ct
from agent_mpo.config import ABLATIONS, ADR_ABLATIONS, get_config
from goalcycle_suite import curriculum, suite
from goalcycle_suite.bots.baselines import BASELINES


def orchestrator(ablation="MEDAL-ADR", seed=0, **changes):
    return Orchestrator(get_config("cpu", ablation, **changes), seed)


def test_adr_ablations_keep_medal_switches_and_train_on_five_goals():
    medal = get_config("cpu", "MEDAL")
    for ablation, mode in ADR_ABLATIONS.items():
        config = get_config("cpu", ablation)
        assert config.adr_mode == mode
        assert (config.memory, config.expert, config.dropout, config.attention) == \
            (medal.memory, medal.expert, medal.dropout, medal.attention)
        assert config.task == "five_goals"
        assert config.task_kwargs()["dropout"] == "probabilistic"
        assert get_config("cpu", ablation, task="four_goals").task == "four_goals"
    for ablation in ABLATIONS:
        assert get_config("cpu", ablation).adr_mode is None
    with pytest.raises(ValueError, match="adr_thresholds"):
        get_config("cpu", "MEDAL-ADR", adr_thresholds=(0.9, 0.8))
    with pytest.raises(ValueError, match="adr_boundary_probability"):
        get_config("cpu", "MEDAL-ADR", adr_boundary_probability=1.5)


def test_without_adr_every_set_is_the_preset_task_in_a_new_world():
    orch = orchestrator("MEDAL")
    config = orch.config
    sets = [orch.next_assignment() for _ in range(20)]
    assert all(a.task_kwargs == config.task_kwargs() and a.boundary is None for a in sets)
    assert all(a.episodes == config.episodes_per_task for a in sets)
    seeds = [a.world_seed for a in sets]
    assert len(set(seeds)) == 20 and all(0 <= s < WORLD_SEED_LIMIT for s in seeds)
    assert [a.index for a in sets] == list(range(20))
    # Same seed, same sequence; another seed, other worlds.
    again = orchestrator("MEDAL")
    assert [again.next_assignment().world_seed for _ in range(20)] == seeds
    other = orchestrator("MEDAL", seed=1)
    assert [other.next_assignment().world_seed for _ in range(20)] != seeds
    # Training CT is logged but moves nothing.
    assert orch.report(sets[0], 0.9) == {}
    assert orch.scalars()["training_ct"] == pytest.approx(0.9)
    assert not any(k.startswith("adr/") for k in orch.scalars())


def test_adr_sets_start_at_the_initial_values_and_are_valid_tasks():
    orch = orchestrator()
    initial = {p.name: p.initial for p in curriculum.PAPER_PARAMETERS}
    boundaries = 0
    for _ in range(40):
        a = orch.next_assignment()
        params = suite.task_params(orch.config.task, **a.task_kwargs)  # valid TaskParams
        for name, value in initial.items():
            assert getattr(params, name) == pytest.approx(value)
        assert params.coplayer == "bot" and params.dropout == "probabilistic"
        boundaries += a.boundary is not None
    assert 5 < boundaries < 35  # p_b = 0.5


def _expand_once(orch, ct):
    """Reports `ct` for boundary-sampled sets until one ADR update has happened."""
    moved = {}
    while not moved:
        a = orch.next_assignment()
        moved = orch.report(a, ct if a.boundary is not None else None)
        if orch.reported > 500:
            break
    return moved


def test_high_training_ct_expands_the_boundaries_it_was_measured_at():
    orch = orchestrator(adr_update_every=1)
    before = dict(orch.distribution.ranges)
    moved = {}
    for _ in range(60):
        a = orch.next_assignment()
        moved.update(orch.report(a, 0.95 if a.boundary is not None else None))
    after = orch.distribution.ranges
    assert moved
    for key, (old, new) in moved.items():
        name, side = key.split("/")
        assert (new > old) if side == "high" else (new < old)
    changed = {n for n in after if after[n] != before[n]}
    assert changed == {k.split("/")[0] for k in moved}
    scalars = orch.scalars()
    for name, (low, high) in after.items():
        assert scalars[f"adr/{name}/low"] == low and scalars[f"adr/{name}/high"] == high
    assert scalars["adr/mean_normalised_range"] > 0


def test_low_training_ct_never_moves_the_ranges_past_their_start():
    orch = orchestrator(adr_update_every=1)
    start = dict(orch.distribution.ranges)
    for _ in range(40):
        a = orch.next_assignment()
        orch.report(a, 0.1 if a.boundary is not None else None)
    assert orch.distribution.ranges == start


def test_updates_wait_for_the_update_interval_and_ignore_unmeasurable_sets():
    orch = orchestrator(adr_update_every=4)
    reports = []
    while len([r for r in reports if r[1]]) < 1:
        a = orch.next_assignment()
        reports.append((orch.reported + 1, orch.report(a, 0.99 if a.boundary else None)))
    assert all(n % 4 == 0 for n, moved in reports if moved)
    none = orchestrator(adr_update_every=1)
    for _ in range(20):
        assert none.report(none.next_assignment(), None) == {}
    assert "training_ct" not in none.scalars()
    with pytest.raises(ValueError, match="ct=nan"):
        none.report(none.next_assignment(), float("nan"))


def test_state_dict_round_trips_through_json_and_continues_identically():
    orch = orchestrator(adr_update_every=1)
    for _ in range(30):
        a = orch.next_assignment()
        orch.report(a, 0.9 if a.boundary is not None else None)
    restored = orchestrator(adr_update_every=1)
    restored.load_state_dict(json.loads(json.dumps(orch.state_dict())))
    assert restored.state_dict() == orch.state_dict()
    for _ in range(10):
        a, b = orch.next_assignment(), restored.next_assignment()
        assert a == b
        assert orch.report(a, 0.9 if a.boundary else None) == \
            restored.report(b, 0.9 if b.boundary else None)
    with pytest.raises(ValueError, match="mode"):
        orchestrator("MEDAL").load_state_dict(orch.state_dict())


def test_dr_is_uniform_over_the_full_ranges_and_fixed_is_the_end_points():
    dr = orchestrator("MEDAL--DR")
    values = {p.name: [] for p in curriculum.PAPER_PARAMETERS}
    for _ in range(300):
        a = dr.next_assignment()
        assert a.boundary is None
        for name in values:
            values[name].append(a.task_kwargs[name])
    for p in curriculum.PAPER_PARAMETERS:
        v = np.array(values[p.name])
        assert v.min() >= p.minimum - 1e-12 and v.max() <= p.maximum + 1e-12
        span = p.maximum - p.minimum
        assert v.max() - v.min() > 0.8 * span  # covers the range
    fixed = orchestrator("MEDAL---")
    expected = curriculum.task_kwargs(curriculum.endpoint_values(curriculum.PAPER_PARAMETERS))
    for _ in range(5):
        a = fixed.next_assignment()
        assert {k: a.task_kwargs[k] for k in expected} == expected
    # Neither adapts.
    for orch in (dr, fixed):
        assert orch.report(orch.next_assignment(), 0.99) == {}


def test_training_ct_plays_the_three_episodes_with_the_bot():
    config = get_config("cpu", "M----")  # no expert in training, but CT needs one
    orch = Orchestrator(config.replace(task_overrides=(("world_size", 16.0),
                                                       ("episode_length", 900))), seed=3)
    a = orch.next_assignment()
    assert a.task_kwargs["coplayer"] == "none"
    follower = training_ct(BASELINES["follower"], orch.config, a)
    random = training_ct(BASELINES["random"], orch.config, a)
    assert follower is not None and random is not None
    assert follower > random + 0.2
    # An expert that scores nothing demonstrates nothing: no CT.
    short = Orchestrator(config.replace(task_overrides=(("episode_length", 5),)), seed=3)
    assert training_ct(BASELINES["random"], short.config, short.next_assignment()) is None
