"""Gymnasium interface: `import goalcycle_suite.gym` registers `GoalCycle3D/<task>-v0`.

    import gymnasium
    import goalcycle_suite.gym  # registers every task of goalcycle_suite.suite.ALL_TASKS

    env = gymnasium.make("GoalCycle3D/five_goals-v0", seed=0, episode_length=900)
    obs, info = env.reset()          # obs: {"lidar": (14, 14, 9), "prev_reward": ()}
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

    envs = gymnasium.make_vec("GoalCycle3D/five_goals-v0", num_envs=16,
                              vectorization_mode="vector_entry_point")
    obs, info = envs.reset(seed=0)   # obs["lidar"]: (16, 14, 14, 9)

Observations are what the MEDAL agent's network takes, and nothing more: "lidar" (14, 14,
9) and "prev_reward" (). `privileged=True` adds the PRIVILEGED readings "avatar" (3,),
the nearest visible co-player's position in the agent's frame, and "avatar_visible" ():
the paper uses them only as the attention loss's target and mask, never as an input, so a
policy that acts on them is not comparable with the agent's. Ask for them for an
auxiliary loss, as the agent uses them.

`make`'s keyword arguments: `seed` (the world seed, `task_kwargs["random"]` of
`suite.load`), `privileged` (default False), `render_mode` (None or "rgb_array"),
`render_kwargs` (for
`Physics.render`: height, width, camera_id; the default is a 240x320 view from behind
the focal avatar) and any task parameter (`TaskParams` field). The single environment is
Shimmy's dm_control conversion (`DmControlCompatibilityV0`: Dict observation space and
Box action space from the dm_env specs, the episode's end by its length as `truncated`,
a physics divergence as `terminated`); `reset(seed=s)` reseeds the world, which then
plays the episodes of `suite.load(..., task_kwargs={"random": s})`.

`make_vec(..., vectorization_mode="vector_entry_point")` is `GoalCycleVectorEnv`, backed
by `goalcycle_suite.vector.VectorEnv`, with Gymnasium's next-step autoreset (the step
after a world's last returns its reset observation, reward 0, and ignores its action);
`reset(seed=s)` gives world b the seed s + b (a list gives one per world).

Rendering offscreen without a display needs MuJoCo's GL backend chosen before dm_control
is first imported, e.g. `MUJOCO_GL=osmesa` (or egl) in the environment; this module
sets no environment variables.
"""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium
import numpy as np
from gymnasium.vector.utils import batch_space
from shimmy.dm_control_compatibility import DmControlCompatibilityV0
from shimmy.utils.dm_env import dm_spec2gym_space

from goalcycle_suite import dimensions as dims
from goalcycle_suite import suite
from goalcycle_suite.tasks.goalcycle import AGENT_OBSERVATIONS, PRIVILEGED_OBSERVATIONS
from goalcycle_suite.vector import LAST, VectorEnv

NAMESPACE = "GoalCycle3D"
RENDER_MODES = ("rgb_array",)
DEFAULT_RENDER_KWARGS = {"height": 240, "width": 320, "camera_id": "focal/third_person"}
_RENDER_FPS = round(1.0 / dims.CONTROL_TIMESTEP)


def env_id(task: str) -> str:
    """The Gymnasium id of a task: "GoalCycle3D/<task>-v0"."""
    return f"{NAMESPACE}/{task}-v0"


# Observations whose values have known bounds (the dm_env specs leave every one open):
# the LIDAR's one-hots, distance / view distance and goal RGB, and a 0/1 flag.
_BOUNDED = {"lidar": (0.0, 1.0), "avatar_visible": (0.0, 1.0)}


def observation_space(spec) -> gymnasium.spaces.Dict:
    """Shimmy's Dict space of a world's dm_env observation specs, with the LIDAR and
    the visibility flag bounded to [0, 1]."""
    space = dm_spec2gym_space(spec)
    for name, (low, high) in _BOUNDED.items():
        if name in space.spaces:
            box = space.spaces[name]
            space.spaces[name] = gymnasium.spaces.Box(low, high, box.shape, box.dtype)
    return space


def check_privileged(privileged) -> bool:
    """`privileged` as a bool; ValueError for anything but True or False."""
    if not isinstance(privileged, (bool, np.bool_)):
        raise ValueError(f"privileged={privileged!r}: expected True (add the privileged "
                         f"readings {PRIVILEGED_OBSERVATIONS}) or False (only "
                         f"{AGENT_OBSERVATIONS}, the agent's network inputs)")
    return bool(privileged)


def observed(space: gymnasium.spaces.Dict, privileged: bool) -> gymnasium.spaces.Dict:
    """The part of a world's Dict space a policy is given: AGENT_OBSERVATIONS, and with
    `privileged` every observation (the AVATAR readings too)."""
    if check_privileged(privileged):
        return space
    return gymnasium.spaces.Dict({name: space.spaces[name] for name in AGENT_OBSERVATIONS})


def _select(observation, space: gymnasium.spaces.Dict) -> dict:
    return {name: observation[name] for name in space.spaces}


def _check_render(render_mode, render_kwargs) -> dict:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode={render_mode!r}: expected None or one of {RENDER_MODES}")
    return dict(DEFAULT_RENDER_KWARGS, **(render_kwargs or {}))


class GoalCycleGymEnv(DmControlCompatibilityV0):
    """One GoalCycle3D world as a `gymnasium.Env` (what `gymnasium.make` builds). It
    observes "lidar" and "prev_reward"; `privileged=True` adds the PRIVILEGED "avatar"
    and "avatar_visible" readings (a loss target, never the agent's input)."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": _RENDER_FPS}

    def __init__(self, task: str = "five_goals", seed: int | None = None,
                 render_mode: str | None = None, render_kwargs: dict | None = None,
                 privileged: bool = False, **task_kwargs: Any):
        render_kwargs = _check_render(render_mode, render_kwargs)
        check_privileged(privileged)  # a bad value fails before the world is built
        if "random" in task_kwargs:
            raise ValueError("task_kwargs['random'] is not allowed here: pass seed= instead")
        env = suite.load(suite.DOMAIN, task, task_kwargs=dict(task_kwargs, random=seed))
        super().__init__(env, render_mode=render_mode, render_kwargs=render_kwargs)
        self.observation_space = observed(observation_space(env.observation_spec()),
                                          privileged)
        self.privileged = bool(privileged)
        self._closed = False
        # Shimmy writes render_fps into the class's metadata; each instance has its own.
        self.metadata = dict(GoalCycleGymEnv.metadata, render_fps=_RENDER_FPS)

    @property
    def dm_env(self):
        """The wrapped `GoalCycleEnvironment` (task, physics, snapshots)."""
        return self._env

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            # In place (the task's controllers hold it): RandomState(seed)'s stream.
            self._env.random_state.seed(seed)
        observation, info = super().reset(seed=seed, options=options)
        return _select(observation, self.observation_space), info

    def step(self, action):
        observation, reward, terminated, truncated, info = super().step(action)
        return _select(observation, self.observation_space), reward, terminated, truncated, info

    def close(self) -> None:
        if not self._closed:  # a second close is allowed (the physics is freed once)
            self._closed = True
            super().close()


class GoalCycleVectorEnv(gymnasium.vector.VectorEnv):
    """B GoalCycle3D worlds as a `gymnasium.vector.VectorEnv` (next-step autoreset),
    stepped by `goalcycle_suite.vector.VectorEnv`; what `make_vec(...,
    vectorization_mode="vector_entry_point")` builds. Observations as GoalCycleGymEnv's
    (`privileged=True` adds the AVATAR readings), with a leading axis of B."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": _RENDER_FPS,
                "autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, task: str = "five_goals",
                 seed: int | Sequence[int] | None = None, render_mode: str | None = None,
                 render_kwargs: dict | None = None, privileged: bool = False,
                 **task_kwargs: Any):
        self._render_kwargs = _check_render(render_mode, render_kwargs)
        self.privileged = check_privileged(privileged)  # before the worlds are built
        self.render_mode = render_mode
        self._vector = VectorEnv(task, num_envs=num_envs, seeds=seed, task_kwargs=task_kwargs)
        self.num_envs = self._vector.num_envs
        self.single_observation_space = observed(
            observation_space(self._vector.observation_spec()), privileged)
        self.single_action_space = dm_spec2gym_space(self._vector.action_spec())
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    @property
    def vector(self) -> VectorEnv:
        """The `goalcycle_suite.vector.VectorEnv` underneath."""
        return self._vector

    def reset(self, *, seed: int | Sequence[int] | None = None,
              options: dict[str, Any] | None = None):
        if seed is None or isinstance(seed, (int, np.integer)):
            super().reset(seed=seed, options=options)  # the wrapper's own np_random
        batch = self._vector.reset(seeds=seed)
        return _select(batch.observation, self.single_observation_space), {}

    def step(self, actions):
        batch = self._vector.step(actions)
        last = batch.step_type == LAST
        terminated = last & (batch.discount == 0.0)
        truncated = last & (batch.discount > 0.0)
        return (_select(batch.observation, self.single_observation_space), batch.reward,
                terminated, truncated, {})

    def render(self):
        if self.render_mode is None:
            return None
        return tuple(env.physics.render(**self._render_kwargs) for env in self._vector.envs)

    def close_extras(self, **kwargs):
        self._vector.close()


def register_all() -> None:
    """Registers `GoalCycle3D/<task>-v0` for every task of `suite.ALL_TASKS` (again
    after a `gymnasium.registry` reset; an id already there is left as it is)."""
    for _, task in suite.ALL_TASKS:
        if env_id(task) in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id(task),
            entry_point=f"{__name__}:GoalCycleGymEnv",
            vector_entry_point=f"{__name__}:GoalCycleVectorEnv",
            kwargs={"task": task},
            disable_env_checker=False,
        )


register_all()
