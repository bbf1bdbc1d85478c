"""eval memory (eval/memory.py): Delta_mem on paired worlds, its controls, the reference
policies beside it, the paired standard error, determinism and the CLI."""

from __future__ import annotations

import json
import math

import pytest

from eval import memory
from eval.__main__ import main
from eval.common import PolicySpec, Settings
from eval.report import reference_spec


SEED_BASE = 900_000_000
# Short episodes: the expert shown for 300 steps (10 s), enough for the bot to show the
# remember reference a full cycle in most worlds; 300 steps scored after the switch.
SHORT = {"episode_length": 600, "switch_step": 300}


@pytest.fixture(scope="module")
def four_goals():
    """remember (and, beside it, follower) in 3 short worlds of the trained setting."""
    config = memory.MemoryConfig(worlds=3, **SHORT)
    return memory.evaluate(reference_spec("remember"), config, SEED_BASE, workers=2)


def test_remember_scores_delta_mem_and_the_follower_about_nothing(four_goals):
    remember = four_goals["measurements"]["follow-and-remember"]["summary"]
    follower = four_goals["measurements"]["follower"]["summary"]
    assert remember["n"] == follower["n"] == 3
    # Shown, it keeps scoring once the expert has gone; never shown it stands still.
    assert remember["delta_mem"]["mean"] > 3.0
    assert remember["delta_mem"]["mean"] > 2 * remember["delta_mem"]["se"]
    assert remember["full_after"] == 0.0
    assert remember["correct_share_after_first"] > 0.9
    # A follower stops with the expert: shown or not, about the same after the switch.
    assert abs(follower["delta_mem"]["mean"]) < 1.0
    assert follower["entries_per_30s"] < 3.0
    assert four_goals["reference_check"]["as_expected"] is True
    # The goals' colours permuted among the positions: remember stores goals (the
    # order), not places, so it keeps most of its score.
    assert remember["relocated_minus_full"]["mean"] > 0.5 * remember["delta_mem"]["mean"]
    # With 4 goals a wrong full cycle pays 0 per lap: copying it loses what was gained.
    assert remember["wrong_minus_half"]["mean"] < -0.5 * remember["delta_mem"]["mean"]
    assert 0.3 < remember["behind_it"]["wrong"]["correct_share_after_first"] < 0.7
    # A reference policy decides every step: states 300..599 after the switch.
    assert follower["behind_it"]["shown"]["decisions"] == 3 * 300
    rows = four_goals["measurements"]["follow-and-remember"]["worlds"]
    assert [r["seed"] for r in rows] == [SEED_BASE + memory.SEED_OFFSET + k for k in range(3)]
    for row in rows:
        assert row["delta_mem"] == row["half_after"] - row["full_after"]


def test_a_wrong_demonstrator_costs_a_rememberer_below_never_shown():
    """Six goals, where an incorrect cycle pays -1.3 a lap on average: remember copies the
    wrong cycle and scores below its never-shown world; the follower does not."""
    config = memory.MemoryConfig(worlds=2, episode_length=650, switch_step=350,
                                 task="six_goals")
    numbers = memory.evaluate(reference_spec("remember"), config, SEED_BASE, workers=2)
    remember = numbers["measurements"]["follow-and-remember"]["summary"]
    assert remember["wrong_minus_full"]["mean"] < -1.0
    assert remember["wrong_after"] < remember["full_after"] == 0.0
    assert remember["behind_it"]["wrong"]["correct_share_after_first"] < 0.6
    follower = numbers["measurements"]["follower"]["summary"]
    assert abs(follower["wrong_minus_full"]["mean"]) < 1.0


def test_paired_standard_error_by_hand():
    shown, never = [3.0, 5.0, 4.0, 8.0], [1.0, 2.0, 1.0, 4.0]  # differences 2, 3, 3, 4
    result = memory.paired_difference(shown, never)
    # mean 3; sample variance ((1 + 0 + 0 + 1) / 3); SE = sqrt(2/3) / sqrt(4)
    assert result == {"mean": 3.0, "se": pytest.approx(math.sqrt(2 / 3) / 2), "n": 4}
    assert memory.paired_difference([2.0], [1.0]) == {"mean": 1.0, "se": None, "n": 1}
    with pytest.raises(ValueError, match="equally long"):
        memory.paired_difference([1.0, 2.0], [1.0])


def test_entry_counts_leave_out_the_first_visit_and_reentries():
    entries = [(301, 2, -1.0), (310, 2, 0.0), (320, 3, 1.0), (330, 0, 1.0), (331, 0, 0.0),
               (340, 2, -1.0)]
    assert memory.entry_counts(entries) == {"visits": 4, "reentries": 2,
                                            "correct_after_first": 2, "wrong_after_first": 1}
    rows = [{"visits": 4, "reentries": 2, "correct_after_first": 2, "wrong_after_first": 1,
             "decisions": 100, "near_barrier_decisions": 25, "metres": 30.0},
            {"visits": 0, "reentries": 0, "correct_after_first": 0, "wrong_after_first": 0,
             "decisions": 100, "near_barrier_decisions": 75, "metres": 0.0}]
    behind = memory.behind_it(rows, after_steps=1800)  # a minute after the switch
    assert behind["entries_per_30s"] == 1.0     # 2 visits per world per minute
    assert behind["correct_share_after_first"] == 2 / 3
    assert behind["near_barrier_share"] == 0.5
    assert behind["metres_per_30s"] == 7.5


def test_an_agent_is_measured_sampled_and_with_its_mean_the_same_seeds_the_same_json(
        make_smoke_checkpoint, tmp_path):
    path = make_smoke_checkpoint(tmp_path / "agent", scale=0.3)
    agent = PolicySpec("checkpoint", path, "smoke")
    config = memory.MemoryConfig(worlds=2, episode_length=60, switch_step=20)
    first = memory.evaluate(agent, config, SEED_BASE, workers=1)
    again = memory.evaluate(agent, config, SEED_BASE, workers=1)
    assert json.dumps(first, sort_keys=True) == json.dumps(again, sort_keys=True)
    assert list(first["measurements"]) == ["smoke, sampled actions", "smoke, mean action",
                                           "follower", "follow-and-remember"]
    assert first["headline"] == "smoke, sampled actions"
    assert first["checkpoint"].startswith("checkpoint_") and first["env_steps"] == 0
    sampled = first["measurements"]["smoke, sampled actions"]["worlds"]
    mean = first["measurements"]["smoke, mean action"]["worlds"]
    # Sampling changes where the agent goes; each world's samples are its own.
    assert [r["shown"]["metres"] for r in sampled] != [r["shown"]["metres"] for r in mean]
    assert sampled[0]["shown"]["metres"] != sampled[1]["shown"]["metres"]


def test_the_cli_writes_memory_json_and_the_report_section(tmp_path):
    out = tmp_path / "out"
    assert main(["memory", "--policy", "follower", "--worlds", "1", "--trial-steps", "60",
                 "--world-size", "20", "--recordings", "0", "--workers", "1",
                 "--baselines", "random", "--no-progress", "--out", str(out)]) == 0
    numbers = json.loads((out / "memory.json").read_text())
    assert numbers["config"]["episode_length"] == 120 and numbers["switch_step"] == 30
    assert dict(numbers["config"]["task_kwargs"])["world_size"] == 20.0
    assert list(numbers["measurements"]) == ["follower", "follow-and-remember"]
    assert len(numbers["measurements"]["follower"]["worlds"]) == 1
    report = json.loads((out / "report.json").read_text())
    assert report["sections"]["memory"]["numbers"]["seeds"] == numbers["seeds"]
    text = (out / "report.md").read_text()
    assert "Delta_mem ± SE" in text and "Reference check" in text
    assert "| follower |" in (out / "memory.md").read_text()
    # A baseline plays the same worlds (the same config) and is compared in one table.
    beside = json.loads((out / "baselines" / "random" / "memory.json").read_text())
    assert beside["seeds"] == numbers["seeds"] and beside["config"] == numbers["config"]
    assert list(beside["measurements"])[0] == "random"
    assert "beside the reference policies" in text and "| random |" in text


@pytest.mark.parametrize("argv, message", [
    (["--worlds", "0"], "--worlds takes an integer in [1, 300000]"),
    (["--worlds", "many"], "'many' is not an integer; --worlds"),
    (["--world-size", "12"], "--world-size takes metres, a number in [16, 37]"),
    (["--task", "seven_goals"], "argument --task: invalid choice: 'seven_goals'"),
    (["--task", "five_goals", "--trial-steps", "0"], "--trial-steps"),
])
def test_bad_cli_input_names_the_flag_the_value_and_what_is_allowed(tmp_path, capsys, argv,
                                                                    message):
    with pytest.raises(SystemExit) as exit_:
        main(["memory", "--policy", "follower", "--out", str(tmp_path), *argv])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_config_errors_name_the_field_and_what_is_allowed():
    with pytest.raises(ValueError, match=r"switch_step=600 must be an integer in \[1, "):
        memory.MemoryConfig(episode_length=600, switch_step=600)
    with pytest.raises(ValueError, match="sets these itself"):
        memory.MemoryConfig(task_kwargs=(("dropout", "no"),))
    with pytest.raises(ValueError, match="one bot co-player"):
        memory.MemoryConfig(task_kwargs=(("coplayer", "none"),))
    with pytest.raises(ValueError, match="mode='sampled' does not fit"):
        memory.play_world(reference_spec("follower"), "sampled", memory.MemoryConfig(),
                          SEED_BASE, "shown")
    settings = Settings(trial_steps=100)
    config = memory.config_for(reference_spec("follower"), settings, worlds=5)
    assert (config.worlds, config.episode_length, config.switch_step) == (5, 200, 50)
    assert dict(config.task_kwargs)["world_size"] == 16.0 and config.task == "four_goals"
    assert config.kwargs("relocated")["relocation_step"] == 50
    assert config.kwargs("wrong")["coplayer_roles"] == ("wrong",)
    assert config.kwargs("never_shown")["dropout"] == "full"


def test_the_worlds_are_held_out_and_apart_from_the_other_sections():
    from eval import ct, fidelity, generalisation, neural, recall, relocation, selectivity
    from eval.__main__ import SEED_ROOM
    others = [ct.SEED_OFFSET, recall.SEED_OFFSET, fidelity.SEED_OFFSET,
              fidelity.CONDITION_SEED_OFFSET, neural.SEED_OFFSET, relocation.SEED_OFFSET,
              selectivity.SEED_OFFSET, selectivity.CT_SEED_OFFSET,
              *generalisation.SEED_OFFSETS.values()]
    # The nearest below (selectivity's CT worlds) leaves 50,000 worlds' room.
    assert memory.SEED_OFFSET - max(others) >= 50_000
    assert memory.SEED_OFFSET + memory.MAX_WORLDS <= SEED_ROOM
    seeds = memory.world_seeds(memory.MemoryConfig(worlds=2), SEED_BASE)
    assert seeds == [900_700_000, 900_700_001]
