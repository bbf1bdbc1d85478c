"""Training curves are drawn from a run's log.jsonl."""

import json

from agent_mpo import plots


def test_plot_training_writes_a_png(tmp_path):
    rows = [{"env_steps": 100 * i, "score": i / 10, "critic_loss": 1 / (i + 1),
             "policy_loss": 8 - i / 10, "attention_loss": 0.2} for i in range(5)]
    (tmp_path / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert [r["env_steps"] for r in plots.read_log(str(tmp_path))] == [0, 100, 200, 300, 400]
    out = plots.plot_training(str(tmp_path))
    with open(out, "rb") as f:
        data = f.read()
    assert data.startswith(b"\x89PNG") and len(data) > 10_000


def test_plot_diagnostics_draws_the_learning_signal_and_refuses_a_log_without_it(tmp_path):
    import pytest
    rows = [{"env_steps": 100 * i, "saturation/forward": 0.01 * i, "saturation/jump": 0.0,
             "q_spread": 0.05, "td_error": 0.1 + i / 100, "coplayer_in_lidar": 0.3,
             "grad_norm/policy": 2.0, "grad_norm/critic": 0.5, "grad_norm/attention": 9.0}
            for i in range(5)]
    (tmp_path / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = plots.plot_diagnostics(str(tmp_path))
    with open(out, "rb") as f:
        assert f.read().startswith(b"\x89PNG")
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "log.jsonl").write_text(json.dumps({"env_steps": 0, "score": 1.0}) + "\n")
    with pytest.raises(ValueError, match="no learning-signal diagnostics"):
        plots.plot_diagnostics(str(bare))


def test_the_next_goal_heads_panel_is_drawn_only_for_a_run_with_the_head():
    plain = [{"env_steps": 0, "q_spread": 0.01, "td_error": 0.1}]
    head = [{**plain[0], "next_goal_accuracy": 0.4, "next_goal_known": 0.7}]
    title = "next-goal head: accuracy, share known"
    assert title not in [p[0] for p in plots.diagnostic_panels(plain)]
    assert [p[0] for p in plots.diagnostic_panels(head)][-1] == title


def test_training_phases_follow_the_training_ct():
    ct = [float("nan"), 0.1, 0.3, 0.6, 0.7, 0.9, 0.95, 0.4, 0.2]
    rows = [{"env_steps": 10 * i, "training_ct": v} for i, v in enumerate(ct)]
    assert plots.training_phases(rows) == [(1, 0, 30), (2, 30, 50), (3, 50, 70), (4, 70, 80)]
    assert plots.training_phases(rows[:3]) == [(1, 0, 20)]   # only startup so far


def _held_out_file(path, env_steps, seeds, cts, own_setting=True):
    per_seed = [{"seed": s, "ct": c} for s, c in zip(seeds, cts)]
    result = {"checkpoint": "checkpoint_x.safetensors", "env_steps": env_steps,
              "own_setting": own_setting,
              "sampled_actions": {"per_seed": per_seed},
              "mean_action": {"per_seed": [{"seed": s, "ct": c + 0.1} for s, c in
                                           zip(seeds, cts)]}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result))


def test_held_out_ct_is_pooled_per_checkpoint_and_drawn_beside_the_training_ct(tmp_path):
    import numpy as np
    import pytest
    rows = [{"env_steps": 100 * i, "score": 1.0, "training_ct": 0.1 * i, "critic_loss": 1.0,
             "policy_loss": 1.0, "attention_loss": 0.2} for i in range(6)]
    (tmp_path / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    # Two files on other worlds of the newest checkpoint pool into one point; a
    # re-measured world counts once; a transfer test and a file without steps do not count.
    _held_out_file(tmp_path / "ct.json", 500, [1, 2], [0.2, 0.4])
    _held_out_file(tmp_path / "held_out" / "more.json", 500, [2, 3], [0.4, 0.9])
    _held_out_file(tmp_path / "ct_early.json", 200, [1], [0.05])
    _held_out_file(tmp_path / "held_out" / "transfer.json", 500, [1], [0.99], own_setting=False)
    (tmp_path / "held_out" / "following.json").write_text(json.dumps({"score": 3.0}))
    entries = plots.read_held_out(str(tmp_path))
    assert [(e["env_steps"], e["worlds"]) for e in entries] == [(200, 1), (500, 3)]
    assert entries[1]["ct"] == pytest.approx(0.5)
    assert entries[1]["ct_se"] == pytest.approx(np.std([0.2, 0.4, 0.9]) / np.sqrt(3))
    assert entries[1]["mean_action_ct"] == pytest.approx(0.6)
    with open(plots.plot_training(str(tmp_path)), "rb") as f:
        assert f.read().startswith(b"\x89PNG")
    # A run without training CT still gets the CT panel for its held-out points.
    for row in rows:
        row.pop("training_ct")
    (tmp_path / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert plots.plot_training(str(tmp_path)).endswith("training.png")


def test_a_warm_started_run_draws_its_source_held_out_ct_before_the_warm_start(tmp_path):
    source, new = tmp_path / "source", tmp_path / "new"
    for folder, steps in ((source, [100, 200, 300]), (new, [300, 400])):
        folder.mkdir()
        (folder / "log.jsonl").write_text("".join(
            json.dumps({"env_steps": s, "score": 1.0}) + "\n" for s in steps))
    _held_out_file(source / "held_out" / "a.json", 200, [1], [0.3])
    _held_out_file(source / "held_out" / "b.json", 300, [1], [0.35])  # at the warm start
    _held_out_file(source / "held_out" / "c.json", 350, [1], [0.0])   # after it: not ours
    _held_out_file(new / "ct.json", 400, [1], [0.6])
    (new / "warm_start.json").write_text(json.dumps(
        {"checkpoint": "../source/checkpoint_0000000003.safetensors", "env_steps": 300,
         "task": "four_goals"}))
    assert [(e["env_steps"], e["ct"]) for e in plots.read_held_out(str(new))] == [
        (200, 0.3), (300, 0.35), (400, 0.6)]
