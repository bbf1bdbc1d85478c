"""`VectorEnv`: B GoalCycle3D worlds stepped in one call, with stacked observations.

    from goalcycle_suite.vector import VectorEnv
    envs = VectorEnv("five_goals", num_envs=16, seeds=range(16))
    batch = envs.reset()                  # batch.observation["lidar"]: (16, 14, 14, 9)
    batch = envs.step(actions)            # actions: (16, 5)

World b is the environment `suite.load("goalcycle", task, {"random": seeds[b],
**task_kwargs})` and plays the same episodes, bit for bit, as that environment stepped
with the same actions (tests/suite/test_vector_env.py).

Auto-reset (dm_env's convention, and Gymnasium's "next step" autoreset), per world:
  - a world whose episode ends returns its LAST time step (its final observation,
    reward and discount) in the batch of the step that ended it;
  - at the next `step` that world is reset instead of stepped: its row holds its new
    episode's FIRST time step (reward 0.0, discount 1.0) and its action is ignored
    (not even checked); the other worlds step as usual;
  - before the first `reset()`, `step` resets every world in the same way.

What is done for all B worlds at once: the actions are checked (a non-finite entry
raises ValueError naming the world and the entry before any world has moved; each
world's task clips its row to [-1, 1], as a single environment does), and
observations, rewards, discounts and step types are written into stacked buffers (no
per-world mapping or TimeStep is built). The rest of a world's step (physics, the
co-player's controller, scoring, the AVATAR sensor, the LIDAR) runs through that
world's own task, the code a single environment runs, so that the worlds cannot drift
from it. benchmarks/vector_speed.py measures it (--mujoco-share): MuJoCo's own calls
(mj_step, the LIDAR's casts, the avatars' ray and distance queries) are about half of a
world's step, so even with nothing around them 16 worlds would run at under 2x a
single environment's steps/s per core; the other half is each world's task, bot and
avatars in Python. MuJoCo's `rollout` module is slower here and returns no solver warm
start, so it cannot step these worlds a control step at a time bit for bit.
"""

from __future__ import annotations

import operator
from typing import Any, Mapping, NamedTuple, Sequence

import dm_env
import numpy as np

from goalcycle_suite import suite

FIRST, MID, LAST = (int(dm_env.StepType.FIRST), int(dm_env.StepType.MID),
                    int(dm_env.StepType.LAST))


class VectorTimeStep(NamedTuple):
    """One time step of every world: arrays with the world on axis 0.

    step_type: (B,) int8 of dm_env.StepType values (FIRST 0, MID 1, LAST 2);
    reward, discount: (B,) float64 (0.0 and 1.0 in a FIRST row);
    observation: {name: (B, *shape)} of each observation's own dtype.
    The arrays belong to the caller: later steps do not write into them.
    """
    step_type: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    observation: dict[str, np.ndarray]

    def first(self) -> np.ndarray:
        return self.step_type == FIRST

    def mid(self) -> np.ndarray:
        return self.step_type == MID

    def last(self) -> np.ndarray:
        return self.step_type == LAST


def _world_seeds(seeds, num_envs: int) -> list:
    """The `random` of each world: seeds[b], seeds + b for an int, None for None."""
    if seeds is None:
        return [None] * num_envs
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        return [int(seeds) + b for b in range(num_envs)]
    try:
        seeds = list(seeds)
    except TypeError:
        raise ValueError(f"seeds={seeds!r}: expected None, an int (world b gets seeds + b) "
                         f"or a sequence of {num_envs} ints") from None
    if len(seeds) != num_envs:
        raise ValueError(f"seeds has {len(seeds)} entries ({seeds!r}); expected num_envs="
                         f"{num_envs}, one seed per world")
    out = []
    for b, seed in enumerate(seeds):
        try:
            out.append(None if seed is None else operator.index(seed))
        except TypeError:
            raise ValueError(f"seeds[{b}]={seed!r} is not an int or None") from None
    return out


class VectorEnv:
    """B GoalCycle3D worlds of one task, stepped together (see the module's docstring).

    Args:
      task: a task name of `goalcycle_suite.suite.TASKS` ("five_goals", ...).
      num_envs: B >= 1, the number of worlds.
      seeds: world b's seed (`task_kwargs["random"]` of a single environment): a
        sequence of B ints (or None entries), an int s (world b gets s + b, as
        Gymnasium's vector environments seed), or None (fresh entropy for every world).
      task_kwargs: what `suite.load` takes as task_kwargs, for every world, except
        "random" (that is `seeds`) and "coplayer_controllers" (controllers hold
        per-world state; pass `coplayer_factory` instead).
      environment_kwargs: `suite.load`'s environment_kwargs, for every world.
      coplayer_factory: optional callable(b) -> list of CoPlayers for world b.
    """

    def __init__(self, task: str, num_envs: int, seeds: Sequence[int | None] | int | None = None,
                 task_kwargs: Mapping[str, Any] | None = None,
                 environment_kwargs: Mapping[str, Any] | None = None,
                 coplayer_factory=None):
        if task not in suite.TASKS:
            raise ValueError(f"task={task!r} is not a GoalCycle3D task; valid tasks are "
                             f"{sorted(suite.TASKS)}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) \
                or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r}: expected an int >= 1 (the number of worlds)")
        num_envs = int(num_envs)
        task_kwargs = dict(task_kwargs or {})
        for key, instead in (("random", "seeds"), ("coplayer_controllers", "coplayer_factory")):
            if key in task_kwargs:
                raise ValueError(f"task_kwargs[{key!r}] is not allowed here: pass {instead} "
                                 f"to VectorEnv instead")
        world_seeds = _world_seeds(seeds, num_envs)
        self._task_name = task
        self._envs = []
        for b, seed in enumerate(world_seeds):
            kwargs = dict(task_kwargs, random=seed)
            if coplayer_factory is not None:
                kwargs["coplayer_controllers"] = coplayer_factory(b)
            self._envs.append(suite.load(suite.DOMAIN, task, task_kwargs=kwargs,
                                         environment_kwargs=environment_kwargs))
        self._seeds = tuple(world_seeds)
        self._num_envs = num_envs
        self._observation_spec = self._envs[0].observation_spec()
        self._action_spec = self._envs[0].action_spec()
        self._action_dim = self._action_spec.shape[0]
        # Stacked buffers the worlds write into, and each world's row views of them.
        self._obs = {name: np.zeros((num_envs, *spec.shape), dtype=spec.dtype)
                     for name, spec in self._observation_spec.items()}
        self._rows = [{name: buffer[b, ...] for name, buffer in self._obs.items()}
                      for b in range(num_envs)]
        self._step_type = np.zeros(num_envs, dtype=np.int8)
        self._reward = np.zeros(num_envs)
        self._discount = np.ones(num_envs)
        self._needs_reset = np.ones(num_envs, dtype=bool)

    # ---- what a caller reads ----------------------------------------------------------

    @property
    def num_envs(self) -> int:
        return self._num_envs

    @property
    def task(self) -> str:
        return self._task_name

    @property
    def seeds(self) -> tuple:
        """Each world's seed (its single environment's `task_kwargs["random"]`)."""
        return self._seeds

    @property
    def envs(self) -> tuple:
        """The worlds' own environments (their tasks, physics and snapshots); stepping
        one of them directly puts it out of step with this object."""
        return tuple(self._envs)

    def observation_spec(self):
        """One world's observation specs (a batch adds a leading axis of size B)."""
        return self._observation_spec

    def action_spec(self):
        """One world's action spec; `step` takes (B, *shape)."""
        return self._action_spec

    # ---- stepping ---------------------------------------------------------------------

    def reset(self, seeds: Sequence[int | None] | int | None = None) -> VectorTimeStep:
        """Starts a new episode in every world; every row is a FIRST step.

        `seeds` (as the constructor takes them) reseeds the worlds first: world b then
        plays the episodes of a new `suite.load(..., {"random": seeds[b]})`."""
        if seeds is not None:
            world_seeds = _world_seeds(seeds, self._num_envs)
            for env, seed in zip(self._envs, world_seeds):
                env.random_state.seed(seed)  # in place: the task's controllers hold it
            self._seeds = tuple(world_seeds)
        for b in range(self._num_envs):
            self._reset_world(b)
        self._needs_reset[:] = False
        return self._batch()

    def step(self, actions) -> VectorTimeStep:
        """Steps every world with its row of `actions` ((B, action_dim), finite, clipped
        to [-1, 1]); worlds whose last step was LAST (or that were never reset) are reset
        instead and ignore their row."""
        actions = np.asarray(actions, dtype=np.float64)
        expected = (self._num_envs, self._action_dim)
        if actions.shape != expected:
            raise ValueError(f"actions has shape {actions.shape}; expected {expected} "
                             f"(num_envs, action_dim), values in [-1, 1]")
        resetting = self._needs_reset
        stepping = ~resetting
        finite = np.isfinite(actions)
        if not finite.all() and not finite[stepping].all():
            bad = np.argwhere(~finite & stepping[:, None])
            where = ", ".join(f"actions[{b}, {i}]={actions[b, i]}" for b, i in bad[:8])
            raise ValueError(f"non-finite action entries: {where}; expected finite values "
                             f"in [-1, 1] (no world was stepped)")
        step_type, reward, discount = self._step_type, self._reward, self._discount
        envs, rows = self._envs, self._rows
        for b in range(self._num_envs):
            if resetting[b]:
                self._reset_world(b)
                continue
            kind, r, d = envs[b].step_into(actions[b], rows[b])  # the task clips
            step_type[b] = kind
            reward[b] = r
            discount[b] = d
        np.equal(step_type, LAST, out=self._needs_reset)
        return self._batch()

    def close(self) -> None:
        for env in self._envs:
            env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- internals --------------------------------------------------------------------

    def _reset_world(self, b: int) -> None:
        timestep = self._envs[b].reset()
        row = self._rows[b]
        for name, value in timestep.observation.items():
            row[name][...] = value
        self._step_type[b] = FIRST
        self._reward[b] = 0.0
        self._discount[b] = 1.0

    def _batch(self) -> VectorTimeStep:
        return VectorTimeStep(self._step_type.copy(), self._reward.copy(),
                              self._discount.copy(),
                              {name: buffer.copy() for name, buffer in self._obs.items()})
