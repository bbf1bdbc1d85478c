"""The shipped agents: small files only, one way to load each, an index in sync with the
run folders, and one recorded world's CT reproduced exactly from every exported agent."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess

import numpy as np
import pytest

import agent_mpo
from agent_mpo import export, shipped
from agent_mpo.actor import Actor
from goalcycle_suite import metrics

ROOT = pathlib.Path(__file__).resolve().parents[2]
MAX_TRACKED_BYTES = 8 * 2 ** 20
INDEX = shipped.load_index()
NAMES = [item["name"] for item in INDEX["agents"]]


def test_every_tracked_file_is_under_8_mb_and_no_training_state_is_tracked():
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                           check=True).stdout.decode().split("\0")
    files = [f for f in files if f and os.path.isfile(ROOT / f)]
    assert len(files) > 100
    sizes = {f: os.path.getsize(ROOT / f) for f in files}
    large = {f: s for f, s in sizes.items() if s >= MAX_TRACKED_BYTES}
    assert not large, f"tracked files of 8 MB or more: {large}"
    # Every tracked safetensors file is an exported agent, never a training checkpoint.
    tensors = [f for f in files if f.endswith(".safetensors")]
    assert tensors
    for f in tensors:
        assert export.is_export(str(ROOT / f)), f"{f} is not an exported agent"


def test_the_index_readme_and_cards_are_made_from_the_run_folders():
    assert shipped.out_of_date() == [], "run python -m agent_mpo.shipped --build"
    readme = (ROOT / "results" / "README.md").read_text()
    for item in INDEX["agents"]:
        assert f"[{item['name']}]({item['path']}/AGENT.md)" in readme
        assert (ROOT / "results" / item["path"] / "AGENT.md").is_file()


def test_best_is_the_highest_sampled_ct_and_names_are_listed():
    assert shipped.pretrained_names()[0] == "best"
    assert agent_mpo.pretrained_names()[1:] == NAMES
    scored = [a for a in INDEX["agents"] if a["ct"]["sampled_actions"]]
    best = max(scored, key=lambda a: a["ct"]["sampled_actions"]["ct"])
    assert INDEX["best"] == best["name"] == "medal_cpu_four_goals_half_dropout"
    assert shipped.entry("best") == best
    # The README's headline: 0.63 sampled, 0.67 with the mean action, over 48 worlds.
    ct = best["ct"]
    assert ct["sampled_actions"]["worlds"] == ct["mean_action"]["worlds"] == 48
    assert round(ct["sampled_actions"]["ct"], 2) == 0.63
    assert round(ct["mean_action"]["ct"], 2) == 0.67
    with pytest.raises(ValueError, match=r"name='nobody' is not a shipped agent; allowed: "
                                         r"\['best', 'ladder/a'"):
        agent_mpo.pretrained("nobody")


@pytest.mark.parametrize("name", NAMES)
def test_every_shipped_agent_loads_as_its_card_says(name):
    item = shipped.entry(name)
    path = shipped.pretrained_path(name)
    meta = export.read_metadata(path)
    assert meta["dtype"] == item["dtype"] == "float32"
    assert meta["config"].task == item["task"] and meta["config"].ablation == item["ablation"]
    assert meta["counters"]["env_steps"] == item["env_steps"]
    assert meta["source"] == item["source_checkpoint"]
    actor = agent_mpo.pretrained(name)
    assert isinstance(actor, Actor) and not actor._deterministic
    assert agent_mpo.pretrained(name, deterministic=True)._deterministic
    # What the card says was privileged: the AVATAR target wherever attention trains.
    assert any("AVATAR" in p for p in item["privileged"]) == meta["config"].attention


def _reproduce(name):
    item = shipped.entry(name)
    r = item["reproduce"]
    result = metrics.measure_ct(
        agent_mpo.actor_factory(shipped.pretrained_path(name), deterministic=False),
        r["task"], seeds=[r["seed"]], task_kwargs=r["task_kwargs"])
    [world] = result.per_seed
    measured = {k: getattr(world, k) for k in ("expert", "full", "solo", "half", "ct")}
    assert measured == {k: r[k] for k in measured}, (name, measured, r)


def test_the_best_agent_reproduces_a_recorded_world_exactly():
    from agent_mpo.process_settings import one_blas_thread
    assert shipped.entry("best")["reproduce"]["file"] == "ct.json"
    with one_blas_thread():
        _reproduce("best")


@pytest.mark.slow  # 1800-step episodes: three per agent
@pytest.mark.parametrize("name", [n for n in NAMES if n != INDEX["best"]])
def test_every_shipped_agent_reproduces_a_recorded_world_exactly(name):
    from agent_mpo.process_settings import one_blas_thread
    with one_blas_thread():
        _reproduce(name)


# ------------------------------------------------------------------ building an index
def _write(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _held_out(env_steps, seeds, cts, own=True):
    rows = [{"seed": s, "expert": 30.0, "full": 20.0, "solo": 5.0, "half": 10.0, "ct": c,
             "full_after": 0.0, "solo_after": 0.0, "half_after": 0.0}
            for s, c in zip(seeds, cts)]
    mode = {"ct": float(np.mean(cts)), "per_seed": rows}
    return {"env_steps": env_steps, "own_setting": own, "task": "four_goals",
            "task_kwargs": {"coplayer": "bot"}, "seeds": [seeds[0], seeds[-1]],
            "sampled_actions": mode, "mean_action": {**mode, "per_seed": [
                {**row, "ct": row["ct"] + 0.1} for row in rows]}}


def test_an_index_built_from_run_folders(make_smoke_checkpoint, tmp_path):
    results = tmp_path / "results"
    for name, steps, cts in (("parent", 100, [0.2, 0.4]), ("child", 300, [0.5, 0.7])):
        logdir = make_smoke_checkpoint(tmp_path / "runs" / name, 0.1, env_steps=steps)
        export.export(logdir, str(results / name))
        rows = [{"env_steps": s, "wall_seconds": 36.0 * s} for s in (steps // 2, steps)]
        (results / name / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        _write(results / name / "ct.json", _held_out(steps, [900, 901], cts))
        # Another checkpoint's measurement and a transfer test are not this agent's CT.
        _write(results / name / "held_out" / "ct_other.json", _held_out(steps - 1, [902], [9]))
        _write(results / name / "held_out" / "ct_transfer.json",
               _held_out(steps, [903], [9], own=False))
    _write(results / "child" / "held_out" / "ct_more.json", _held_out(300, [901, 904],
                                                                       [0.7, 0.9]))
    # The paper's probabilistic setting: reported beside CT, never counted in it.
    _write(results / "child" / "ct_probabilistic.json", {
        **_held_out(300, [905, 906], [0.3, 0.5], own=False), "dropout": "probabilistic",
        "transfer": False, "task_kwargs": {"coplayer": "bot"},
        "dropout_probability": 20 / 1800})
    # ... and a transfer test in that setting (another task) is not the agent's figure.
    _write(results / "parent" / "ct_probabilistic.json", {
        **_held_out(100, [905], [0.9], own=False), "dropout": "probabilistic",
        "transfer": True, "task": "five_goals", "dropout_probability": 20 / 1800})
    _write(results / "child" / "warm_start.json",
           {"checkpoint": "../parent/checkpoint_0000000000.safetensors", "env_steps": 100})
    _write(results / "child" / "memory" / "memory.json", {"measurements": {
        "child, sampled": {"mode": "sampled", "policy": {"kind": "checkpoint"},
                           "summary": {"n": 3, "delta_mem": {"mean": 1.5, "se": 0.5}}},
        "follower": {"mode": "reference", "policy": {"kind": "reference"},
                     "summary": {"n": 3, "delta_mem": {"mean": 0.0, "se": 0.1}}}}})
    _write(results / "agents.json", [
        {"name": name, "path": name, "summary": f"the {name}", "command": [f"train {name}"],
         "limits": ["one seed"], "reproduce": {"file": "ct.json", "seed": 901}}
        for name in ("parent", "child")])
    written = shipped.build(str(results))
    assert len(written) == 4 and shipped.out_of_date(str(results)) == []
    index = shipped.load_index(str(results))
    assert index["best"] == "child"
    child = shipped.entry("child", str(results))
    sampled = child["ct"]["sampled_actions"]
    assert sampled["worlds"] == 3  # 900, 901 (in both files), 904
    assert sampled["ct"] == pytest.approx(np.mean([0.5, 0.7, 0.9]))
    assert sampled["ct_std"] == pytest.approx(np.std([0.5, 0.7, 0.9]))
    assert child["ct"]["mean_action"]["ct"] == pytest.approx(0.8)
    assert child["parent"] == {"path": "parent", "name": "parent",
                               "checkpoint": "checkpoint_0000000000.safetensors",
                               "env_steps": 100}
    assert child["stage_env_steps"] == 200 and child["env_steps"] == 300
    assert child["total_hours"] == 3.0 and child["hours"] == 2.0  # 36 s per step, from logs
    assert child["delta_mem"]["sampled_actions"] == {"delta_mem": 1.5, "se": 0.5, "worlds": 3}
    assert "mean_action" not in child["delta_mem"]
    assert shipped.entry("parent", str(results))["delta_mem"] is None
    assert shipped.entry("parent", str(results))["ct_probabilistic"] is None
    probabilistic = child["ct_probabilistic"]
    assert probabilistic["sampled_actions"]["ct"] == pytest.approx(0.4)
    assert probabilistic["mean_action"]["ct"] == pytest.approx(0.5)
    assert probabilistic["sampled_actions"]["worlds"] == 2
    assert shipped.entry("parent", str(results))["ct_probabilistic"] is None
    assert child["reproduce"]["seed"] == 901 and child["reproduce"]["ct"] == 0.7
    card = (results / "child" / "AGENT.md").read_text()
    assert "(the best shipped agent)" in card and "0.70 ± 0.16 (3 worlds)" in card
    assert "Delta_mem: 1.50 ± 0.50 SE (3 worlds)" in card and "1. `train child`" in card
    assert ("probabilistic setting: 0.40 ± 0.10 (2 worlds), mean action 0.50 ± 0.10 "
            "(2 worlds) (the third episode's expert flips with probability 20/1800") in card
    actor = shipped.pretrained("best", results=str(results))
    assert isinstance(actor, Actor)
    # A hand edit of a made file, or a world measured twice with two results, is caught.
    (results / "README.md").write_text("edited")
    assert shipped.out_of_date(str(results)) == [str(results / "README.md")]
    assert shipped.main(["--check", "--results", str(results)]) == 1
    _write(results / "child" / "held_out" / "ct_more.json", _held_out(300, [901], [0.1]))
    with pytest.raises(ValueError, match="world 901 .* has CT 0.1, another file 0.7"):
        shipped.build_index(str(results))
    shutil.rmtree(results / "child" / "held_out")
    os.remove(results / "index.json")
    with pytest.raises(FileNotFoundError, match="no index of pretrained agents"):
        shipped.pretrained_names(str(results))
