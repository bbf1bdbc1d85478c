"""The paper's cultural transmission (CT) metric.

    CT = 1/2 (A_full - A_solo) / E + 1/2 (A_half - A_solo) / E

E: the expert's score with no dropout; A_full, A_solo, A_half: the agent's scores with
the expert present all episode ("no" dropout), never ("full") and for the first half
("half"). An independent agent scores CT ~ 0, a pure follower ~ 0.75, and an agent that
follows and then remembers ~ 1.

`measure_ct(..., dropout="probabilistic")` measures the same formula in the paper's
probabilistic setting: the third episode's expert flips between visible and hidden with
the task's `dropout_probability` at every step (20/1800 by default, the paper's ADR
start) all episode instead of leaving at the half; A_half is then that episode's score.
A follower without memory loses the trail each time the expert hides and finds it again
only by chance, so it keeps much less than the share of steps the expert is visible for.

Beside CT, `CTResult.retention` says how much of what the expert brings an agent keeps
once the expert has gone (the paper's memorisation; the paper gives no such number): the
ratio (A_half - A_solo) / (A_full - A_solo) of the scores over the steps after the half
episode's switch (TaskParams.half_switch_step: floor(N/2) or the task's dropout_step).
It is 1 for an agent that goes on as if the expert were still there, 0 for one that
falls back to what it does alone, and negative for one that does worse than alone.

`run_jobs` is the process pool that measure_ct's seeds and eval's sections (through
eval.parallel) run their episodes in.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import multiprocessing
import os
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Sequence

import numpy as np
import tqdm

from goalcycle_suite import suite
from goalcycle_suite.loop import play_episode


def cultural_transmission(expert: float, full: float, solo: float, half: float) -> float:
    """The paper's CT metric for one task; the expert's score must be positive."""
    values = {"expert": expert, "full": full, "solo": solo, "half": half}
    for name, value in values.items():
        if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
            raise ValueError(f"{name}={value!r} must be a finite number")
    if expert <= 0:
        raise ValueError(f"expert={expert!r}: CT needs the expert's score E > 0 "
                         "(an expert that scores nothing demonstrates nothing)")
    return 0.5 * (full - solo) / expert + 0.5 * (half - solo) / expert


@dataclasses.dataclass(frozen=True)
class SeedResult:
    """One world's scores; the *_after ones count only the steps after the half
    episode's switch (the same steps in all three episodes)."""
    seed: int
    expert: float
    full: float
    solo: float
    half: float
    ct: float
    full_after: float
    solo_after: float
    half_after: float


@dataclasses.dataclass(frozen=True)
class CTResult:
    """CT averaged over seeds (the paper's uniform average over tasks), with the parts;
    `dropout` is the third episode's scheme ("half", or "probabilistic": then `half` is
    that episode's score)."""

    ct: float
    expert: float
    full: float
    solo: float
    half: float
    per_seed: tuple[SeedResult, ...]
    dropout: str = "half"

    @property
    def ct_std(self) -> float:
        return float(np.std([s.ct for s in self.per_seed]))

    def _mean(self, field: str) -> float:
        return float(np.mean([getattr(s, field) for s in self.per_seed]))

    @property
    def full_after(self) -> float:
        return self._mean("full_after")

    @property
    def solo_after(self) -> float:
        return self._mean("solo_after")

    @property
    def half_after(self) -> float:
        return self._mean("half_after")

    @property
    def retention(self) -> float:
        """(A_half - A_solo) / (A_full - A_solo) over the steps after the switch, from
        the means over seeds; NaN where the expert's presence gained nothing there, and in
        the probabilistic setting (its expert is never gone for good)."""
        if self.dropout != "half":
            return float("nan")
        gain = self.full_after - self.solo_after
        return (self.half_after - self.solo_after) / gain if gain > 0 else float("nan")


class EpisodeScores(NamedTuple):
    focal: float        # the focal player's score
    expert: float       # the first co-player's score (NaN without co-players)
    focal_after: float  # the focal player's score over the steps after the half switch


class _ScoreAfter:
    """The actor, passed through, summing the focal rewards of steps t > after_step."""

    def __init__(self, actor, after_step: int):
        self._actor, self._after_step = actor, after_step
        self.steps, self.score = 0, 0.0

    def observe_first(self, timestep):
        self._actor.observe_first(timestep)

    def select_action(self, observation):
        return self._actor.select_action(observation)

    def observe(self, action, timestep):
        self._actor.observe(action, timestep)
        self.steps += 1
        if self.steps > self._after_step:
            self.score += float(timestep.reward)


def run_episode(make_actor, task: str, seed: int, task_kwargs: Mapping[str, Any]) -> EpisodeScores:
    """One episode; the focal player's score, the first co-player's, and the focal
    player's over the steps after the half dropout's switch (TaskParams.half_switch_step)."""
    env = suite.load("goalcycle", task, task_kwargs={**task_kwargs, "random": seed})
    try:  # closed even when the actor stops the episode by raising
        actor = _ScoreAfter(make_actor(env), env.task.params.half_switch_step)
        play_episode(env, actor)
        players = env.task.snapshot(env.physics).players
    finally:
        env.close()
    expert = players[1].score if len(players) > 1 else float("nan")
    return EpisodeScores(players[0].score, expert, actor.score)


def _seed_result(make_actor, task, seed, task_kwargs, dropout="half") -> SeedResult:
    kwargs = dict(task_kwargs or {})
    kwargs.setdefault("coplayer", "bot")
    # The same seed gives the same world, game and bot in all three episodes.
    full = run_episode(make_actor, task, seed, {**kwargs, "dropout": "no"})
    solo = run_episode(make_actor, task, seed, {**kwargs, "dropout": "full"})
    half = run_episode(make_actor, task, seed, {**kwargs, "dropout": dropout})
    expert = full.expert
    if expert <= 0:
        raise ValueError(f"task {task!r} seed {seed}: the expert scored {expert}; CT needs E > 0")
    return SeedResult(seed, expert, full.focal, solo.focal, half.focal,
                      cultural_transmission(expert, full.focal, solo.focal, half.focal),
                      full.focal_after, solo.focal_after, half.focal_after)


CT_DROPOUTS = ("half", "probabilistic")  # the third episode's schemes measure_ct takes


def measure_ct(make_actor: Callable, task: str = "five_goals", seeds: Iterable[int] = range(8),
               task_kwargs: Mapping[str, Any] | None = None, workers: int = 1,
               dropout: str = "half") -> CTResult:
    """CT of the actors `make_actor(env)` builds, on `task`, one world per seed; the third
    episode's expert follows `dropout` ("half": the paper's CT; "probabilistic": the
    paper's probabilistic setting, at the task's `dropout_probability` all episode, so
    `task_kwargs` may not set a dropout_step).

    `make_actor(env)` is called once per episode with the env it will play in and returns
    an Acme-style actor (observe_first, select_action, observe). With workers > 1 the
    seeds run in separate processes (make_actor must then be picklable); every episode
    is fixed by its seed, so the result does not depend on the number of workers.
    """
    if dropout not in CT_DROPOUTS:
        raise ValueError(f"dropout={dropout!r}: CT's third episode is one of {CT_DROPOUTS}")
    dropout_step = (task_kwargs or {}).get("dropout_step")
    if dropout == "probabilistic" and dropout_step is not None:
        raise ValueError(f"task_kwargs dropout_step={dropout_step!r} with dropout="
                         "'probabilistic': the probabilistic setting's expert flips all "
                         "episode, and a dropout_step would hide it for good after that "
                         "step; leave dropout_step out (None)")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must name at least one seed")
    results = run_jobs(_seed_result, [(make_actor, task, s, task_kwargs, dropout)
                                      for s in seeds], workers, progress=False)
    mean = lambda field: float(np.mean([getattr(r, field) for r in results]))
    return CTResult(ct=mean("ct"), expert=mean("expert"), full=mean("full"), solo=mean("solo"),
                    half=mean("half"), per_seed=tuple(results), dropout=dropout)


# ---- the process pool ---------------------------------------------------------------


def default_workers() -> int:
    """The cores this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


def _one_blas_thread() -> None:
    """A pool worker's BLAS at one thread, for the worker's life: OpenBLAS's default
    threads gain nothing on one observation at a time and wait for cores the other workers
    hold (acting about 5x slower on a busy 2-core machine)."""
    import threadpoolctl
    global _BLAS_LIMIT
    _BLAS_LIMIT = threadpoolctl.threadpool_limits(limits=1, user_api="blas")


_BLAS_LIMIT = None  # the worker's limit, kept for the worker's life


def run_jobs(function: Callable[..., Any], jobs: Sequence[tuple], workers: int = 1,
             progress: bool = True, description: str = "episodes") -> list[Any]:
    """[function(*job) for job in jobs], in order, in `workers` processes (spawned).

    Every job is a picklable function and arguments that fix its episode completely (its
    world seed among them), so 1 or N processes give the same results in the same order.
    With one worker or one job everything runs in this process (its settings untouched);
    the worker processes, which the pool owns, each use one BLAS thread
    (`_one_blas_thread`), since their episodes multiply one observation at a time.
    """
    if workers < 1:
        raise ValueError(f"workers={workers!r} must be >= 1")
    jobs = list(jobs)
    bar = tqdm.tqdm(total=len(jobs), desc=description, disable=not progress, leave=False,
                    dynamic_ncols=True)
    try:
        if workers == 1 or len(jobs) <= 1:
            results = []
            for job in jobs:
                results.append(function(*job))
                bar.update(1)
            return results
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(min(workers, len(jobs)),
                                                    mp_context=context,
                                                    initializer=_one_blas_thread) as pool:
            futures = [pool.submit(function, *job) for job in jobs]
            for _ in concurrent.futures.as_completed(futures):
                bar.update(1)
            return [f.result() for f in futures]
    finally:
        bar.close()
