"""One evaluation episode, fixed completely by an `EpisodeSpec`; scores read at set steps.

    spec = EpisodeSpec("five_goals", {"random": 900_000_000, "dropout": "half",
                                      "dropout_step": 900}, marks=(900, 1800))
    result = play(policy, spec)          # result.score(900, 1): the expert at step 900

The sections step through each episode themselves (rather than `loop.play_episode`) to
read every player's score at the `marks` (trial ends, the expert's 900th step) from the
task's snapshot. `play` is a module-level function of picklable arguments, so
`eval.parallel.run_jobs(play, [(policy, spec), ...], workers)` runs episodes in any
number of processes with the same results.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping, Sequence

from goalcycle_suite import probes, suite

from eval.common import PolicySpec
from eval.policies import factory


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """What one episode is: a suite task, its task_kwargs (with the "random" seed).

    marks: steps after which every player's score is read (the last step always is).
    record: an MCAP path to record the episode to (goalcycle_suite.recording).
    """

    task: str
    task_kwargs: tuple[tuple[str, Any], ...]
    marks: tuple[int, ...] = ()
    record: str | None = None

    def __init__(self, task: str, task_kwargs: Mapping[str, Any] | Sequence[tuple[str, Any]],
                 marks: Sequence[int] = (), record: str | None = None):
        items = dict(task_kwargs)
        if "random" not in items or isinstance(items["random"], bool) \
                or not isinstance(items["random"], int):
            raise ValueError(f"task_kwargs['random']={items.get('random')!r}: an evaluation "
                             "episode needs an integer seed that fixes its world")
        object.__setattr__(self, "task", task)
        object.__setattr__(self, "task_kwargs", tuple(sorted(items.items())))
        object.__setattr__(self, "marks", tuple(sorted({int(m) for m in marks})))
        object.__setattr__(self, "record", record)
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
        fields = {"task": self.task, "marks": self.marks, "record": self.record}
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
    return suite.load(suite.DOMAIN, spec.task, task_kwargs=spec.kwargs)


def play(policy: PolicySpec, spec: EpisodeSpec) -> EpisodeResult:
    """Plays one episode of `policy` as `spec` says; the scores at its marks."""
    env = build_env(spec)
    recorder = None
    if spec.record:
        from goalcycle_suite.recording import RecordingEnvironment
        os.makedirs(os.path.dirname(os.path.abspath(spec.record)), exist_ok=True)
        stem = os.path.splitext(spec.record)[0]
        recorder = RecordingEnvironment(
            env, stem + ".part{episode}.mcap", source=f"eval: {policy.label}",
            metadata={"policy": policy.label, "policy_kind": policy.kind,
                      "policy_source": policy.source, "task": spec.task,
                      "task_kwargs": repr(spec.kwargs)})
        env = recorder
    try:
        actor = factory(policy)(env)
        length = env.task.params.episode_length
        marks = set(spec.marks) | {length}
        timestep = env.reset()
        actor.observe_first(timestep)
        scores, visible_steps, last_visible, step = [], 0, 0, 0
        while not timestep.last():
            action = actor.select_action(timestep.observation)
            timestep = env.step(action)
            actor.observe(action, timestep)
            step += 1
            if timestep.observation["avatar_visible"] > 0.5:
                visible_steps += 1
                last_visible = step
            if step in marks:
                snapshot = env.task.snapshot(env.physics)
                assert snapshot.step == step, (snapshot.step, step)
                scores.append((step, tuple(float(p.score) for p in snapshot.players)))
        snapshot = env.task.snapshot(env.physics)
        crossings, num_goals = int(snapshot.crossings), len(snapshot.goal_positions)
    finally:
        env.close()
    path = None
    if recorder is not None and recorder.paths:
        os.replace(recorder.paths[-1], spec.record)
        path = spec.record
    return EpisodeResult(seed=spec.seed, length=length, scores=tuple(scores),
                         visible_steps=visible_steps, last_visible_step=last_visible,
                         crossings=crossings, num_goals=num_goals, recording=path)


def check_seed(seed: int) -> int:
    """`seed` itself, checked to be a valid evaluation world seed (>= 0, below the probes'
    reserved range); for sections that build their own worlds from seed_base + offset."""
    if seed < 0:
        raise ValueError(f"seed {seed}: evaluation seeds must be >= 0 (check seed_base)")
    try:
        return probes.check_training_seed(seed)
    except ValueError:
        raise ValueError(f"seed {seed} lies in the probes' reserved range; seed_base must "
                         f"leave room below {probes.PROBE_SEED_MIN}") from None


def eval_seed(seed_base: int, offset: int) -> int:
    """A held-out evaluation seed: `seed_base + offset`, checked to lie below the probes'
    reserved range (goalcycle_suite.probes.PROBE_SEED_MIN)."""
    seed = int(seed_base) + int(offset)
    if seed < 0:
        raise ValueError(f"seed_base={seed_base}: evaluation seeds must be >= 0")
    try:
        return probes.check_training_seed(seed)
    except ValueError:
        raise ValueError(f"seed_base={seed_base}: the evaluation seed {seed} lies in the probes' "
                         f"reserved range; seed_base must leave room below "
                         f"{probes.PROBE_SEED_MIN}") from None


def record_path(out_dir: str, name: str) -> str:
    """Where a section's recording `name` goes: <out_dir>/recordings/<name>.mcap."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
    return os.path.join(out_dir, "recordings", safe + ".mcap")
