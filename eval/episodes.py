"""One evaluation episode, fixed completely by an `EpisodeSpec`; scores read at set steps.

    spec = EpisodeSpec("five_goals", {"random": 900_000_000, "dropout": "half",
                                      "dropout_step": 900}, marks=(900, 1800))
    result = play(policy, spec)          # result.score(900, 1): the expert at step 900

`run_episode(policy, env, observer, record=...)` is the one episode loop of every
section: it builds the policy's actor, optionally records the episode to MCAP, and calls
the observer's hooks (`EpisodeObserver`) so that each section reads what it needs (here
every player's score at the `marks`, in fidelity the goal entries, in neural the
beliefs) from the task's snapshot. `play` is a module-level function of picklable
arguments, so `eval.parallel.run_jobs(play, [(policy, spec), ...], workers)` runs
episodes in any number of processes with the same results.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping, Sequence

from goalcycle_suite import suite
from goalcycle_suite.snapshot import Snapshot

from eval.common import PolicySpec, file_tag
from eval.policies import factory


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """What one episode is: a suite task, its task_kwargs (with the "random" seed).

    marks: steps after which every player's score is read (the last step always is).
    record: an MCAP path to record the episode to (goalcycle_suite.recording).
    expert: an agent checkpoint (file or logdir) whose agent drives the first co-player
      instead of the bot (agent_mpo.expert_coplayer), or None.
    """

    task: str
    task_kwargs: tuple[tuple[str, Any], ...]
    marks: tuple[int, ...] = ()
    record: str | None = None
    expert: str | None = None

    def __init__(self, task: str, task_kwargs: Mapping[str, Any] | Sequence[tuple[str, Any]],
                 marks: Sequence[int] = (), record: str | None = None,
                 expert: str | None = None):
        items = dict(task_kwargs)
        if "random" not in items or isinstance(items["random"], bool) \
                or not isinstance(items["random"], int):
            raise ValueError(f"task_kwargs['random']={items.get('random')!r}: an evaluation "
                             "episode needs an integer seed that fixes its world")
        object.__setattr__(self, "task", task)
        object.__setattr__(self, "task_kwargs", tuple(sorted(items.items())))
        object.__setattr__(self, "marks", tuple(sorted({int(m) for m in marks})))
        object.__setattr__(self, "record", record)
        object.__setattr__(self, "expert", None if expert is None else os.fspath(expert))
        params = self.params  # validates the task and every field now, not in a worker
        for mark in self.marks:
            if not 1 <= mark <= params.episode_length:
                raise ValueError(f"mark {mark} is outside the episode's steps "
                                 f"[1, {params.episode_length}]")

    @property
    def kwargs(self) -> dict[str, Any]:
        return dict(self.task_kwargs)

    @property
    def seed(self) -> int:
        return int(self.kwargs["random"])

    @property
    def params(self):
        kwargs = self.kwargs
        kwargs.pop("random")
        return suite.task_params(self.task, **kwargs)

    def replace(self, **changes: Any) -> "EpisodeSpec":
        """A copy with task_kwargs entries changed (keys of TaskParams) or fields (marks,
        record, task)."""
        fields = {"task": self.task, "marks": self.marks, "record": self.record,
                  "expert": self.expert}
        kwargs = self.kwargs
        for key, value in changes.items():
            if key in fields:
                fields[key] = value
            else:
                kwargs[key] = value
        return EpisodeSpec(fields.pop("task"), kwargs, **fields)


@dataclasses.dataclass(frozen=True)
class EpisodeResult:
    """scores: {step: (score of every player)} at the spec's marks and the last step.

    visible_steps: steps after which the co-players were visible (the dropout check);
    crossings and num_goals: the game that was played.
    """

    seed: int
    length: int
    scores: tuple[tuple[int, tuple[float, ...]], ...]
    visible_steps: int
    last_visible_step: int
    crossings: int
    num_goals: int
    recording: str | None = None

    def score(self, step: int, player: int = 0) -> float:
        table = dict(self.scores)
        if step not in table:
            raise KeyError(f"no score read at step {step}; marks are {sorted(table)}")
        row = table[step]
        if player >= len(row):
            return float("nan")  # no such co-player (coplayer="none")
        return row[player]

    @property
    def final(self) -> tuple[float, ...]:
        return dict(self.scores)[self.length]


def build_env(spec: EpisodeSpec):
    kwargs = spec.kwargs
    if spec.expert is not None:
        from eval.policies import expert_controllers
        kwargs["coplayer_controllers"] = expert_controllers(spec.expert, spec.params)
    return suite.load(suite.DOMAIN, spec.task, task_kwargs=kwargs)


class EpisodeObserver:
    """What a section reads from an episode while `run_episode` plays it (no-op hooks).

    started(env, actor): the actor is built, the episode not yet reset.
    reset(env, timestep): after the reset, in state 0.
    acted(env, actor, step): the actor chose its action in state `step`, not yet taken.
    stepped(env, timestep, step): after the step into state `step` (1, 2, ...).
    """

    def started(self, env, actor) -> None:
        pass

    def reset(self, env, timestep) -> None:
        pass

    def acted(self, env, actor, step: int) -> None:
        pass

    def stepped(self, env, timestep, step: int) -> None:
        pass


@dataclasses.dataclass(frozen=True)
class PlayedEpisode:
    """The last state's snapshot, the steps played and the recording (None: not recorded)."""

    snapshot: Snapshot
    steps: int
    recording: str | None


def run_episode(policy: PolicySpec, env, observer: EpisodeObserver | None = None, *,
                record: str | None = None, source: str = "eval",
                metadata: Mapping[str, str] | None = None,
                sample_seed: int | None = None) -> PlayedEpisode:
    """Plays one episode of `policy` in `env` (closed afterwards), calling the observer.

    sample_seed: None, the agent acts with its policy's mean; an integer, an agent
    checkpoint samples its actions as in training from a generator seeded with it (the
    same seed, the same episode). Reference policies take None.

    record: an MCAP path; the episode is recorded there (goalcycle_suite.recording) with
    `source` and the policy's fields plus `metadata` as the recording's metadata. An
    agent checkpoint's recording also carries its belief after each decision
    (agent_mpo.belief_of: the attention head's co-player position, the mean action, the
    value, and the units policy.belief_neurons) on the /belief/* topics.
    """
    observer = EpisodeObserver() if observer is None else observer
    recorder = None
    try:
        if record:
            from goalcycle_suite.recording import RecordingEnvironment
            os.makedirs(os.path.dirname(os.path.abspath(record)), exist_ok=True)
            recorder = RecordingEnvironment(
                env, os.path.splitext(record)[0] + ".part{episode}.mcap", source=source,
                metadata={"policy": policy.label, "policy_kind": policy.kind,
                          "policy_source": policy.source, **dict(metadata or {})})
            env = recorder
        if sample_seed is None:
            actor = factory(policy)(env)
        else:
            actor = factory(policy, sampled=True)(env, seed=int(sample_seed))
        belief_of = None
        if recorder is not None and policy.kind == "checkpoint":
            import agent_mpo
            belief_of = agent_mpo.belief_of
        observer.started(env, actor)
        timestep = env.reset()
        actor.observe_first(timestep)
        observer.reset(env, timestep)
        step = 0
        while not timestep.last():
            action = actor.select_action(timestep.observation)
            if belief_of is not None:
                belief = belief_of(actor, env.task.snapshot(env.physics), policy.belief_neurons)
                if belief is not None:
                    recorder.record_belief(belief)
            observer.acted(env, actor, step)
            timestep = env.step(action)
            actor.observe(action, timestep)
            step += 1
            observer.stepped(env, timestep, step)
        snapshot = env.task.snapshot(env.physics)
    finally:
        env.close()
    path = None
    if recorder is not None and recorder.paths:
        os.replace(recorder.paths[-1], record)
        path = record
    return PlayedEpisode(snapshot, step, path)


class _ScoreReader(EpisodeObserver):
    """Every player's score at the marks and the last step; the co-players' visibility."""

    def __init__(self, marks: Sequence[int]):
        self.marks = set(marks)
        self.scores: list[tuple[int, tuple[float, ...]]] = []
        self.visible_steps = self.last_visible = 0

    def started(self, env, actor) -> None:
        self.length = env.task.params.episode_length
        self.marks.add(self.length)

    def stepped(self, env, timestep, step: int) -> None:
        if timestep.observation["avatar_visible"] > 0.5:
            self.visible_steps += 1
            self.last_visible = step
        if step in self.marks:
            snapshot = env.task.snapshot(env.physics)
            assert snapshot.step == step, (snapshot.step, step)
            self.scores.append((step, tuple(float(p.score) for p in snapshot.players)))


def play(policy: PolicySpec, spec: EpisodeSpec) -> EpisodeResult:
    """Plays one episode of `policy` as `spec` says; the scores at its marks."""
    reader = _ScoreReader(spec.marks)
    played = run_episode(policy, build_env(spec), reader, record=spec.record,
                         source=f"eval: {policy.label}",
                         metadata={"task": spec.task, "task_kwargs": repr(spec.kwargs)})
    snapshot = played.snapshot
    return EpisodeResult(seed=spec.seed, length=reader.length, scores=tuple(reader.scores),
                         visible_steps=reader.visible_steps,
                         last_visible_step=reader.last_visible,
                         crossings=int(snapshot.crossings),
                         num_goals=len(snapshot.goal_positions), recording=played.recording)


def record_path(out_dir: str, name: str) -> str:
    """Where a section's recording `name` goes: <out_dir>/recordings/<name>.mcap."""
    return os.path.join(out_dir, "recordings", file_tag(name) + ".mcap")
