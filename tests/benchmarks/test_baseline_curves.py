"""benchmarks/baseline_curves.py and the curve benchmarks/baselines.py records: the runs'
training scores drawn beside MEDAL's ladder logs."""

import importlib.util
import json
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


def _load(name):
    spec = importlib.util.spec_from_file_location(f"{name}_under_test",
                                                  REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def curves():
    return _load("baseline_curves")


@pytest.fixture(scope="module")
def bl():
    return _load("baselines")


def _write_lines(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_a_runs_curve_is_its_log_and_empty_without_one(bl, tmp_path):
    assert bl.training_curve(str(tmp_path)) == []
    _write_lines(tmp_path / "log.jsonl", [
        {"env_steps": 800, "decisions": 200, "wall_seconds": 30.0, "score_last_20": None,
         "steps_per_second": 26.7},
        {"env_steps": 1600, "decisions": 400, "wall_seconds": 60.5, "score_last_20": 1.5}])
    assert bl.training_curve(str(tmp_path)) == [
        {"env_steps": 800, "wall_seconds": 30.0, "score_last_20": None},
        {"env_steps": 1600, "wall_seconds": 60.5, "score_last_20": 1.5}]
    assert bl.training_curve(str(tmp_path), up_to=1599) == [
        {"env_steps": 800, "wall_seconds": 30.0, "score_last_20": None}]


def test_the_series_keeps_rows_with_a_score_in_hours(curves):
    steps, hours, score = curves.curve_series([
        {"env_steps": 10, "wall_seconds": 1800.0, "score_last_20": None},
        {"env_steps": 20, "wall_seconds": 7200.0, "score_last_20": 3.0}])
    assert (steps, hours, score) == ([20], [2.0], [3.0])


def _report(path, results):
    path.write_text(json.dumps({"results": results}))
    return str(path)


def _result(stage, algo, curve, steps=1_000_000):
    return {"stage": stage, "algo": algo, "frame_stack": 4, "env_steps": steps, "curve": curve}


def test_the_figure_draws_medal_and_each_run_and_names_those_without_a_curve(curves, tmp_path):
    _write_lines(tmp_path / "ladder" / "a" / "log.jsonl", [
        {"env_steps": 20_000, "wall_seconds": 30.0, "score": 0.5},
        {"env_steps": 40_000, "wall_seconds": 60.0, "score": 2.0}])
    curve = [{"env_steps": 8_000, "wall_seconds": 60.0, "score_last_20": 1.0},
             {"env_steps": 16_000, "wall_seconds": 120.0, "score_last_20": 1.5}]
    first = _report(tmp_path / "sac.json", [_result("a", "sac", curve, steps=16_000)])
    second = _report(tmp_path / "ppo.json", [_result("a", "ppo", [], steps=1_507_328)])
    results = curves.read_results([first, second])
    assert [r["source"] for r in results] == [first, second]
    assert curves.medal_curve(str(tmp_path / "ladder"), "a")[1] == {
        "env_steps": 40_000, "wall_seconds": 60.0, "score_last_20": 2.0}
    assert curves.medal_curve(str(tmp_path / "ladder"), "b") == []
    out = tmp_path / "figures" / "curves.png"
    left_out = curves.plot_curves(results, str(tmp_path / "ladder"), str(out))
    assert left_out == [f"sbx PPO (k=4), 1.51 M steps ({second})"]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.parent.glob("*.tmp*"))


def test_bad_input_is_refused_naming_it(curves, tmp_path, capsys):
    with pytest.raises(SystemExit):
        curves.main([str(tmp_path / "absent.json")])
    assert "absent.json" in capsys.readouterr().err
    not_a_report = tmp_path / "other.json"
    not_a_report.write_text(json.dumps([1, 2]))
    with pytest.raises(SystemExit):
        curves.main([str(not_a_report), "--out", str(tmp_path / "x.png")])
    assert "not a benchmarks/baselines.py report" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        curves.main([_report(tmp_path / "empty.json", []), "--out", str(tmp_path / "x.png")])
    assert "no baseline results to draw" in capsys.readouterr().err
