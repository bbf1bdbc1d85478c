"""The load benchmark (benchmarks/study_load.py), small: a few simulated participants
for a few seconds over loopback. The 16-participant figure is the benchmark's own run."""

from __future__ import annotations

import importlib.util
import tempfile
from pathlib import Path

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("websockets")

BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "study_load.py"


@pytest.mark.slow
def test_simulated_participants_are_stepped_and_recorded():
    spec = importlib.util.spec_from_file_location("study_load", BENCHMARK)
    study_load = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study_load)
    with tempfile.TemporaryDirectory() as out:
        result = study_load.run(participants=4, seconds=4.0, task="four_goals",
                                coplayer="bot", out=out)
    lateness = result["stats"]["lateness"]
    assert result["server_exit"] == 0 and result["errors"] == 0
    assert result["recordings"] == 4 and min(result["recorded_steps"]) >= 4 * 30
    # every world stepped for the whole window (at most a few steps short on a busy machine)
    assert lateness["samples"] >= 4 * 4.0 * 30 * 0.8
    assert min(result["states"]) >= 4.0 * 30 * 0.8
