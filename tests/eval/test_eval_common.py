"""What the evaluation sections share (eval.common): the one table of seed offsets, the
one seed check, the one episode-length rule and the one file-name tag."""

from __future__ import annotations

import numpy as np
import pytest

from eval import common
from eval.common import SEED_OFFSETS, SEED_ROOM, Settings, episode_length, eval_seed, file_tag
from goalcycle_suite.seeds import PROBE_SEED_MIN


def test_the_seed_table_holds_unique_offsets_inside_the_seed_room():
    offsets = list(SEED_OFFSETS.values())
    assert len(set(offsets)) == len(offsets), SEED_OFFSETS
    assert all(isinstance(o, int) and 0 <= o < SEED_ROOM for o in offsets)
    # The blocks the sections played before the table, unchanged (the same worlds).
    assert SEED_OFFSETS == {
        "ct": 0, "recall": 10_000, "generalisation/world": 20_000,
        "generalisation/slices": 21_000, "generalisation/game": 30_000,
        "generalisation/expert": 40_000, "fidelity": 300_000, "fidelity/conditions": 350_000,
        "neural": 400_000, "relocation": 500_000, "selectivity": 600_000,
        "selectivity/ct": 650_000, "memory": 700_000}


def test_every_section_reads_its_offsets_from_the_table():
    from eval import ct, fidelity, generalisation, memory, neural, recall, relocation, selectivity
    assert ct.SEED_OFFSET == SEED_OFFSETS["ct"]
    assert recall.SEED_OFFSET == SEED_OFFSETS["recall"]
    assert generalisation.SEED_OFFSETS == {
        space: SEED_OFFSETS[f"generalisation/{space}"]
        for space in ("world", "slices", "game", "expert")}
    assert fidelity.SEED_OFFSET == SEED_OFFSETS["fidelity"]
    assert fidelity.CONDITION_SEED_OFFSET == SEED_OFFSETS["fidelity/conditions"]
    assert neural.SEED_OFFSET == SEED_OFFSETS["neural"]
    assert relocation.SEED_OFFSET == SEED_OFFSETS["relocation"]
    assert selectivity.SEED_OFFSET == SEED_OFFSETS["selectivity"]
    assert selectivity.CT_SEED_OFFSET == SEED_OFFSETS["selectivity/ct"]
    assert memory.SEED_OFFSET == SEED_OFFSETS["memory"]
    from eval.__main__ import SEED_ROOM as cli_room
    assert cli_room == SEED_ROOM


def test_eval_seed_adds_the_offset_and_checks_the_seed():
    base = Settings().seed_base
    assert eval_seed(base, SEED_OFFSETS["recall"] + 3) == base + 10_003
    assert eval_seed(base + 5) == base + 5
    assert eval_seed(np.int64(7), np.int64(2)) == 9 and type(eval_seed(np.int64(7))) is int
    with pytest.raises(ValueError, match=r"seed_base=-10: the evaluation seed -5 is negative"):
        eval_seed(-10, 5)
    with pytest.raises(ValueError, match=r"seed_base=999999999: .* 1000000000 lies in or above "
                                         r"the probes' reserved range"):
        eval_seed(PROBE_SEED_MIN - 1, 1)
    with pytest.raises(ValueError, match="lies in or above"):
        eval_seed(2**33)
    for bad in (True, 1.5, "3"):
        with pytest.raises(ValueError, match="evaluation seeds are integers"):
            eval_seed(bad)
        with pytest.raises(ValueError, match="offset="):
            eval_seed(0, bad)


def test_one_episode_length_rule():
    assert episode_length(Settings()) == 1800
    assert episode_length(Settings(trial_steps=120)) == 240
    assert episode_length(Settings(trial_steps=120), trials=4) == 480


@pytest.mark.parametrize("text", ["follow-and-remember", "solo oracle", "a/b:c.d", "ü_x", ""])
def test_the_file_tag_keeps_what_a_file_name_may_hold(text):
    assert file_tag(text) == "".join(c if c.isalnum() or c in "-_." else "_" for c in text)
    assert common.file_tag("solo oracle") == "solo_oracle"
