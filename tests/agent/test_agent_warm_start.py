"""run.py --warm-start: a new logdir starts from another run's checkpoint (its learner
state and step counts) under its own configuration and task (checkpoint.restore)."""

import json

import jax
import numpy as np
import pytest

from agent_mpo import checkpoint, plots, run
from agent_mpo.config import CONFIG_CHANGES, WARM_START, MPOConfig, get_config
from agent_mpo.learner import init_state
from agent_mpo.networks import Networks

SMOKE = get_config("smoke")


def template(config=SMOKE):
    networks = Networks(config, 5)
    return jax.eval_shape(lambda key: init_state(networks, key), jax.random.PRNGKey(0))


def leaves(state):
    return [np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(state)]


def test_a_new_logdir_takes_the_source_state_and_counts_its_steps(
        make_smoke_checkpoint, tmp_path, capsys):
    source = make_smoke_checkpoint(tmp_path / "source", 0.1, env_steps=1234)
    [source_file] = checkpoint.list_checkpoints(source)
    _, expected, _, _ = checkpoint.load_latest(source, template())
    state, counters, orchestrator, used = checkpoint.restore(
        str(tmp_path / "new"), template(), warm_start=source)
    assert used == source_file and orchestrator is None   # a fresh orchestrator
    assert counters == {"env_steps": 1234, "episodes": 0, "ct_steps": 0}
    assert all(np.array_equal(a, b) for a, b in zip(leaves(state), leaves(expected)))
    assert "warm start from" in capsys.readouterr().out
    record = json.loads((tmp_path / "new" / WARM_START).read_text())
    assert record["checkpoint"] == source_file and record["env_steps"] == 1234
    assert record["task"] == SMOKE.task
    # The checkpoint file itself serves as well as its logdir.
    state2, _, _, _ = checkpoint.restore(str(tmp_path / "new2"), template(), source_file)
    assert all(np.array_equal(a, b) for a, b in zip(leaves(state2), leaves(expected)))


def test_a_logdir_with_its_own_checkpoint_resumes_and_ignores_the_warm_start(
        make_smoke_checkpoint, tmp_path, capsys):
    source = make_smoke_checkpoint(tmp_path / "source", 0.1, seed=1, env_steps=50)
    own = make_smoke_checkpoint(tmp_path / "own", 0.1, seed=2, env_steps=900)
    _, expected, _, _ = checkpoint.load_latest(own, template())
    state, counters, _, _ = checkpoint.restore(own, template(), warm_start=source)
    assert counters["env_steps"] == 900
    assert all(np.array_equal(a, b) for a, b in zip(leaves(state), leaves(expected)))
    out = capsys.readouterr().out
    assert "resuming from" in out and "is ignored" in out
    assert not (tmp_path / "own" / WARM_START).exists()


def test_no_warm_start_and_no_checkpoint_is_a_fresh_start(tmp_path):
    assert checkpoint.restore(str(tmp_path), template()) == (
        None, {"env_steps": 0, "episodes": 0, "ct_steps": 0}, None, None)


def test_networks_that_do_not_fit_are_refused_by_name(make_smoke_checkpoint, tmp_path, capsys):
    source = make_smoke_checkpoint(tmp_path / "source", 0.1)
    bigger = SMOKE.replace(core_size=SMOKE.core_size * 2)
    with pytest.raises(checkpoint.CheckpointError, match=r"has shape .* expected"):
        checkpoint.restore(str(tmp_path / "new"), template(bigger), warm_start=source)
    assert not (tmp_path / "new" / WARM_START).exists()
    # The command line says so and trains nothing.
    logdir = tmp_path / "cli"
    assert run.main(["--preset", "smoke", "--set", f"core_size={bigger.core_size}",
                     "--logdir", str(logdir), "--warm-start", source]) == 2
    assert "run.py: error:" in capsys.readouterr().err
    assert not checkpoint.list_checkpoints(str(logdir))


def test_a_missing_source_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        run.parse_args(["--warm-start", str(tmp_path / "nowhere")])
    assert info.value.code == 2
    assert "--warm-start" in capsys.readouterr().err
    with pytest.raises(checkpoint.CheckpointError, match="no readable checkpoint"):
        checkpoint.restore(str(tmp_path / "new"), template(), warm_start=str(tmp_path))


def test_a_warm_started_run_trains_its_own_task_from_the_source_steps(tmp_path):
    # A trained source: random optimiser moments (make_smoke_checkpoint) cannot train on.
    source = str(tmp_path / "source")
    common = ["--preset", "smoke", "--set", "samples_per_insert=1.0", "--log-every", "0.5"]
    assert run.main(common + ["--steps", "1000", "--logdir", source]) == 0
    assert SMOKE.task != "five_goals"
    source_learner_steps = int(checkpoint.load_latest(source, template())[1].steps)
    logdir = tmp_path / "five"
    assert run.main(common + ["--task", "five_goals", "--steps", "2500", "--logdir",
                              str(logdir), "--warm-start", source]) == 0
    saved = MPOConfig.from_json(json.loads((logdir / "config.json").read_text()))
    assert saved.task == "five_goals"
    _, state, config, counters = checkpoint.load_latest(str(logdir), template())
    assert config.task == "five_goals"
    assert counters["env_steps"] == 2500     # 1,000 from the source, 1,500 trained here
    assert int(state.steps) > source_learner_steps > 0   # the learner went on from it
    rows = [json.loads(line) for line in (logdir / "log.jsonl").read_text().splitlines()]
    assert rows and all(row["env_steps"] >= 1000 for row in rows)


def test_the_plots_draw_the_source_run_before_the_warm_start(tmp_path):
    def write_log(folder, steps):
        folder.mkdir()
        (folder / "log.jsonl").write_text("".join(json.dumps(
            {"env_steps": n, "score": n / 1000, "critic_loss": 1.0, "policy_loss": 1.0,
             "attention_loss": 0.2, "q_spread": 0.01, "td_error": 0.1}) + "\n" for n in steps))
    write_log(tmp_path / "source", [100, 200, 300, 400])   # 400: after the warm start
    (tmp_path / "source" / CONFIG_CHANGES).write_text("".join(json.dumps(
        {"env_steps": n, "changes": {"unroll_length": [40, 120]}}) + "\n" for n in (150, 350)))
    write_log(tmp_path / "new", [300, 500])
    (tmp_path / "new" / WARM_START).write_text(json.dumps(
        {"checkpoint": "../source/checkpoint_0000000009.safetensors", "env_steps": 250,
         "task": "four_goals"}))
    rows, changes, record = plots.read_history(str(tmp_path / "new"))
    assert [r["env_steps"] for r in rows] == [100, 200, 300, 500]
    assert [c["env_steps"] for c in changes] == [150] and record["env_steps"] == 250
    for draw in (plots.plot_training, plots.plot_diagnostics):
        with open(draw(str(tmp_path / "new")), "rb") as f:
            assert f.read().startswith(b"\x89PNG")
    # A source whose log is not found leaves the run's own rows, still marked.
    (tmp_path / "source" / "log.jsonl").unlink()
    rows, changes, record = plots.read_history(str(tmp_path / "new"))
    assert [r["env_steps"] for r in rows] == [300, 500] and changes == [] and record
