"""PettingZoo: every avatar of a GoalCycle3D world can be a learner.

    from goalcycle_suite.pettingzoo import parallel_env

    env = parallel_env("five_goals", seed=0, num_coplayers=2, episode_length=300)
    observations, infos = env.reset()
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

`parallel_env(task, ...)` is a PettingZoo `ParallelEnv` over the same task, physics and
rules as `suite.load` (it wraps a `GoalCycleEnvironment`); what it decides:

Agents. "player_<i>", i the player's index in `Snapshot.players` and recordings:
  "player_0" is the focal player, "player_1".. the co-players (`num_coplayers` of them).
  `possible_agents` lists them in that order.
Bots. A co-player that `suite.load` drives with the expert bot is, here, an agent driven
  by the caller's actions. `bots=(i, ...)` keeps players i (co-players, 1..) as expert
  bots (speed `bot_speed`, noise `bot_noise`, as in `suite.load`); they are not agents.
  With every co-player a bot, the one agent "player_0" plays exactly the episodes of
  `suite.load(..., task_kwargs={"random": seed})` (tested). `coplayer="none"` leaves the
  focal player alone; replayed co-players (`coplayer="replay"`) are not offered.
Observations. Each agent's own, from its own viewpoint, what the MEDAL agent's network
  takes: "lidar" (14, 14, 9) float32 from its own centre (its own body excluded) and
  "prev_reward" () float32: its reward of the step that led here. `privileged=True` adds
  the PRIVILEGED readings (the paper's attention-loss target and mask, never an input;
  for auxiliary losses): "avatar" (3,) float32, the nearest other visible player in its
  frame, and "avatar_visible" () float32, whether some other player is visible. The keys,
  shapes and dtypes are the single-agent environment's; "player_0"'s values are its
  observations.
Rewards. Each agent's game reward of the step, by the same rules for every player
  (`goalcycle_suite.rules.game`: each player is scored on its own goal entries).
Dropout. The task's dropout scheme (`dropout`) hides and shows the co-players (players
  1..) together, as in the single-agent task: a hidden co-player is seen by no other
  player's LIDAR or AVATAR sensor and touches no player, but it stays an agent: it
  observes (its own sensors keep working), acts and scores. The focal player is never
  hidden. `infos[agent]["visible"]` says whether the agent is shown.
Episode end. Episodes end after `episode_length` steps (the task's time limit): that step
  truncates every agent (`truncations` all True, `terminations` all False), and `agents`
  is empty until the next `reset`. A physics error (which composer ends with discount 0)
  terminates every agent instead.
Seeds. `parallel_env(seed=s)` and `reset(seed=s)` seed the environment's random state as
  `suite.load(..., {"random": s})` does: the same seed gives the same episode (world,
  spawn points, dropout flips, bots' choices), whatever was played before.

Actions: one (5,) float array in [-1, 1] per live agent every step (the entries are
`goalcycle_suite.avatar.ACTION_NAMES`); out-of-range entries are clipped,
non-finite ones raise ValueError before any action is applied.
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping

import dm_env
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from goalcycle_suite import dimensions as dims
from goalcycle_suite import suite
from goalcycle_suite.avatar import validate_action
from goalcycle_suite.bots.expert import ExpertBot
from goalcycle_suite.coplayers import CoPlayer
from goalcycle_suite.params import TaskParams
from goalcycle_suite.tasks.goalcycle import AGENT_OBSERVATIONS, PRIVILEGED_OBSERVATIONS

__all__ = ["GoalCycleParallelEnv", "parallel_env", "agent_name"]

RENDER_MODES = ("rgb_array",)


def agent_name(player: int) -> str:
    """The agent name of player `player` (0: the focal player)."""
    return f"player_{player}"


class ExternalCoPlayer(CoPlayer):
    """A co-player whose action is set from outside before every step."""

    def __init__(self):
        self.action = np.zeros(5)

    def initialize_episode(self, snapshot, player, random_state) -> None:
        self.action = np.zeros(5)

    def act(self, snapshot, player) -> np.ndarray:
        return self.action


def _observation_space(privileged: bool) -> spaces.Dict:
    boxes = {
        "lidar": spaces.Box(0.0, 1.0, (dims.LIDAR_ROWS, dims.LIDAR_COLS, dims.LIDAR_CHANNELS),
                            np.float32),
        "avatar": spaces.Box(-np.inf, np.inf, (3,), np.float32),
        "avatar_visible": spaces.Box(0.0, 1.0, (), np.float32),
        "prev_reward": spaces.Box(-np.inf, np.inf, (), np.float32),
    }
    names = AGENT_OBSERVATIONS + (PRIVILEGED_OBSERVATIONS if privileged else ())
    return spaces.Dict({name: boxes[name] for name in names})


def _task_params(task, task_kwargs: Mapping[str, Any]) -> TaskParams:
    for name in ("random", "coplayer_controllers"):
        if name in task_kwargs:
            allowed = "seed=" if name == "random" else "bots="
            raise ValueError(f"parallel_env: task_kwargs[{name!r}] is not taken here; "
                             f"use {allowed}")
    if isinstance(task, TaskParams):
        params = TaskParams.from_kwargs(task, dict(task_kwargs))
    elif isinstance(task, str):
        params = suite.task_params(task, **task_kwargs)
    else:
        raise ValueError(f"parallel_env: task={task!r} must be a task name, one of "
                         f"{sorted(suite.TASKS)}, or a TaskParams")
    if params.coplayer not in ("bot", "none"):
        raise ValueError(f"parallel_env: coplayer={params.coplayer!r} is not offered; "
                         f"allowed: 'bot' (co-players are agents or bots) or 'none'")
    return params


class GoalCycleParallelEnv(ParallelEnv):
    """A GoalCycle3D world whose players are PettingZoo agents (see the module's doc)."""

    metadata = {"name": "goalcycle3d_v0", "render_modes": list(RENDER_MODES),
                "render_fps": round(1.0 / dims.CONTROL_TIMESTEP), "is_parallelizable": True}

    def __init__(self, params: TaskParams, *, seed=None, bots: Iterable[int] = (),
                 render_mode: str | None = None, render_size: tuple[int, int] = (240, 320),
                 environment_kwargs: Mapping[str, Any] | None = None,
                 privileged: bool = False):
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode={render_mode!r} is not one of "
                             f"{[None, *RENDER_MODES]}")
        if not isinstance(privileged, (bool, np.bool_)):
            raise ValueError(f"privileged={privileged!r}: expected True (add the privileged "
                             f"readings {PRIVILEGED_OBSERVATIONS}) or False (only "
                             f"{AGENT_OBSERVATIONS}, the agent's network inputs)")
        self.privileged = bool(privileged)
        num_players = 1 + (params.num_coplayers if params.has_coplayers else 0)
        bots = tuple(bots)
        allowed = list(range(1, num_players))
        for player in bots:
            if isinstance(player, bool) or not isinstance(player, (int, np.integer)) \
                    or player not in allowed:
                raise ValueError(f"bots: player {player!r} is not a co-player; allowed: "
                                 f"{allowed} (player 0 is the focal player, always an agent)")
        if len(set(bots)) != len(bots):
            raise ValueError(f"bots={bots!r} names a player twice")
        self.params = params
        self.render_mode = render_mode
        self._render_size = tuple(render_size)
        self._bots = frozenset(int(p) for p in bots)
        self._controllers = [ExpertBot(speed=params.bot_speed, noise=params.bot_noise)
                             if p in self._bots else ExternalCoPlayer()
                             for p in range(1, num_players)]
        self._env = suite.build_environment(params, random_state=seed,
                                            coplayer_controllers=self._controllers,
                                            environment_kwargs=environment_kwargs)
        self._players = [p for p in range(num_players) if p not in self._bots]
        self.possible_agents = [agent_name(p) for p in self._players]
        self.agents: list[str] = []
        self._player_of = dict(zip(self.possible_agents, self._players))
        self._observation_space = {a: _observation_space(self.privileged)
                                   for a in self.possible_agents}
        self._action_space = {a: spaces.Box(-1.0, 1.0, (5,), np.float64)
                              for a in self.possible_agents}
        self._rewards = np.zeros(num_players)

    # ---- spaces -----------------------------------------------------------------------

    def _check_agent(self, agent) -> None:
        if agent not in self._player_of:
            raise ValueError(f"agent={agent!r} is not one of {self.possible_agents}")

    def observation_space(self, agent: str) -> spaces.Dict:
        self._check_agent(agent)
        return self._observation_space[agent]

    def action_space(self, agent: str) -> spaces.Box:
        self._check_agent(agent)
        return self._action_space[agent]

    # ---- what tools need --------------------------------------------------------------

    @property
    def environment(self):
        """The wrapped `GoalCycleEnvironment` (its task, physics and specs)."""
        return self._env

    @property
    def task(self):
        return self._env.task

    @property
    def physics(self):
        return self._env.physics

    def player(self, agent: str) -> int:
        """The player index (in `Snapshot.players`) of `agent`."""
        self._check_agent(agent)
        return self._player_of[agent]

    def snapshot(self):
        """The task's privileged record of the current state (every player's)."""
        return self._env.task.snapshot(self._env.physics)

    # ---- ParallelEnv ------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._env.random_state.seed(seed)  # as suite.load(..., {"random": seed}) seeds it
        timestep = self._env.reset()
        self.agents = list(self.possible_agents)
        return self._observations(timestep), self._infos()

    def step(self, actions: Mapping[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called with no live agents: call reset() first "
                               "(or again, after the episode's end)")
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.agents]
        if missing or unknown:
            raise ValueError(f"actions: missing for {missing}, given for agents that are not "
                             f"live {unknown}; expected one for each of {self.agents}")
        # Every action is checked before any is applied (the task checks them again).
        checked = {}
        for agent in self.agents:
            try:
                checked[agent] = validate_action(actions[agent])
            except ValueError as error:
                raise ValueError(f"actions[{agent!r}]: {error}") from None
        focal = checked.get(agent_name(0), np.zeros(5))  # player 0 is an agent
        for player, controller in enumerate(self._controllers, start=1):
            if isinstance(controller, ExternalCoPlayer):
                controller.action = checked[agent_name(player)]
        timestep = self._env.step(focal)
        observations = self._observations(timestep)
        rewards = self._env.task.player_rewards
        reward_of = {a: float(rewards[p]) for a, p in zip(self.agents, self._players)}
        done = timestep.last()
        terminated = done and timestep.discount == 0.0  # a physics error
        terminations = dict.fromkeys(self.agents, bool(terminated))
        truncations = dict.fromkeys(self.agents, bool(done and not terminated))
        infos = self._infos()
        if done:
            self.agents = []
        return observations, reward_of, terminations, truncations, infos

    def _observations(self, timestep: dm_env.TimeStep) -> dict[str, dict[str, np.ndarray]]:
        task, physics = self._env.task, self._env.physics
        observations = {}
        names = AGENT_OBSERVATIONS + (PRIVILEGED_OBSERVATIONS if self.privileged else ())
        for agent, player in zip(self.possible_agents, self._players):
            observation = (timestep.observation if player == 0
                           else task.player_observation(physics, player))
            observations[agent] = {name: observation[name] for name in names}
        return observations

    def _infos(self) -> dict[str, dict[str, Any]]:
        avatars = self._env.task.avatars
        return {agent: {"player": player, "visible": bool(avatars[player].state.visible)}
                for agent, player in zip(self.possible_agents, self._players)}

    def render(self):
        """A top-down RGB image (H, W, 3) uint8 when render_mode is "rgb_array"."""
        if self.render_mode is None:
            return None
        height, width = self._render_size
        return self._env.physics.render(height, width, camera_id="top_down")

    def close(self) -> None:
        self._env.close()

    def state(self) -> np.ndarray:
        """The global state: every player's (x, y, z, yaw) as a flat float64 array."""
        snapshot = self.snapshot()
        return np.array([[*p.position, p.yaw] for p in snapshot.players]).ravel()


def parallel_env(task: str | TaskParams = "five_goals", *, seed=None, bots: Iterable[int] = (),
                 render_mode: str | None = None, privileged: bool = False,
                 **task_kwargs) -> GoalCycleParallelEnv:
    """A `GoalCycleParallelEnv` for a registered task name (or a `TaskParams`), with any
    `TaskParams` field overridden through `task_kwargs` (e.g. num_coplayers, dropout,
    episode_length); see the module's doc for agents, bots, dropout and episode ends.
    Agents observe "lidar" and "prev_reward"; `privileged=True` adds the PRIVILEGED
    "avatar" and "avatar_visible" readings (a loss target, never the agent's input)."""
    return GoalCycleParallelEnv(_task_params(task, task_kwargs), seed=seed, bots=bots,
                                render_mode=render_mode, privileged=privileged)
