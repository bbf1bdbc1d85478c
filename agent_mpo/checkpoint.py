"""Checkpoints: safetensors files (arrays only, nothing is unpickled) written atomically.

A checkpoint holds the whole training state (online and target parameters, dual
variables, the three optimisers' states, the learner's step and PRNG key) as named
arrays, plus JSON metadata: the configuration and counters. Files are written to a
temporary name, flushed and renamed, so a crash leaves the previous checkpoint intact;
the newest few are kept. Loading validates every file (its header, its metadata and a
SHA-256 digest of the arrays, which safetensors itself does not check) and falls back to
the previous good one when the newest is corrupt or truncated.
"""

from __future__ import annotations

import glob
import hashlib
import json
import logging
import os
import re
from typing import Any

import jax
import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from agent_mpo.config import WARM_START, MPOConfig

FILE_PATTERN = "checkpoint_{step:010d}.safetensors"
_STEP = re.compile(r"checkpoint_(\d{10})\.safetensors$")
KEEP = 3


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read; the message names it."""


def _flatten(tree) -> dict[str, np.ndarray]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def _digest(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over every array's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(json.dumps([key, a.dtype.str, list(a.shape)]).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# Heads a configuration may add to its source's networks (config.next_goal_weight,
# config.recent_goals_weight): a warm start takes their parameters and optimiser moments
# from a fresh state.
ADDED_HEADS = ("['next_goal']", "['recent_goals']")


def _unflatten(template, arrays: dict[str, np.ndarray], path: str, fresh=None):
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    fresh_arrays = None if fresh is None else _flatten(fresh)
    values = []
    for key_path, leaf in leaves:
        key = jax.tree_util.keystr(key_path)
        if key not in arrays and fresh_arrays is not None and any(
                head in key for head in ADDED_HEADS):
            values.append(fresh_arrays[key])
            continue
        if key not in arrays:
            raise CheckpointError(f"{path}: missing array {key} (a different configuration?)")
        value = arrays[key]
        if value.shape != np.shape(leaf):
            raise CheckpointError(f"{path}: array {key} has shape {value.shape}, "
                                  f"expected {np.shape(leaf)} (a different configuration?)")
        values.append(value)
    return jax.tree_util.tree_unflatten(treedef, values)


def save(directory: str, state, config: MPOConfig, counters: dict[str, Any]) -> str:
    """Writes the checkpoint for `state.steps` atomically; returns its path."""
    os.makedirs(directory, exist_ok=True)
    step = int(state.steps)
    path = os.path.join(directory, FILE_PATTERN.format(step=step))
    tmp = path + ".tmp"
    arrays = _flatten(jax.device_get(state))
    metadata = {"config": json.dumps(config.to_json()), "counters": json.dumps(counters),
                "format": "goalcycle-agent-mpo/1", "sha256": _digest(arrays)}
    save_file(arrays, tmp, metadata=metadata)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    for old in list_checkpoints(directory)[:-KEEP]:
        os.remove(old)
    return path


def list_checkpoints(directory: str) -> list[str]:
    """Checkpoint files in `directory`, oldest first."""
    paths = [p for p in glob.glob(os.path.join(directory, "checkpoint_*.safetensors"))
             if _STEP.search(p)]
    return sorted(paths, key=lambda p: int(_STEP.search(p).group(1)))


def read_metadata(path: str) -> dict[str, Any]:
    from safetensors import safe_open
    try:
        with safe_open(path, "np") as f:
            metadata = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: not a readable checkpoint ({e})") from e
    if metadata.get("format") != "goalcycle-agent-mpo/1":
        raise CheckpointError(f"{path}: not a goalcycle agent checkpoint")
    try:
        return {"config": MPOConfig.from_json(json.loads(metadata["config"])),
                "counters": json.loads(metadata["counters"]),
                "sha256": metadata.get("sha256")}  # None in files from before the digest
    except (KeyError, TypeError, ValueError) as e:  # json.JSONDecodeError is a ValueError
        raise CheckpointError(f"{path}: unreadable checkpoint metadata ({e!r})") from e


def load(path: str, template, fresh=None):
    """(state shaped like `template`, config, counters) from one checkpoint file.

    `fresh`: a whole state shaped like `template` whose arrays stand in for those of
    heads the file's networks lack (ADDED_HEADS: a warm start that adds one)."""
    meta = read_metadata(path)
    try:
        arrays = load_file(path)
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({e})") from e
    if meta["sha256"] is not None and _digest(arrays) != meta["sha256"]:
        raise CheckpointError(f"{path}: corrupt checkpoint (the arrays do not match the "
                              "SHA-256 digest written with them)")
    return _unflatten(template, arrays, path, fresh), meta["config"], meta["counters"]


def load_latest(directory: str, template, fresh=None):
    """The newest readable checkpoint in `directory`, falling back past bad ones; None if none."""
    for path in reversed(list_checkpoints(directory)):
        try:
            return (path,) + load(path, template, fresh)
        except CheckpointError as e:
            logging.warning("skipping checkpoint: %s", e)
    return None


def latest_metadata(directory: str) -> dict[str, Any] | None:
    """read_metadata of the newest readable checkpoint in `directory`; None if none."""
    for path in reversed(list_checkpoints(directory)):
        try:
            return read_metadata(path)
        except CheckpointError as e:
            logging.warning("skipping checkpoint: %s", e)
    return None


def restore(logdir: str, template, warm_start: str | None = None, fresh=None):
    """Where a run starts: (state or None, counters, orchestrator state or None, source).

    A logdir holding a good checkpoint resumes from it (warm_start is then ignored). Else,
    with `warm_start` (a checkpoint file or a run's logdir), the run starts from that
    checkpoint's learner state and counters; with an exported agent (agent_mpo.export: its
    file or folder) from its online parameters (the target networks equal to them), its
    duals, learner step and counters, with `fresh()`'s optimiser moments and PRNG key, so its steps count the experience behind
    them, with a fresh orchestrator; the template's shapes must match (CheckpointError
    names the array otherwise) and logdir/WARM_START records the source. Else (None,
    zero counters, None, None): a fresh start. `source` is the checkpoint file used.
    `fresh()` (optional) gives a freshly initialised state: a warm start whose networks
    add a head (ADDED_HEADS) takes that head's arrays from it."""
    counters = {"env_steps": 0, "episodes": 0, "ct_steps": 0}
    restored = load_latest(logdir, template)
    if restored is not None:
        path, state, _, saved = restored
        orchestrator_state = saved.pop("orchestrator", None)
        counters.update(saved)
        print(f"resuming from {path} at {counters['env_steps']:,} environment steps")
        if warm_start is not None:
            print(f"note: {logdir} already holds a run; --warm-start {warm_start} is ignored")
        return state, counters, orchestrator_state, path
    if warm_start is None:
        return None, counters, None, None
    from agent_mpo import export
    if export.is_export(warm_start):
        if fresh is None:
            raise CheckpointError(f"--warm-start {warm_start}: an exported agent has no "
                                  "optimiser moments; restore(fresh=...) must give a fresh "
                                  "state to take them from")
        path = export.export_file(warm_start)
        state, config, saved = export.load_training_state(path, template, fresh())
        return _warm_started(logdir, path, state, config, saved, counters, exported=True)
    initial = None if fresh is None else fresh()
    if os.path.isdir(warm_start):
        loaded = load_latest(warm_start, template, initial)
        if loaded is None:
            found = list_checkpoints(warm_start)
            if found:
                load(found[-1], template, initial)  # raises, naming why the newest does not fit
            raise CheckpointError(f"--warm-start {warm_start}: no readable checkpoint there")
        path, state, config, saved = loaded
    elif os.path.isfile(warm_start):
        path = warm_start
        state, config, saved = load(path, template, initial)
    else:
        raise CheckpointError(f"--warm-start {warm_start!r}: no such file or folder; expected "
                              "an agent checkpoint file, a training logdir or an exported "
                              "agent")
    return _warm_started(logdir, path, state, config, saved, counters, exported=False)


def _warm_started(logdir, path, state, config, saved, counters, exported: bool):
    saved.pop("orchestrator", None)
    counters.update(saved)
    os.makedirs(logdir, exist_ok=True)
    record = {"checkpoint": os.path.abspath(path), "env_steps": int(counters["env_steps"]),
              "task": config.task, "task_overrides": [list(kv) for kv in config.task_overrides],
              "ablation": config.ablation,
              # An export: fresh optimiser moments, target networks = its online networks.
              "exported": exported}
    tmp = os.path.join(logdir, WARM_START + ".tmp")
    with open(tmp, "w") as f:
        json.dump(record, f, indent=1)
    os.replace(tmp, os.path.join(logdir, WARM_START))
    print(f"warm start from {'the exported agent ' if exported else ''}{path} "
          f"({config.task}, {config.ablation}) at {counters['env_steps']:,} environment steps"
          + (" (fresh optimiser moments)" if exported else ""))
    return state, counters, None, path


def latest_config(directory: str) -> MPOConfig | None:
    metadata = latest_metadata(directory)
    return None if metadata is None else metadata["config"]
