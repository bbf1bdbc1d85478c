"""One description of a world (goalcycle_suite.world.WorldSpec): checked when made, and
the same world whether the desktop window's command line, a study trial or
`suite.load` builds it."""

from __future__ import annotations

import argparse
import sys

import numpy as np
import pytest

from goalcycle_suite import probes, suite
from goalcycle_suite.study.studyfile import Trial
from goalcycle_suite.study.world import trial_spec
from goalcycle_suite.viewing import play
from goalcycle_suite.world import WorldSpec, WorldSpecError, build_env


def first_observation(env) -> dict:
    return env.reset().observation


def assert_same_world(a, b):
    assert a.task.params == b.task.params
    first, second = first_observation(a), first_observation(b)
    assert sorted(first) == sorted(second)
    for key in first:
        assert np.asarray(first[key]).tobytes() == np.asarray(second[key]).tobytes(), key


@pytest.mark.parametrize("kwargs,fragments", [
    ({}, ["task=None", "probe=None", "exactly one"]),
    ({"task": "four_goals", "probe": "empty_4goal_c0_a"}, ["exactly one"]),
    ({"task": "nine_goals"}, ["task='nine_goals'", "four_goals"]),
    ({"probe": "no_such_probe"}, ["probe='no_such_probe'", "empty_4goal_c0_a"]),
    ({"probe": "empty_4goal_c0_a", "seed": 3}, ["seed=3", "a probe has its own"]),
    ({"task": "four_goals", "seed": -1}, ["seed=-1", "[0, 4294967295]"]),
    ({"task": "four_goals", "seed": True}, ["seed=True", "integer"]),
    ({"task": "four_goals", "seed": 2**32}, ["seed=4294967296", "[0, 4294967295]"]),
    ({"task": "four_goals", "episode_length": 0}, ["episode_length=0", "[1, 1000000]"]),
    ({"task": "four_goals", "episode_length": 2.5}, ["episode_length=2.5", "whole number"]),
    ({"task": "four_goals", "coplayer": "human"}, ["coplayer='human'", "'bot'", "'agent'"]),
    ({"task": "four_goals", "coplayer": "bot", "dropout": "some"},
     ["dropout='some'", "'half'", "'probabilistic'"]),
    ({"task": "four_goals", "coplayer": "replay"}, ["recording=None", "four_goals",
                                                     "needs a recording"]),
    ({"task": "four_goals", "coplayer": "bot", "recording": "x.mcap"},
     ["recording='x.mcap'", "coplayer='replay'", "coplayer='bot'"]),
    ({"task": "four_goals", "coplayer": "agent"}, ["agent=None", "module:function"]),
    ({"task": "four_goals", "coplayer": "agent", "agent": "agent_mpo"},
     ["agent='agent_mpo'", "module:function"]),
    ({"task": "four_goals", "coplayer": "bot", "agent": "m:f"},
     ["agent='m:f'", "coplayer='agent'", "coplayer='bot'"]),
    ({"task": "four_goals", "agent_path": "runs/x"}, ["agent_path='runs/x'", "coplayer='agent'"]),
    ({"task": "four_goals", "overrides": {"dropout": "half"}},
     ["overrides name 'dropout'", "its own field"]),
    ({"task": "four_goals", "overrides": {"num_gaols": 5}},
     ["overrides name 'num_gaols'", "not a TaskParams field", "num_goals"]),
    ({"task": "four_goals", "overrides": (("num_goals", 5), ("num_goals", 6))},
     ["name a field twice"]),
])
def test_a_spec_that_cannot_be_built_names_the_parameter_value_and_what_is_allowed(
        kwargs, fragments):
    with pytest.raises(WorldSpecError) as error:
        WorldSpec(**kwargs)
    message = str(error.value)
    assert message.startswith("WorldSpec.")
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    assert isinstance(error.value, ValueError)


def test_a_spec_is_frozen_and_takes_overrides_as_a_mapping():
    spec = WorldSpec(task="five_goals", overrides={"world_size": 30.0, "num_coplayers": 2})
    assert spec.overrides == (("world_size", 30.0), ("num_coplayers", 2))
    with pytest.raises(Exception):
        spec.seed = 3
    assert spec.params().world_size == 30.0 and spec.params().num_coplayers == 2
    assert spec.name == "five_goals" and spec.suite_task == "five_goals"
    probe = WorldSpec(probe="complex_4goal_c1")
    assert probe.name == "complex_4goal_c1" and probe.suite_task == "complex_four_goals"
    assert probe.task_kwargs()["random"] == probes.get_probe("complex_4goal_c1").seed


def args(**overrides) -> argparse.Namespace:
    """The desktop window's parsed command line (viewing.play's defaults)."""
    values = dict(task="four_goals", probe=None, seed=None, episode_length=None,
                  coplayer=None, agent=None, agent_path=None, dropout=None)
    values.update(overrides)
    return argparse.Namespace(**values)


@pytest.mark.parametrize("command_line,trial,seed,task,task_kwargs", [
    (args(task="five_goals", seed=7, coplayer="bot", dropout="half", episode_length=60),
     Trial(name="t", task="five_goals", coplayer="bot", dropout="half", length=60), 7,
     "five_goals",
     {"random": 7, "coplayer": "bot", "dropout": "half", "episode_length": 60}),
    (args(probe="empty_4goal_c1_a", coplayer="replay", dropout="full", episode_length=60),
     Trial(name="t", probe="empty_4goal_c1_a", coplayer="replay", dropout="full", length=60),
     None, "four_goals",
     probes.get_probe("empty_4goal_c1_a").task_kwargs(
         coplayer="replay", replay_player=0, dropout="full", episode_length=60,
         replay_path=str(probes.get_probe("empty_4goal_c1_a").demonstration_path))),
    (args(task="complex_four_goals", seed=11, coplayer="none", episode_length=60),
     Trial(name="t", task="complex_four_goals", coplayer="none", length=60), 11,
     "complex_four_goals", {"random": 11, "coplayer": "none", "episode_length": 60}),
])
def test_the_command_line_a_study_trial_and_suite_load_build_the_same_world(
        command_line, trial, seed, task, task_kwargs):
    from_window = play.world_spec(command_line)
    from_trial = trial_spec(trial, seed)
    assert from_window.params() == from_trial.params()
    loaded = suite.load(suite.DOMAIN, task, task_kwargs=task_kwargs)
    assert_same_world(build_env(from_window), loaded)
    assert_same_world(build_env(from_trial), suite.load(suite.DOMAIN, task,
                                                        task_kwargs=task_kwargs))
    assert_same_world(build_env(from_trial), suite.load(
        suite.DOMAIN, from_trial.suite_task, task_kwargs=from_trial.task_kwargs()))


def test_a_replay_of_a_given_recording_is_the_same_world_from_a_trial_and_suite_load():
    probe = probes.get_probe("empty_4goal_c0_a")
    trial = Trial(name="t", probe=probe.name, coplayer="replay",
                  recording=str(probe.demonstration_path), dropout="half", length=40)
    spec = trial_spec(trial, None)
    assert spec.recording == str(probe.demonstration_path)
    assert_same_world(build_env(spec), probes.load_probe(probe.name, dropout="half",
                                                         episode_length=40))


AGENT_MODULE = "world_test_agent_factory"


def test_an_agent_coplayer_is_imported_by_name_only_when_its_world_is_built(
        tmp_path, monkeypatch):
    (tmp_path / f"{AGENT_MODULE}.py").write_text(
        "import numpy as np\n"
        "CALLS = []\n"
        "class Forward:\n"
        "    def observe_first(self, timestep): pass\n"
        "    def select_action(self, observation): return np.array([1.0, 0, 0, 0, 0])\n"
        "    def observe(self, action, next_timestep): pass\n"
        "def make(path=None):\n"
        "    CALLS.append(path)\n"
        "    return Forward()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, AGENT_MODULE, raising=False)
    window = play.world_spec(args(seed=4, agent=f"{AGENT_MODULE}:make", agent_path="runs/x", dropout="no",
                                  episode_length=30))
    trial = trial_spec(Trial(name="t", task="four_goals", coplayer="agent",
                             agent=f"{AGENT_MODULE}:make", checkpoint="runs/x", length=30), 4)
    assert window == trial
    assert AGENT_MODULE not in sys.modules  # a spec only names it
    env = build_env(window)
    factory = sys.modules[AGENT_MODULE]
    assert factory.CALLS == ["runs/x"]
    assert env.task.params.coplayer == "bot" and env.task.num_players == 2
    timestep = env.reset()
    start = env.task.snapshot(env.physics).players[1].position.copy()
    for _ in range(20):
        timestep = env.step(np.zeros(5))
    moved = env.task.snapshot(env.physics).players[1].position
    assert np.linalg.norm(moved[:2] - start[:2]) > 0.5  # the agent, not the bot, drives it
    assert_same_world(build_env(trial), build_env(window))
    assert factory.CALLS == ["runs/x"] * 3
