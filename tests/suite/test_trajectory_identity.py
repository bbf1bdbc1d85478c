"""Recorded trajectories stay bit-identical: speed work must not change behaviour.

For a few tasks and seeds, a fixed action sequence plays one full episode and the first
steps of the next (through the automatic reset). Every step's observations (each key),
reward, discount, step type, MuJoCo integration state (`mj_getState` with
`mjSTATE_INTEGRATION`: time, qpos, qvel, act, warm start, ctrl, applied forces, ...), the
model fields the task edits at run time (geom sizes, groups, contact bits, drive force
ranges) and the task's snapshot (every player's pose, score, last goal, visibility,
posture) are hashed and compared with tests/suite/data/trajectory_identity.npz, which was
recorded before the environment's speed work. A mismatch names the first step and part
that differ. Rewards, discounts and some full arrays are stored as well, so a failure
shows values, not only hashes.

The reference holds exact bits of floating-point results, so it belongs to the machine
and library versions it was made with (recorded in the file, printed on a mismatch).
Regenerate it only when behaviour is meant to change, with the code whose behaviour is
the new reference:

    python tests/suite/test_trajectory_identity.py --regenerate
"""

from __future__ import annotations

import argparse
import hashlib
import platform
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from goalcycle_suite import suite

REFERENCE = Path(__file__).parent / "data" / "trajectory_identity.npz"
NEXT_EPISODE_STEPS = 30  # steps of the following episode, after the automatic reset

# (name, task, task_kwargs): flat with the bot, complex with the bot, and the training
# setting's dropout (co-players flip between visible and hidden).
CASES = (
    ("five_goals_seed0", "five_goals", {"random": 0}),
    ("five_goals_seed7", "five_goals", {"random": 7}),
    ("complex_five_goals_seed0", "complex_five_goals", {"random": 0}),
    ("four_goals_dropout_seed3", "four_goals",
     {"random": 3, "world_size": 16.0, "dropout": "probabilistic"}),
)
PARTS = ("lidar", "avatar", "avatar_visible", "prev_reward", "state", "model", "snapshot")
# The observation steps whose LIDAR and state are stored whole.
FULL_STEPS = (0, 1, 900, -1)

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def fixed_actions(n: int, seed: int) -> np.ndarray:
    """Held random actions (1-30 steps each), some outside [-1, 1] (the task clips them),
    with jumps and crouches, so that avatars travel, enter goals and change posture."""
    rng = np.random.default_rng(seed)
    actions = np.empty((n, 5))
    t = 0
    while t < n:
        hold = int(rng.integers(1, 31))
        actions[t:t + hold] = rng.uniform(-1.2, 1.2, size=5)
        t += hold
    return actions


def _hash(*arrays) -> np.uint64:
    h = hashlib.blake2b(digest_size=8)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return np.frombuffer(h.digest(), dtype="<u8")[0]


def _model_fields(model) -> tuple[np.ndarray, ...]:
    return (model.geom_size, model.geom_rbound, model.geom_aabb, model.geom_group,
            model.geom_contype, model.geom_conaffinity, model.actuator_forcerange)


def _snapshot_arrays(snapshot) -> tuple[np.ndarray, ...]:
    players = snapshot.players
    return (np.array([snapshot.step]),
            np.stack([p.position for p in players]),
            np.array([p.yaw for p in players]),
            np.array([p.score for p in players]),
            np.array([-1 if p.last_goal is None else p.last_goal for p in players]),
            np.array([(p.visible, p.crouched) for p in players]))


def record(task: str, task_kwargs: dict) -> dict[str, np.ndarray]:
    env = suite.load("goalcycle", task, task_kwargs=dict(task_kwargs))
    length = env.task.params.episode_length
    steps = length + 1 + NEXT_EPISODE_STEPS  # the step after LAST resets
    actions = fixed_actions(steps, seed=int(task_kwargs["random"]) + 1000)
    state = None
    hashes = {part: [] for part in PARTS}
    rewards, discounts, step_types, lidars, states = [], [], [], [], []

    def observe(timestep):
        nonlocal state
        obs = timestep.observation
        # Looked up every step: a reset may replace the physics.
        model, data = env.physics.model.ptr, env.physics.data.ptr
        if state is None:
            state = np.empty(mujoco.mj_stateSize(model, _STATE))
        for key in ("lidar", "avatar", "avatar_visible", "prev_reward"):
            hashes[key].append(_hash(np.asarray(obs[key])))
        mujoco.mj_getState(model, data, state, _STATE)
        hashes["state"].append(_hash(state))
        hashes["model"].append(_hash(*_model_fields(model)))
        hashes["snapshot"].append(_hash(*_snapshot_arrays(env.task.snapshot(env.physics))))
        rewards.append(np.nan if timestep.reward is None else timestep.reward)
        discounts.append(np.nan if timestep.discount is None else timestep.discount)
        step_types.append(int(timestep.step_type))
        lidars.append(np.asarray(obs["lidar"]).copy())
        states.append(state.copy())

    observe(env.reset())
    for action in actions:
        observe(env.step(action))
    env.close()
    out = {f"hash_{part}": np.array(values, dtype="<u8") for part, values in hashes.items()}
    out["reward"] = np.array(rewards)
    out["discount"] = np.array(discounts)
    out["step_type"] = np.array(step_types, dtype=np.int8)
    out["full_lidar"] = np.stack([lidars[i] for i in FULL_STEPS])
    out["full_state"] = np.stack([states[i] for i in FULL_STEPS])
    return out


def _versions() -> str:
    import numba
    return (f"mujoco {mujoco.__version__}, numpy {np.__version__}, numba {numba.__version__}, "
            f"python {platform.python_version()}, {platform.machine()}")


@pytest.fixture(scope="module")
def reference():
    if not REFERENCE.exists():
        pytest.fail(f"{REFERENCE} is missing; see this module's docstring")
    with np.load(REFERENCE) as ref:
        return {key: ref[key] for key in ref.files}


@pytest.mark.parametrize("name,task,task_kwargs", CASES, ids=[c[0] for c in CASES])
def test_trajectory_is_bit_identical_to_the_reference(reference, name, task, task_kwargs):
    got = record(task, task_kwargs)
    recorded_with = str(reference["versions"])
    for key, value in got.items():
        expected = reference[f"{name}/{key}"]
        assert expected.shape == value.shape, (key, expected.shape, value.shape)
        if key.startswith("hash_"):
            differs = np.flatnonzero(expected != value)
            if differs.size:
                pytest.fail(f"{name}: {key[5:]} first differs at observation {differs[0]} "
                            f"({differs.size} of {value.size} differ); reference made with "
                            f"{recorded_with}, now {_versions()}")
        else:
            np.testing.assert_array_equal(value, expected, err_msg=f"{name}: {key}")
    # The reference exercises what it guards: goal entries and, with dropout, flips.
    assert np.any(got["reward"][1:length_of(task_kwargs, task) + 1] != 0.0)
    if "dropout" in task_kwargs:
        assert np.any(np.diff(got["hash_avatar_visible"].astype(np.int64)) != 0)


def length_of(task_kwargs, task) -> int:
    return suite.task_params(task, **{k: v for k, v in task_kwargs.items()
                                      if k != "random"}).episode_length


def regenerate() -> None:
    arrays = {"versions": np.array(_versions())}
    for name, task, task_kwargs in CASES:
        for key, value in record(task, task_kwargs).items():
            arrays[f"{name}/{key}"] = value
        print(f"{name}: focal return {np.nansum(arrays[f'{name}/reward']):+.0f}")
    REFERENCE.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(REFERENCE, **arrays)
    print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regenerate", action="store_true",
                        help="record the reference with the code as it is now")
    if not parser.parse_args().regenerate:
        sys.exit("nothing to do; run it with pytest, or pass --regenerate")
    regenerate()
