"""ADR distribution: the paper's parameter table, boundary sampling, threshold updates, state."""

import json
import math

import numpy as np
import pytest

from goalcycle_suite.curriculum import (PAPER_PARAMETERS, ADRDistribution, ADRParameter,
                                        endpoint_values, task_kwargs, uniform_values)
from goalcycle_suite.params import TaskParams

ABOVE, BETWEEN, BELOW = 0.9, 0.8, 0.5  # against the default thresholds (0.75, 0.85)


def move(distribution, boundary, ct, times=1):
    """Runs `times` updates, each with one CT value at `boundary`."""
    for _ in range(times):
        distribution.record(boundary, ct)
        distribution.update()


def expand_everything(distribution, times):
    for _ in range(times):
        for boundary in distribution.boundaries:
            distribution.record(boundary, 1.0)
        distribution.update()


def test_paper_table_in_taskparams_units():
    table = {p.name: (p.minimum, p.initial, p.maximum, p.step) for p in PAPER_PARAMETERS}
    assert table == {
        "world_size": (20.0, 20.0, 32.0, 1.0),
        "horizontal_obstacle_density": (0.0001, 0.0001, 0.007, 0.0001),
        "vertical_obstacle_density": (0.0, 0.0, 0.05, 0.0005),
        "terrain_amplitude": (0.0, 0.0, 5.0, 0.1),
        "terrain_frequency": (0.01, 0.01, 0.1, 0.002),
        "bot_speed": (7.0, 11.0, 14.0, 0.1),
        "dropout_probability": (2 / 1800, 20 / 1800, 40 / 1800, 2 / 1800),
    }
    two_sided = {p.name for p in PAPER_PARAMETERS if not p.one_sided}
    assert two_sided == {"bot_speed", "dropout_probability"}
    assert all(p.paper_name and p.mapping for p in PAPER_PARAMETERS)
    assert "- 10" in next(p.mapping for p in PAPER_PARAMETERS if p.name == "terrain_amplitude")


def test_ranges_start_at_the_initial_values():
    distribution = ADRDistribution()
    assert distribution.ranges == {p.name: (p.initial, p.initial) for p in PAPER_PARAMETERS}
    assert set(distribution.normalised_ranges().values()) == {0.0}
    values, _ = distribution.sample(np.random.default_rng(0))
    assert values == {p.name: p.initial for p in PAPER_PARAMETERS}


def test_expands_above_th_high():
    distribution = ADRDistribution()
    distribution.record(("world_size", "high"), ABOVE)
    changes = distribution.update()
    assert changes == {("world_size", "high"): (20.0, 21.0)}
    assert distribution.ranges["world_size"] == (20.0, 21.0)
    assert distribution.expansions[("world_size", "high")] == 1
    assert distribution.evaluations[("world_size", "high")] == 1
    assert distribution.last_mean_ct[("world_size", "high")] == ABOVE

    move(distribution, ("bot_speed", "low"), ABOVE)
    assert distribution.ranges["bot_speed"] == pytest.approx((10.9, 11.0), abs=1e-12)


def test_contracts_below_th_low():
    distribution = ADRDistribution()
    move(distribution, ("world_size", "high"), ABOVE, times=3)
    move(distribution, ("world_size", "high"), BELOW)
    assert distribution.ranges["world_size"] == (20.0, 22.0)
    move(distribution, ("bot_speed", "low"), ABOVE, times=2)
    move(distribution, ("bot_speed", "low"), BELOW)
    assert distribution.ranges["bot_speed"] == pytest.approx((10.9, 11.0), abs=1e-12)
    assert distribution.contractions[("world_size", "high")] == 1
    assert distribution.contractions[("bot_speed", "low")] == 1


@pytest.mark.parametrize("ct", [BETWEEN, 0.75, 0.85])  # the thresholds themselves: strict
def test_no_change_between_the_thresholds(ct):
    distribution = ADRDistribution()
    move(distribution, ("world_size", "high"), ABOVE)
    distribution.record(("world_size", "high"), ct)
    assert distribution.update() == {("world_size", "high"): (21.0, 21.0)}
    assert distribution.expansions[("world_size", "high")] == 1
    assert distribution.contractions[("world_size", "high")] == 0


def test_the_queue_mean_decides_and_used_queues_are_emptied():
    distribution = ADRDistribution()
    for ct in (0.9, 0.9, 0.6):  # mean 0.8: between the thresholds
        distribution.record(("terrain_amplitude", "high"), ct)
    distribution.record(("bot_speed", "high"), 0.95)
    distribution.update()
    assert distribution.ranges["terrain_amplitude"] == (0.0, 0.0)
    assert distribution.last_mean_ct[("terrain_amplitude", "high")] == pytest.approx(0.8)
    assert distribution.ranges["bot_speed"] == pytest.approx((11.0, 11.1), abs=1e-12)
    assert all(not queue for queue in distribution.queues.values())


def test_empty_queues_change_nothing():
    distribution = ADRDistribution()
    move(distribution, ("world_size", "high"), ABOVE)
    before = distribution.ranges
    assert distribution.update() == {}
    assert distribution.ranges == before
    assert distribution.num_updates == 2
    assert distribution.evaluations[("world_size", "high")] == 1


def test_one_sided_parameters_keep_their_fixed_side():
    distribution = ADRDistribution()
    expand_everything(distribution, 5)
    for parameter in PAPER_PARAMETERS:
        low, high = distribution.ranges[parameter.name]
        if parameter.one_sided:
            assert low == parameter.minimum == parameter.initial
            assert high > parameter.initial
        else:
            assert low < parameter.initial < high
    with pytest.raises(ValueError, match=r"'world_size'.*'low'.*fixed"):
        distribution.record(("world_size", "low"), ABOVE)


def test_a_parameter_starting_at_its_maximum_moves_only_its_low_side():
    parameter = ADRParameter("bot_speed", 7.0, 14.0, 14.0, 1.0, harder_end="low")
    assert parameter.variable_sides == ("low",)
    distribution = ADRDistribution([parameter])
    assert distribution.boundaries == (("bot_speed", "low"),)
    move(distribution, ("bot_speed", "low"), ABOVE, times=2)
    assert distribution.ranges["bot_speed"] == (12.0, 14.0)


def test_clamped_at_the_maximum():
    distribution = ADRDistribution()
    move(distribution, ("world_size", "high"), ABOVE, times=20)
    assert distribution.ranges["world_size"] == (20.0, 32.0)
    assert distribution.expansions[("world_size", "high")] == 12  # clamped moves don't count
    assert distribution.evaluations[("world_size", "high")] == 20
    assert distribution.normalised_ranges()["world_size"] == 1.0


def test_contraction_stops_at_the_initial_value():
    distribution = ADRDistribution()
    move(distribution, ("bot_speed", "high"), ABOVE, times=2)
    move(distribution, ("bot_speed", "high"), BELOW, times=5)
    move(distribution, ("bot_speed", "low"), BELOW, times=5)
    move(distribution, ("world_size", "high"), BELOW, times=3)
    assert distribution.ranges["bot_speed"] == (11.0, 11.0)
    assert distribution.ranges["world_size"] == (20.0, 20.0)
    assert distribution.contractions[("bot_speed", "high")] == 2
    assert distribution.contractions[("bot_speed", "low")] == 0


def test_200_expansions_stop_exactly_at_every_limit():
    distribution = ADRDistribution()
    expand_everything(distribution, 200)
    assert distribution.ranges == {p.name: (p.minimum, p.maximum) for p in PAPER_PARAMETERS}
    assert set(distribution.normalised_ranges().values()) == {1.0}
    # ...and as many contractions bring every range back to the initial value exactly.
    for _ in range(200):
        for boundary in distribution.boundaries:
            distribution.record(boundary, 0.0)
        distribution.update()
    assert distribution.ranges == {p.name: (p.initial, p.initial) for p in PAPER_PARAMETERS}


def test_thirty_small_steps_land_exactly_on_the_limit():
    parameter = ADRParameter("horizontal_obstacle_density", 0.0001, 0.0001, 0.0031, 0.0001)
    distribution = ADRDistribution([parameter])
    move(distribution, ("horizontal_obstacle_density", "high"), ABOVE, times=29)
    assert distribution.ranges["horizontal_obstacle_density"][1] < 0.0031
    move(distribution, ("horizontal_obstacle_density", "high"), ABOVE)
    assert distribution.ranges["horizontal_obstacle_density"] == (0.0001, 0.0031)


def test_a_limit_off_the_step_grid_is_still_reached_and_left_on_the_grid():
    distribution = ADRDistribution([ADRParameter("world_size", 20.0, 20.0, 22.5, 1.0)])
    move(distribution, ("world_size", "high"), ABOVE, times=4)
    assert distribution.ranges["world_size"] == (20.0, 22.5)
    move(distribution, ("world_size", "high"), BELOW)
    assert distribution.ranges["world_size"] == (20.0, 22.0)


def test_ranges_always_contain_the_initial_value_under_random_updates():
    distribution = ADRDistribution()
    rng = np.random.default_rng(11)
    for _ in range(300):
        for boundary in distribution.boundaries:
            if rng.random() < 0.7:
                distribution.record(boundary, rng.uniform(0.6, 1.0))
        distribution.update()
        for parameter in PAPER_PARAMETERS:
            low, high = distribution.ranges[parameter.name]
            assert parameter.minimum <= low <= parameter.initial <= high <= parameter.maximum


def test_boundary_sampling_frequencies():
    distribution = ADRDistribution()
    expand_everything(distribution, 3)
    ranges = distribution.ranges
    rng = np.random.default_rng(2024)
    n = 20_000
    chosen = {p.name: 0 for p in PAPER_PARAMETERS}
    sides = {p.name: {"low": 0, "high": 0} for p in PAPER_PARAMETERS}
    boundary_sampled = 0
    for _ in range(n):
        values, boundary = distribution.sample(rng)
        for name, value in values.items():
            assert ranges[name][0] <= value <= ranges[name][1]
        if boundary is None:
            continue
        boundary_sampled += 1
        name, side = boundary
        chosen[name] += 1
        sides[name][side] += 1
        # The fixed component is the boundary value exactly, not a draw near it.
        assert values[name] == distribution.boundary_value(boundary)
        assert values[name] == ranges[name][0 if side == "low" else 1]

    # Binomial counts: within 5 standard deviations.
    assert abs(boundary_sampled - n / 2) < 5 * math.sqrt(n / 4)
    share = 1 / len(PAPER_PARAMETERS)
    for parameter in PAPER_PARAMETERS:
        count = chosen[parameter.name]
        assert abs(count - boundary_sampled * share) < 5 * math.sqrt(
            boundary_sampled * share * (1 - share))
        if parameter.one_sided:
            assert sides[parameter.name] == {"low": 0, "high": count}
        else:
            assert abs(sides[parameter.name]["low"] - count / 2) < 5 * math.sqrt(count / 4)


def test_unfixed_values_are_spread_over_their_ranges():
    distribution = ADRDistribution(boundary_probability=0.0)
    expand_everything(distribution, 200)
    rng = np.random.default_rng(3)
    samples = [distribution.sample(rng) for _ in range(4000)]
    assert all(boundary is None for _, boundary in samples)
    for parameter in PAPER_PARAMETERS:
        column = np.array([values[parameter.name] for values, _ in samples])
        middle = (parameter.minimum + parameter.maximum) / 2
        spread = parameter.maximum - parameter.minimum
        # Uniform: mean at the middle (std of the mean ~ spread * 0.0046), quartiles 1/4 out.
        assert abs(column.mean() - middle) < 0.03 * spread
        assert abs(np.quantile(column, 0.25) - (parameter.minimum + spread / 4)) < 0.04 * spread


def test_boundary_probability_one_always_fixes_a_boundary():
    distribution = ADRDistribution(boundary_probability=1.0)
    rng = np.random.default_rng(0)
    assert all(distribution.sample(rng)[1] is not None for _ in range(200))


def test_sampling_is_deterministic_for_a_seed():
    distribution = ADRDistribution()
    expand_everything(distribution, 4)
    first = [distribution.sample(np.random.default_rng(7)) for _ in range(3)]
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    run_a = [distribution.sample(rng_a) for _ in range(50)]
    run_b = [distribution.sample(rng_b) for _ in range(50)]
    assert run_a == run_b
    assert first[0] == first[1] == run_a[0]
    other = [distribution.sample(np.random.default_rng(8)) for _ in range(50)]
    assert other != run_a


def test_state_dict_round_trips_through_json():
    distribution = ADRDistribution(thresholds=(0.7, 0.9), boundary_probability=0.3)
    move(distribution, ("world_size", "high"), 0.95, times=4)
    move(distribution, ("bot_speed", "low"), 0.95, times=3)
    move(distribution, ("bot_speed", "low"), 0.1)
    move(distribution, ("dropout_probability", "high"), 0.95, times=2)
    distribution.record(("terrain_frequency", "high"), 0.81)  # left pending in the queue
    distribution.record(("bot_speed", "high"), 0.5)

    state = json.loads(json.dumps(distribution.state_dict()))
    restored = ADRDistribution.from_state_dict(state)
    assert restored.state_dict() == distribution.state_dict()
    assert restored.ranges == distribution.ranges
    assert restored.queues[("terrain_frequency", "high")] == [0.81]
    assert restored.contractions[("bot_speed", "low")] == 1
    assert restored.expansions[("world_size", "high")] == 4
    assert restored.num_updates == distribution.num_updates
    assert restored.thresholds == (0.7, 0.9) and restored.boundary_probability == 0.3
    assert restored.parameters == distribution.parameters
    # The two go on identically.
    assert restored.update() == distribution.update()
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    assert [restored.sample(rng_a) for _ in range(20)] == [
        distribution.sample(rng_b) for _ in range(20)]


def test_from_state_dict_rejects_inconsistent_state():
    distribution = ADRDistribution()
    move(distribution, ("world_size", "high"), ABOVE)
    state = json.loads(json.dumps(distribution.state_dict()))
    state["ranges"]["world_size"] = [20.0, 25.0]
    with pytest.raises(ValueError, match="world_size"):
        ADRDistribution.from_state_dict(state)
    state = json.loads(json.dumps(distribution.state_dict()))
    state["steps_out"]["world_size"]["high"] = 13
    with pytest.raises(ValueError, match=r"world_size.*13"):
        ADRDistribution.from_state_dict(state)


@pytest.mark.parametrize("arguments, message", [
    (("world_size", 20.0, 19.0, 32.0, 1.0), r"'world_size'.*initial=19\.0.*\[20\.0, 32\.0\]"),
    (("world_size", 20.0, 33.0, 32.0, 1.0), r"'world_size'.*initial=33\.0"),
    (("bot_speed", 7.0, 11.0, 14.0, 0.0), r"'bot_speed'.*step=0\.0.*> 0"),
    (("bot_speed", 7.0, 11.0, 14.0, -0.1), r"'bot_speed'.*step=-0\.1"),
    (("world_size", 10.0, 20.0, 32.0, 1.0), r"'world_size'.*minimum=10\.0.*\[16\.0, 37\.0\]"),
    (("terrain_amplitude", 0.0, 0.0, 10.0, 0.1), r"'terrain_amplitude'.*maximum=10\.0"),
    (("tree_density", 0.0, 0.0, 1.0, 0.1), r"'tree_density'.*allowed names"),
    (("num_goals", 2, 2, 8, 1), r"'num_goals'.*float field"),
    (("world_size", 20.0, 20.0, 20.0, 1.0), r"'world_size'.*minimum=20\.0.*below"),
    (("world_size", 20.0, float("nan"), 32.0, 1.0), r"'world_size'.*initial=nan.*finite"),
])
def test_bad_parameters_are_named(arguments, message):
    with pytest.raises(ValueError, match=message):
        ADRParameter(*arguments)


def test_bad_parameter_types_and_ends():
    with pytest.raises(TypeError, match=r"'world_size'.*maximum='32'"):
        ADRParameter("world_size", 20.0, 20.0, "32", 1.0)
    with pytest.raises(ValueError, match=r"'world_size'.*harder_end='low'.*\['high'\]"):
        ADRParameter("world_size", 20.0, 20.0, 32.0, 1.0, harder_end="low")


def test_bad_distributions_are_rejected():
    with pytest.raises(ValueError, match=r"th_L=0\.9.*th_H=0\.8"):
        ADRDistribution(thresholds=(0.9, 0.8))
    with pytest.raises(ValueError, match=r"boundary_probability=1\.5"):
        ADRDistribution(boundary_probability=1.5)
    with pytest.raises(ValueError, match=r"\['world_size'\].*more than once"):
        ADRDistribution([PAPER_PARAMETERS[0], PAPER_PARAMETERS[1], PAPER_PARAMETERS[0]])
    with pytest.raises(ValueError, match="at least one"):
        ADRDistribution([])
    with pytest.raises(TypeError, match="Generator"):
        ADRDistribution().sample(np.random)


def test_bad_records_are_rejected_and_leave_the_queues_alone():
    distribution = ADRDistribution()
    with pytest.raises(ValueError, match=r"unknown parameter 'tree_density'"):
        distribution.record(("tree_density", "high"), 0.9)
    with pytest.raises(ValueError, match=r"'bot_speed'.*side 'middle'"):
        distribution.record(("bot_speed", "middle"), 0.9)
    with pytest.raises(ValueError, match=r"'terrain_frequency'.*'low'.*fixed at 0\.01"):
        distribution.record(("terrain_frequency", "low"), 0.9)
    with pytest.raises(ValueError, match=r"'bot_speed'.*'high'.*ct=nan.*finite"):
        distribution.record(("bot_speed", "high"), float("nan"))
    with pytest.raises(ValueError, match=r"ct=inf"):
        distribution.record(("bot_speed", "high"), math.inf)
    with pytest.raises(ValueError, match="pair"):
        distribution.record("bot_speed", 0.9)
    assert all(not queue for queue in distribution.queues.values())
    distribution.record(["bot_speed", "high"], np.float32(0.9))  # a JSON-decoded boundary
    assert distribution.queues[("bot_speed", "high")] == [pytest.approx(0.9)]


def test_domain_randomisation_values_cover_the_whole_table():
    rng = np.random.default_rng(1)
    samples = [uniform_values(PAPER_PARAMETERS, rng) for _ in range(3000)]
    for parameter in PAPER_PARAMETERS:
        column = np.array([values[parameter.name] for values in samples])
        spread = parameter.maximum - parameter.minimum
        assert parameter.minimum <= column.min() < parameter.minimum + 0.01 * spread
        assert parameter.maximum - 0.01 * spread < column.max() <= parameter.maximum
    assert uniform_values(PAPER_PARAMETERS, np.random.default_rng(4)) == uniform_values(
        PAPER_PARAMETERS, np.random.default_rng(4))


def test_endpoint_values_are_the_hardest_ends():
    assert endpoint_values(PAPER_PARAMETERS) == {
        "world_size": 32.0,
        "horizontal_obstacle_density": 0.007,
        "vertical_obstacle_density": 0.05,
        "terrain_amplitude": 5.0,
        "terrain_frequency": 0.1,
        "bot_speed": 7.0,
        "dropout_probability": 40 / 1800,
    }


def test_taskparams_accepts_every_sample():
    rng = np.random.default_rng(9)
    distribution = ADRDistribution()
    samples = [endpoint_values(PAPER_PARAMETERS)]
    for expansions in (0, 7, 200):
        expand_everything(distribution, expansions)
        samples += [distribution.sample(rng)[0] for _ in range(300)]
    samples += [uniform_values(PAPER_PARAMETERS, rng) for _ in range(300)]
    for values in samples:
        kwargs = task_kwargs(values)
        assert all(type(value) is float for value in kwargs.values())
        params = TaskParams(**kwargs)
        assert all(getattr(params, name) == value for name, value in kwargs.items())


def test_task_kwargs_rejects_unknown_or_bad_values():
    assert task_kwargs({"bot_speed": np.float64(9.5)}) == {"bot_speed": 9.5}
    with pytest.raises(ValueError, match=r"'coplayer'.*float field"):
        task_kwargs({"coplayer": 1.0})
    with pytest.raises(ValueError, match=r"'world_size'.*finite"):
        task_kwargs({"world_size": float("inf")})


def test_normalised_ranges():
    distribution = ADRDistribution()
    move(distribution, ("world_size", "high"), ABOVE, times=6)
    move(distribution, ("bot_speed", "low"), ABOVE, times=20)
    move(distribution, ("bot_speed", "high"), ABOVE, times=10)
    normalised = distribution.normalised_ranges()
    assert normalised["world_size"] == pytest.approx(0.5)
    assert normalised["bot_speed"] == pytest.approx(3.0 / 7.0)
    assert normalised["terrain_amplitude"] == 0.0
