"""A resumed run keeps its configuration but for the learner's schedule
(config.RESUME_CHANGEABLE), and records what changed where (config_changes.jsonl)."""

import json

import pytest

from agent_mpo import plots, run
from agent_mpo.config import RESUME_CHANGEABLE, MPOConfig, get_config

SMOKE = get_config("smoke")


def test_a_new_logdir_takes_the_configuration_as_given(tmp_path):
    config = SMOKE.replace(unroll_length=7)
    assert run.prepare_logdir(config, str(tmp_path), ["unroll_length=7"]) == config
    assert MPOConfig.from_json(json.loads((tmp_path / "config.json").read_text())) == config
    assert not (tmp_path / run.CONFIG_CHANGES).exists()


def test_a_resume_takes_a_schedule_change_and_records_it(make_smoke_checkpoint, tmp_path, capsys):
    logdir = str(tmp_path)
    make_smoke_checkpoint(logdir, 0.1, env_steps=1234)
    requested = SMOKE.replace(unroll_length=SMOKE.unroll_length + 3, batch_size=3)
    config = run.prepare_logdir(requested, logdir, [
        f"unroll_length={SMOKE.unroll_length + 3}", "batch_size=3"])
    assert config == requested
    assert (f"resuming with batch_size {SMOKE.batch_size} -> 3, unroll_length "
            f"{SMOKE.unroll_length} -> {SMOKE.unroll_length + 3} from 1,234 environment "
            f"steps on") in capsys.readouterr().out
    [record] = [json.loads(line) for line in (tmp_path / run.CONFIG_CHANGES).read_text()
                .splitlines()]
    assert record == {"env_steps": 1234, "changes": {
        "batch_size": [SMOKE.batch_size, 3],
        "unroll_length": [SMOKE.unroll_length, SMOKE.unroll_length + 3]}}
    assert MPOConfig.from_json(json.loads((tmp_path / "config.json").read_text())) == config
    # Once a checkpoint holds the new schedule, asking for it again changes nothing.
    make_smoke_checkpoint(logdir, 0.1, config=config, env_steps=2000)
    assert run.prepare_logdir(requested, logdir, ["batch_size=3"]) == config
    assert len((tmp_path / run.CONFIG_CHANGES).read_text().splitlines()) == 1
    assert plots.read_config_changes(logdir) == [record]


def test_a_resume_without_set_keeps_the_saved_run_whatever_the_preset(
        make_smoke_checkpoint, tmp_path, capsys):
    logdir = str(tmp_path)
    make_smoke_checkpoint(logdir, 0.1)
    assert run.prepare_logdir(get_config("cpu"), logdir, []) == SMOKE.replace(
        envs_per_actor=get_config("cpu").envs_per_actor)
    assert "resuming it as saved" in capsys.readouterr().out
    assert not (tmp_path / run.CONFIG_CHANGES).exists()


@pytest.mark.parametrize("item, named", [("core_size=8", "core_size=16"),
                                         ("epsilon=0.5", "epsilon="),
                                         ("task.world_size=20", "task_overrides=")])
def test_a_resume_refuses_what_would_change_the_saved_run(
        make_smoke_checkpoint, tmp_path, item, named, capsys):
    logdir = str(tmp_path)
    make_smoke_checkpoint(logdir, 0.1)
    before = (tmp_path / "config.json").exists()
    with pytest.raises(ValueError, match=r"a resumed run keeps its configuration but for "
                                         r"action_penalty_epsilon, batch_size, burn_in") as error:
        run.prepare_logdir(SMOKE, logdir, [item])
    assert named in str(error.value) and "start a new logdir" in str(error.value)
    assert (tmp_path / "config.json").exists() == before   # nothing was written
    assert not (tmp_path / run.CONFIG_CHANGES).exists()
    # The command line says so and trains nothing.
    assert run.main(["--preset", "smoke", "--logdir", logdir, "--set", item]) == 2
    assert "run.py: error: --set" in capsys.readouterr().err


def test_the_changeable_fields_leave_a_checkpoint_loadable():
    # None of them is a network size: a checkpoint's contents do not depend on them, so
    # the same saved state loads under either value (the action penalty's bound while
    # the penalty stays on; its dual exists only then, so turning it on or off is refused).
    import jax

    from agent_mpo.learner import init_state
    from agent_mpo.networks import Networks
    shapes = lambda config: jax.tree_util.tree_map(
        lambda leaf: (leaf.shape, leaf.dtype), jax.eval_shape(
            lambda key: init_state(Networks(config, 5), key), jax.random.PRNGKey(0)))
    penalised = SMOKE.replace(action_penalty_epsilon=1e-3)
    changed = {"unroll_length": 9, "burn_in": 2, "batch_size": 3, "samples_per_insert": 2.0,
               "replay_capacity": 50, "min_replay_size": 4, "rate_limit_buffer": 8.0,
               "param_sync_period": 3, "diagnostics_period": 7,
               "action_penalty_epsilon": 1e-2, "shaping_scale": 0.1, "shaping_fade_start": 10,
               "shaping_fade_end": 20, "solo_practice_share": 0.5, "solo_practice_goals": 3,
               "show_then_leave_share": 0.5, "show_then_leave_step": 300}
    assert set(changed) == RESUME_CHANGEABLE
    assert shapes(penalised.replace(**changed)) == shapes(penalised)
    assert shapes(SMOKE) != shapes(penalised)


def test_a_resume_may_change_the_action_penalty_but_not_turn_it_on_or_off(
        make_smoke_checkpoint, tmp_path):
    on, off = str(tmp_path / "on"), str(tmp_path / "off")
    penalised = SMOKE.replace(action_penalty_epsilon=1e-3)
    make_smoke_checkpoint(on, 0.1, config=penalised, env_steps=500)
    stronger = run.prepare_logdir(SMOKE, on, ["action_penalty_epsilon=0.01"])
    assert stronger == penalised.replace(action_penalty_epsilon=0.01)
    assert plots.read_config_changes(on) == [
        {"env_steps": 500, "changes": {"action_penalty_epsilon": [1e-3, 0.01]}}]
    with pytest.raises(ValueError, match=r"--set action_penalty_epsilon=0.0: .* saved with "
                                         r"action_penalty_epsilon=0.001; .* not turn the "
                                         r"penalty on or off"):
        run.prepare_logdir(SMOKE, on, ["action_penalty_epsilon=0"])
    make_smoke_checkpoint(off, 0.1)
    with pytest.raises(ValueError, match=r"action_penalty_epsilon=0.01: .* saved with "
                                         r"action_penalty_epsilon=0.0;"):
        run.prepare_logdir(SMOKE, off, ["action_penalty_epsilon=0.01"])
    assert not (tmp_path / "off" / run.CONFIG_CHANGES).exists()


def test_training_png_marks_a_schedule_change(tmp_path):
    rows = [{"env_steps": 100 * i, "score": i / 10, "critic_loss": 1.0, "policy_loss": 1.0,
             "attention_loss": 0.2, "q_spread": 0.01, "td_error": 0.1} for i in range(5)]
    (tmp_path / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / run.CONFIG_CHANGES).write_text(json.dumps(
        {"env_steps": 250, "changes": {"unroll_length": [40, 120]}}) + "\n")
    for draw in (plots.plot_training, plots.plot_diagnostics):
        with open(draw(str(tmp_path)), "rb") as f:
            assert f.read().startswith(b"\x89PNG")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots()
    plots._mark_config_changes(ax, plots.read_config_changes(str(tmp_path)))
    [line] = ax.lines
    assert list(line.get_xdata()) == [250, 250]
    assert line.get_label() == "unroll_length 40->120"
    plt.close(fig)
