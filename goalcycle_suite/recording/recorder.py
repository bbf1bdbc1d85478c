"""`RecordingEnvironment`: writes one MCAP file per episode of any suite environment.

    from goalcycle_suite import suite
    from goalcycle_suite.recording import RecordingEnvironment

    with RecordingEnvironment(suite.load("goalcycle", "five_goals"),
                              "runs/ep_{episode:04d}.mcap") as env:
        timestep = env.reset()
        while not timestep.last():
            timestep = env.step(action)

Everything but `reset`, `step` and `close` is the wrapped environment's (specs, `task`,
`physics`). A file is finished when its episode ends, when the environment is reset or
closed, when the with-block exits (also on an exception), and, as a safety net, when the
wrapper is garbage-collected or the interpreter exits. While an episode runs, a chunk is
written out every `flush_every` steps, so a file cut short by a crash is readable up to
its last complete chunk (`read_trajectory(path, allow_truncated=True)`).

An agent's belief in a state goes on the belief topics when the caller hands it over
after choosing its action and before taking the step:

        action = agent.select_action(timestep.observation)
        env.record_belief(Belief(coplayer_position=..., mean_action=..., value=...))
        timestep = env.step(action)

The belief channels are registered at an episode's first belief: a recording without
beliefs is byte for byte what it would be without this feature.
"""

from __future__ import annotations

import dataclasses
import json
import os
import weakref
from importlib import metadata as importlib_metadata
from typing import Mapping

import dm_env
import numpy as np

from goalcycle_suite import dimensions as dims
from goalcycle_suite.recording import schemas
from goalcycle_suite.recording.belief import Belief
from goalcycle_suite.recording.mcap_writer import McapWriter
from goalcycle_suite.recording.scene import StepEncoder, belief_update, world_update
from goalcycle_suite.wrappers import EnvironmentWrapper

COMPRESSIONS = ("zstd", "lz4", "none")
# Chunks are finished every `flush_every` steps; this cap only bounds a chunk's memory.
_CHUNK_SIZE_CAP = 4 * 1024 * 1024
_ZSTD_LEVEL = 1


def package_version() -> str:
    try:
        return importlib_metadata.version("goalcycle-suite")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _json(value) -> str:
    return json.dumps(value, separators=(",", ":"))


_JSON_BOOL = {True: "true", False: "false"}


def _state_format(players: int) -> str:
    """%-format of the per-player fields of a /step record (schemas.STEP_SCHEMA)."""
    def array(item: str) -> str:
        return "[" + ",".join([item] * players) + "]"
    return ('"rewards":' + array("%r") + ',"scores":' + array("%r") + ',"visible":'
            + array("%s") + ',"crouched":' + array("%s") + ',"last_goal":' + array("%s")
            + ',"goal_entered":%s,"goals_entered":' + array("%s"))


def _layout_record(layout) -> dict:
    """The numbers of a world, for readers that do not rebuild it from its seed."""
    return {
        "pillars": np.asarray(layout.pillars).tolist(),
        "logs": np.asarray(layout.logs).tolist(),
        "goal_color_ids": np.asarray(layout.goal_color_ids).tolist(),
        "spawn_positions": np.asarray(layout.spawn_positions).tolist(),
        "spawn_yaws": np.asarray(layout.spawn_yaws).tolist(),
        "terrain_flat": bool(layout.terrain.flat),
        "terrain_cell": float(layout.terrain.cell),
    }


class _EpisodeFile:
    """One episode's MCAP file: its writer, channels and per-step encoder."""

    def __init__(self, path: str, episode: int, task, physics, source: str,
                 extra_metadata: Mapping[str, str], compression: str, flush_every: int):
        directory = os.path.dirname(path)
        if directory:
            os.makedirs(directory, exist_ok=True)
        self.path = path
        snapshot = task.snapshot(physics)
        self.num_players = len(snapshot.players)
        self._flush_every = flush_every
        self.steps = 0
        self.closed = False
        self._encoder = StepEncoder(self.num_players)
        self._goals = np.ascontiguousarray(snapshot.goal_positions, dtype=float)
        self._goals_source = snapshot.goal_positions
        self._goal_moves: list = []  # (step, goal positions) when the goals moved
        self._goal_r2 = float(snapshot.goal_radius) ** 2
        self._inside = np.full(self.num_players, -1, dtype=np.int64)
        self._scores = [0.0] * self.num_players
        self._queue: list = []
        self._beliefs: list = []  # (state, snapshot, belief) not yet encoded
        self._belief_step = -1    # the last state that has a belief
        self._belief_channels: dict[str, int] | None = None
        self._neuron_names: tuple[str, ...] | None = None
        self._marker_shown = False
        self._last_snapshot = None
        self._state_format = _state_format(self.num_players)
        self._json_goal = {None: "null", -1: "null",
                           **{g: str(g) for g in range(len(snapshot.goal_positions))}}
        self._stream = open(path, "wb")
        self._writer = None
        try:
            self._writer = McapWriter(self._stream, compression=compression,
                                      level=_ZSTD_LEVEL, chunk_size=_CHUNK_SIZE_CAP)
            self._writer.start(profile=schemas.PROFILE,
                               library=f"goalcycle_suite/{package_version()}")
            self._channels = self._register_channels()
            self._write_episode_metadata(episode, task, snapshot, source, extra_metadata)
        except BaseException:
            self.closed = True
            try:
                if self._writer is not None:
                    self._writer.finish()
            finally:
                self._stream.close()
            raise

    def _register_channels(self) -> dict[str, int]:
        channels = {}
        schema_ids = {}
        for topic, message_class in schemas.PROTOBUF_TOPICS.items():
            name = message_class.DESCRIPTOR.full_name
            if name not in schema_ids:
                schema_ids[name] = self._writer.register_schema(
                    name=name, encoding="protobuf",
                    data=schemas.file_descriptor_set(message_class))  # cached
            channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=schema_ids[name])
        step_schema = self._writer.register_schema(
            name=schemas.STEP_SCHEMA["title"], encoding="jsonschema",
            data=schemas.step_schema_bytes())
        channels[schemas.TOPIC_STEP] = self._writer.register_channel(
            topic=schemas.TOPIC_STEP, message_encoding="json", schema_id=step_schema)
        return channels

    def _write_episode_metadata(self, episode, task, snapshot, source, extra) -> None:
        layout = snapshot.layout if snapshot.layout is not None else task.layout
        params = task.params
        seed = getattr(task, "episode_seed", None)
        record = {
            "format": schemas.FORMAT,
            "format_version": str(schemas.FORMAT_VERSION),
            "package_version": package_version(),
            "source": str(source),
            "episode": str(episode),
            "episode_seed": _json(None if seed is None else [int(s) for s in seed]),
            "params": _json(dataclasses.asdict(params)),
            "num_players": str(self.num_players),
            "player_roles": _json(["focal"] + ["coplayer"] * (self.num_players - 1)),
            "orders": _json([list(o) for o in snapshot.orders]),
            "crossings": str(int(snapshot.crossings)),
            "world_size": repr(float(snapshot.world_size)),
            "goal_positions": _json(np.asarray(snapshot.goal_positions).tolist()),
            "goal_colors": _json(np.asarray(snapshot.goal_colors).tolist()),
            "goal_radius": repr(float(snapshot.goal_radius)),
            "control_timestep": repr(float(dims.CONTROL_TIMESTEP)),
            "layout": _json(_layout_record(layout)) if layout is not None else "null",
        }
        for key, value in extra.items():
            if key in record:
                raise ValueError(f"metadata key {key!r} is reserved by the recorder")
            record[str(key)] = str(value)
        self._writer.add_metadata(schemas.METADATA_EPISODE, record)
        if layout is not None:
            self._writer.add_message(self._channels[schemas.TOPIC_WORLD], 0,
                                     world_update(layout), 0)

    def write_step(self, snapshot, lidar, action, reward) -> None:
        """Queues one step; every `flush_every` steps the queue is written as one chunk.

        Encoding a batch of steps in one go runs several times faster than the same work
        interleaved with physics steps (the interpreter's and CPU's caches stay warm).
        `lidar` is kept by reference until then (observations are fresh arrays).
        """
        if snapshot.goal_positions is not self._goals_source:
            self._goals_moved(snapshot)
        if action is not None:  # a copy: the caller may reuse its array
            action = action.tolist() if isinstance(action, np.ndarray) else \
                np.asarray(action, dtype=np.float64).tolist()
        queue = self._queue
        queue.append((snapshot, lidar, action, reward))
        self._last_snapshot = snapshot
        self.steps += 1
        if len(queue) >= self._flush_every or self.steps == 1:
            self.flush()

    def write_belief(self, belief: Belief) -> None:
        """Queues the belief of the last state written (the one the agent acted on); it
        goes into the same chunks as the steps."""
        if not isinstance(belief, Belief):
            raise ValueError(f"belief={belief!r} is a {type(belief).__name__}; expected a "
                             "goalcycle_suite.recording.Belief")
        state = self.steps - 1
        if state < 0:
            raise ValueError("record_belief: no state is recorded yet; call reset first")
        if state == self._belief_step:
            raise ValueError(f"record_belief: state {state} already has a belief; one "
                             "belief per state, handed over before the step")
        if belief.neurons:
            names = tuple(belief.neurons)
            if self._neuron_names is None:
                self._neuron_names = names
            elif set(names) != set(self._neuron_names):
                raise ValueError(f"Belief.neurons names {sorted(names)} in state {state}; "
                                 f"expected this episode's names {sorted(self._neuron_names)}"
                                 " (or none)")
        self._register_belief_channels()
        self._belief_step = state
        self._beliefs.append((state, self._last_snapshot, belief))

    def _register_belief_channels(self) -> None:
        channels = self._belief_channels
        if channels is None:
            channels = self._belief_channels = {}
            schema = self._writer.register_schema(
                name="foxglove.SceneUpdate", encoding="protobuf",
                data=schemas.file_descriptor_set(schemas.PROTOBUF_TOPICS[schemas.TOPIC_SCENE]))
            channels[schemas.TOPIC_BELIEF_ATTENTION] = self._writer.register_channel(
                topic=schemas.TOPIC_BELIEF_ATTENTION, message_encoding="protobuf",
                schema_id=schema)
            channels[schemas.TOPIC_BELIEF_POLICY] = self._json_channel(
                schemas.TOPIC_BELIEF_POLICY, schemas.BELIEF_POLICY_SCHEMA)
        if self._neuron_names is not None and schemas.TOPIC_BELIEF_NEURONS not in channels:
            channels[schemas.TOPIC_BELIEF_NEURONS] = self._json_channel(
                schemas.TOPIC_BELIEF_NEURONS, schemas.belief_neurons_schema(self._neuron_names))

    def _json_channel(self, topic: str, schema: dict) -> int:
        schema_id = self._writer.register_schema(
            name=schema["title"], encoding="jsonschema", data=_json(schema).encode())
        return self._writer.register_channel(topic=topic, message_encoding="json",
                                             schema_id=schema_id)

    def _encode_beliefs(self) -> None:
        """Encodes the queued beliefs into the open chunk."""
        channels = self._belief_channels
        messages = []
        for state, snapshot, belief in self._beliefs:
            t = int(round(state * dims.CONTROL_TIMESTEP * 1e9))
            position, error, nearest = belief.coplayer_position, None, None
            if position is not None:
                nearest = _nearest_visible(snapshot)
                if nearest is not None:
                    error = float(np.linalg.norm(np.subtract(position, nearest)))
            if position is not None or self._marker_shown:
                messages.append((t, channels[schemas.TOPIC_BELIEF_ATTENTION],
                                 belief_update(t, position, nearest, error)))
                self._marker_shown = position is not None
            messages.append((t, channels[schemas.TOPIC_BELIEF_POLICY], _json({
                "step": state,
                "mean_action": None if belief.mean_action is None else list(belief.mean_action),
                "value": belief.value,
                "coplayer_position": None if position is None else list(position),
                "coplayer_error": error}).encode()))
            if belief.neurons:
                messages.append((t, channels[schemas.TOPIC_BELIEF_NEURONS], _json(
                    {"step": state, "activations": belief.neurons}).encode()))
        self._writer.add_batch(messages)
        self._beliefs.clear()

    def _goals_moved(self, snapshot) -> None:
        """The goals were relocated (TaskParams.relocation): the steps before are encoded
        with the old goals, the new world goes on /world at this step's time, and the end
        record lists the move."""
        self._encode()
        self._goals_source = snapshot.goal_positions
        self._goals = np.ascontiguousarray(snapshot.goal_positions, dtype=float)
        self._goal_moves.append((int(snapshot.step), self._goals.tolist()))
        # As the task scores it: a player a moved goal now covers has not entered it.
        positions = np.array([p.position for p in snapshot.players], dtype=float)
        within = np.square(positions[:, None, :] - self._goals[None]).sum(-1) < self._goal_r2
        self._inside = np.where(within.any(axis=1), within.argmax(axis=1), -1)
        if snapshot.layout is not None:
            t = int(round(snapshot.step * dims.CONTROL_TIMESTEP * 1e9))
            self._writer.add_message(self._channels[schemas.TOPIC_WORLD], t,
                                     world_update(snapshot.layout), t)

    def flush(self) -> None:
        """Encodes the queued steps, ends the chunk and has it written out."""
        self._encode()
        self._writer.flush()

    def _encode(self) -> None:
        """Encodes the queued steps (and beliefs) into the open chunk."""
        queue = self._queue
        if not queue:
            if self._beliefs:
                self._encode_beliefs()
            return
        players = [entry[0].players for entry in queue]
        steps = [entry[0].step for entry in queue]
        num_players = self.num_players
        positions = np.array([p.position for ps in players for p in ps]).reshape(-1, num_players, 3)
        yaws = np.array([p.yaw for ps in players for p in ps]).reshape(-1, num_players)
        scores = [[p.score for p in ps] for ps in players]
        visible = [[p.visible for p in ps] for ps in players]
        crouched = [[p.crouched for p in ps] for ps in players]
        last_goal = [[p.last_goal for p in ps] for ps in players]
        # The goal each player's centre is in (-1: none); entered when it differs from
        # the step before, as the task scores it.
        d2 = np.square(positions[:, :, None, :] - self._goals).sum(axis=-1)
        within = d2 < self._goal_r2
        inside = np.where(within.any(axis=-1), within.argmax(axis=-1), -1)
        before = np.concatenate([self._inside[None], inside[:-1]])
        entered = np.where((inside >= 0) & (inside != before), inside, -1).tolist()
        self._inside = inside[-1]
        rewards = np.diff(np.array([self._scores] + scores, dtype=float), axis=0).tolist()
        self._scores = scores[-1]
        lidar = np.array([entry[1] for entry in queue], dtype=np.float32).reshape(
            len(queue), -1, dims.LIDAR_CHANNELS)
        # Actions as the task applies them (clipped to [-1, 1]), at float32 precision:
        # 9 significant digits print a float32 exactly, and format 3x faster than repr.
        actions = [entry[2] for entry in queue if entry[2] is not None]
        if actions:
            actions = np.clip(np.array(actions, dtype=np.float64), -1.0, 1.0).astype(
                np.float32).tolist()
            action_format = "[" + ",".join(["%.9g"] * len(actions[0])) + "]"
            actions = iter([action_format % tuple(a) for a in actions])
        times = np.rint(np.array(steps) * (dims.CONTROL_TIMESTEP * 1e9)).astype(np.int64).tolist()

        encoder = self._encoder
        stamps = encoder.timestamps(times)
        transforms = encoder.transforms(stamps, positions, yaws)
        clouds = encoder.lidar(stamps, lidar)
        channels = self._channels
        tf_channel, scene_channel = channels[schemas.TOPIC_TF], channels[schemas.TOPIC_SCENE]
        lidar_channel, step_channel = channels[schemas.TOPIC_LIDAR], channels[schemas.TOPIC_STEP]
        goal, boolean = self._json_goal, _JSON_BOOL
        state_format, rest, last_state = self._state_format, "", None
        messages = []
        add = messages.append
        for k, entry in enumerate(queue):
            t = times[k]
            add((t, tf_channel, transforms[k]))
            # The players' part of the scene and of the /step record changes only when a
            # player scores, enters a goal, crouches or drops out: it is encoded only then.
            state = (rewards[k], scores[k], visible[k], crouched[k], last_goal[k], entered[k])
            if state != last_state:
                last_state = state
                scene = encoder.scene(stamps[k], scores[k], visible[k], crouched[k])
                if scene is not None:
                    add((t, scene_channel, scene))
                # Formatted by hand: several times faster than json.dumps. Every number
                # is an int or a finite float, whose repr is valid JSON.
                row = entered[k]
                rest = state_format % (
                    *rewards[k], *scores[k], *[boolean[v] for v in visible[k]],
                    *[boolean[v] for v in crouched[k]], *[goal[g] for g in last_goal[k]],
                    goal[row[0]], *[goal[g] for g in row])
            add((t, lidar_channel, clouds[k]))
            record = '{"step":%d,"reward":%r,"action":%s,%s}' % (
                steps[k], float(entry[3]), "null" if entry[2] is None else next(actions), rest)
            add((t, step_channel, record.encode()))
        self._writer.add_batch(messages)
        queue.clear()
        if self._beliefs:
            self._encode_beliefs()

    def close(self, reason: str, complete: bool) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.flush()
            self._writer.add_metadata(schemas.METADATA_END, {
                "steps": str(max(self.steps - 1, 0)),
                "complete": "true" if complete else "false",
                "reason": reason,
                "final_scores": _json(list(self._scores)),
                "goal_moves": _json([[step, goals] for step, goals in self._goal_moves]),
            })
        finally:
            try:
                self._writer.finish()
            finally:
                self._stream.close()


def _nearest_visible(snapshot):
    """The position of the visible co-player nearest the focal player (None: none is),
    the player the AVATAR sensor and the attention head's target describe."""
    if snapshot is None:
        return None
    focal = np.asarray(snapshot.players[0].position, dtype=float)
    best, nearest = np.inf, None
    for player in snapshot.players[1:]:
        if player.visible:
            d2 = float(np.square(np.asarray(player.position, dtype=float) - focal).sum())
            if d2 < best:
                best, nearest = d2, tuple(float(v) for v in player.position)
    return nearest


class _Sink:
    """Holds the open episode file, so a finaliser can close it without the wrapper."""

    def __init__(self):
        self.file: _EpisodeFile | None = None

    def close(self, reason: str, complete: bool = False) -> None:
        file, self.file = self.file, None
        if file is not None:
            file.close(reason, complete)


class RecordingEnvironment(EnvironmentWrapper):
    """Wraps a suite environment and records each episode to its own MCAP file.

    Args:
      env: a suite environment (`suite.load(...)`): it must expose `task` (a
        GoalCycleTask) and `physics`.
      path_template: file path with an `{episode}` field, e.g.
        "runs/ep_{episode:04d}.mcap"; parent folders are created.
      source: free-form label stored in the metadata ("synthetic", "human", a policy).
      metadata: further str -> str pairs for the episode metadata record.
      compression: "zstd" (default), "lz4" or "none".
      flush_every: steps per MCAP chunk; a crash loses at most this many steps.
      first_episode: index of the first episode's file.
    """

    def __init__(self, env, path_template: str, *, source: str = "synthetic",
                 metadata: Mapping[str, str] | None = None, compression: str = "zstd",
                 flush_every: int = 150, first_episode: int = 0):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression={compression!r} is not one of {COMPRESSIONS}")
        if int(flush_every) < 1:
            raise ValueError(f"flush_every={flush_every!r} must be a positive number of steps")
        try:
            first, second = (str(path_template).format(episode=k) for k in (0, 1))
        except (KeyError, IndexError, ValueError) as error:
            raise ValueError(f"path_template {path_template!r} must be a format string whose "
                             f"only field is {{episode}}: {error}") from None
        if first == second:
            raise ValueError(f"path_template {path_template!r} has no {{episode}} field, so "
                             "every episode would overwrite the same file")
        self._env = env
        self._template = str(path_template)
        self._source = source
        self._metadata = dict(metadata or {})
        self._compression = compression
        self._flush_every = int(flush_every)
        self._next_episode = int(first_episode)
        self._sink = _Sink()
        self._finalizer = weakref.finalize(self, self._sink.close, "finalizer")
        self._paths: list[str] = []
        self._needs_reset = True
        self._task = self._physics = None

    # ---- what the wrapper adds --------------------------------------------------------

    @property
    def environment(self):
        """The wrapped environment."""
        return self._env

    @property
    def path(self) -> str | None:
        """The file of the episode being recorded (None between episodes)."""
        return None if self._sink.file is None else self._sink.file.path

    @property
    def paths(self) -> tuple[str, ...]:
        """Every file this wrapper has started, in order."""
        return tuple(self._paths)

    def record_belief(self, belief: Belief) -> None:
        """Records the focal agent's belief in the current state (the one it has just
        chosen its action in): call it between choosing the action and `step`. At most
        one per state; the first of an episode registers the belief topics
        (schemas.TOPIC_BELIEF_*)."""
        file = self._sink.file
        if file is None:
            raise ValueError("record_belief: no episode is being recorded (call reset first; "
                             "the last state of an episode takes no belief)")
        file.write_belief(belief)

    # ---- dm_env.Environment -----------------------------------------------------------

    def reset(self) -> dm_env.TimeStep:
        self._sink.close("reset")
        timestep = self._env.reset()
        self._start_episode(timestep)
        return timestep

    def step(self, action) -> dm_env.TimeStep:
        if self._needs_reset:
            return self.reset()
        timestep = self._env.step(action)
        if timestep.first():  # the wrapped environment began a new episode itself
            self._sink.close("reset")
            self._start_episode(timestep)
            return timestep
        self._record(timestep, action)
        if timestep.last():
            self._sink.close("episode end", complete=True)
            self._needs_reset = True
        return timestep

    def close(self) -> None:
        try:
            self._sink.close("close")
        finally:
            self._env.close()

    def __exit__(self, exc_type, exc, traceback):
        if exc_type is not None:
            self._sink.close(f"exception: {exc_type.__name__}: {exc}")
        self.close()


    # ---- recording --------------------------------------------------------------------

    def _start_episode(self, timestep) -> None:
        # The physics can change at a reset (composer recompiles on request).
        self._task, self._physics = self._env.task, self._env.physics
        path = self._template.format(episode=self._next_episode)
        self._sink.file = _EpisodeFile(path, self._next_episode, self._task,
                                       self._physics, self._source,
                                       self._metadata, self._compression, self._flush_every)
        self._paths.append(path)
        self._next_episode += 1
        self._needs_reset = False
        self._record(timestep, None)

    def _record(self, timestep, action) -> None:
        file = self._sink.file
        if file is None:
            return
        task, physics = self._task, self._physics
        observation = timestep.observation
        lidar = observation.get("lidar") if isinstance(observation, dict) else None
        if lidar is None:
            lidar = task.cast_lidar(physics)
        reward = 0.0 if timestep.reward is None else timestep.reward
        file.write_step(task.snapshot(physics), lidar, action, reward)
