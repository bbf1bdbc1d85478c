"""The task registry: `suite.load(domain, task, task_kwargs, environment_kwargs)`.

    from goalcycle_suite import suite
    env = suite.load("goalcycle", "five_goals", task_kwargs={"random": 0})

`task_kwargs` holds "random" (a seed or np.random.RandomState), any `TaskParams` field,
and optionally "coplayer_controllers" (a list of `CoPlayer`s that replace the default
co-players). `environment_kwargs` go to `composer.Environment`.

A world to play (a task or a probe, its seed, overrides and co-player: a bot, a replay
or a trained agent) is described by `goalcycle_suite.world.WorldSpec`; its
`build_env(spec)` builds through this registry's core (`task_params`, then
`build_environment`, what `load` calls), and `spec.task_kwargs()` are `load`'s
task_kwargs of the same world.
"""

from __future__ import annotations

from typing import Any, Mapping

from goalcycle_suite.environment import GoalCycleEnvironment
from goalcycle_suite.params import TaskParams
from goalcycle_suite.tasks.goalcycle import GoalCycleTask

DOMAIN = "goalcycle"

# The paper's game-space setting: flat, empty 23 m worlds.
_GAME_SPACE = TaskParams(world_size=23.0)
# Obstacles and bumps inside the paper's in-distribution ranges (its appendix table).
_COMPLEX = TaskParams(world_size=32.0, horizontal_obstacle_density=0.002,
                      vertical_obstacle_density=0.02, terrain_amplitude=2.0,
                      terrain_frequency=0.05)

TASKS: dict[str, TaskParams] = {
    "four_goals": _GAME_SPACE.replace(num_goals=4),
    "five_goals": _GAME_SPACE.replace(num_goals=5),
    "six_goals": _GAME_SPACE.replace(num_goals=6),
    "complex_four_goals": _COMPLEX.replace(num_goals=4),
    "complex_five_goals": _COMPLEX.replace(num_goals=5),
}

ALL_TASKS: tuple[tuple[str, str], ...] = tuple((DOMAIN, name) for name in TASKS)


def task_params(task: str, **overrides: Any) -> TaskParams:
    """The registered `TaskParams` of `task`, with `overrides` applied and validated."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks are {sorted(TASKS)}")
    return TaskParams.from_kwargs(TASKS[task], overrides)


def load(domain: str, task: str, task_kwargs: Mapping[str, Any] | None = None,
         environment_kwargs: Mapping[str, Any] | None = None) -> GoalCycleEnvironment:
    """Returns the dm_env.Environment for (domain, task)."""
    if domain != DOMAIN:
        raise ValueError(f"unknown domain {domain!r}; valid domains are [{DOMAIN!r}]")
    kwargs = dict(task_kwargs or {})
    random_state = kwargs.pop("random", None)
    controllers = kwargs.pop("coplayer_controllers", None)
    params = task_params(task, **kwargs)
    return build_environment(params, random_state, controllers, environment_kwargs)


def build_environment(params: TaskParams, random_state=None, coplayer_controllers=None,
                      environment_kwargs: Mapping[str, Any] | None = None) -> GoalCycleEnvironment:
    """An environment for any `TaskParams` (what ADR and the evaluation use)."""
    env_kwargs = dict(environment_kwargs or {})
    env_kwargs.setdefault("time_limit", float("inf"))  # the task counts steps itself
    env_kwargs.setdefault("recompile_mjcf_every_episode", False)
    env_kwargs.setdefault("strip_singleton_obs_buffer_dim", True)
    task = GoalCycleTask(params, coplayers=coplayer_controllers)
    return GoalCycleEnvironment(task, random_state=random_state, **env_kwargs)
