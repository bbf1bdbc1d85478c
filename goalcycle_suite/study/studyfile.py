"""The study file (TOML): what a participant is shown and which trials they play.

    [study]
    name = "example"                 # letters, digits, "_" and "-": names the output folder
    title = "GoalCycle3D"            # the page's heading (default: the name)
    consent = '''...'''              # shown before the first trial; the participant agrees
    instructions = '''...'''         # shown with the consent, and before each trial
    max_playing = 16                 # worlds built or playing at once (default
                                     # DEFAULT_MAX_PLAYING); the others wait their turn
    out = "runs/study"               # the output folder (serve's --out overrides it)

    [[trials]]
    name = "solo_probe"              # unique within the study; names the trial's MCAP file
    probe = "empty_4goal_c0_a"       # a probe world (goalcycle_suite.probes) ...
    # task = "four_goals"            # ... or a suite task (suite.TASKS), not both
    coplayer = "none"                # "none", "bot", "replay" or "agent"
    dropout = "no"                   # "no", "full", "half" or "probabilistic"
    length = 900                     # control steps (30 per second)
    seed = 900000001                 # tasks only: the world; default, one per participant
    recording = "some.mcap"          # replay: the recording to replay (default for a
                                     # probe: its shipped demonstration)
    checkpoint = "runs/medal"        # agent: the argument of the agent factory
    agent = "agent_mpo:load_actor"   # agent: module:function returning an actor (default)
    instructions = "..."             # optional text shown before this trial

Relative paths in the file (`out`, `recording`, `checkpoint`) are relative to the study
file's folder; paths on the command line (`--out`) to the current folder.
Unknown keys are errors, so a misspelt field never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import os
import re
import tomllib
import zlib
from pathlib import Path
from typing import Any

from goalcycle_suite import seeds
from goalcycle_suite.params import DROPOUT_SCHEMES

COPLAYERS = ("none", "bot", "replay", "agent")
DEFAULT_AGENT = "agent_mpo:load_actor"
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
MAX_LENGTH = 30 * 60 * 30  # half an hour of control steps
# Worlds built or playing at once. On the project's 2-core machine, shared with a
# training run, 16 participants met the 10 ms p99 lateness target while 60 did not (p99
# 96 ms; docs/studies.md has the figures); the rest wait their turn.
DEFAULT_MAX_PLAYING = 16
MAX_PLAYING_LIMIT = 1024


class StudyError(ValueError):
    """A study file that cannot be run (the message says which field and why)."""


@dataclasses.dataclass(frozen=True)
class Trial:
    name: str
    task: str | None = None
    probe: str | None = None
    coplayer: str = "none"
    dropout: str = "no"
    length: int = 1800
    seed: int | None = None
    recording: str | None = None
    checkpoint: str | None = None
    agent: str = DEFAULT_AGENT
    instructions: str = ""

    @property
    def world(self) -> str:
        """The probe's or the task's name."""
        return self.probe or self.task

    def world_seed(self, study: str, participant: str, index: int) -> int | None:
        """The task world's seed: the trial's own, or one drawn for this participant from
        the held-out range (goalcycle_suite.seeds), the same at every reconnect; None for
        a probe (it has its own world)."""
        if self.probe is not None:
            return None
        if self.seed is not None:
            return self.seed
        key = f"{study}/{participant}/{index}/{self.name}".encode()
        return seeds.HELD_OUT_SEED_MIN + zlib.crc32(key) % len(seeds.HELD_OUT_SEEDS)

    @property
    def kind(self) -> tuple:
        """What decides the code a trial's world runs (and so which numba kernels it
        compiles): everything but its name, length, seed and text."""
        return (self.task, self.probe, self.coplayer, self.dropout, self.recording,
                self.checkpoint, self.agent if self.coplayer == "agent" else None)

    def public(self) -> dict:
        """What the participant's page is told about the trial."""
        return {"name": self.name, "world": self.world, "coplayer": self.coplayer,
                "dropout": self.dropout, "length": self.length,
                "instructions": self.instructions}


@dataclasses.dataclass(frozen=True)
class Study:
    name: str
    trials: tuple[Trial, ...]
    title: str = ""
    consent: str = ""
    instructions: str = ""
    path: str | None = None
    max_playing: int = DEFAULT_MAX_PLAYING
    out: str | None = None

    @property
    def has_agent(self) -> bool:
        return any(t.coplayer == "agent" for t in self.trials)

    def public(self) -> dict:
        return {"name": self.name, "title": self.title or self.name, "consent": self.consent,
                "instructions": self.instructions,
                "trials": [t.public() for t in self.trials]}


_STUDY_KEYS = {"name", "title", "consent", "instructions", "max_playing", "out"}
_STUDY_TEXT = ("name", "title", "consent", "instructions", "out")
_TRIAL_KEYS = {f.name for f in dataclasses.fields(Trial)}


def _string(where: str, key: str, value: Any) -> str:
    if not isinstance(value, str):
        raise StudyError(f"{where}: {key} must be a string, not {value!r}")
    return value


def _check_unknown(where: str, table: dict, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise StudyError(f"{where}: unknown field(s) {unknown}; the fields are {sorted(allowed)}")


def _resolve(base: Path | None, value: str) -> str:
    path = Path(value).expanduser()
    if not path.is_absolute() and base is not None:
        path = base / path
    return os.fspath(path)


def parse_trial(table: Any, index: int, base: Path | None = None) -> Trial:
    from goalcycle_suite import probes, suite
    where = f"trials[{index}]"
    if not isinstance(table, dict):
        raise StudyError(f"{where} must be a table")
    _check_unknown(where, table, _TRIAL_KEYS)
    if "name" not in table:
        raise StudyError(f"{where}: name is required")
    name = _string(where, "name", table["name"])
    if not NAME.match(name):
        raise StudyError(f"{where}: name {name!r} must be 1-64 letters, digits, '_' or '-'")
    where = f"trial {name!r}"
    fields = {k: v for k, v in table.items()}
    for key in ("task", "probe", "coplayer", "dropout", "recording", "checkpoint", "agent",
                "instructions"):
        if key in fields:
            _string(where, key, fields[key])
    task, probe = fields.get("task"), fields.get("probe")
    if (task is None) == (probe is None):
        raise StudyError(f"{where}: give exactly one of task (a suite task) or probe")
    if task is not None and task not in suite.TASKS:
        raise StudyError(f"{where}: unknown task {task!r}; the tasks are {sorted(suite.TASKS)}")
    if probe is not None and probe not in probes.PROBES:
        raise StudyError(f"{where}: unknown probe {probe!r}; the probes are "
                         f"{sorted(probes.PROBES)}")
    coplayer = fields.get("coplayer", "none")
    if coplayer not in COPLAYERS:
        raise StudyError(f"{where}: coplayer {coplayer!r} is not one of {COPLAYERS}")
    dropout = fields.get("dropout", "no")
    if dropout not in DROPOUT_SCHEMES:
        raise StudyError(f"{where}: dropout {dropout!r} is not one of {DROPOUT_SCHEMES}")
    length = fields.get("length", 1800)
    if isinstance(length, bool) or not isinstance(length, int) or not 1 <= length <= MAX_LENGTH:
        raise StudyError(f"{where}: length {length!r} must be a whole number of steps in "
                         f"[1, {MAX_LENGTH}] (30 steps per second)")
    seed = fields.get("seed")
    if seed is not None:
        if probe is not None:
            raise StudyError(f"{where}: a probe has its own world; seed is for tasks")
        if isinstance(seed, bool) or not isinstance(seed, int) or not \
                0 <= seed < seeds.PROBE_SEED_MIN:
            raise StudyError(f"{where}: seed {seed!r} must be an integer in "
                             f"[0, {seeds.PROBE_SEED_MIN}) (the probe seeds are reserved)")
    recording = fields.get("recording")
    if recording is not None:
        if coplayer != "replay":
            raise StudyError(f"{where}: recording is for coplayer = \"replay\"")
        recording = _resolve(base, recording)
        if not os.path.isfile(recording):
            raise StudyError(f"{where}: recording {recording!r} does not exist")
    elif coplayer == "replay" and probe is None:
        raise StudyError(f"{where}: a replay co-player in a task needs recording = PATH "
                         "(a probe replays its own demonstration by default)")
    checkpoint = fields.get("checkpoint")
    agent = fields.get("agent", DEFAULT_AGENT)
    if coplayer == "agent":
        if checkpoint is None:
            raise StudyError(f"{where}: coplayer = \"agent\" needs checkpoint = PATH")
        checkpoint = _resolve(base, checkpoint)
        module, _, function = agent.partition(":")
        if not module or not function:
            raise StudyError(f"{where}: agent {agent!r} must be module:function")
    elif checkpoint is not None or "agent" in fields:
        raise StudyError(f"{where}: checkpoint and agent are for coplayer = \"agent\"")
    if dropout != "no" and coplayer == "none":
        raise StudyError(f"{where}: dropout {dropout!r} needs a co-player")
    return Trial(name=name, task=task, probe=probe, coplayer=coplayer, dropout=dropout,
                 length=length, seed=seed, recording=recording, checkpoint=checkpoint,
                 agent=agent, instructions=fields.get("instructions", ""))


def parse_study(data: dict, base: Path | None = None, path: str | None = None) -> Study:
    _check_unknown("study file", data, {"study", "trials"})
    head = data.get("study")
    if not isinstance(head, dict):
        raise StudyError("study file: a [study] table with name = ... is required")
    _check_unknown("[study]", head, _STUDY_KEYS)
    for key in set(_STUDY_TEXT) & set(head):
        _string("[study]", key, head[key])
    name = head.get("name")
    if name is None or not NAME.match(name):
        raise StudyError(f"[study]: name {name!r} must be 1-64 letters, digits, '_' or '-'")
    trials = data.get("trials")
    if not isinstance(trials, list) or not trials:
        raise StudyError("study file: at least one [[trials]] table is required")
    parsed = tuple(parse_trial(t, i, base) for i, t in enumerate(trials))
    names = [t.name for t in parsed]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise StudyError(f"study file: trial names must be unique; repeated: {duplicates}")
    max_playing = head.get("max_playing", DEFAULT_MAX_PLAYING)
    if isinstance(max_playing, bool) or not isinstance(max_playing, int) or \
            not 1 <= max_playing <= MAX_PLAYING_LIMIT:
        raise StudyError(f"[study]: max_playing {max_playing!r} must be a whole number of "
                         f"worlds in [1, {MAX_PLAYING_LIMIT}] (default {DEFAULT_MAX_PLAYING}"
                         ", what the project's 2-core machine holds)")
    out = head.get("out")
    if out is not None:
        if not out.strip():
            raise StudyError("[study]: out must be a folder, not an empty string")
        out = _resolve(base, out)
    return Study(name=name, trials=parsed, title=head.get("title", ""),
                 consent=head.get("consent", ""), instructions=head.get("instructions", ""),
                 path=path, max_playing=max_playing, out=out)


def load_study(path) -> Study:
    """Reads and checks a study file (StudyError says what is wrong)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as error:
        raise StudyError(f"{path}: not valid TOML: {error}") from None
    except FileNotFoundError:
        raise StudyError(f"study file {os.fspath(path)!r} does not exist (looked in "
                         f"{os.fspath(path.resolve().parent)}); give the path of a TOML "
                         "study file such as studies/example.toml") from None
    except IsADirectoryError:
        raise StudyError(f"study file {os.fspath(path)!r} is a folder; give the path of "
                         "a TOML study file such as studies/example.toml") from None
    except OSError as error:
        raise StudyError(f"study file {os.fspath(path)!r} cannot be read: "
                         f"{error.strerror or error}") from None
    return parse_study(data, base=path.resolve().parent, path=os.fspath(path))
