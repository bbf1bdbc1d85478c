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


def test_training_phases_follow_the_training_ct():
    ct = [float("nan"), 0.1, 0.3, 0.6, 0.7, 0.9, 0.95, 0.4, 0.2]
    rows = [{"env_steps": 10 * i, "training_ct": v} for i, v in enumerate(ct)]
    assert plots.training_phases(rows) == [(1, 0, 30), (2, 30, 50), (3, 50, 70), (4, 70, 80)]
    assert plots.training_phases(rows[:3]) == [(1, 0, 20)]   # only startup so far
