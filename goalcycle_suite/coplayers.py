"""Co-player controllers: policies that drive the avatars other than the focal one.

After Melting Pot, a co-player is a policy, not part of the task: the task asks each
controller for an action every step and applies it through the same action interface
and physics as the focal player's. Controllers see the task's privileged `Snapshot`.

Construction lives here too: `default_coplayers(params)` builds the co-players a
`TaskParams` asks for (the task's default), `role_coplayer` the bot of one of its roles.
The bots they build (goalcycle_suite.bots) build on `CoPlayer` from this module, so
those two import them when called.
"""

from __future__ import annotations

import abc
import math

import dm_env
import numpy as np

from goalcycle_suite.params import COPLAYER_ROLES, TaskParams
from goalcycle_suite.snapshot import Snapshot


class CoPlayer(abc.ABC):
    """A controller for one avatar (`player` indexes `Snapshot.players`).

    A `kinematic` co-player (a replayed recording) is not simulated: every step the task
    puts its avatar at `pose(snapshot, player)`, and the avatar collides with nothing.
    """

    kinematic = False

    def attach(self, task, physics, player: int) -> None:
        """Called once per episode, before `initialize_episode`, with the task and physics
        it plays in: a controller that acts on a player's own sensors (`ActorCoPlayer`)
        keeps them; the others ignore it."""

    def initialize_episode(self, snapshot: Snapshot, player: int,
                           random_state: np.random.RandomState) -> None:
        """Called once per episode after the world is laid out."""

    @abc.abstractmethod
    def act(self, snapshot: Snapshot, player: int) -> np.ndarray:
        """Returns an action of shape (5,) in [-1, 1]."""

    def pose(self, snapshot: Snapshot, player: int) -> tuple[np.ndarray, float]:
        """Kinematic co-players: the avatar's (position (3,), yaw) at `snapshot.step`."""
        raise TypeError(f"{type(self).__name__} is not kinematic")


def role_coplayer(role: str, params: TaskParams, direction: int | None = None) -> CoPlayer:
    """The bot (an `ExpertBot`) that plays one of TaskParams' co-player roles
    (params.COPLAYER_ROLES); `direction` fixes its rewarding order (0: sigma, 1: sigma^-1;
    None: drawn)."""
    from goalcycle_suite.bots.expert import ExpertBot
    if role == "expert":
        return ExpertBot(speed=params.bot_speed, noise=params.bot_noise, direction=direction)
    if role == "wrong":
        return ExpertBot(speed=params.bot_speed, noise=params.bot_noise, direction=direction,
                         incorrect_from_step=0)
    if role == "noisy":
        return ExpertBot(speed=params.bot_speed, noise=params.distractor_noise,
                         direction=direction)
    if role == "random":
        return ExpertBot(speed=params.bot_speed, noise=1.0, direction=direction)
    raise ValueError(f"role={role!r} is not one of {COPLAYER_ROLES}")


def default_coplayers(params: TaskParams, trajectory=None) -> list[CoPlayer]:
    """The co-players `params` asks for, players 1.. in order (the task's default): none,
    the replayed player of a "replay" task (of `trajectory`, a `recording.Trajectory`;
    None: `bots.replay.load_replay(params)` reads it), the bots of `coplayer_roles`, or
    `num_coplayers` expert bots."""
    if not params.has_coplayers:
        return []
    if params.coplayer == "replay":
        from goalcycle_suite.bots.replay import ReplayCoPlayer, load_replay
        if trajectory is None:
            trajectory = load_replay(params)
        return [ReplayCoPlayer(trajectory, player=params.replay_player)]
    if params.coplayer_roles is not None:
        return [role_coplayer(role, params) for role in params.coplayer_roles]
    from goalcycle_suite.bots.expert import ExpertBot
    return [ExpertBot(speed=params.bot_speed, noise=params.bot_noise)
            for _ in range(params.num_coplayers)]


def steer_towards(position: np.ndarray, yaw: float, target: np.ndarray,
                  speed_fraction: float) -> np.ndarray:
    """Action that moves straight towards `target` at `speed_fraction` of full speed.

    The move is split into forward and strafe parts in the avatar's frame, so the path
    is straight whichever way the avatar faces; the turn command turns it to face the
    way it goes, in proportion to the heading error.
    """
    dx, dy = float(target[0]) - float(position[0]), float(target[1]) - float(position[1])
    if math.hypot(dx, dy) < 1e-6:
        return np.zeros(5)
    heading_error = (math.atan2(dy, dx) - yaw + math.pi) % (2 * math.pi) - math.pi
    return np.array([speed_fraction * math.cos(heading_error),
                     speed_fraction * math.sin(heading_error),
                     min(max(3.0 * heading_error, -1.0), 1.0), 0.0, 0.0])


def detour_around_goals(position: np.ndarray, target: int, goal_positions: np.ndarray,
                        goal_radius: float, margin: float = 1.0) -> np.ndarray:
    """Where to head for `target` without entering another goal on the way.

    When the straight path crosses another goal's sphere (within `margin`), returns a
    waypoint beside the first such goal on the side the path already leans to; once
    the path clears it, the target's own centre.
    """
    start = position[:2]
    end = goal_positions[target, :2]
    segment = end - start
    length2 = float(segment @ segment)
    if length2 < 1e-9:
        return goal_positions[target]
    best_t, waypoint = np.inf, None
    for j, centre in enumerate(goal_positions[:, :2]):
        if j == target:
            continue
        t = float(np.clip((centre - start) @ segment / length2, 0.0, 1.0))
        closest = start + t * segment
        away = closest - centre
        distance = float(np.hypot(*away))
        if distance >= goal_radius + margin or t <= 0.0 or t >= 1.0 or t >= best_t:
            continue
        if distance < 1e-6:  # dead centre: pass on the left
            away = np.array([-segment[1], segment[0]])
            distance = float(np.hypot(*away))
        best_t = t
        waypoint = centre + away / distance * (goal_radius + margin + 0.5)
    if waypoint is None:
        return goal_positions[target]
    return np.array([waypoint[0], waypoint[1], goal_positions[target, 2]])


class StraightLineExpert(CoPlayer):
    """Drives straight at the next goal of a rewarding order, around other goals only.

    It stands in for the expert bot in flat, empty worlds and calibrates the avatar's
    speed: at bot speed 11 it enters about 20 goals per 1800-step episode in a 32 m
    world with 4 goals, as the paper's expert does (tests/suite/test_calibration.py).
    """

    def __init__(self, speed: float = 11.0, direction: int | None = None):
        self._speed_fraction = float(np.clip(speed / 14.0, 0.0, 1.0))
        self._fixed_direction = direction
        self._order: tuple[int, ...] = ()

    def initialize_episode(self, snapshot, player, random_state):
        direction = (self._fixed_direction if self._fixed_direction is not None
                     else int(random_state.randint(2)))
        self._order = snapshot.orders[direction]

    def next_goal(self, snapshot: Snapshot, player: int) -> int:
        last = snapshot.players[player].last_goal
        if last is None:
            distances = np.linalg.norm(snapshot.goal_positions[:, :2]
                                       - snapshot.players[player].position[:2], axis=1)
            return int(np.argmin(distances))
        return self._order[(self._order.index(last) + 1) % len(self._order)]

    def act(self, snapshot, player):
        me = snapshot.players[player]
        target = detour_around_goals(me.position, self.next_goal(snapshot, player),
                                     snapshot.goal_positions, snapshot.goal_radius)
        return steer_towards(me.position, me.yaw, target, self._speed_fraction)


class PrivilegedActor:
    """Drives the focal avatar with a co-player controller, as an Acme-style actor.

    It reads the task's snapshot (privileged state), so it is a baseline, not an agent:
    `make_actor(env)` functions such as `lambda env: PrivilegedActor(env, Bot())` plug it
    into anything that runs actors.
    """

    def __init__(self, env, controller: CoPlayer, seed: int = 0):
        self._env = env
        self._controller = controller
        self._random_state = np.random.RandomState(seed)

    def _snapshot(self) -> Snapshot:
        return self._env.task.snapshot(self._env.physics)

    def observe_first(self, timestep) -> None:
        self._controller.initialize_episode(self._snapshot(), 0, self._random_state)

    def select_action(self, observation) -> np.ndarray:
        return np.asarray(self._controller.act(self._snapshot(), 0), dtype=np.float64)

    def observe(self, action, next_timestep) -> None:
        pass

    def update(self, wait: bool = False) -> None:
        pass


class PlayerView:
    """What an actor driving one co-player is built for (the `env` of `make_actor(env)`):
    the task and physics it plays in, its player index, and its own observations.

    `observation()` is the player's observation in the current state
    (`GoalCycleTask.player_observation`: its own LIDAR, AVATAR sensor and reward);
    `seed` is drawn from the episode's random state, for actors that sample.
    """

    def __init__(self, task, physics, player: int, seed: int):
        self.task = task
        self.physics = physics
        self.player = int(player)
        self.seed = int(seed)

    def observation(self) -> dict[str, np.ndarray]:
        return self.task.player_observation(self.physics, self.player)

    def snapshot(self) -> Snapshot:
        return self.task.snapshot(self.physics)


class ActorCoPlayer(CoPlayer):
    """Drives a co-player with any Acme-style actor (observe_first, select_action,
    observe) acting on that player's own observations: its LIDAR from its own
    viewpoint, its AVATAR sensor (the nearest other visible player) and its own reward,
    with the keys and shapes of the environment's observation.

        task_kwargs={"coplayer_controllers": [ActorCoPlayer(make_actor)]}

    `make_actor(view)` is called once per episode with a `PlayerView` (its task,
    physics, player and a seed drawn from the episode's random state) and returns the
    episode's actor; an agent (`agent_mpo.expert_coplayer(path)` builds one from a
    checkpoint) or any other actor can stand wherever a co-player can. Every step the
    actor sees the state the focal player's observation shows: the first step
    `observe_first(restart(obs))`, then `observe(previous action, transition(reward,
    obs))`, then `select_action(obs)`. One instance drives one avatar.
    """

    def __init__(self, make_actor):
        if not callable(make_actor):
            raise ValueError(f"make_actor={make_actor!r} must be callable: "
                             "make_actor(view) -> an actor")
        self.make_actor = make_actor
        self.actor = None
        self.view: PlayerView | None = None
        self._task = self._physics = None
        self._player = None

    def attach(self, task, physics, player: int) -> None:
        self._task, self._physics, self._player = task, physics, int(player)

    def initialize_episode(self, snapshot, player, random_state) -> None:
        if self._task is None:
            raise RuntimeError(f"{type(self).__name__}: no task attached (the task calls "
                               "attach(task, physics, player) before each episode)")
        seed = int(random_state.randint(2**31 - 1))
        self.view = PlayerView(self._task, self._physics, player, seed)
        self.actor = self.make_actor(self.view)
        self._first = True
        self._action = np.zeros(5)

    def observation(self, snapshot=None, player=None) -> dict[str, np.ndarray]:
        """This co-player's observation in the current state."""
        return self._task.player_observation(self._physics, self._player)

    def act(self, snapshot, player) -> np.ndarray:
        if self.actor is None:
            raise RuntimeError(f"{type(self).__name__}.act before initialize_episode")
        observation = self._task.player_observation(self._physics, player)
        if self._first:
            self._first = False
            self.actor.observe_first(dm_env.restart(observation))
        else:
            self.actor.observe(self._action, dm_env.transition(
                float(observation["prev_reward"]), observation))
        self._action = np.asarray(self.actor.select_action(observation), dtype=np.float64)
        return self._action
