"""What every evaluation section shares: the policy under test, the run settings, results.

Each section is a module `eval/<name>.py` with

    def run(policy: PolicySpec, settings: Settings, out_dir: str) -> SectionResult

that writes its figures (PNG) and recordings (MCAP) under `out_dir` and returns every
number it measured. `eval/report.py` runs the sections and assembles the report. The
sections share the table of their worlds' seed offsets (SEED_OFFSETS) and its check
(eval_seed), the episode-length rule (episode_length) and the file-name tag (file_tag).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from goalcycle_suite import seeds

REFERENCE_POLICIES = ("random", "oracle", "follower", "remember", "path")

# The paper's trial length: the expert is present for the first 900 steps of an episode.
TRIAL_STEPS = 900

# Where each section's held-out worlds start above `Settings.seed_base`: world k of a
# block plays in seed_base + SEED_OFFSETS[block] + k (eval_seed). One table, so no two
# sections share a world by accident; every block lies below seed_base + SEED_ROOM.
SEED_OFFSETS: dict[str, int] = {
    "ct": 0,                        # + 1000 * probe set + k
    "recall": 10_000,
    "generalisation/world": 20_000,
    "generalisation/slices": 21_000,
    "generalisation/game": 30_000,
    "generalisation/expert": 40_000,
    "fidelity": 300_000,            # trial pair k
    "fidelity/conditions": 350_000,  # the four trajectory conditions' world
    "neural": 400_000,              # episode i
    "relocation": 500_000,
    "selectivity": 600_000,         # following pair k
    "selectivity/ct": 650_000,      # CT world k
    "memory": 700_000,              # up to memory.MAX_WORLDS worlds, the last block
}
SEED_ROOM = 1_000_000  # seeds the sections may draw above seed_base (eval's --seed-base)


def eval_seed(seed_base: int, offset: int = 0) -> int:
    """A held-out evaluation world's seed: `seed_base + offset` (a SEED_OFFSETS block
    plus the world's index), checked to be an integer >= 0 below the probes' reserved
    range (goalcycle_suite.seeds.PROBE_SEED_MIN); `eval_seed(seed)` checks a seed made
    before."""
    for name, value in (("seed_base", seed_base), ("offset", offset)):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name}={value!r}: evaluation seeds are integers")
    seed = int(seed_base) + int(offset)
    if seed < 0:
        raise ValueError(f"seed_base={seed_base}: the evaluation seed {seed} is negative; "
                         "evaluation seeds must be >= 0")
    if seed >= seeds.PROBE_SEED_MIN:
        raise ValueError(f"seed_base={seed_base}: the evaluation seed {seed} lies in or above "
                         f"the probes' reserved range [{seeds.PROBE_SEED_MIN}, "
                         f"{seeds.PROBE_SEED_MAX}]; seed_base must leave room below "
                         f"{seeds.PROBE_SEED_MIN}")
    return seeds.check_training_seed(seed)


def episode_length(settings: "Settings", trials: int = 2) -> int:
    """An episode of `trials` trials of `settings.trial_steps` (the paper's: two trials,
    1800 steps, the expert present for the first; shorter where the settings shrink the
    trial)."""
    return int(trials) * int(settings.trial_steps)


def file_tag(text: str) -> str:
    """`text` (a policy's label, a recording's name) as a file name: letters, digits,
    "-", "_" and "." kept, anything else "_"."""
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in text)


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """The policy under evaluation: an agent checkpoint (or logdir), or a reference policy.

    `make_actor(env)` builds an Acme-style actor for one episode (the signature that
    goalcycle_suite.metrics.measure_ct takes). It must be picklable when episodes run in
    worker processes, so it is rebuilt from `kind` and `source` in each process.
    """

    kind: str      # "checkpoint" or "reference"
    source: str    # checkpoint path / logdir, or one of REFERENCE_POLICIES
    label: str     # how the report names it
    # Belief units (e.g. the neural section's social neurons) whose activations an
    # agent's recordings carry on /belief/neurons; checkpoints only.
    belief_neurons: tuple[int, ...] = ()

    def __post_init__(self):
        if self.kind not in ("checkpoint", "reference"):
            raise ValueError(f"PolicySpec.kind={self.kind!r} must be 'checkpoint' or 'reference'")
        if self.kind == "reference" and self.source not in REFERENCE_POLICIES:
            raise ValueError(f"policy={self.source!r} is not one of {REFERENCE_POLICIES}")
        units = tuple(self.belief_neurons)
        if any(isinstance(u, bool) or not isinstance(u, int) or u < 0 for u in units):
            raise ValueError(f"belief_neurons={self.belief_neurons!r}: expected belief unit "
                             "indices, integers >= 0")
        if units and self.kind != "checkpoint":
            raise ValueError(f"belief_neurons={units!r}: only an agent checkpoint has belief "
                             f"units (policy {self.source!r} is a reference policy)")
        object.__setattr__(self, "belief_neurons", units)


@dataclasses.dataclass(frozen=True)
class Settings:
    """How big and how parallel an evaluation is; `quick` is the smoke-size report."""

    quick: bool = False
    workers: int = 1               # episodes run in this many processes
    # Held-out worlds (goalcycle_suite.seeds): above every training world, below the probes.
    seed_base: int = seeds.HELD_OUT_SEED_MIN
    progress: bool = True          # progress bars on stderr
    recordings_per_section: int = 2
    # The paper's trial: 900 steps; its episodes are two trials (1800 steps), the expert
    # present for the first. Every section scales its episodes with it (tests shrink it).
    trial_steps: int = TRIAL_STEPS
    # An agent checkpoint whose agent is the expert of the CT section's extra condition
    # ("agent expert, held-out worlds"), or None.
    expert_checkpoint: str | None = None

    def __post_init__(self):
        if self.workers < 1:
            raise ValueError(f"workers={self.workers!r} must be >= 1")
        if isinstance(self.trial_steps, bool) or not isinstance(self.trial_steps, int) \
                or not 1 <= self.trial_steps <= TRIAL_STEPS:
            raise ValueError(f"trial_steps={self.trial_steps!r} must be an integer in "
                             f"[1, {TRIAL_STEPS}] (the paper's trial is {TRIAL_STEPS} steps)")
        if self.recordings_per_section < 0:
            raise ValueError(f"recordings_per_section={self.recordings_per_section!r} must be >= 0")


@dataclasses.dataclass
class SectionResult:
    """One section of the report: its numbers (JSON-able), figures and recordings.

    Paths in `figures` and `recordings` are relative to the report's output folder;
    `markdown` is the section's body (tables and short prose), without its heading.
    """

    name: str
    title: str
    numbers: dict[str, Any]
    markdown: str
    figures: list[str] = dataclasses.field(default_factory=list)
    recordings: list[str] = dataclasses.field(default_factory=list)
