"""The world seeds (`task_kwargs["random"]`) each use draws from, defined here only.

    training worlds   TRAINING_SEEDS  [0, 8e8)          agent_mpo.adr draws them
    held-out worlds   HELD_OUT_SEEDS  [9e8, 1e9)        eval/ and agent_mpo.held_out_ct
    probe worlds      PROBE_SEEDS     [1e9, 2**32 - 1]  goalcycle_suite.probes only

The ranges are disjoint, so no held-out or probe world is ever a training world.
Everything that is not a probe must draw below PROBE_SEED_MIN (`check_training_seed`
raises for a probe seed); evaluation's `--seed-base` may move its worlds anywhere below
the probes, the default being HELD_OUT_SEED_MIN.
"""

from __future__ import annotations

TRAINING_SEED_LIMIT = 800_000_000   # training worlds are drawn from [0, this)
HELD_OUT_SEED_MIN = 900_000_000     # the first held-out evaluation world
PROBE_SEED_MIN = 10**9              # the probes' reserved range, up to PROBE_SEED_MAX
PROBE_SEED_MAX = 2**32 - 1          # the largest seed np.random.RandomState takes

TRAINING_SEEDS = range(0, TRAINING_SEED_LIMIT)
HELD_OUT_SEEDS = range(HELD_OUT_SEED_MIN, PROBE_SEED_MIN)
PROBE_SEEDS = range(PROBE_SEED_MIN, PROBE_SEED_MAX + 1)


def is_probe_seed(seed: int) -> bool:
    """True for a `random` seed in the range reserved for the probes."""
    return PROBE_SEED_MIN <= int(seed) <= PROBE_SEED_MAX


def check_training_seed(seed: int) -> int:
    """`seed`, or ValueError when it lies in the probes' reserved range."""
    if is_probe_seed(seed):
        raise ValueError(f"seed {seed} is reserved for the probe tasks "
                         f"([{PROBE_SEED_MIN}, {PROBE_SEED_MAX}]); training and evaluation "
                         f"seeds must be below {PROBE_SEED_MIN}")
    return int(seed)
