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
