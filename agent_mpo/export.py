"""Exported agents: an agent's inference parameters and dual variables in one small file.

    python -m agent_mpo.export runs/medal --out results/my_agent        # agent.safetensors

A training checkpoint (agent_mpo.checkpoint) holds the whole learner state: online and
target networks and three optimisers' moments, 22.8 MB for the cpu preset. An export
keeps what acting and a warm start need: the online parameters (every head: the policy
and LSTM act, the critic gives belief_of its value, the attention and next-goal heads
their predictions), the MPO dual variables (the E-step and action-penalty temperatures
and the mean and stddev KL multipliers, so that a run warm-started from it goes on with
its constraints where they were) and the learner's step, 5.7 MB in float32. It is a
safetensors file (arrays only, nothing is unpickled) whose metadata carries the
configuration, the step counters and training time, the source checkpoint's name, the stored dtype and a
SHA-256 digest of the arrays; it is written atomically.

Everything that loads an agent (agent_mpo.load_actor, actor_factory, CheckpointActors,
expert_coplayer, agent_mpo.held_out_ct, python -m eval, the benchmarks) takes an export
file, or a folder holding one (FILE), as it takes a checkpoint or a training logdir; a
folder holding both checkpoints and an export is a training logdir (its newest good
checkpoint is used). `run.py --warm-start EXPORT` starts a run from it: online
parameters, target networks equal to them, the duals and the learner step from the
export, fresh optimiser moments, and the step counters from its metadata, so that step
counts go on.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

import jax
import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from agent_mpo import checkpoint
from agent_mpo.config import MPOConfig

FORMAT = "goalcycle-agent-mpo-export/1"
FILE = "agent.safetensors"
DTYPES = ("float32", "float16")


def is_export(path: str) -> bool:
    """Whether `path` is an export file (by its metadata's format), or a folder holding
    FILE and no training checkpoint."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return (os.path.isfile(os.path.join(path, FILE))
                and not checkpoint.list_checkpoints(path))
    if not os.path.isfile(path):
        return False
    from safetensors import safe_open
    try:
        with safe_open(path, "np") as f:
            return (f.metadata() or {}).get("format") == FORMAT
    except (SafetensorError, OSError, ValueError):
        return False


def export_file(path: str) -> str:
    """The export file at `path`: the file itself, or FILE in the folder."""
    path = os.fspath(path)
    return os.path.join(path, FILE) if os.path.isdir(path) else path


def _tree(state) -> dict[str, Any]:
    return {"params": state.params, "duals": state.duals, "steps": state.steps}


def write(path: str, state, config: MPOConfig, counters: dict[str, Any],
          source: str | None = None, dtype: str = "float32") -> str:
    """Writes the export of training state `state` (its online parameters, duals and
    learner step) to `path` atomically; float parameters are stored as `dtype` (the duals
    and the step keep theirs). Returns `path`."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype={dtype!r} is not allowed; expected one of {DTYPES}")
    arrays = checkpoint._flatten(jax.device_get(_tree(state)))
    if dtype != "float32":
        arrays = {k: (v.astype(dtype) if k.startswith("['params']")
                      and np.issubdtype(v.dtype, np.floating) else v)
                  for k, v in arrays.items()}
    # The step counters (a warm start's counts go on from them) and the training time.
    counters = {**{k: int(counters[k]) for k in ("env_steps", "episodes", "ct_steps")
                   if k in counters},
                **({"wall_seconds": float(counters["wall_seconds"])}
                   if "wall_seconds" in counters else {})}
    metadata = {"format": FORMAT, "config": json.dumps(config.to_json()),
                "counters": json.dumps(counters), "dtype": dtype,
                "source": os.path.basename(source) if source else "",
                "sha256": checkpoint._digest(arrays)}
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = path + ".tmp"
    save_file(arrays, tmp, metadata=metadata)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def read_metadata(path: str) -> dict[str, Any]:
    """{"config", "counters", "dtype", "source", "sha256"} of an export file (or a folder
    holding one); CheckpointError names a file that is not one."""
    path = export_file(path)
    from safetensors import safe_open
    try:
        with safe_open(path, "np") as f:
            metadata = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise checkpoint.CheckpointError(f"{path}: not a readable exported agent ({e})") from e
    if metadata.get("format") != FORMAT:
        raise checkpoint.CheckpointError(f"{path}: not an exported goalcycle agent "
                                         f"(format {metadata.get('format')!r}, expected "
                                         f"{FORMAT!r})")
    try:
        return {"config": MPOConfig.from_json(json.loads(metadata["config"])),
                "counters": json.loads(metadata["counters"]), "dtype": metadata["dtype"],
                "source": metadata.get("source") or None, "sha256": metadata["sha256"]}
    except (KeyError, TypeError, ValueError) as e:
        raise checkpoint.CheckpointError(f"{path}: unreadable export metadata ({e!r})") from e


def _arrays(path: str) -> dict[str, np.ndarray]:
    meta = read_metadata(path)
    path = export_file(path)
    try:
        arrays = load_file(path)
    except (SafetensorError, OSError, ValueError) as e:
        raise checkpoint.CheckpointError(f"{path}: corrupt or truncated export ({e})") from e
    if checkpoint._digest(arrays) != meta["sha256"]:
        raise checkpoint.CheckpointError(f"{path}: corrupt export (the arrays do not match "
                                         "the SHA-256 digest written with them)")
    # Acting and training run in float32 whatever the file stores.
    return {k: (v.astype(np.float32) if v.dtype == np.float16 else v)
            for k, v in arrays.items()}


def load_params(path: str, params_template):
    """The online parameters of an export, shaped like `params_template` (float32)."""
    arrays = _arrays(path)
    params = {k[len("['params']"):]: v for k, v in arrays.items() if k.startswith("['params']")}
    return checkpoint._unflatten(params_template, params, export_file(path))


def load_training_state(path: str, template, fresh):
    """(state shaped like `template`, config, counters) for a warm start from an export:
    its online parameters (a head the export lacks, checkpoint.ADDED_HEADS, from `fresh`),
    target parameters equal to them, its duals and learner step; the optimisers' moments
    and the PRNG key from `fresh` (a freshly initialised state)."""
    meta = read_metadata(path)
    arrays = _arrays(path)
    wanted = {"params": template.params, "duals": template.duals, "steps": template.steps}
    tree = checkpoint._unflatten(wanted, arrays, export_file(path), fresh=_tree(fresh))
    params = jax.tree.map(np.asarray, tree["params"])
    state = fresh._replace(params=params, target_params=jax.tree.map(np.copy, params),
                           duals=tree["duals"], steps=np.asarray(tree["steps"]))
    return state, meta["config"], dict(meta["counters"])


def resolve(path: str) -> tuple[str, dict[str, Any]]:
    """(file, metadata) of the agent at `path`: a training logdir's newest readable
    checkpoint, a folder's export (FILE, no checkpoints there), or the file itself (an
    export or a checkpoint). metadata: {"config", "counters", "export": bool, "source":
    the checkpoint the parameters come from (its name)}. CheckpointError or
    FileNotFoundError name what is not an agent."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no agent at {path!r}: expected an exported agent "
                                f"({FILE} or its folder), a checkpoint file or a training "
                                "logdir")
    if os.path.isdir(path):
        found = checkpoint.list_checkpoints(path)
        if found:
            for file in reversed(found):
                try:
                    meta = checkpoint.read_metadata(file)
                except checkpoint.CheckpointError:
                    continue
                return file, {**meta, "export": False, "source": os.path.basename(file)}
            raise checkpoint.CheckpointError(f"{path}: no readable checkpoint")
        if not os.path.isfile(os.path.join(path, FILE)):
            raise FileNotFoundError(f"{path}: neither a training checkpoint nor an exported "
                                    f"agent ({FILE}) there")
        path = os.path.join(path, FILE)
    if is_export(path):
        meta = read_metadata(path)
        return path, {**meta, "export": True}
    meta = checkpoint.read_metadata(path)
    return path, {**meta, "export": False, "source": os.path.basename(path)}


def export(source: str, out: str, dtype: str = "float32") -> str:
    """Exports the training checkpoint `source` (a checkpoint file, or a logdir's newest
    good one) to `out` (a file, or FILE in the folder `out`); returns the file written."""
    from agent_mpo import builder
    source = os.fspath(source)
    if os.path.isdir(source):
        found = None
        for path in reversed(checkpoint.list_checkpoints(source)):
            try:
                checkpoint.read_metadata(path)
                found = path
                break
            except checkpoint.CheckpointError:
                continue
        if found is None:
            raise checkpoint.CheckpointError(f"{source}: no readable training checkpoint")
        source = found
    config = checkpoint.read_metadata(source)["config"]
    template = builder.state_template(builder.make_networks(config))
    state, config, counters = checkpoint.load(source, template)
    out = os.fspath(out)
    if os.path.isdir(out) or not out.endswith(".safetensors"):
        out = os.path.join(out, FILE)
    return write(out, state, config, counters, source=source, dtype=dtype)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Exports an agent's inference parameters "
                                                 "and duals from a training checkpoint")
    parser.add_argument("source", help="a checkpoint file or a training logdir (its newest "
                                       "good checkpoint)")
    parser.add_argument("--out", required=True,
                        help=f"a folder (the file is FOLDER/{FILE}) or a .safetensors file")
    parser.add_argument("--dtype", choices=DTYPES, default="float32",
                        help="how the parameters are stored (default float32)")
    args = parser.parse_args(argv)
    if not os.path.exists(args.source):
        parser.error(f"source={args.source!r}: no such file or folder; expected a checkpoint "
                     "file or a training logdir")
    try:
        path = export(args.source, args.out, args.dtype)
    except checkpoint.CheckpointError as error:
        print(f"agent_mpo.export: error: {error}", file=sys.stderr)
        return 2
    print(f"{path} ({os.path.getsize(path) / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
