"""benchmarks/learning_ladder.py end to end, shrunk: short stages in short episodes."""

import importlib.util
import json
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
SMALL = ["--set", "task.episode_length=60", "--set", "core_size=16", "--set",
         "torso_sizes=[16, 16, 16]", "--set", "head_size=16", "--set", "conv_channels=4",
         "--set", "unroll_length=8", "--set", "burn_in=2", "--set", "min_replay_size=2",
         "--set", "envs_per_actor=2"]


def _ladder():
    spec = importlib.util.spec_from_file_location("learning_ladder",
                                                  REPO / "benchmarks" / "learning_ladder.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # two short trainings and their held-out episodes
def test_the_ladder_trains_measures_and_reports_each_stage(tmp_path, capsys):
    ladder = _ladder()
    assert ladder.main(["--stages", "a,c", "--steps", "600", "--eval-seeds", "1",
                        "--logdir", str(tmp_path), *SMALL]) == 0
    printed = capsys.readouterr().out
    report = json.loads((tmp_path / "ladder.json").read_text())
    a, c = report["results"]
    assert (a["stage"], c["stage"]) == ("a", "c")
    assert a["env_steps"] >= 600 and c["env_steps"] >= 600
    assert a["bot_score"] > 0 and "vs bot" in a["figure"]
    assert {"ct", "ct_std", "ct_mean_action", "retention"} <= set(c)
    assert "retention" in c["figure"]
    for stage in ("a", "c"):
        assert (tmp_path / stage / "training.png").exists()
        assert (tmp_path / stage / "diagnostics.png").exists() or "no learning" in printed
        assert f"{stage} " in printed


def test_the_ladder_refuses_unknown_stages_and_bad_overrides(capsys):
    ladder = _ladder()
    with pytest.raises(SystemExit):
        ladder.main(["--stages", "a,z"])
    assert "unknown ['z']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ladder.main(["--set", "epsilon=fast"])
    assert "epsilon takes a float" in capsys.readouterr().err
