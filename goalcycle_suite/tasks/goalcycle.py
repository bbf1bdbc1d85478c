"""The GoalCycle3D composer task: world, players, game rules and observations."""

from __future__ import annotations

import math

from typing import Sequence

import mujoco
import numpy as np
from dm_control import composer
from dm_control.composer.observation import observable
from dm_env import specs

from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas.goalcycle_arena import CLASS_AVATAR, CLASS_NONE, GoalCycleArena
from goalcycle_suite.arenas.layout import WorldLayout, relocate_goals, sample_layout
from goalcycle_suite.avatar import Avatar, player_rgba, validate_action
from goalcycle_suite.bots.replay import load_replay
from goalcycle_suite.coplayers import CoPlayer, default_coplayers
from goalcycle_suite.lidar import Lidar
from goalcycle_suite.params import TaskParams
from goalcycle_suite.snapshot import Snapshot, make_player_snapshot, make_snapshot, read_only
from goalcycle_suite.rules import dropout, game, geometry

_TAU = 2 * np.pi

# What a policy observes (the MEDAL network's only inputs) and what only the environment
# knows: the AVATAR reading and its visibility flag are PRIVILEGED (the paper's training
# target for the attention loss, never an input). The Gymnasium and PettingZoo interfaces
# give AGENT_OBSERVATIONS unless asked for the privileged ones too.
AGENT_OBSERVATIONS = ("lidar", "prev_reward")
PRIVILEGED_OBSERVATIONS = ("avatar", "avatar_visible")


class GoalCycleTask(composer.Task):
    """One focal player (index 0) and optional co-players in a GoalCycle3D world.

    Rewards: the focal player's game reward this step. Each player is scored by the same
    rules independently; `snapshot` exposes every player's score, `player_rewards` every
    player's reward of the last step.

    The players' bodies are `avatars` (entities that own their model handles, state,
    sensors and action, as dm_control's walkers do); the observation is the focal
    avatar's sensors (`Avatar.observables`) and the reward of the last step. Tools read
    each player's sensors through `cast_lidar` and `avatar_sensor`.
    """

    def __init__(self, params: TaskParams, coplayers: Sequence[CoPlayer] | None = None):
        self._params = params
        trajectory = load_replay(params) if params.coplayer == "replay" else None
        self._coplayers = list(default_coplayers(params, trajectory) if coplayers is None
                               else coplayers)
        self._arena = GoalCycleArena(params)
        self._avatars = tuple(
            Avatar(name="focal" if i == 0 else f"coplayer_{i - 1}", rgba=player_rgba(i))
            for i in range(1 + len(self._coplayers)))
        for avatar in self._avatars:
            self._arena.attach(avatar)
        self.set_timesteps(control_timestep=dims.CONTROL_TIMESTEP,
                           physics_timestep=dims.PHYSICS_TIMESTEP)
        self._layout: WorldLayout | None = None
        self._fixed_layout: WorldLayout | None = None
        self.episode_seed: tuple[int, ...] | None = None
        self._fixed_seed: tuple[int, ...] | None = None
        self._snapshot_key = None
        self._snapshot_cache: Snapshot | None = None
        self._state_version = 0
        if trajectory is not None:  # the recorded world, rebuilt from its seed
            self._fixed_seed = tuple(int(x) for x in trajectory.episode_seed)
            self._fixed_layout = sample_layout(
                params, np.random.default_rng(list(self._fixed_seed)), self.num_players)
        # The focal avatar's sensors under the observation's names (its own observables,
        # "focal/lidar", ..., stay disabled), and the reward of the last step.
        self._task_observables = {
            # LIDAR is the agent's input.
            "lidar": observable.Generic(self._avatars[0].observables.read_lidar),
            # The AVATAR sensor, read once per step (`_update_avatar_sensor` at a reset,
            # then in one call with the goal entries in `after_step`): privileged loss
            # targets, never network inputs.
            "avatar": observable.Generic(self._observe_avatar),
            "avatar_visible": observable.Generic(self._observe_avatar_visible),
            "prev_reward": observable.Generic(self._observe_prev_reward),
        }
        for obs in self._task_observables.values():
            obs.enabled = True
        self._lidar: Lidar | None = None
        self._step_count = 0
        self._focal_reward = 0.0
        self._no_rewards = read_only(np.zeros(self.num_players))
        self._player_rewards = self._no_rewards

    # ---- composer.Task interface ------------------------------------------------------

    @property
    def root_entity(self):
        return self._arena

    @property
    def params(self) -> TaskParams:
        return self._params

    @property
    def task_observables(self):
        return self._task_observables

    # Task observables whose callables return a new ndarray at every call, which an
    # environment may hand out without copying (goalcycle_suite.environment).
    fresh_observables = frozenset({"lidar", "avatar"})

    @property
    def num_players(self) -> int:
        return len(self._avatars)

    @property
    def layout(self) -> WorldLayout | None:
        return self._layout

    @property
    def avatars(self) -> tuple[Avatar, ...]:
        """Every player's avatar entity, the focal player's first (`Snapshot.players`'
        order); each owns its `handles`, `state` and `apply_action`."""
        return self._avatars

    @property
    def coplayers(self) -> tuple[CoPlayer, ...]:
        """The controllers of players 1.. (index i - 1 drives player i)."""
        return tuple(self._coplayers)

    @property
    def lidar_sensor(self) -> Lidar:
        """The compiled model's LIDAR caster, shared by every player (after compile)."""
        return self._lidar

    @property
    def player_rewards(self) -> np.ndarray:
        """Every player's game reward of the last step, read-only (the focal player's is
        `get_reward`'s); zeros after a reset."""
        return self._player_rewards

    def action_spec(self, physics):
        return self._avatars[0].action_spec

    def get_reward_spec(self):
        return specs.Array(shape=(), dtype=np.float64, name="reward")

    def get_discount_spec(self):
        return specs.BoundedArray(shape=(), dtype=np.float64, minimum=0.0, maximum=1.0,
                                  name="discount")

    def after_compile(self, physics, random_state):
        model = physics.model
        handles = [avatar.bind(physics) for avatar in self._avatars]
        geom_class = np.full(model.ngeom, CLASS_NONE, dtype=np.int8)
        for gid, cls in self._arena.geom_classes(physics).items():
            geom_class[gid] = cls
        for h in handles:
            geom_class[h.geom_id] = CLASS_AVATAR
        terrain_id = physics.bind(self._arena.terrain).element_id
        hfield_id = None if self._params.flat else int(model.geom_dataid[terrain_id])
        self._lidar = Lidar(model, geom_class, terrain_id, hfield_id)
        for avatar in self._avatars:
            avatar.observables.connect(self._lidar, self._avatars)
        self._goal_geom_ids = self._arena.goal_geom_ids(physics)
        # Per-player qpos addresses of (x, y, z) and yaw, for vectorised reads.
        self._xyz_adr = np.stack([h.qpos[:3] for h in handles])
        self._yaw_adr = np.array([h.qpos[3] for h in handles])
        self._kinematic: list[int] = []
        self._avatar_obs = np.zeros(3, dtype=np.float32)
        self._avatar_seen = False

    def use_layout(self, layout: WorldLayout | None, seed: tuple[int, ...] | None = None) -> None:
        """Plays every following episode in `layout` (hand-built scenes, probes); None undoes it.

        `seed`: the seed `layout` was drawn from, if it was (recordings store it); a
        hand-built layout has none, and episodes then record `episode_seed` None.
        """
        if layout is not None:
            if layout.params.world_size != self._params.world_size or \
                    layout.params.num_goals != self._params.num_goals:
                raise ValueError("layout's world_size and num_goals must match the task's params")
            if len(layout.spawn_positions) != self.num_players:
                raise ValueError(f"layout has {len(layout.spawn_positions)} spawn points; "
                                 f"the task has {self.num_players} players")
        self._fixed_layout = layout
        self._fixed_seed = None if layout is None or seed is None else tuple(int(x) for x in seed)

    def initialize_episode(self, physics, random_state):
        self._state_version += 1  # a new episode: no snapshot of the last one stays valid
        seed = random_state.randint(0, 2**31 - 1, size=4)
        rng = np.random.default_rng(seed)
        # sample_layout(params, default_rng(list(episode_seed)), players) rebuilds this world;
        # a fixed layout has the seed it was drawn from, or None when it was built by hand.
        if self._fixed_layout is None:
            self.episode_seed = tuple(int(x) for x in seed)
        else:
            self.episode_seed = self._fixed_seed
        layout = self._fixed_layout or sample_layout(self._params, rng, self.num_players)
        self._layout = layout
        model = physics.model.ptr
        self._arena.apply_layout(physics, layout)
        self._lidar.refresh_terrain(model)
        self._lidar.geom_rgb[self._goal_geom_ids] = layout.goal_colors
        for avatar, pos, yaw in zip(self._avatars, layout.spawn_positions, layout.spawn_yaws):
            avatar.reset(physics, pos, yaw)
        self._game_states = [game.PlayerGameState() for _ in self._avatars]
        # Each player's goal entries this episode, as palette indices of the entered
        # goal's colour then (recent_goal_colours; a relocation moves the colours).
        self._entered_colours: list[list[int]] = [[] for _ in self._avatars]
        self._scores = np.zeros(self.num_players)
        self._inside = np.full(self.num_players, -1)
        self._containing = np.full(self.num_players, -1)  # the next step's buffer
        self._step_count = 0
        self._focal_reward = 0.0
        self._player_rewards = self._no_rewards
        self._goal_r2 = layout.goal_radius ** 2
        self._goal_colors_ro = read_only(layout.goal_colors)
        self._use_goals(layout)
        self._dropout = dropout.make_schedule(self._params, rng)
        # Goal relocation (opt-in): its own stream, drawn after every other, so that the
        # episode up to the move is the one without relocation.
        self._relocate_at = self._params.relocation_at
        if self._relocate_at is not None:
            self._relocation_rng = np.random.default_rng(rng.integers(2**63))
        coplayer_visible = self._dropout.initial_visible()
        self._set_coplayers_visible(physics, coplayer_visible)
        self._update_avatar_sensor(physics)
        snapshot = self.snapshot(physics)
        for i, controller in enumerate(self._coplayers, start=1):
            controller.attach(self, physics, i)
            controller.initialize_episode(snapshot, i, random_state)
        self._kinematic = [i for i, c in enumerate(self._coplayers, start=1) if c.kinematic]
        if self._kinematic:
            self._place_kinematic(physics)
        self._state_version += 1

    def before_step(self, physics, action, random_state):
        action = validate_action(action)
        if not self._coplayers:
            self._avatars[0].apply_action(physics, action)
        else:
            # Every player acts on the same state: all actions are chosen and validated
            # before any is applied.
            snapshot = self.snapshot(physics)
            actions = [action] + [None if c.kinematic else validate_action(c.act(snapshot, i))
                                  for i, c in enumerate(self._coplayers, start=1)]
            for avatar, a in zip(self._avatars, actions):
                if a is not None:
                    avatar.apply_action(physics, a)
        self._state_version += 1

    def after_step(self, physics, random_state):
        model, data = physics.model.ptr, physics.data.ptr
        self._step_count += 1
        if self._kinematic:
            self._place_kinematic(physics)
        if self._step_count == self._relocate_at:
            self._relocate_goals(physics)
        # Geom poses for the sensors: mj_step leaves them one substep behind qpos.
        mujoco.mj_kinematics(model, data)
        if self._coplayers:
            visible = self._dropout.next_visible(self._step_count)
            if visible != self._avatars[1].state.visible:
                self._set_coplayers_visible(physics, visible)
        # Goal entries and the AVATAR sensor (after the visibility it reports) in one call.
        self._avatar_seen = len(self._avatars) > 1 and self._avatars[1].state.visible
        current = self._containing
        entries = geometry.entries_and_sensor(
            data.qpos, self._xyz_adr, self._goal_xyz, self._goal_r2, self._inside, current,
            self._avatar_seen, self._yaw_adr[0], self._avatar_obs)
        self._focal_reward = self._score_goal_entries(current, entries)
        self._state_version += 1

    def get_reward(self, physics):
        return self._focal_reward

    def get_discount(self, physics):
        return 1.0

    def should_terminate_episode(self, physics):
        return self._step_count >= self._params.episode_length

    # ---- game -------------------------------------------------------------------------

    def _score_goal_entries(self, current: np.ndarray, entries: int) -> float:
        """Rewards every player whose centre crossed into a goal this step: `current` holds
        each player's goal (-1 for none, from geometry.goal_entries), `entries` how many
        players entered one."""
        focal_reward = 0.0
        if entries:
            rewards = np.zeros(self.num_players)
            for p in np.flatnonzero((current >= 0) & (current != self._inside)):
                goal, previous = int(current[p]), self._game_states[p].last_goal
                reward, self._game_states[p] = game.enter_goal(
                    self._game_states[p], goal, self._layout.orders)
                if goal != previous:  # a re-entry is not progress
                    self._entered_colours[p].append(int(self._layout.goal_color_ids[goal]))
                self._scores[p] += reward
                rewards[p] = reward
                if p == 0:
                    focal_reward = reward
            self._player_rewards = read_only(rewards)
        else:
            self._player_rewards = self._no_rewards
        self._inside, self._containing = current, self._inside
        return focal_reward

    def _relocate_goals(self, physics) -> None:
        """Moves the goals (TaskParams.relocation): a new layout, the goal geoms and the
        game's goal table. A player whose centre a goal now covers counts as already in
        it (no entry without moving)."""
        qpos = physics.data.qpos
        players_xy = qpos[self._xyz_adr][:, :2]
        layout = relocate_goals(self._layout, self._params.relocation, players_xy,
                                self._relocation_rng)
        self._layout = layout
        model = physics.model
        model.geom_pos[self._goal_geom_ids] = layout.goal_positions
        self._use_goals(layout)
        d2 = np.square(qpos[self._xyz_adr][:, None, :] - layout.goal_positions[None]).sum(-1)
        within = d2 < self._goal_r2
        self._inside = np.where(within.any(axis=1), within.argmax(axis=1), -1)
        self._state_version += 1

    def _use_goals(self, layout: WorldLayout) -> None:
        """The goals of `layout` (an episode's, or after a relocation) for scoring and
        for the episode record: the snapshot's fields that hold until the goals move, in
        the record's order (the goals' colours never change within an episode)."""
        self._goal_xyz = layout.goal_positions
        self._goal_positions_ro = read_only(layout.goal_positions)
        self._episode_record = (self._goal_positions_ro, self._goal_colors_ro,
                                layout.goal_radius, layout.orders, layout.crossings,
                                self._params.world_size)

    def _place_kinematic(self, physics) -> None:
        """Puts replayed avatars where their recording says they are at this step."""
        snapshot = self.snapshot(physics)
        for i in self._kinematic:
            position, yaw = self._coplayers[i - 1].pose(snapshot, i)
            self._avatars[i].place(physics, position, yaw)
        self._state_version += 1

    def _set_coplayers_visible(self, physics, visible: bool) -> None:
        for avatar, controller in zip(self._avatars[1:], self._coplayers):
            avatar.set_visible(physics, visible, collides=not controller.kinematic)

    # ---- observations -----------------------------------------------------------------

    def _check_player(self, player) -> None:
        if not 0 <= player < len(self._avatars):
            raise ValueError(f"player={player!r} is outside the task's players "
                             f"[0, {len(self._avatars) - 1}]")

    def cast_lidar(self, physics, player: int = 0, out: np.ndarray | None = None) -> np.ndarray:
        """Player `player`'s (14, 14, 9) float32 LIDAR reading in the current state, from
        its own viewpoint (its own body excluded); player 0's is the "lidar" observation
        (both are its avatar's `AvatarObservables.read_lidar`).

        out: a C-contiguous float32 array of that shape to write into (returned).
        """
        self._check_player(player)
        return self._avatars[player].observables.read_lidar(physics, out)

    def avatar_sensor(self, physics, player: int = 0) -> tuple[np.ndarray, bool]:
        """Player `player`'s AVATAR sensor in the current state: the nearest other visible
        player's offset (3,) float32 in `player`'s frame (x forward, y left, z up), and
        whether any other player is visible (zeros when none is). Player 0's is the
        "avatar" and "avatar_visible" observations. A hidden (dropped-out) player still
        senses the others; the focal player is never hidden."""
        self._check_player(player)
        return self._avatars[player].observables.read_avatar(physics)

    def goal_sensor(self, physics, player: int = 0) -> tuple[np.ndarray, bool, float]:
        """Privileged readings of the game's hidden order for player `player` (training
        targets and shaping only, never an agent's input; see wrappers.GoalSensor):
        the offset (3,) float32 of the goal that pays next, in the player's frame (x
        forward, y left, z up; zeros while it is not fixed), whether it is fixed (the
        direction is known: rules.game.next_goal), and the distance in metres to the
        nearest goal whose entry would pay now (rules.game.paying_goals)."""
        self._check_player(player)
        qpos = physics.data.qpos
        here = qpos[self._xyz_adr[player]]
        yaw = float(qpos[int(self._yaw_adr[player])])
        state, orders = self._game_states[player], self._layout.orders
        paying = list(game.paying_goals(state, orders))
        offsets = self._goal_xyz[paying] - here
        nearest = float(np.sqrt(np.min(np.sum(offsets[:, :2] ** 2, axis=1))))
        out = np.zeros(3, dtype=np.float32)
        goal = game.next_goal(state, orders)
        if goal is not None:
            dx, dy, dz = self._goal_xyz[goal] - here
            c, s = math.cos(yaw), math.sin(yaw)
            out[:] = (c * dx + s * dy, -s * dx + c * dy, dz)
        return out, goal is not None, nearest

    def next_goal_colour(self, player: int = 0) -> int:
        """Privileged, as goal_sensor: the palette index (dimensions.GOAL_PALETTE) of the
        goal that pays next for player `player`, or -1 while its direction is not fixed."""
        self._check_player(player)
        goal = game.next_goal(self._game_states[player], self._layout.orders)
        return -1 if goal is None else int(self._layout.goal_color_ids[goal])

    def recent_goal_colours(self, player: int = 0, count: int = 3) -> np.ndarray:
        """The palette indices (dimensions.GOAL_PALETTE) of the colours of the last
        `count` goals player `player` entered this episode, the most recent first, -1
        where it has entered fewer (re-entering the goal just left does not count again,
        as the game does not): what the player itself saw (no hidden order is in it),
        read from the game's state for a training target (wrappers.GoalSensor)."""
        self._check_player(player)
        if count < 1:
            raise ValueError(f"count={count!r} must be >= 1")
        out = np.full(count, -1, dtype=np.int32)
        entered = self._entered_colours[player][-count:][::-1]
        out[:len(entered)] = entered
        return out

    def player_observation(self, physics, player: int) -> dict[str, np.ndarray]:
        """Player `player`'s observation in the current state, with the keys, shapes and
        dtypes of the environment's: "lidar" (14, 14, 9) float32 from its own viewpoint,
        "avatar" (3,) float32 and "avatar_visible" () float32 (its AVATAR sensor) and
        "prev_reward" () float32 (its reward of the step that led here, 0 after a reset).
        Player 0's is the environment's observation; co-players driven by actors
        (`coplayers.ActorCoPlayer`), PettingZoo agents and viewers all read this one."""
        avatar, seen = self.avatar_sensor(physics, player)
        return {"lidar": self.cast_lidar(physics, player), "avatar": avatar,
                "avatar_visible": np.asarray(seen, dtype=np.float32),
                "prev_reward": np.asarray(self._player_rewards[player], dtype=np.float32)}

    def _update_avatar_sensor(self, physics) -> None:
        """The focal avatar's AVATAR sensor at an episode's start (`read_avatar`), kept
        for both of its observables; `after_step` refreshes it once per step, in one
        call with the goal entries."""
        reading, self._avatar_seen = self._avatars[0].observables.read_avatar(physics)
        self._avatar_obs[:] = reading

    def _observe_avatar(self, physics):
        return self._avatar_obs.copy()

    def _observe_avatar_visible(self, physics):
        return np.float32(self._avatar_seen)

    def _observe_prev_reward(self, physics):
        # The reward of the step that led here (0 at the first step), as the paper feeds it.
        return np.float32(self._focal_reward)

    # ---- tools ------------------------------------------------------------------------

    def snapshot(self, physics) -> Snapshot:
        """A frozen record of the current state; see `goalcycle_suite.snapshot.Snapshot`.

        Built once per state: co-players, recorders and tools that ask again between two
        changes get the same (immutable) record.
        """
        qpos = physics.data.qpos
        # The version covers the task's own state; qpos covers edits from outside.
        key = (self._state_version, qpos.tobytes())
        if key == self._snapshot_key:
            return self._snapshot_cache
        # One read-only copy of every player's position (each player's row is a view of
        # it, never of live simulation memory) and every yaw wrapped to [-pi, pi) (Python
        # floats follow the same IEEE operations as numpy's, remainder included).
        positions = qpos[self._xyz_adr]
        positions.setflags(write=False)
        yaws = qpos[self._yaw_adr].tolist()
        scores = self._scores.tolist()
        game_states = self._game_states
        players = []
        for i, avatar in enumerate(self._avatars):
            state = avatar.state
            players.append(make_player_snapshot(
                positions[i], (yaws[i] + math.pi) % _TAU - math.pi, scores[i],
                bool(state.visible), game_states[i].last_goal, state.crouched))
        self._snapshot_cache = make_snapshot(*self._episode_record, self._step_count,
                                             tuple(players), self._layout)
        self._snapshot_key = key
        return self._snapshot_cache
