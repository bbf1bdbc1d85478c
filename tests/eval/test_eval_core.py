"""eval/: the CT, recall and generalisation sections, the episode runner, the report and
the CLI.

Everything runs on the reference policies (goalcycle_suite.bots.baselines), whose place
on each scale is known, except one end-to-end report from a smoke-sized agent checkpoint
(made directly with agent_mpo.checkpoint: an untrained MEDAL network) with 40-step
trials, which keeps the agent's episodes short.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import re

import numpy as np
import pytest

from eval import ct, recall, report
from eval import generalisation as gen
from eval.__main__ import main
from eval.common import Settings
from eval.episodes import EpisodeObserver, EpisodeSpec, build_env, play, run_episode
from eval.parallel import run_jobs
from goalcycle_suite import probes, suite
from goalcycle_suite.seeds import PROBE_SEED_MIN

QUICK = Settings(quick=True, progress=False, recordings_per_section=0)


def ref(name):
    return report.reference_spec(name)


# ---- recall ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recall_numbers():
    config = recall.RecallConfig(trials=3, bot_seeds=1, human_probes=1)
    return {name: recall.evaluate(ref(name), QUICK, config) for name in ("follower", "remember")}


def test_follow_and_remember_keeps_scoring_after_dropout_and_the_follower_does_not(recall_numbers):
    for expert in ("bot", "human proxy"):
        remember = recall_numbers["remember"]["table"][expert]["agent_mean"]
        follower = recall_numbers["follower"]["table"][expert]["agent_mean"]
        assert follower[0] >= 5 and remember[0] >= 5, (expert, follower, remember)
        assert min(remember[1:]) >= 0.8 * remember[0], (expert, remember)
        assert max(follower[1:]) <= 1.0, (expert, follower)
        assert recall_numbers["remember"]["table"][expert]["retention"] > 0.8
        assert recall_numbers["follower"]["table"][expert]["retention"] < 0.1


def test_recall_trials_bucket_the_scores_and_the_replay_stops_at_its_end(recall_numbers):
    numbers = recall_numbers["remember"]
    assert numbers["episode_length"] == 3 * 900
    bot, human = numbers["episodes"]
    assert (bot["expert"], human["expert"]) == ("bot", "human proxy")
    # The hidden bot keeps playing; the 1800-step demonstration has ended by trial 3.
    assert bot["expert_score"][2] > 0
    assert human["expert_score"][2] == 0
    demo = probes.load_demonstration(human["world"])
    assert sum(human["expert_score"][:2]) == demo.scores[-1, 0]
    assert human["seed"] == probes.get_probe(human["world"]).seed
    assert bot["seed"] not in {p.seed for p in probes.PROBES.values()}


# ---- CT on probes ------------------------------------------------------------------------


def test_ct_on_probes_orders_the_reference_policies():
    config = ct.CTConfig(conditions=("human proxy", "bot, probe worlds"), sets=("empty 4-goal",),
                         probes_per_set=1)
    numbers = {name: ct.evaluate(ref(name), QUICK, config)
               for name in ("random", "follower", "remember")}
    for condition in config.conditions:
        value = {n: numbers[n]["table"][condition]["all"]["CT"]["mean"] for n in numbers}
        assert value["remember"] > value["follower"] > value["random"], (condition, value)
        assert abs(value["random"]) < 0.1 and 0.6 < value["follower"] < 0.85, value
        assert value["remember"] > 0.9, value
    # E is the demonstrator's score: the replay scores what the recording scored.
    row = next(r for r in numbers["follower"]["worlds"] if r["condition"] == "human proxy")
    assert row["E"] == probes.load_demonstration(row["world"]).scores[-1, 0]


def test_ct_probe_sets_cover_the_registry():
    names = [n for s in ct.PROBE_SETS for n in ct.probe_names(s)]
    assert sorted(names) == sorted(probes.PROBES)
    assert [len(ct.probe_names(s)) for s in ct.PROBE_SETS] == [4, 5, 4]
    full = ct.worlds(ct.CTConfig(), Settings())
    assert len(full) == 13 + 13 + 3 * 8
    with pytest.raises(ValueError, match="probe set 'hard' is not one of"):
        ct.CTConfig(sets=("hard",))


# ---- parallelism and determinism ---------------------------------------------------------


def test_results_do_not_depend_on_the_number_of_workers():
    specs = [EpisodeSpec("five_goals", {"random": 900_000_500 + k, "episode_length": 200,
                                        "dropout": "half"}, marks=(100,)) for k in range(2)]
    jobs = [(ref("remember"), specs[0]), (ref("remember"), specs[1]), (ref("random"), specs[0])]
    one = run_jobs(play, jobs, workers=1, progress=False)
    two = run_jobs(play, jobs, workers=2, progress=False)
    assert one == two
    assert one[0].scores != one[1].scores or one[0].crossings != one[1].crossings \
        or one[0].final != one[1].final  # another seed is another world
    assert one[0].visible_steps == 100


def test_eval_runs_its_episodes_in_the_suites_pool():
    from eval import parallel
    from goalcycle_suite import metrics
    assert parallel.run_jobs is metrics.run_jobs  # measure_ct's pool too


# ---- the episode runner ------------------------------------------------------------------


def test_the_episode_runner_calls_its_observer_in_every_state_and_records(tmp_path):
    calls = []

    class Log(EpisodeObserver):
        def started(self, env, actor):
            calls.append("started")

        def reset(self, env, timestep):
            calls.append(("reset", env.task.snapshot(env.physics).step))

        def acted(self, env, actor, step):
            calls.append(("acted", step, env.task.snapshot(env.physics).step))

        def stepped(self, env, timestep, step):
            calls.append(("stepped", step, env.task.snapshot(env.physics).step))

    spec = EpisodeSpec("four_goals", {"random": 900_050_000, "episode_length": 3,
                                      "world_size": 16.0})
    path = tmp_path / "recordings" / "episode.mcap"
    played = run_episode(ref("random"), build_env(spec), Log(), record=str(path),
                         source="eval test", metadata={"note": "runner"})
    assert calls == ["started", ("reset", 0), ("acted", 0, 0), ("stepped", 1, 1),
                     ("acted", 1, 1), ("stepped", 2, 2), ("acted", 2, 2), ("stepped", 3, 3)]
    assert played.steps == 3 and played.snapshot.step == 3
    assert played.recording == str(path) and os.listdir(path.parent) == ["episode.mcap"]
    from goalcycle_suite.recording import read_trajectory
    trajectory = read_trajectory(str(path))
    assert trajectory.num_steps == 3
    assert trajectory.metadata["note"] == "runner"
    assert trajectory.metadata["policy"] == ref("random").label
    assert trajectory.source == "eval test"
    unrecorded = run_episode(ref("random"), build_env(spec))  # no observer, no recording
    assert unrecorded.recording is None and unrecorded.snapshot.step == 3


def test_a_dropout_step_ends_probabilistic_dropout():
    spec = EpisodeSpec("five_goals", {"random": 900_040_000, "episode_length": 300,
                                      "dropout": "probabilistic", "dropout_probability": 0.0},
                       marks=(150,))
    assert play(ref("random"), spec).last_visible_step == 300
    hidden = play(ref("random"), spec.replace(dropout_step=150))
    assert hidden.last_visible_step == 150 and hidden.visible_steps == 150


# ---- generalisation ------------------------------------------------------------------------


def test_in_and_out_of_distribution_follow_the_papers_table():
    ood = gen.out_of_distribution
    assert ood({"world_size": 20.0, "terrain_amplitude": 3.4, "bot_speed": 13.7}) == ()
    assert ood({"world_size": 19.9}) == ("world_size",)
    assert ood({"world_size": 26.1}) == ("world_size",)
    assert ood({"horizontal_obstacle_density": 0.0}) == ("horizontal_obstacle_density",)
    assert ood({"horizontal_obstacle_density": 0.0001, "vertical_obstacle_density": 0.0}) == ()
    assert ood({"vertical_obstacle_density": 0.026}) == ("vertical_obstacle_density",)
    assert ood({"terrain_frequency": 0.0, "terrain_amplitude": 3.5}) == (
        "terrain_frequency", "terrain_amplitude")
    assert ood({"dropout_probability": 0.0}) == ("dropout_probability",)
    assert gen.in_distribution({"dropout_probability": 40 / 1800, "bot_speed": 9.0})
    assert not gen.in_distribution({"bot_speed": 8.6})
    assert gen.in_distribution({"num_goals": 5, "bot_noise": 0.0})
    assert ood({"num_goals": 6, "bot_noise": 0.1}) == ("num_goals", "bot_noise")
    with pytest.raises(ValueError, match=r"unknown parameters \['speed'\]"):
        gen.in_distribution({"speed": 10})


def test_complexities_map_onto_the_evaluated_ranges():
    low, high = gen.world_parameters(0.0, 0.0), gen.world_parameters(1.0, 1.0)
    assert low == {"world_size": 18.0, "terrain_amplitude": 0.0, "terrain_frequency": 0.0,
                   "horizontal_obstacle_density": 0.0, "vertical_obstacle_density": 0.0}
    assert high == pytest.approx({"world_size": 31.0, "terrain_amplitude": 4.1,
                                  "terrain_frequency": 0.12, "horizontal_obstacle_density": 0.003,
                                  "vertical_obstacle_density": 0.031})
    middle = gen.world_parameters(0.4, 0.6)
    assert gen.complexity({n: middle[n] for n in gen.TERRAIN}) == pytest.approx(0.4)
    assert gen.complexity({n: middle[n] for n in gen.OBSTACLES}) == pytest.approx(0.6)
    # In distribution: terrain complexity in [2/13, 8/13] (world size 20..26 of 18..31),
    # obstacle complexity in [1/30, 0.8]; the paper: "both complexities exceed 0.8 (and are
    # therefore out-of-distribution)".
    assert gen.in_distribution(gen.world_parameters(0.16, 0.04))
    assert gen.in_distribution(gen.world_parameters(0.61, 0.8))
    assert not gen.in_distribution(gen.world_parameters(0.15, 0.5))
    assert not gen.in_distribution(gen.world_parameters(0.5, 0.81))
    assert not gen.in_distribution(gen.world_parameters(0.85, 0.85))
    with pytest.raises(ValueError, match=r"terrain_complexity=1.5 must be a number in \[0, 1\]"):
        gen.world_parameters(1.5, 0.0)
    assert np.isnan(gen.normalised_score(3.0, 0.0)) and gen.normalised_score(3.0, 2.0) == 1.5


@pytest.mark.parametrize("task,crossings", [("four_goals", 1), ("five_goals", 5), ("six_goals", 7)])
def test_seed_search_finds_worlds_with_the_crossings_asked_for(task, crossings):
    seeds = gen.seeds_with_crossings(task, crossings, 2, 900_030_000, {"coplayer": "bot"})
    assert len(seeds) == 2 and all(900_030_000 <= s < PROBE_SEED_MIN for s in seeds)
    env = suite.load("goalcycle", task, task_kwargs={"random": seeds[0], "coplayer": "bot"})
    env.reset()
    assert env.task.snapshot(env.physics).crossings == crossings
    env.close()


def test_infeasible_games_are_refused():
    with pytest.raises(ValueError, match=r"crossings=4 is impossible with 5 goals"):
        gen.seeds_with_crossings("five_goals", 4, 1, 900_030_000)
    with pytest.raises(ValueError, match=r"game \(5 goals, 4 crossings\) is infeasible"):
        gen.GeneralisationConfig(games=((5, 4),))
    assert len(gen.GeneralisationConfig().all_games) == 2 + 5 + 8


def test_generalisation_quick_grid_scores_and_marks_out_of_distribution_cells():
    config = gen.GeneralisationConfig.for_settings(QUICK)
    config = dataclasses.replace(config, spaces=("world", "expert"))
    numbers = gen.evaluate(ref("remember"), QUICK, config)
    marks = {(c["terrain_complexity"], c["obstacle_complexity"]): c["ood"] for c in numbers["world"]}
    assert marks == {(0.3, 0.3): False, (0.3, 0.9): True, (0.9, 0.3): True, (0.9, 0.9): True}
    experts = {(c["bot_speed"], c["dropout_probability"]): c["ood"] for c in numbers["expert"]}
    assert experts == {(8.0, 0.0): True, (8.0, 20 / 1800): True, (12.0, 0.0): True,
                       (12.0, 20 / 1800): False}
    assert [c["ood"] for c in numbers["noise"]] == [False, True]
    cells = numbers["world"] + numbers["expert"] + numbers["noise"]
    for cell in cells:
        for episode in cell["episodes"]:
            assert np.isfinite(episode["normalised"]) and episode["normaliser"] > 0
    # Follow-and-remember keeps scoring after the bot has gone: about twice the expert.
    assert numbers["summary"]["world: in-distribution"] > 1.5
    visible = {(c["bot_speed"], c["dropout_probability"]): c["episodes"][0]["expert_visible_steps"]
               for c in numbers["expert"]}
    assert visible[(12.0, 0.0)] == 900 and visible[(12.0, 20 / 1800)] < 900


# ---- report and CLI ----------------------------------------------------------------------


def test_a_section_whose_imports_fail_is_not_skipped(tmp_path, monkeypatch):
    (tmp_path / "broken_eval_section.py").write_text("import a_module_that_is_not_there_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(report.SECTION_MODULES, "neural",
                        lambda: importlib.import_module("broken_eval_section"))
    with pytest.raises(ModuleNotFoundError, match="a_module_that_is_not_there_xyz"):
        report.build_report(ref("remember"), QUICK, str(tmp_path / "out"), sections=("neural",))


@pytest.mark.parametrize("argv,expected", [
    (["report", "--policy", "best", "--out", "o"],
     ["--policy", "'best'", "'random', 'oracle', 'follower', 'remember'"]),
    (["report", "--policy", "random", "--out", "o", "--workers", "0"],
     ["--workers", "0", ">= 1"]),
    (["report", "--policy", "random", "--out", "o", "--workers", "two"],
     ["--workers", "'two'", "integer >= 1"]),
    (["report", "--policy", "random", "--out", "o", "--sections", "ct,speed"],
     ["--sections", "'speed'", "ct, recall, generalisation, fidelity, neural"]),
    (["ct", "--policy", "random", "--out", "o", "--baselines", "random"],
     ["--baselines", "'random'", "policy under test"]),
    (["ct", "--policy", "random", "--out", "o", "--baselines", "follower,nobody"],
     ["--baselines", "'nobody'", "random, oracle, follower, remember"]),
    (["ct", "--checkpoint", "/no/such/checkpoint", "--out", "o"],
     ["--checkpoint", "/no/such/checkpoint", "no such file"]),
    (["ct", "--policy", "random", "--checkpoint", ".", "--out", "o"], ["not allowed with"]),
    (["recall", "--out", "o"], ["--checkpoint", "--policy", "required"]),
    (["recall", "--policy", "random", "--out", "o", "--trial-steps", "901"],
     ["--trial-steps", "901", "[1, 900]"]),
    (["generalisation", "--policy", "random", "--out", "o", "--seed-base", "999999999"],
     ["--seed-base", "999999999", "[0, 999000000]"]),
    ([], ["name a command", "report"]),
])
def test_the_cli_rejects_bad_input_naming_flag_value_and_what_is_allowed(argv, expected, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    for text in expected:
        assert text in err, (text, err)


def test_the_cli_rejects_a_file_that_is_no_checkpoint(tmp_path, capsys):
    bad = tmp_path / "checkpoint_0000000001.safetensors"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit):
        main(["ct", "--checkpoint", str(bad), "--out", str(tmp_path / "o")])
    assert re.search(r"--checkpoint '.*checkpoint_0000000001.safetensors': not a readable agent "
                     r"checkpoint", capsys.readouterr().err)


def test_help_explains_every_flag(capsys):
    with pytest.raises(SystemExit):
        main(["report", "--help"])
    out = capsys.readouterr().out
    for flag in ("--checkpoint", "--policy", "--out", "--quick", "--workers", "--sections",
                 "--baselines", "--seed-base", "--trial-steps", "--recordings", "--no-progress"):
        assert flag in out


def test_reference_policies_beside_the_policy_in_every_table(tmp_path):
    settings = dataclasses.replace(QUICK, trial_steps=300)
    result = report.build_report(ref("follower"), settings, str(tmp_path), sections=("recall",),
                                 baselines=("remember",))
    text = (tmp_path / "report.md").read_text()
    assert "### Recall: beside the reference policies" in text
    assert "| expert | trial | follower | follow-and-remember |" in text
    assert (tmp_path / "figures" / "recall_compared.png").is_file()
    assert (tmp_path / "baselines" / "remember" / "figures" / "recall.png").is_file()
    section = result["sections"]["recall"]
    follower = section["numbers"]["table"]["bot"]["agent_mean"]
    remember = section["baselines"]["follow-and-remember"]["numbers"]["table"]["bot"]["agent_mean"]
    assert sum(remember[1:]) > sum(follower[1:])
    with pytest.raises(ValueError, match="baseline 'follower' is the policy under test"):
        report.build_report(ref("follower"), settings, str(tmp_path), ("recall",), ("follower",))



def test_a_report_builds_end_to_end_from_a_smoke_checkpoint(smoke_checkpoint, tmp_path, capsys):
    out = tmp_path / "report"
    rc = main(["report", "--checkpoint", str(smoke_checkpoint), "--out", str(out), "--quick",
               "--workers", "1", "--sections", "ct,recall,generalisation", "--trial-steps", "40",
               "--recordings", "1", "--no-progress"])
    assert rc == 0
    assert str(out / "report.md") in capsys.readouterr().out
    text = (out / "report.md").read_text()
    for title in ("Cultural transmission on the probe tasks", "Recall", "Generalisation",
                  "Held-out seeds", "900000000", "n/a"):
        assert title in text
    links = re.findall(r"\]\(([^)]+)\)", text)
    figures = [link for link in links if link.endswith(".png")]
    assert len(figures) == 6
    for link in links:
        assert (out / link).is_file(), link
    for figure in figures:
        assert (out / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    def strict(constant):
        raise ValueError(f"report.json holds {constant}")
    data = json.loads((out / "report.json").read_text(), parse_constant=strict)
    assert data["policy"]["kind"] == "checkpoint" and data["settings"]["trial_steps"] == 40
    assert set(data["sections"]) == {"ct", "recall", "generalisation"}
    assert data["held_out_seeds"]["by_section"]["recall"] == [900_010_000]
    ct_table = data["sections"]["ct"]["numbers"]["table"]
    assert set(ct_table) == set(ct.CONDITIONS)
    assert len(data["sections"]["recall"]["numbers"]["table"]["bot"]["agent_mean"]) == 4
    assert data["sections"]["generalisation"]["numbers"]["game"][0]["crossings"] == 1
    assert (out / "report.html").read_text().count("<table>") >= 5

    from goalcycle_suite.recording import read_trajectory
    recordings = [r for s in data["sections"].values() for r in s["recordings"]]
    assert len(recordings) == 3
    for path in recordings:
        trajectory = read_trajectory(out / path)
        assert trajectory.complete and trajectory.num_steps == 80
