"""The one acting loop of training, for every launcher (Acme's environment loop shape).

A `TrainingWorld` is one simulated world in training: it asks the orchestrator for a
parameter set, builds that task, plays the set's episodes with the training actor (whose
adder writes replay), then plays the three training-CT episodes with the current policy
and reports their CT, and asks for the next set. `step()` advances it by one training
environment step, doing whichever of those comes next, so a launcher decides only how
many steps to take and when to stop:

  embedded (agent_mpo/run.py): the actor thread's worlds, until --steps;
  Ray (agent_mpo/distributed.py): each EnvWorker's worlds, in chunks.

Both act for config.envs_per_actor worlds at once (`TrainingWorlds`): every world takes
one step per round, and the decisions due in that round are one batched network step.

What a launcher keeps for itself goes through two small interfaces: `Orchestrator`
(next_assignment, report: a local agent_mpo.adr.Orchestrator or a Ray actor's proxy) and
`Progress` (counts steps, episodes and training-CT steps; says when to stop). Whatever
changes in acting (action repeat, batched worlds) changes here.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

import numpy as np

from agent_mpo.actor import ActorGroup
from agent_mpo.adr import Assignment, training_ct
from agent_mpo.config import MPOConfig


class Orchestrator(Protocol):
    def next_assignment(self) -> Assignment: ...

    def report(self, assignment: Assignment, ct: float | None) -> dict: ...


class Progress(Protocol):
    def stop_requested(self) -> bool:
        """True once the run is stopping: a training-CT set in progress is abandoned."""

    def count_step(self) -> None:
        """One training environment step was taken."""

    def count_episode(self, score: float, coplayer_in_lidar: float) -> None:
        """A training episode ended with `score`; the share of its steps with a co-player
        in the LIDAR."""

    def count_ct_step(self) -> None:
        """One training-CT step was taken (not training data)."""


class Stopped(Exception):
    """The run stopped during a training-CT episode; the set is not reported."""


def coplayer_in_lidar(observation) -> bool:
    """Whether some LIDAR ray's first hit is a co-player (channel 3 of the one-hot)."""
    return bool(np.max(observation["lidar"][..., 3]) > 0.5)


def load_training_env(config: MPOConfig, assignment: Assignment):
    """The suite's task for one parameter set, with the privileged goal readings when
    the configuration trains on them and the set's shaping when it has one."""
    from goalcycle_suite import suite
    env = suite.load("goalcycle", config.task, task_kwargs={
        "random": assignment.world_seed, **assignment.task_kwargs})
    return with_training_signals(env, config, assignment)


def with_training_signals(env, config: MPOConfig, assignment: Assignment):
    """`env` with the PRIVILEGED goal readings (wrappers.GoalSensor) when the config's
    next-goal head, recent-goals head or shaping needs them, and the set's shaping
    (agent_mpo.shaping) when assignment.shaping_scale > 0; `env` itself otherwise."""
    if not config.privileged_goal_signals:
        return env
    from goalcycle_suite.wrappers import GoalSensor
    env = GoalSensor(env)
    if assignment.shaping_scale > 0:
        from agent_mpo.shaping import ShapedTowardsNextGoal
        env = ShapedTowardsNextGoal(env, assignment.shaping_scale, config.discount)
    return env


class TrainingWorld:
    """One world of training: episodes of each parameter set, then its training CT."""

    def __init__(self, config: MPOConfig, actor, orchestrator: Orchestrator,
                 progress: Progress, make_ct_actor: Callable[[Assignment], Any],
                 make_env: Callable[[MPOConfig, Assignment], Any] | None = None):
        """`actor` acts in training (its adder writes replay); `make_ct_actor(assignment)`
        gives the actor of one of that set's training-CT episodes (the current policy);
        `make_env(config, assignment)` builds a set's training world (default: the
        suite's task; a diagnostic may wrap it, e.g. benchmarks/upper_bound.py)."""
        self._config = config
        self._make_env = make_env or load_training_env
        self._actor = actor
        self._orchestrator = orchestrator
        self._progress = progress
        self._make_ct_actor = make_ct_actor
        self._assignment: Assignment | None = None
        self._env = None
        self._timestep = None
        self._completed = 0
        self._score = 0.0
        self._seen = 0
        self._steps_in_episode = 0

    def step(self) -> None:
        """One training step; the episode, the task or the training CT as they come."""
        self.finish_step(self._actor.select_action(self.observation_to_act()))

    def observation_to_act(self):
        """The observation the next step acts on (starting a set or an episode first if
        one is due); `finish_step(action)` then takes the step."""
        if self._env is None:
            self._assignment = self._orchestrator.next_assignment()
            self._env = self._make_env(self._config, self._assignment)
            self._completed, self._timestep = 0, None
        if self._timestep is None or self._timestep.last():
            self._timestep = self._env.reset()
            self._actor.observe_first(self._timestep)
            self._score, self._seen, self._steps_in_episode = 0.0, 0, 0
        return self._timestep.observation

    def finish_step(self, action) -> None:
        """Steps the world with the actor's `action` for observation_to_act()'s
        observation; ends the episode, the set and its training CT as they come."""
        self._timestep = self._env.step(action)
        self._actor.observe(action, self._timestep)
        self._score += float(self._timestep.reward)
        self._seen += coplayer_in_lidar(self._timestep.observation)
        self._steps_in_episode += 1
        self._progress.count_step()
        if self._timestep.last():
            self._progress.count_episode(self._score, self._seen / self._steps_in_episode)
            self._completed += 1
            if self._completed == self._assignment.episodes:
                self._finish_set()

    def _finish_set(self) -> None:
        """Closes the set's world, measures its training CT and reports it."""
        assignment = self._assignment
        self.close()
        make_actor = lambda env: _CountingActor(self._make_ct_actor(assignment), self._progress)
        try:
            ct = training_ct(make_actor, self._config, assignment)
        except Stopped:
            return
        self._orchestrator.report(assignment, ct)

    def close(self) -> None:
        """Closes the current world (a new set starts at the next step)."""
        if self._env is not None:
            self._env.close()
        self._env, self._assignment, self._timestep = None, None, None


class TrainingWorlds:
    """config.envs_per_actor training worlds acting together: each world has its own
    actor (state, random stream, adder), and the worlds' decisions are taken in one
    batched network step (agent_mpo.actor.ActorGroup). One `step()` is one step of every
    world; a world whose set ends runs its training CT then, as it would alone."""

    def __init__(self, worlds: list[TrainingWorld], actors):
        if len(worlds) != len(actors):
            raise ValueError(f"{len(worlds)} worlds for {len(actors)} actors")
        self.worlds, self.actors = worlds, actors

    def step(self) -> None:
        actions = self.actors.select_actions([w.observation_to_act() for w in self.worlds])
        for world, action in zip(self.worlds, actions):
            world.finish_step(action)

    def update(self) -> None:
        """The actors take the newest parameters."""
        self.actors.update()

    def close(self) -> None:
        for world in self.worlds:
            world.close()


def training_worlds(config: MPOConfig, make_actor: Callable[[int], Any],
                    orchestrator: Orchestrator, progress: Progress,
                    make_ct_actor: Callable[[Assignment], Any],
                    make_env: Callable[[MPOConfig, Assignment], Any] | None = None
                    ) -> TrainingWorlds:
    """The launchers' acting: config.envs_per_actor worlds, the k-th acting with
    `make_actor(k)` (an agent_mpo.actor.Actor with its adder), deciding together."""
    actors = ActorGroup([make_actor(k) for k in range(config.envs_per_actor)])
    worlds = [TrainingWorld(config, actor, orchestrator, progress, make_ct_actor, make_env)
              for actor in actors.actors]
    return TrainingWorlds(worlds, actors)


class _CountingActor:
    """A training-CT actor: counts its steps and stops when the run stops, so that a
    stop is not held up by three episodes."""

    def __init__(self, actor, progress: Progress):
        self._actor, self._progress = actor, progress

    def observe_first(self, timestep):
        self._actor.observe_first(timestep)

    def select_action(self, observation):
        if self._progress.stop_requested():
            raise Stopped
        self._progress.count_ct_step()
        return self._actor.select_action(observation)

    def observe(self, action, next_timestep):
        self._actor.observe(action, next_timestep)
