"""One typed description of a world to play: `WorldSpec`, and `build_env(spec)`.

    from goalcycle_suite.world import WorldSpec, build_env
    env = build_env(WorldSpec(task="five_goals", seed=3, coplayer="bot", dropout="half"))
    env = build_env(WorldSpec(probe="empty_4goal_c0_a", coplayer="replay"))
    env = build_env(WorldSpec(task="five_goals", coplayer="agent",
                              agent="agent_mpo:load_actor", agent_path="runs/medal"))

The desktop window (`viewing.play`, from its command line) and the browser study
(`study.world`, from a study file's trial) describe their worlds with it. It builds
through the registry's own core (`suite.task_params` and `suite.build_environment`,
what `suite.load` calls), and `spec.task_kwargs()` are the `suite.load` task_kwargs of
the same world, so `suite.load(suite.DOMAIN, spec.suite_task, task_kwargs=...)` builds
it too (an agent co-player aside: that is a controller, see below).

A world is a suite task (`task`, optionally with a seed) or a probe (`probe`: its own
task, overrides and reserved seed, goalcycle_suite.probes). Its co-player is "none",
"bot" (the expert bot), "replay" (a recorded player: `recording`, by default a probe's
shipped demonstration) or "agent" (a trained agent: `agent`, a "module:function"
returning an Acme-style actor, called with `agent_path` when given).

The agent co-player is the one thing the suite cannot name: the factory's module is
imported by name (`importlib`) only when `build_env` builds an agent world, so
`goalcycle_suite` never imports the agent package (tests/test_layers.py) unless a world
has an agent co-player.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Mapping

from goalcycle_suite import probes, suite
from goalcycle_suite.coplayers import ActorCoPlayer
from goalcycle_suite.environment import GoalCycleEnvironment
from goalcycle_suite.params import DROPOUT_SCHEMES, RANGES, TaskParams
from goalcycle_suite.seeds import PROBE_SEED_MAX

COPLAYERS = ("none", "bot", "replay", "agent")
# TaskParams fields a spec names with its own fields (overrides may not set them).
OWN_FIELDS = ("coplayer", "dropout", "episode_length", "replay_path")


class WorldSpecError(ValueError):
    """A world that cannot be built (the message names the parameter, its value and what
    is allowed)."""


def _whole(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, int)


@dataclasses.dataclass(frozen=True)
class WorldSpec:
    """A world to play: its task or probe, seed, TaskParams overrides and co-player.

    task: a suite task (suite.TASKS), or probe: a probe (probes.PROBES); exactly one.
    seed: a task world's seed (`task_kwargs["random"]`; None: a fresh one); a probe has
      its own.
    episode_length, dropout: None keeps the task's (the probe's) own.
    coplayer: "none", "bot", "replay" or "agent".
    recording: replay: the MCAP recording to replay (default for a probe: its shipped
      demonstration; a task needs one).
    agent, agent_path: agent: the "module:function" returning an actor, and its argument
      (None: called without one).
    overrides: other TaskParams fields, (name, value) pairs (a mapping is accepted).
    """

    task: str | None = None
    probe: str | None = None
    seed: int | None = None
    episode_length: int | None = None
    coplayer: str = "none"
    dropout: str | None = None
    recording: str | None = None
    agent: str | None = None
    agent_path: str | None = None
    overrides: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self):
        if isinstance(self.overrides, Mapping):
            object.__setattr__(self, "overrides", tuple(self.overrides.items()))
        else:
            object.__setattr__(self, "overrides", tuple(tuple(p) for p in self.overrides))
        self._validate()

    def _fail(self, message: str):
        raise WorldSpecError(f"WorldSpec.{message}")

    def _validate(self) -> None:
        if (self.task is None) == (self.probe is None):
            self._fail(f"task={self.task!r}, probe={self.probe!r}: give exactly one of task "
                       "(a suite task) or probe")
        if self.task is not None and self.task not in suite.TASKS:
            self._fail(f"task={self.task!r} is not a suite task; the tasks are "
                       f"{sorted(suite.TASKS)}")
        if self.probe is not None and self.probe not in probes.PROBES:
            self._fail(f"probe={self.probe!r} is not a probe; the probes are "
                       f"{sorted(probes.PROBES)}")
        if self.seed is not None:
            if self.probe is not None:
                self._fail(f"seed={self.seed!r}: a probe has its own world and seed; seed is "
                           "for tasks")
            if not _whole(self.seed) or not 0 <= self.seed <= PROBE_SEED_MAX:
                self._fail(f"seed={self.seed!r} must be None or an integer in "
                           f"[0, {PROBE_SEED_MAX}]")
        if self.episode_length is not None:
            low, high = RANGES["episode_length"]
            if not _whole(self.episode_length) or not low <= self.episode_length <= high:
                self._fail(f"episode_length={self.episode_length!r} must be None or a whole "
                           f"number of steps in [{low}, {high}]")
        if self.coplayer not in COPLAYERS:
            self._fail(f"coplayer={self.coplayer!r} is not one of {COPLAYERS}")
        if self.dropout is not None and self.dropout not in DROPOUT_SCHEMES:
            self._fail(f"dropout={self.dropout!r} is not None or one of {DROPOUT_SCHEMES}")
        if self.recording is not None:
            if self.coplayer != "replay":
                self._fail(f"recording={self.recording!r} is for coplayer='replay', not "
                           f"coplayer={self.coplayer!r}")
            if not isinstance(self.recording, str) or not self.recording:
                self._fail(f"recording={self.recording!r} must be a path (a string)")
        elif self.coplayer == "replay" and self.probe is None:
            self._fail(f"recording=None: a replay co-player in task {self.task!r} needs a "
                       "recording (a probe replays its own demonstration by default)")
        if self.coplayer == "agent":
            module, _, function = (self.agent or "").partition(":")
            if not isinstance(self.agent, str) or not module or not function:
                self._fail(f"agent={self.agent!r} must be 'module:function' (a function "
                           "returning an actor, e.g. 'agent_mpo:load_actor') for "
                           "coplayer='agent'")
        elif self.agent is not None or self.agent_path is not None:
            self._fail(f"agent={self.agent!r}, agent_path={self.agent_path!r} are for "
                       f"coplayer='agent', not coplayer={self.coplayer!r}")
        fields = TaskParams.field_names()
        for pair in self.overrides:
            if len(pair) != 2 or not isinstance(pair[0], str):
                self._fail(f"overrides={self.overrides!r} must be (name, value) pairs")
            name = pair[0]
            if name in OWN_FIELDS:
                self._fail(f"overrides name {name!r}: the spec has its own field for it "
                           f"(the spec's fields for TaskParams are {OWN_FIELDS})")
            if name not in fields:
                self._fail(f"overrides name {name!r}, not a TaskParams field; the fields are "
                           f"{[f for f in fields if f not in OWN_FIELDS]}")
        names = [name for name, _ in self.overrides]
        if len(set(names)) != len(names):
            self._fail(f"overrides={self.overrides!r} name a field twice")

    @property
    def name(self) -> str:
        """The probe's or the task's name."""
        return self.probe or self.task

    @property
    def suite_task(self) -> str:
        """The suite task the world is built from (a probe's own task)."""
        return probes.get_probe(self.probe).task if self.probe is not None else self.task

    def task_kwargs(self) -> dict[str, Any]:
        """The `suite.load` task_kwargs of this world (an agent co-player's avatar is a
        "bot" one, which `build_env` gives to the agent's controller)."""
        if self.probe is not None:
            kwargs = probes.get_probe(self.probe).task_kwargs()  # its seed and overrides
        else:
            kwargs = {} if self.seed is None else {"random": self.seed}
        kwargs.update(self.overrides)
        kwargs["coplayer"] = "bot" if self.coplayer == "agent" else self.coplayer
        if self.coplayer == "replay":
            kwargs["replay_path"] = (self.recording if self.recording is not None else
                                     str(probes.get_probe(self.probe).demonstration_path))
            kwargs.setdefault("replay_player", 0)
        if self.episode_length is not None:
            kwargs["episode_length"] = self.episode_length
        if self.dropout is not None:
            kwargs["dropout"] = self.dropout
        return kwargs

    def params(self) -> TaskParams:
        """The world's TaskParams (validated)."""
        kwargs = self.task_kwargs()
        kwargs.pop("random", None)
        return suite.task_params(self.suite_task, **kwargs)


class AgentCoPlayer(ActorCoPlayer):
    """Drives a co-player avatar with one Acme-style actor instance (a trained agent)
    from its own observations: its LIDAR, its AVATAR sensor (nearest other player) and
    its reward (`coplayers.ActorCoPlayer` with the same actor every episode).

    `bind(env)` is kept for callers that have it; the task attaches itself.
    """

    def __init__(self, actor):
        super().__init__(lambda view: actor)
        self.actor = actor

    def bind(self, env) -> "AgentCoPlayer":
        return self


def load_factory(spec: str):
    """The function `spec` ("module:function") names, its module imported only now."""
    module, _, name = spec.partition(":")
    if not name:
        raise ValueError(f"--agent {spec!r} must be module:function")
    return getattr(importlib.import_module(module), name)


def agent_coplayer(spec: WorldSpec) -> AgentCoPlayer:
    """The agent co-player of an agent world: its factory called with agent_path (or
    without an argument when there is none)."""
    factory = load_factory(spec.agent)
    return AgentCoPlayer(factory(spec.agent_path) if spec.agent_path else factory())


def build_env(spec: WorldSpec, environment_kwargs: Mapping[str, Any] | None = None
              ) -> GoalCycleEnvironment:
    """The environment of `spec`, not reset (a probe's world is its first episode)."""
    if not isinstance(spec, WorldSpec):
        raise TypeError(f"build_env takes a WorldSpec, not {type(spec).__name__}")
    agent = agent_coplayer(spec) if spec.coplayer == "agent" else None
    kwargs = spec.task_kwargs()
    random_state = kwargs.pop("random", None)
    params = suite.task_params(spec.suite_task, **kwargs)
    env = suite.build_environment(params, random_state, None if agent is None else [agent],
                                  environment_kwargs)
    if agent is not None:
        agent.bind(env)
    return env
