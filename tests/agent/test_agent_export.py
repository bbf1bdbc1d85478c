"""agent_mpo.export: an agent's online parameters, duals and step counts in a small file,
loaded everywhere a checkpoint is, and a warm start from it (fresh optimiser moments)."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest
from safetensors.numpy import save_file

import agent_mpo
from agent_mpo import checkpoint, export, held_out_ct, run
from agent_mpo.config import WARM_START, get_config
from agent_mpo.learner import init_state
from agent_mpo.networks import Networks
from goalcycle_suite import suite

SMOKE = get_config("smoke")


def template(config=SMOKE):
    networks = Networks(config, 5)
    return jax.eval_shape(lambda key: init_state(networks, key), jax.random.PRNGKey(0))


def fresh_state(config=SMOKE, seed=3):
    networks = Networks(config, 5)
    return jax.device_get(jax.jit(init_state, static_argnums=0)(networks,
                                                                jax.random.PRNGKey(seed)))


def assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def source(make_smoke_checkpoint, tmp_path_factory):
    """A smoke checkpoint (random weights) and its export."""
    root = tmp_path_factory.mktemp("export")
    logdir = make_smoke_checkpoint(root / "run", 0.1, seed=4, env_steps=4321)
    [file] = checkpoint.list_checkpoints(logdir)
    _, state, _, counters = checkpoint.load_latest(logdir, template())
    exported = export.export(logdir, str(root / "agent"))
    return logdir, file, state, counters, exported


def _actions(actor, seed=7, steps=60):
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": seed, "episode_length": steps, "world_size": 16.0})
    timestep = env.reset()
    actor.observe_first(timestep)
    actions = []
    while not timestep.last():
        action = actor.select_action(timestep.observation)
        actions.append(action)
        timestep = env.step(action)
        actor.observe(action, timestep)
    env.close()
    return np.stack(actions)


def test_the_export_holds_the_online_parameters_duals_step_and_counters(source):
    logdir, file, state, counters, exported = source
    assert exported.endswith(os.path.join("agent", export.FILE))
    assert export.is_export(exported) and export.is_export(os.path.dirname(exported))
    assert not export.is_export(file) and not export.is_export(logdir)
    meta = export.read_metadata(exported)
    assert meta["config"] == SMOKE and meta["dtype"] == "float32"
    assert meta["counters"] == {"env_steps": 4321, "episodes": 0}
    assert meta["source"] == os.path.basename(file)
    networks, params = agent_mpo.load_params(os.path.dirname(exported))
    assert networks.config == SMOKE
    assert_trees_equal(params, jax.device_get(state.params))
    # Neither the target networks nor any optimiser moment is in the file.
    from safetensors import safe_open
    with safe_open(exported, "np") as f:
        names = list(f.keys())
    assert names and all(k.startswith(("['params']", "['duals']", "['steps']")) for k in names)
    assert any(k.startswith("['duals'].log_temperature") for k in names)
    assert os.path.getsize(exported) < 0.5 * os.path.getsize(file)


def test_an_export_acts_exactly_as_its_checkpoint_in_both_modes(source):
    logdir, file, _, _, exported = source
    for deterministic in (True, False):
        a = _actions(agent_mpo.load_actor(file, deterministic=deterministic, seed=5))
        b = _actions(agent_mpo.load_actor(exported, deterministic=deterministic, seed=5))
        np.testing.assert_array_equal(a, b)
    make = agent_mpo.actor_factory(os.path.dirname(exported), deterministic=False)
    np.testing.assert_array_equal(_actions(make(None, seed=2)),
                                  _actions(agent_mpo.load_actor(logdir, False, seed=2)))


def test_float16_stores_half_the_bytes_and_loads_as_float32(source, tmp_path):
    logdir, _, state, _, exported = source
    half = export.export(logdir, str(tmp_path / "half.safetensors"), dtype="float16")
    assert export.read_metadata(half)["dtype"] == "float16"
    assert os.path.getsize(half) < 0.6 * os.path.getsize(exported)
    _, params = agent_mpo.load_params(half)
    for got, want in zip(jax.tree.leaves(params), jax.tree.leaves(jax.device_get(state.params))):
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, np.asarray(want).astype(np.float16).astype(np.float32))
    with pytest.raises(ValueError, match=r"dtype='bfloat16' is not allowed; expected one of"):
        export.export(logdir, str(tmp_path / "x"), dtype="bfloat16")


def test_a_corrupt_or_foreign_file_is_refused_by_name(source, tmp_path):
    exported = source[4]
    data = bytearray(open(exported, "rb").read())
    data[-3] ^= 0xFF  # an array byte: the header still parses, the digest does not match
    bad = tmp_path / "bad" / export.FILE
    bad.parent.mkdir()
    bad.write_bytes(bytes(data))
    with pytest.raises(checkpoint.CheckpointError, match=r"bad.*SHA-256"):
        agent_mpo.load_params(str(bad.parent))
    foreign = tmp_path / "foreign" / export.FILE
    foreign.parent.mkdir()
    save_file({"x": np.zeros(3, np.float32)}, str(foreign))
    with pytest.raises(checkpoint.CheckpointError, match="not a goalcycle agent checkpoint"):
        agent_mpo.load_params(str(foreign))
    with pytest.raises(checkpoint.CheckpointError, match="not an exported goalcycle agent"):
        export.read_metadata(str(foreign))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="neither a training checkpoint nor"):
        agent_mpo.load_params(str(tmp_path / "empty"))
    with pytest.raises(SystemExit) as info:
        export.main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])
    assert info.value.code == 2


def test_a_logdir_with_checkpoints_and_an_export_is_a_training_logdir(
        make_smoke_checkpoint, source, tmp_path):
    logdir, file, _, _, exported = source
    mixed = tmp_path / "mixed"
    newer = make_smoke_checkpoint(mixed, 0.2, seed=9, env_steps=99)
    os.link(exported, mixed / export.FILE)
    resolved, meta = export.resolve(newer)
    assert resolved == checkpoint.list_checkpoints(newer)[-1] and meta["export"] is False
    assert meta["counters"]["env_steps"] == 99


def test_a_warm_start_from_an_export_takes_networks_duals_and_counts_with_fresh_moments(
        source, tmp_path, capsys):
    _, _, state, _, exported = source
    fresh = fresh_state()
    restored, counters, orchestrator, used = checkpoint.restore(
        str(tmp_path / "new"), template(), warm_start=os.path.dirname(exported),
        fresh=lambda: fresh)
    assert used == exported and orchestrator is None
    assert counters == {"env_steps": 4321, "episodes": 0, "ct_steps": 0}
    assert_trees_equal(restored.params, jax.device_get(state.params))
    assert_trees_equal(restored.target_params, jax.device_get(state.params))
    assert_trees_equal(restored.duals, jax.device_get(state.duals))
    assert int(restored.steps) == int(state.steps)
    for name in ("actor_opt", "critic_opt", "dual_opt", "key"):
        assert_trees_equal(getattr(restored, name), getattr(fresh, name))
    assert jax.tree.structure(restored) == jax.tree.structure(template())
    record = json.loads((tmp_path / "new" / WARM_START).read_text())
    assert record["checkpoint"] == os.path.abspath(exported) and record["exported"] is True
    assert record["env_steps"] == 4321
    assert "fresh optimiser moments" in capsys.readouterr().out
    with pytest.raises(checkpoint.CheckpointError, match="no optimiser moments"):
        checkpoint.restore(str(tmp_path / "nofresh"), template(), warm_start=exported)
    # A warm start adds the next-goal head from the fresh state (checkpoint.ADDED_HEADS).
    config = SMOKE.replace(next_goal_weight=1.0)
    fresh_ng = fresh_state(config)
    restored, _, _, _ = checkpoint.restore(str(tmp_path / "ng"), template(config),
                                           warm_start=exported, fresh=lambda: fresh_ng)
    assert_trees_equal(restored.params["next_goal"], fresh_ng.params["next_goal"])
    assert_trees_equal(restored.target_params["next_goal"], fresh_ng.params["next_goal"])
    np.testing.assert_array_equal(restored.params["torso"]["encoder"]["conv"]["kernel"],
                                  state.params["torso"]["encoder"]["conv"]["kernel"])
    # Other networks must fit.
    bigger = SMOKE.replace(core_size=2 * SMOKE.core_size)
    with pytest.raises(checkpoint.CheckpointError, match="has shape .* expected"):
        checkpoint.restore(str(tmp_path / "big"), template(bigger), warm_start=exported,
                           fresh=lambda: fresh_state(bigger))


def test_run_py_trains_on_from_an_export_and_its_step_counts_go_on(tmp_path):
    source = str(tmp_path / "source")
    common = ["--preset", "smoke", "--set", "samples_per_insert=1.0", "--log-every", "0.5"]
    shipped = tmp_path / "shipped"  # what a run that moves machines commits
    assert run.main(common + ["--steps", "800", "--logdir", source,
                              "--export-to", str(shipped)]) == 0
    newest, source_state, _, source_counters = checkpoint.load_latest(source, template())
    meta = export.read_metadata(str(shipped))
    assert meta["source"] == os.path.basename(newest)
    assert meta["counters"]["env_steps"] == source_counters["env_steps"] == 800
    assert meta["counters"]["wall_seconds"] == source_counters["wall_seconds"] > 0
    _, params = agent_mpo.load_params(str(shipped))
    assert_trees_equal(params, source_state.params)
    assert export.main([source, "--out", str(tmp_path / "exported")]) == 0
    assert_trees_equal(agent_mpo.load_params(str(tmp_path / "exported"))[1], params)
    with pytest.raises(SystemExit):
        run.parse_args(["--distributed", "ray", "--export-to", str(shipped)])
    logdir = tmp_path / "next"
    assert run.main(common + ["--steps", "1600", "--logdir", str(logdir),
                              "--warm-start", str(tmp_path / "exported")]) == 0
    _, state, _, counters = checkpoint.load_latest(str(logdir), template())
    assert counters["env_steps"] == 1600
    assert counters["wall_seconds"] > source_counters["wall_seconds"]  # hours go on too
    assert int(state.steps) > int(source_state.steps) > 0
    rows = [json.loads(line) for line in (logdir / "log.jsonl").read_text().splitlines()]
    assert rows and all(row["env_steps"] >= 800 for row in rows)


def test_held_out_ct_evaluates_an_export_in_its_run_setting(source):
    _, file, _, _, exported = source
    agent_file, task, kwargs = held_out_ct.evaluation_setting(os.path.dirname(exported))
    assert agent_file == exported and task == SMOKE.task
    assert kwargs["coplayer"] == "bot" and "dropout" not in kwargs
    assert held_out_ct.evaluation_setting(file)[1:] == (task, kwargs)


def test_held_out_ct_of_an_export_equals_its_checkpoints_and_names_its_source(source):
    _, file, _, _, exported = source
    from_export = held_out_ct.held_out_ct(os.path.dirname(exported), seeds=1)
    from_checkpoint = held_out_ct.held_out_ct(file, seeds=1)
    assert from_export["checkpoint"] == from_checkpoint["checkpoint"] == os.path.basename(file)
    assert from_export["agent"] == export.FILE and "agent" not in from_checkpoint
    assert from_export["env_steps"] == from_checkpoint["env_steps"] == 4321
    for mode in ("sampled_actions", "mean_action"):
        assert from_export[mode] == from_checkpoint[mode]
