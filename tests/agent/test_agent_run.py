"""End-to-end tests of agent_mpo/run.py and of the evaluation entry points
(agent_mpo.load_actor, agent_mpo.actor_factory with goalcycle_suite.metrics.measure_ct).

Compiling the learner's update dominates a short run; compiled executables are kept in a
per-session JAX compilation cache (a fresh temporary directory) that the Ctrl-C
subprocess shares.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import struct
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import agent_mpo
from agent_mpo import checkpoint, run
from agent_mpo.config import MPOConfig, get_config
from agent_mpo.learner import init_state, make_update
from agent_mpo.networks import Networks

REPO = pathlib.Path(__file__).resolve().parents[2]
SMOKE = get_config("smoke")
# The smoke runs below hold their actor to the learner (the smoke preset lets it run free),
# so that the learner reports within the step budget however busy the machine is.
RATE_LIMITED = ("--set", "samples_per_insert=1.0")
METRIC_KEYS = {"critic_loss", "policy_loss", "attention_loss"}






@pytest.fixture(scope="module", autouse=True)
def warm_update():
    """Compiles the smoke preset's update once (a cache hit if another test did)."""
    networks = Networks(SMOKE, 5)
    state = jax.eval_shape(lambda k: init_state(networks, k), jax.random.PRNGKey(0))
    t, b = SMOKE.unroll_length, SMOKE.batch_size
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, np.float32)
    batch = {"lidar": f32(t, b, 14, 14, 9), "prev_reward": f32(t, b), "avatar": f32(t, b, 3),
             "avatar_visible": f32(t, b), "is_first": jax.ShapeDtypeStruct((t, b), np.bool_),
             "action": f32(t, b, 5), "behaviour_log_prob": f32(t, b), "reward": f32(t, b),
             "discount": f32(t, b)}
    carry = (f32(b, SMOKE.core_size), f32(b, SMOKE.core_size))
    jax.jit(make_update(networks), donate_argnums=0).lower(state, batch, carry).compile()


def read_rows(logdir):
    with open(os.path.join(logdir, "log.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def event_tags(logdir):
    """Scalar tags in the TensorBoard event files (TFRecord framing, Event protos)."""
    from tensorboardX.proto import event_pb2
    tags = set()
    files = sorted(pathlib.Path(logdir).glob("events.out.tfevents.*"))
    for path in files:
        data = path.read_bytes()
        offset = 0
        while offset + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[offset:offset + 8])
            record = data[offset + 12:offset + 12 + length]
            offset += 12 + length + 4
            event = event_pb2.Event.FromString(record)
            tags |= {v.tag for v in event.summary.value}
    return files, tags


def final_checkpoint(logdir):
    template = jax.eval_shape(lambda k: init_state(Networks(SMOKE, 5), k),
                              jax.random.PRNGKey(0))
    found = checkpoint.load_latest(str(logdir), template)
    assert found is not None
    return found  # path, state, config, counters


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One short training run of the smoke preset; (logdir, its log rows, checkpoint)."""
    logdir = tmp_path_factory.mktemp("medal_smoke")
    start = time.time()
    rc = run.main(["--preset", "smoke", *RATE_LIMITED, "--steps", "3000", "--logdir", str(logdir),
                   "--log-every", "0.5", "--seed", "3"])
    assert rc == 0
    return logdir, read_rows(logdir), final_checkpoint(logdir), time.time() - start


def test_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as info:
        run.main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--preset", "--steps", "--logdir", "--task", "--seed", "--ablation",
                   "--log-every", "--checkpoint-every"):
        assert option in text, option
    for choice in ("smoke", "cpu", "paper", "MEDAL", "M----"):
        assert choice in text
    with pytest.raises(SystemExit) as info:
        run.parse_args(["--ablation", "XYZ"])
    assert info.value.code != 0
    with pytest.raises(SystemExit) as info:
        run.parse_args(["--seed", "-1"])
    assert info.value.code != 0
    assert "--seed=-1 must be >= 0" in capsys.readouterr().err


def test_set_overrides_fields_and_task_parameters_and_names_what_is_wrong(tmp_path, capsys):
    from agent_mpo.config import parse_overrides
    base = get_config("cpu")
    changes = parse_overrides(["epsilon=0.1", "burn_in=10", "attention_sizes=[16, 32]",
                               "task.world_size=12.5", "task.dropout=no"], base)
    config = base.replace(**changes)
    assert (config.epsilon, config.burn_in, config.attention_sizes) == (0.1, 10, (16, 32))
    assert dict(config.task_overrides) == {"world_size": 12.5, "dropout": "no"}
    # An int where a float goes is the same number; nothing else changes type.
    assert parse_overrides(["epsilon=1"], base) == {"epsilon": 1.0}
    for item, message in (("epsilon=abc", "epsilon takes a float"),
                          ("burn_in=1.5", "burn_in takes a int"),
                          ("nonsense=1", "'nonsense' is not a configuration field"),
                          ("ablation=M----", "'ablation' is not a configuration field"),
                          ("epsilon", "expected KEY=VALUE")):
        with pytest.raises(ValueError, match=message):
            parse_overrides([item], base)
    # The command line refuses a bad override before anything is written, and saves a
    # good one in the run's configuration.
    with pytest.raises(SystemExit):
        run.parse_args(["--set", "epsilon=fast", "--logdir", str(tmp_path / "bad")])
    assert "epsilon takes a float" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    # A task parameter is checked by the suite's TaskParams, naming the parameter.
    with pytest.raises(SystemExit):
        run.parse_args(["--set", "task.num_goals=99", "--logdir", str(tmp_path / "bad")])
    assert "num_goals" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        run.parse_args(["--set", "task.no_such_parameter=1", "--logdir", str(tmp_path / "bad")])
    assert "no_such_parameter" in capsys.readouterr().err
    # A show-then-leave step past the episode's end is refused by name too.
    with pytest.raises(SystemExit):
        run.parse_args(["--preset", "smoke", "--set", "show_then_leave_share=0.5", "--set",
                        "show_then_leave_step=5000", "--logdir", str(tmp_path / "bad")])
    assert "dropout_step=5000" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    args = run.parse_args(["--preset", "smoke", "--set", "epsilon=0.3",
                           "--logdir", str(tmp_path / "good")])
    assert run.resolve_config(args).epsilon == 0.3
    saved = json.loads((tmp_path / "good" / "config.json").read_text())
    assert saved["epsilon"] == 0.3


def test_training_run_writes_logs_events_and_a_checkpoint(trained):
    logdir, rows, (path, state, config, counters), _ = trained
    assert rows, "no log rows"
    for row in rows:
        assert {"env_steps", "learner_steps", "episodes", "score", "steps_per_second"} <= set(row)
    steps = [row["env_steps"] for row in rows]
    assert steps == sorted(steps) and 0 < steps[-1] <= 3000
    assert counters["env_steps"] == 3000  # --steps is exact
    assert counters["episodes"] == 30     # the smoke task's episodes are 100 steps long
    # The learner ran: losses were logged and are finite.
    learned = [row for row in rows if METRIC_KEYS <= set(row)]
    assert learned, "the learner never reported: raise --steps"
    for row in learned:
        assert all(np.isfinite(row[k]) for k in METRIC_KEYS)
    assert any(np.isfinite(row["score"]) for row in rows)
    assert int(state.steps) >= learned[-1]["learner_steps"] > 0
    assert config == SMOKE.replace(ablation="MEDAL", samples_per_insert=1.0)
    assert MPOConfig.from_json(json.loads((logdir / "config.json").read_text())) == config
    files, tags = event_tags(logdir)
    assert files and {"score", "critic_loss", "policy_loss", "learner_steps"} <= tags


def test_a_second_run_resumes_counters_and_learner_steps(trained, capsys):
    logdir, rows, (_, state, _, counters), _ = trained
    first_learner_steps = int(state.steps)
    capsys.readouterr()
    rc = run.main(["--preset", "smoke", *RATE_LIMITED, "--steps", "4500", "--logdir", str(logdir),
                   "--log-every", "0.5", "--seed", "3"])
    assert rc == 0
    assert "resuming from" in capsys.readouterr().out
    new_rows = read_rows(logdir)[len(rows):]
    assert new_rows
    assert all(row["env_steps"] >= counters["env_steps"] for row in new_rows)
    assert new_rows[-1]["env_steps"] > counters["env_steps"]
    assert all(row["learner_steps"] >= first_learner_steps for row in new_rows)
    assert all(row["episodes"] >= counters["episodes"] for row in new_rows)
    _, state2, _, counters2 = final_checkpoint(logdir)
    assert counters2["env_steps"] == 4500 and counters2["episodes"] == 45
    assert int(state2.steps) > first_learner_steps
    # Running again to an already reached budget does no more steps.
    rc = run.main(["--preset", "smoke", *RATE_LIMITED, "--steps", "4000", "--logdir", str(logdir),
                   "--log-every", "0.5"])
    assert rc == 0
    assert final_checkpoint(logdir)[3]["env_steps"] == 4500


@pytest.mark.slow  # training in a subprocess
def test_ctrl_c_saves_a_checkpoint_and_exits_cleanly(tmp_path, jax_compilation_cache):
    logdir = tmp_path / "interrupted"
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": jax_compilation_cache,
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5", "MUJOCO_GL": "osmesa"}
    process = subprocess.Popen(
        [sys.executable, "agent_mpo/run.py", "--preset", "smoke", "--steps", "1000000",
         "--logdir", str(logdir), "--log-every", "0.5", "--checkpoint-every", "1000"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Wait until training is under way (the learner has reported), then press Ctrl-C.
        deadline = time.time() + 60
        while time.time() < deadline and process.poll() is None:
            log = logdir / "log.jsonl"
            if log.exists() and any(row.get("learner_steps", 0) > 0 for row in read_rows(logdir)):
                break
            time.sleep(0.25)
        assert process.poll() is None, process.communicate()
        assert not checkpoint.list_checkpoints(str(logdir))  # none before the interrupt
        process.send_signal(signal.SIGINT)
        try:
            out, err = process.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            out, err = process.communicate()
            # run.py prints every thread's stack when its shutdown is stuck (45 s).
            lines = [line for line in err.replace("\r", "\n").splitlines() if "step/s" not in line]
            pytest.fail("no exit within 60 s of Ctrl-C; stdout:\n" + out[-2000:]
                        + "\nstderr:\n" + "\n".join(lines)[-6000:])
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, err[-3000:]
    assert "interrupted" in out and "Traceback" not in err
    _, state, _, counters = final_checkpoint(logdir)
    assert counters["env_steps"] >= read_rows(logdir)[-1]["env_steps"] > 0
    assert int(state.steps) > 0


# ------------------------------------------------------------ 9. evaluation actors
def _episode(actor, seed, length=40, observations=None):
    """Plays one episode; returns its observations and the actions taken."""
    from goalcycle_suite import suite
    env = suite.load("goalcycle", SMOKE.task,
                     task_kwargs={"random": seed, **SMOKE.task_kwargs(), "episode_length": length})
    timestep = env.reset()
    actor.observe_first(timestep)
    seen, actions = [], []
    while not timestep.last():
        observation = timestep.observation if observations is None else observations[len(seen)]
        seen.append(observation)
        action = actor.select_action(observation)
        assert action.shape == (5,) and np.all(np.abs(action) <= 1)
        actions.append(action)
        timestep = env.step(action)
        actor.observe(action, timestep)
    env.close()
    return seen, np.stack(actions)


def test_load_actor_is_deterministic_and_uses_the_trained_parameters(trained):
    logdir, _, (path, state, _, _), _ = trained
    networks, params = agent_mpo.load_params(str(logdir))
    newest = final_checkpoint(logdir)[1]
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(newest.params)):
        np.testing.assert_array_equal(a, b)
    actor = agent_mpo.load_actor(str(logdir))
    observations, actions = _episode(actor, seed=5)
    # The same observations give the same actions, again and from another loaded actor.
    _, again = _episode(actor, seed=5, observations=observations)
    np.testing.assert_array_equal(actions, again)
    other = agent_mpo.load_actor(checkpoint.list_checkpoints(str(logdir))[-1])
    _, replayed = _episode(other, seed=99, observations=observations)
    np.testing.assert_array_equal(actions, replayed)
    # Sampling (deterministic=False) is a different policy from the mean.
    sampling = agent_mpo.load_actor(str(logdir), deterministic=False, seed=1)
    _, sampled = _episode(sampling, seed=5, observations=observations)
    assert not np.allclose(actions, sampled)


def test_actor_factory_works_with_measure_ct(trained):
    from goalcycle_suite.metrics import measure_ct
    logdir = trained[0]
    make_actor = agent_mpo.actor_factory(str(logdir))
    result = measure_ct(make_actor, task="four_goals", seeds=[0],
                        task_kwargs={"episode_length": 100, "world_size": 16.0})
    assert len(result.per_seed) == 1
    assert result.expert > 0 and np.isfinite(result.ct)
    for value in (result.full, result.solo, result.half):
        assert value >= 0
    # Actors from one factory share the loaded parameters but not their state.
    a, b = make_actor(None), make_actor(None)
    observations, actions = _episode(a, seed=2, length=20)
    _, actions_b = _episode(b, seed=2, length=20, observations=observations)
    np.testing.assert_array_equal(actions, actions_b)


def test_held_out_ct_measures_the_run_on_its_own_setting_in_both_modes(trained, tmp_path,
                                                                      capsys):
    from agent_mpo import held_out_ct
    from goalcycle_suite.metrics import measure_ct
    logdir = str(trained[0])
    out = tmp_path / "ct.json"
    assert held_out_ct.main([logdir, "--seeds", "2", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["seeds"] == [900_000_000, 900_000_001]
    checkpoint_file, _, _, counters = final_checkpoint(logdir)
    assert result["checkpoint"] == os.path.basename(checkpoint_file)
    assert result["env_steps"] == counters["env_steps"] > 0
    assert result["own_setting"] is True  # what agent_mpo.plots draws for the run
    assert result["task"] == "four_goals" and result["task_kwargs"]["coplayer"] == "bot"
    assert "dropout" not in result["task_kwargs"]  # measure_ct sets it per episode
    assert result["command"].startswith("python -m agent_mpo.held_out_ct")
    # The run's own setting: the smoke preset's 16 m world and 100-step episodes.
    assert result["task_kwargs"]["world_size"] == 16.0
    assert result["task_kwargs"]["episode_length"] == 100
    direct = measure_ct(agent_mpo.actor_factory(logdir, deterministic=True), "four_goals",
                        seeds=[900_000_000, 900_000_001], task_kwargs=result["task_kwargs"])
    assert result["mean_action"]["ct"] == pytest.approx(direct.ct)
    assert result["mean_action"]["full"] == pytest.approx(direct.full)
    assert result["mean_action"]["half_after"] == pytest.approx(
        np.mean([s.half_after for s in direct.per_seed]))
    retention = result["mean_action"]["retention"]
    assert (retention is None) == (not np.isfinite(direct.retention))
    if retention is not None:
        assert retention == pytest.approx(direct.retention)
    for mode in ("sampled_actions", "mean_action"):
        assert [s["seed"] for s in result[mode]["per_seed"]] == [900_000_000, 900_000_001]
        assert result[mode]["expert"] > 0 and np.isfinite(result[mode]["ct"])
    assert "mean_action: CT" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        held_out_ct.main([logdir, "--seeds", "0"])
    assert "--seeds=0 must be >= 1" in capsys.readouterr().err


def test_held_out_ct_evaluates_on_another_setting_when_asked(trained, tmp_path, capsys):
    from agent_mpo import held_out_ct
    logdir = str(trained[0])
    out = tmp_path / "transfer.json"
    assert held_out_ct.main([logdir, "--seeds", "1", "--task", "five_goals", "--set",
                             "task.world_size=18", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["task"] == "five_goals"
    assert result["task_kwargs"]["world_size"] == 18
    assert result["task_kwargs"]["episode_length"] == 100   # the run's other parameters
    assert "--task five_goals" in result["command"]
    assert result["own_setting"] is False  # a transfer test: not drawn as the run's CT
    assert result["sampled_actions"]["expert"] > 0
    # What cannot change where a checkpoint is evaluated, or does not exist, is refused
    # before any episode, naming it.
    for argv, named in ((["--set", "epsilon=0.5"], "only task parameters"),
                        (["--set", "task.bogus=1"], "bogus"),
                        (["--task", "nine_goals"], "'nine_goals' is not a GoalCycle3D task")):
        with pytest.raises(SystemExit):
            held_out_ct.main([logdir, "--seeds", "1", "--out", str(out)] + argv)
        assert named in capsys.readouterr().err


def test_held_out_ct_in_the_probabilistic_setting_has_its_own_file(trained, capsys):
    from agent_mpo import held_out_ct
    from goalcycle_suite.metrics import measure_ct
    logdir = str(trained[0])
    assert held_out_ct.main([logdir, "--seeds", "1", "--dropout", "probabilistic",
                             "--set", "task.dropout_probability=0.05"]) == 0
    # Its own default file: never ct.json, and never read as the run's training CT.
    result = json.loads(open(os.path.join(logdir, "ct_probabilistic.json")).read())
    assert result["dropout"] == "probabilistic" and result["own_setting"] is False
    assert result["transfer"] is False  # its flip probability is the setting's own parameter
    assert result["task_kwargs"]["dropout_probability"] == 0.05
    assert result["dropout_probability"] == 0.05
    direct = measure_ct(agent_mpo.actor_factory(logdir, deterministic=True), "four_goals",
                        seeds=[900_000_000], task_kwargs=result["task_kwargs"],
                        dropout="probabilistic")
    assert result["mean_action"]["half"] == pytest.approx(direct.half)
    assert result["mean_action"]["retention"] is None  # the expert never leaves for good
    assert "CT (probabilistic)" in capsys.readouterr().out
    with pytest.raises(ValueError, match="dropout='full'"):
        held_out_ct.held_out_ct(logdir, seeds=1, dropout="full")
    # A step after which the flipping expert would be gone for good is refused, naming it,
    # before any episode; a changed task parameter makes it a transfer test.
    with pytest.raises(SystemExit):
        held_out_ct.main([logdir, "--seeds", "1", "--dropout", "probabilistic",
                          "--set", "task.dropout_step=50"])
    assert "task.dropout_step=50 with --dropout probabilistic" in capsys.readouterr().err
    assert held_out_ct.held_out_ct(logdir, seeds=1, task_settings=["task.world_size=18"],
                                   dropout="probabilistic")["transfer"] is True


def test_probabilistic_ct_leaves_out_the_runs_own_leaving_step(trained, tmp_path):
    # A run whose expert left at a fixed step in training: its probabilistic CT flips all
    # episode, as the setting says, instead of hiding the expert for good after that step.
    from agent_mpo import builder, checkpoint, export, held_out_ct
    source = final_checkpoint(str(trained[0]))[0]
    config = checkpoint.read_metadata(source)["config"]
    state, config, counters = checkpoint.load(
        source, builder.state_template(builder.make_networks(config)))
    config = config.replace(task_overrides=config.task_overrides + (("dropout_step", 40),))
    exported = export.write(str(tmp_path / "agent.safetensors"), state, config, counters,
                            source=source)
    _, _, half_kwargs = held_out_ct.evaluation_setting(exported)
    assert half_kwargs["dropout_step"] == 40  # the half setting keeps the run's switch
    _, _, kwargs = held_out_ct.evaluation_setting(exported, dropout="probabilistic")
    assert "dropout_step" not in kwargs


def test_training_ct_is_measured_per_task_set_and_the_orchestrator_is_checkpointed(trained):
    logdir, rows, (_, _, config, counters), _ = trained
    saved = counters["orchestrator"]
    # 30 training episodes at 2 per set: 15 sets finished (each followed by 3 CT episodes).
    assert saved["mode"] is None and saved["reported"] == 15 and saved["issued"] >= 15
    assert counters["ct_steps"] == 15 * 3 * 100
    assert any("task_sets" in row for row in rows)


def test_an_adr_run_logs_ranges_and_resumes_its_adr_state(tmp_path, capsys):
    from agent_mpo.plots import plot_adr_ranges
    logdir = tmp_path / "adr"
    args = ["--preset", "smoke", "--ablation", "MEDAL-ADR", "--steps", "400",
            "--logdir", str(logdir), "--log-every", "0.2"]
    assert run.main(args) == 0
    rows = read_rows(logdir)
    assert any("adr/world_size/high" in row for row in rows)
    template = jax.eval_shape(lambda k: init_state(Networks(SMOKE, 5), k), jax.random.PRNGKey(0))
    _, _, config, counters = checkpoint.load_latest(str(logdir), template)
    assert config.ablation == "MEDAL-ADR" and config.task == "five_goals"
    saved = counters["orchestrator"]
    assert saved["mode"] == "adr" and saved["reported"] == 2
    assert saved["distribution"]["ranges"]["world_size"] == [20.0, 20.0]
    # The resumed run carries the orchestrator on from where it was.
    capsys.readouterr()
    assert run.main(args[:5] + ["800"] + args[6:]) == 0
    assert "resuming from" in capsys.readouterr().out
    counters = checkpoint.load_latest(str(logdir), template)[3]
    assert counters["orchestrator"]["reported"] == 4
    assert counters["orchestrator"]["issued"] >= 4
    assert os.path.exists(plot_adr_ranges(str(logdir)))
