"""What both launchers' drivers share: the score window, the log row, when a log row and
a checkpoint are due, and the progress bar's text.

The embedded run's main thread (agent_mpo/run.py) and the Ray driver
(agent_mpo/distributed.py) count the same things and write the same rows to log.jsonl
(the Ray driver adds `worker_restarts`, the embedded run `wall_seconds`), so that
agent_mpo.plots reads either run's log, and either mode resumes the other's runs.
"""

from __future__ import annotations

import time

import numpy as np

SCORE_WINDOW = 20               # the last episodes `score` and `acting_coplayer_in_lidar` average
PARAMETER_REFRESH_STEPS = 100   # an actor's steps between taking the learner's newest parameters


class ScoreWindow:
    """The last SCORE_WINDOW episodes' scores and shares of steps with a co-player in the
    LIDAR. Each add replaces the lists (never mutates them), so that another thread may
    read `scores` and `coplayer_in_lidar` without a lock."""

    def __init__(self):
        self.scores: list[float] = []
        self.coplayer_in_lidar: list[float] = []

    def add(self, scores, coplayer_in_lidar) -> None:
        self.scores = (self.scores + list(scores))[-SCORE_WINDOW:]
        self.coplayer_in_lidar = (self.coplayer_in_lidar
                                  + list(coplayer_in_lidar))[-SCORE_WINDOW:]

    def score(self) -> float:
        """The mean score over the window (NaN before the first episode)."""
        return _mean(self.scores)

    def coplayer_seen(self) -> float:
        """The mean share of steps with a co-player in the LIDAR over the window (NaN
        before the first episode)."""
        return _mean(self.coplayer_in_lidar)


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


class Clock:
    """The driver's clock: steps per second since it started, and when the next log row
    (every `log_every` seconds) and checkpoint (every `checkpoint_every`) are due."""

    def __init__(self, start_steps: int, log_every: float, checkpoint_every: float):
        self.start_steps, self.start_time = start_steps, time.time()
        self.log_every, self.checkpoint_every = log_every, checkpoint_every
        self.last_log = self.last_checkpoint = time.time()

    def steps_per_second(self, steps: int, now: float) -> float:
        return (steps - self.start_steps) / max(now - self.start_time, 1e-9)

    def log_due(self, now: float, force: bool = False) -> bool:
        """Whether a row is due now (or `force`d); if so, the next one is log_every on."""
        if force or now - self.last_log >= self.log_every:
            self.last_log = now
            return True
        return False

    def checkpoint_due(self, now: float) -> bool:
        """Whether a checkpoint is due now; if so, the next one is checkpoint_every on."""
        if now - self.last_checkpoint >= self.checkpoint_every:
            self.last_checkpoint = now
            return True
        return False


def log_row(env_steps: int, learner_steps: int, episodes: int, score: float,
            coplayer_seen: float, steps_per_second: float, metrics: dict, orchestrator: dict,
            moved: list, before_metrics: dict | None = None,
            after_orchestrator: dict | None = None) -> dict:
    """One row of log.jsonl: the counts, the window's score and coplayer share, the
    learner's metrics, the orchestrator's scalars and, when an ADR boundary moved since the
    last row, `adr_moved`. `before_metrics` and `after_orchestrator` are a launcher's own
    scalars, in those places of the row."""
    row = {"env_steps": env_steps, "learner_steps": learner_steps, "episodes": episodes,
           "score": score, "acting_coplayer_in_lidar": coplayer_seen,
           "steps_per_second": steps_per_second, **(before_metrics or {}),
           **metrics, **orchestrator, **(after_orchestrator or {})}
    if moved:
        row["adr_moved"] = moved
    return row


def progress_bar(total: int, initial: int):
    """The progress bar both launchers show (tqdm)."""
    import tqdm
    return tqdm.tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)


def show_progress(bar, steps: int, score: float, orchestrator: dict, learner_steps: int,
                  metrics: dict, refresh: bool = True) -> None:
    """Moves `bar` to `steps` and shows the score, the training CT, the learner's steps
    and its critic and policy losses."""
    bar.update(steps - bar.n)
    bar.set_postfix(score=f"{score:.1f}", ct=f"{orchestrator.get('training_ct', float('nan')):.2f}",
                    learner=learner_steps,
                    critic=f"{metrics.get('critic_loss', float('nan')):.3f}",
                    policy=f"{metrics.get('policy_loss', float('nan')):.3f}",
                    refresh=refresh)
