"""Tests of agent_mpo.checkpoint: exact round trips, corrupt files, fallback, no pickle."""

from __future__ import annotations

import os
import pathlib
import pickle
import re

import jax
import numpy as np
import pytest
from safetensors.numpy import save_file

import agent_mpo
from agent_mpo import checkpoint
from agent_mpo.config import get_config
from agent_mpo.learner import TrainingState, init_state
from agent_mpo.networks import Networks

jax.config.update("jax_platform_name", "cpu")

SMOKE = get_config("smoke")


@pytest.fixture(scope="module")
def networks():
    return Networks(SMOKE, 5)


@pytest.fixture(scope="module")
def template(networks):
    # Only shapes and the tree structure matter to load(); no need to run the init.
    return jax.eval_shape(lambda k: init_state(networks, k), jax.random.PRNGKey(1))


def random_state(template, seed, steps):
    """A TrainingState shaped like `template` whose every leaf holds distinct values."""
    rng = np.random.default_rng(seed)

    def fill(leaf):
        if np.issubdtype(leaf.dtype, np.floating):
            return rng.normal(size=leaf.shape).astype(leaf.dtype)
        return rng.integers(0, 2**31 - 1, size=leaf.shape).astype(leaf.dtype)

    state = jax.tree.map(fill, template)
    return state._replace(steps=np.asarray(steps, np.int32))


def assert_states_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def test_round_trip_is_exact_for_every_leaf(tmp_path, template):
    state = random_state(template, seed=0, steps=42)
    counters = {"env_steps": 12345, "episodes": 7}
    path = checkpoint.save(str(tmp_path), state, SMOKE, counters)
    assert os.path.basename(path) == "checkpoint_0000000042.safetensors"
    assert not list(tmp_path.glob("*.tmp"))
    loaded, config, loaded_counters = checkpoint.load(path, template)
    assert isinstance(loaded, TrainingState)
    assert_states_equal(loaded, state)
    assert config == SMOKE and loaded_counters == counters
    assert checkpoint.read_metadata(path)["config"] == SMOKE
    # The real initial state (jax arrays, optax states, MPODuals) round-trips too.
    real = jax.jit(init_state, static_argnums=0)(Networks(SMOKE, 5), jax.random.PRNGKey(5))
    path = checkpoint.save(str(tmp_path / "real"), real, SMOKE.replace(ablation="MED--"), {})
    loaded, config, _ = checkpoint.load(path, template)
    assert_states_equal(loaded, jax.device_get(real))
    assert config.ablation == "MED--"


def test_keeps_the_newest_checkpoints(tmp_path, template):
    for step in (5, 10, 15, 20, 25):
        checkpoint.save(str(tmp_path), random_state(template, step, step), SMOKE, {})
    names = [os.path.basename(p) for p in checkpoint.list_checkpoints(str(tmp_path))]
    assert names == [f"checkpoint_{s:010d}.safetensors" for s in (15, 20, 25)][-checkpoint.KEEP:]
    # Temporary and unrelated files are not checkpoints.
    (tmp_path / "checkpoint_0000000030.safetensors.tmp").write_bytes(b"partial")
    (tmp_path / "notes.safetensors").write_bytes(b"x")
    assert len(checkpoint.list_checkpoints(str(tmp_path))) == min(3, checkpoint.KEEP)


def _three_checkpoints(directory, template):
    states = {s: random_state(template, s, s) for s in (10, 20, 30)}
    paths = {s: checkpoint.save(str(directory), st, SMOKE, {"env_steps": s * 100})
             for s, st in states.items()}
    return states, paths


def _truncate(path):
    data = pathlib.Path(path).read_bytes()
    pathlib.Path(path).write_bytes(data[: len(data) // 2])


def _flip_data_bytes(path):
    """Changes bytes inside the array data (the header stays valid)."""
    data = bytearray(pathlib.Path(path).read_bytes())
    for i in range(len(data) - 200, len(data) - 100):
        data[i] ^= 0x5A
    pathlib.Path(path).write_bytes(bytes(data))


def _garble_header(path):
    data = bytearray(pathlib.Path(path).read_bytes())
    data[8:40] = b"\x00\xff" * 16
    pathlib.Path(path).write_bytes(bytes(data))


def _random_bytes(path):
    pathlib.Path(path).write_bytes(np.random.default_rng(0).bytes(5000))


def _empty(path):
    pathlib.Path(path).write_bytes(b"")


def _bad_metadata(path):
    """A valid safetensors file with our format tag but unreadable configuration JSON."""
    arrays = {"x": np.zeros(3, np.float32)}
    save_file(arrays, path, metadata={"format": "goalcycle-agent-mpo/1",
                                      "config": "{not json", "counters": "{}"})


@pytest.mark.parametrize("damage", [_truncate, _flip_data_bytes, _garble_header,
                                    _random_bytes, _empty, _bad_metadata])
def test_damaged_newest_checkpoint_errors_and_load_latest_falls_back(tmp_path, template,
                                                                      damage):
    states, paths = _three_checkpoints(tmp_path, template)
    damage(paths[30])
    with pytest.raises(checkpoint.CheckpointError) as info:
        checkpoint.load(paths[30], template)
    assert paths[30] in str(info.value)
    found = checkpoint.load_latest(str(tmp_path), template)
    assert found is not None
    path, state, config, counters = found
    assert path == paths[20] and counters == {"env_steps": 2000} and config == SMOKE
    assert_states_equal(state, states[20])
    assert checkpoint.latest_config(str(tmp_path)) == SMOKE


def test_foreign_files_give_a_clear_error(tmp_path, template, networks):
    foreign = str(tmp_path / "checkpoint_0000000001.safetensors")
    _random_bytes(foreign)
    with pytest.raises(checkpoint.CheckpointError, match="checkpoint_0000000001"):
        checkpoint.load(foreign, template)
    with pytest.raises(checkpoint.CheckpointError, match="checkpoint_0000000001"):
        checkpoint.read_metadata(foreign)
    # A real safetensors file that is not ours.
    other = str(tmp_path / "model.safetensors")
    save_file({"weight": np.ones((2, 2), np.float32)}, other)
    with pytest.raises(checkpoint.CheckpointError, match="not a goalcycle agent checkpoint"):
        checkpoint.load(other, template)
    # Our format, another configuration: the shapes do not match.
    big = get_config("smoke", core_size=24)
    big_state = jax.eval_shape(lambda k: init_state(Networks(big, 5), k), jax.random.PRNGKey(0))
    path = checkpoint.save(str(tmp_path / "big"), random_state(big_state, 0, 3), big, {})
    with pytest.raises(checkpoint.CheckpointError, match="different configuration"):
        checkpoint.load(path, template)
    # Nothing readable at all.
    assert checkpoint.load_latest(str(tmp_path), template) is None
    assert checkpoint.load_latest(str(tmp_path / "missing"), template) is None


def test_no_pickle_is_used(tmp_path, template, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("pickle used")

    for name in ("load", "loads", "dump", "dumps", "Unpickler", "Pickler"):
        monkeypatch.setattr(pickle, name, refuse)
    monkeypatch.setattr(np, "load", refuse)
    monkeypatch.setattr(np, "save", refuse)
    state = random_state(template, 1, 8)
    path = checkpoint.save(str(tmp_path), state, SMOKE, {"env_steps": 1})
    assert_states_equal(checkpoint.load(path, template)[0], state)
    assert pathlib.Path(path).read_bytes()[:1] != b"\x80"  # not a pickle stream
    # ... and nothing in the agent's sources reaches for it.
    package = pathlib.Path(agent_mpo.__file__).parent
    forbidden = re.compile(r"\b(import|from)\s+(c?pickle|cloudpickle|dill|joblib|shelve)\b"
                           r"|allow_pickle\s*=\s*True|torch\.load|pd\.read_pickle")
    sources = list(package.glob("*.py"))
    assert len(sources) >= 8
    for source in sources:
        match = forbidden.search(source.read_text())
        assert match is None, (source.name, match and match.group(0))


def test_load_params_from_a_logdir_skips_a_corrupt_newest_checkpoint(tmp_path, template):
    states, paths = _three_checkpoints(tmp_path, template)
    _truncate(paths[30])
    networks, params = agent_mpo.load_params(str(tmp_path))
    assert networks.config == SMOKE
    assert_states_equal(params, states[20].params)
    # A single good file by name.
    _, params = agent_mpo.load_params(paths[10])
    assert_states_equal(params, states[10].params)
    with pytest.raises(checkpoint.CheckpointError):
        agent_mpo.load_params(paths[30])
    with pytest.raises(FileNotFoundError):
        agent_mpo.load_params(str(tmp_path / "empty_dir_does_not_exist"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError):
        agent_mpo.load_params(str(tmp_path / "empty"))


def test_learner_save_and_restore(tmp_path, networks, template):
    from agent_mpo.learner import Learner
    from agent_mpo.replay import SequenceReplay
    replay = SequenceReplay(4, SMOKE.unroll_length, SMOKE.core_size)
    saved_state = random_state(template, seed=3, steps=17)
    learner = Learner(networks, replay, state=saved_state)
    path = learner.save(str(tmp_path), {"env_steps": 123})
    other = Learner(networks, replay, state=init_state(networks, jax.random.PRNGKey(1)))
    counters = other.restore(path)
    assert counters == {"env_steps": 123}
    assert other.steps == 17
    assert_states_equal(jax.device_get(other.state), jax.device_get(saved_state))
    assert_states_equal(other.get_variables(), jax.device_get(saved_state.params))
