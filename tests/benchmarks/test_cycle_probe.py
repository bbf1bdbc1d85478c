"""benchmarks/cycle_probe.py: the next-goal labels, the probe's fit and error, end to end."""

import importlib.util
import json
import pathlib

import numpy as np
import pytest


spec = importlib.util.spec_from_file_location(
    "cycle_probe", pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "cycle_probe.py")
cycle_probe = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cycle_probe)

SQUARE = np.array([[10.0, 0, 0], [0, 10, 0], [-10, 0, 0], [0, -10, 0]])
ORDERS = ((0, 1, 2, 3), (0, 3, 2, 1))


def row(last_goal, expert_last_goal, yaw=0.0):
    return {"position": np.zeros(3), "yaw": yaw, "last_goal": last_goal,
            "expert_last_goal": expert_last_goal, "goal_positions": SQUARE, "orders": ORDERS}


def test_the_label_is_the_next_goal_in_the_experts_direction_as_the_player_sees_it():
    rows = [row(None, None), row(0, 2),            # the expert's direction is not known yet
            row(0, 1),                              # 2 -> 1: the reverse order (0, 3, 2, 1)
            row(0, 1, yaw=np.pi / 2),               # next after 0 in reverse: 3, at (0, -10)
            row(3, 0), row(None, 3)]
    labels, valid = cycle_probe.next_goal_bearings(rows)
    assert valid.tolist() == [False, False, True, True, True, False]
    np.testing.assert_allclose(labels[2], [0.0, -1.0], atol=1e-12)   # goal 3, to the right
    np.testing.assert_allclose(labels[3], [-1.0, 0.0], atol=1e-12)   # facing +y: behind
    np.testing.assert_allclose(labels[4], [-1.0, 0.0], atol=1e-12)   # after 3 comes 2
    # The forward direction, shown the other way round.
    labels, valid = cycle_probe.next_goal_bearings([row(None, 1), row(0, 2)])
    assert valid.tolist() == [False, True]
    np.testing.assert_allclose(labels[1], [0.0, 1.0], atol=1e-12)   # after 0 comes 1


def test_angular_error_wraps_and_the_ridge_recovers_a_linear_bearing():
    predicted = np.array([[1.0, 0.0], [np.cos(3.0), np.sin(3.0)], [0.0, 5.0]])
    truth = np.array([[1.0, 0.0], [np.cos(-3.0), np.sin(-3.0)], [0.0, 1.0]])
    np.testing.assert_allclose(cycle_probe.angular_error_degrees(predicted, truth),
                               [0.0, np.degrees(2 * np.pi - 6.0), 0.0], atol=1e-9)
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, 500)
    labels = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    features = np.hstack([labels @ rng.standard_normal((2, 6)),
                          rng.standard_normal((500, 4))])   # 4 units of noise
    model = cycle_probe.fit_ridge(features[:400], labels[:400])
    errors = cycle_probe.angular_error_degrees(cycle_probe.predict(model, features[400:]),
                                               labels[400:])
    assert errors.mean() < 2.0
    shuffled = cycle_probe.fit_ridge(features[:400], labels[rng.permutation(400)])
    assert cycle_probe.angular_error_degrees(
        cycle_probe.predict(shuffled, features[400:]), labels[400:]).mean() > 60.0


def test_the_recent_goals_probe_reads_colours_the_state_holds_and_the_lidar_does_not():
    rng = np.random.default_rng(1)

    def episode(present_share=0.5, steps=300):
        recent = rng.integers(0, 8, size=(steps, 3))
        recent[:20, 1:] = -1                  # the older entries are not made yet
        recent[:5, 0] = -1
        state = np.hstack([np.eye(8)[np.maximum(recent, 0)].reshape(steps, 24),
                           rng.standard_normal((steps, 4))])
        return {"state": state, "lidar": rng.standard_normal((steps, 6)), "recent": recent,
                "present": np.arange(steps) < present_share * steps}

    train, test = [episode() for _ in range(3)], [episode(), episode(present_share=1.0)]
    result = cycle_probe.recent_goals_probe(train, test)
    for phase in ("expert_present", "expert_gone"):
        assert min(result["state"][phase]["accuracy"]) > 0.95
        assert max(result["lidar"][phase]["accuracy"]) < 0.3      # chance: 1 in 8
        assert max(result["constant"][phase]["accuracy"]) < 0.3
    assert result["state"]["expert_gone"]["steps"] == [150, 150, 150]
    assert result["state"]["expert_present"]["steps"] == [145 + 295, 130 + 280, 130 + 280]
    # No test step where an entry was never made: no accuracy rather than a made-up one.
    for e in test:
        e["recent"][:, 2] = -1
    assert cycle_probe.recent_goals_probe(train, test)["lidar"]["expert_gone"]["accuracy"][2] is None


def test_the_heads_own_prediction_is_scored_on_the_entries_made():
    recent = np.array([[3, -1, -1], [3, 5, -1], [4, 3, 5], [4, 3, 5]])
    head = np.array([[3, 0, 0], [2, 5, 0], [4, 3, 1], [4, 0, 1]])
    present = np.array([True, True, False, False])
    result = cycle_probe.head_accuracy([{"recent": recent, "head": head, "present": present}])
    assert result["expert_present"] == {"accuracy": [0.5, 1.0, None], "steps": [2, 1, 0]}
    assert result["expert_gone"] == {"accuracy": [1.0, 0.5, 0.0], "steps": [2, 2, 2]}


def test_end_to_end_on_a_checkpoint(make_smoke_checkpoint, tmp_path, capsys):
    from agent_mpo.config import get_config
    smoke = get_config("smoke")
    # Full-length episodes, so that an untrained agent enters goals the probe can label.
    config = smoke.replace(task_overrides=tuple(
        (k, v) for k, v in smoke.task_overrides if k != "episode_length"))
    logdir = make_smoke_checkpoint(tmp_path / "run", 0.1, config=config)
    out = tmp_path / "probe.json"
    assert cycle_probe.main([logdir, "--worlds", "4", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["train_worlds"] == [900_000_000, 900_000_001, 900_000_002]
    assert result["test_worlds"] == [900_000_003]
    assert set(result) >= {"state", "lidar", "constant", "recent_goals", "scores", "command"}
    for phase in ("expert_present", "expert_gone"):
        for name in ("state", "lidar", "constant"):
            entry = result["recent_goals"][name][phase]
            assert len(entry["accuracy"]) == len(entry["steps"]) == 3
            assert all(a is None or 0.0 <= a <= 1.0 for a in entry["accuracy"])
    for name in ("state", "lidar", "constant"):
        steps = [result[name][phase]["steps"] for phase in ("expert_present", "expert_gone")]
        assert steps == [result["state"][p]["steps"] for p in ("expert_present",
                                                                "expert_gone")]
        for phase in ("expert_present", "expert_gone"):
            entry = result[name][phase]
            if entry["steps"]:
                assert 0.0 <= entry["mean_error_degrees"] <= 180.0
            else:
                assert entry["mean_error_degrees"] is None
    assert "head" not in result["recent_goals"]   # no recent-goals head in this agent
    with pytest.raises(SystemExit):
        cycle_probe.main([logdir, "--worlds", "1"])
    assert "--worlds=1 must be >= 2" in capsys.readouterr().err
    # An agent with the head: its own predictions, scored on the probe's test steps.
    logdir = make_smoke_checkpoint(tmp_path / "head", 0.1,
                                   config=config.replace(recent_goals_weight=1.0))
    assert cycle_probe.main([logdir, "--worlds", "3", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    head = result["recent_goals"]["head"]
    for phase in ("expert_present", "expert_gone"):
        assert head[phase]["steps"] == result["recent_goals"]["state"][phase]["steps"]
        assert all(a is None or 0.0 <= a <= 1.0 for a in head[phase]["accuracy"])
    assert "head    : colours of the last 3 entries" in capsys.readouterr().out
