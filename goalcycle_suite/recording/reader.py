"""`read_trajectory(path) -> Trajectory`: a recorded episode as arrays.

The whole file is read with CRC validation (every chunk's and the data section's). A
file that is not MCAP, is corrupt, was cut short, or is an MCAP file that this package
did not write raises `RecordingError` (a ValueError) naming the file. A file cut short
by a crash can still be read up to its last complete chunk with `allow_truncated=True`.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import struct
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, DataEnd, Message, Metadata
from mcap.stream_reader import StreamReader

from goalcycle_suite import dimensions as dims
from goalcycle_suite.params import TaskParams
from goalcycle_suite.recording import schemas
from goalcycle_suite.recording.belief import ACTION_SIZE, BeliefTrack

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length


class RecordingError(ValueError):
    """A file that is not a readable GoalCycle3D recording (the message names the file)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """One recorded episode. T = num_steps control steps, P players (0 = focal).

    Per-state arrays have T + 1 rows (row t is the state after t steps, row 0 the reset):
      steps (T+1,), times (T+1,) seconds, positions (T+1, P, 3), yaws (T+1, P) radians
      (world frame, 0 = +x, counter-clockwise), scores (T+1, P), visible (T+1, P),
      crouched (T+1, P), last_goal (T+1, P) and goal_entered (T+1, P) (goal indices, -1
      for none).
    Per-step arrays have T rows (row t led from state t to state t + 1):
      rewards (T,) the focal reward, player_rewards (T, P), actions (T, 5) the focal
      actions as the task applied them (clipped to [-1, 1]), at float32 precision.
    The world and game: goal_positions (n, 3), goal_colors (n, 3), goal_radius, params
    (TaskParams), episode_seed (the 4 ints the world was drawn from, or None), orders,
    crossings. complete: the episode ran to its end; truncated: the file was cut short
    and read with allow_truncated=True. metadata: the raw episode metadata record.
    beliefs: the focal agent's beliefs (a BeliefTrack: the belief topics), or None when
    the recording has none.
    """

    path: str
    steps: np.ndarray
    times: np.ndarray
    positions: np.ndarray
    yaws: np.ndarray
    scores: np.ndarray
    visible: np.ndarray
    crouched: np.ndarray
    last_goal: np.ndarray
    goal_entered: np.ndarray
    rewards: np.ndarray
    player_rewards: np.ndarray
    actions: np.ndarray
    goal_positions: np.ndarray
    goal_colors: np.ndarray
    goal_radius: float
    params: TaskParams
    episode_seed: tuple[int, ...] | None
    orders: tuple[tuple[int, ...], tuple[int, ...]]
    crossings: int
    num_players: int
    source: str
    package_version: str
    complete: bool
    truncated: bool
    end_reason: str | None
    metadata: dict[str, str] = dataclasses.field(repr=False)
    # (step, goal positions (n, 3)) each time the goals moved (TaskParams.relocation):
    # from state `step` on they are there; `goal_positions` is where they began.
    goal_moves: tuple = ()
    beliefs: BeliefTrack | None = None

    def goal_positions_at(self, step: int) -> np.ndarray:
        """Where the goals were in state `step`."""
        positions = self.goal_positions
        for moved_at, moved in self.goal_moves:
            if step >= moved_at:
                positions = moved
        return positions

    @property
    def num_steps(self) -> int:
        return len(self.steps) - 1

    def world_layout(self):
        """The recorded world rebuilt from `episode_seed` (checked against the goals)."""
        from goalcycle_suite.arenas.layout import sample_layout
        if self.episode_seed is None:
            raise RecordingError(f"{self.path}: the recording has no episode_seed to "
                                 "rebuild its world from")
        layout = sample_layout(self.params, np.random.default_rng(list(self.episode_seed)),
                               self.num_players)
        if not np.allclose(layout.goal_positions, self.goal_positions, atol=1e-9):
            raise RecordingError(f"{self.path}: episode_seed {self.episode_seed} does not "
                                 "rebuild the recorded world (was it a hand-built layout?)")
        return layout


def _frame(data: bytes, path: str) -> tuple[int, bool, bool]:
    """Walks the records' framing: (bytes up to the last whole record, has a footer,
    ends inside a record)."""
    pos = len(MCAP_MAGIC)
    size = len(data)
    while pos + _RECORD_HEADER.size <= size:
        opcode, length = _RECORD_HEADER.unpack_from(data, pos)
        end = pos + _RECORD_HEADER.size + length
        if end > size:
            return pos, False, True
        if opcode == Opcode.FOOTER:
            if data[end:end + len(MCAP_MAGIC)] != MCAP_MAGIC:
                raise RecordingError(f"{path}: corrupt MCAP file: no closing magic after "
                                     "the footer")
            return end + len(MCAP_MAGIC), True, False
        pos = end
    return pos, False, pos < size


def _read_records(data: bytes, path: str):
    """Schemas, channels, messages and metadata of the (whole-record) bytes `data`."""
    records = []
    try:
        for record in StreamReader(io.BytesIO(data), validate_crcs=True,
                                   record_size_limit=len(data)).records:
            records.append(record)
    except EndOfFile:
        pass  # a prefix of whole records ends without a footer
    except Exception as error:  # CRC mismatch, bad compression, garbled record
        raise RecordingError(f"{path}: corrupt MCAP file: {type(error).__name__}: {error}") \
            from error
    return records


def _params(fields: dict, path: str) -> TaskParams:
    known = {f.name for f in dataclasses.fields(TaskParams)}
    try:
        return TaskParams(**{k: v for k, v in fields.items() if k in known})
    except (TypeError, ValueError) as error:
        raise RecordingError(f"{path}: its TaskParams are not valid here: {error}") from error


def read_trajectory(path, *, allow_truncated: bool = False) -> Trajectory:
    """Reads a recording written by `RecordingEnvironment` (see the module docstring)."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        data = f.read()
    if not data.startswith(MCAP_MAGIC):
        raise RecordingError(f"{path} is not an MCAP file (it does not begin with MCAP's "
                             "magic bytes)")
    whole, has_footer, partial = _frame(data, path)
    records = _read_records(data[:whole], path)
    if has_footer and not any(isinstance(r, DataEnd) for r in records):
        raise RecordingError(f"{path}: corrupt MCAP file: no data end record")

    episode: dict[str, str] | None = None
    end: dict[str, str] | None = None
    channels: dict[int, Channel] = {}
    tf: dict[int, bytes] = {}
    steps: dict[int, bytes] = {}
    beliefs: dict[str, list[bytes]] = {}
    belief_topics = (schemas.TOPIC_BELIEF_POLICY, schemas.TOPIC_BELIEF_NEURONS)
    for record in records:
        if isinstance(record, Metadata):
            if record.name == schemas.METADATA_EPISODE:
                episode = dict(record.metadata)
            elif record.name == schemas.METADATA_END:
                end = dict(record.metadata)
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise RecordingError(f"{path}: corrupt MCAP file: a message on unknown "
                                     f"channel {record.channel_id}")
            if channel.topic == schemas.TOPIC_TF:
                tf[record.log_time] = record.data
            elif channel.topic == schemas.TOPIC_STEP:
                steps[record.log_time] = record.data
            elif channel.topic in belief_topics:
                beliefs.setdefault(channel.topic, []).append(record.data)
    if episode is None or episode.get("format") != schemas.FORMAT:
        raise RecordingError(f"{path} is an MCAP file but not a goalcycle_suite recording "
                             f"(no {schemas.METADATA_EPISODE!r} metadata record)")
    if int(episode.get("format_version", "0")) > schemas.FORMAT_VERSION:
        raise RecordingError(f"{path} has recording format version "
                             f"{episode['format_version']}; this package reads up to "
                             f"{schemas.FORMAT_VERSION}: upgrade goalcycle_suite")

    try:
        rows = _step_rows(steps, tf, int(episode["num_players"]))
        rows["beliefs"] = _belief_track(beliefs, len(rows["step"]))
    except (KeyError, ValueError, TypeError, IndexError) as error:
        raise RecordingError(f"{path}: corrupt recording: {type(error).__name__}: {error}") \
            from error
    num_steps = len(rows["step"]) - 1
    if not has_footer and not allow_truncated:
        where = (f"inside a record at byte {whole} of {len(data)}" if partial
                 else f"after its last whole record, at byte {whole}")
        raise RecordingError(
            f"{path} is truncated: it ends {where}, without MCAP's footer (was the "
            f"recording interrupted?); its first {max(num_steps, 0)} steps are complete "
            "and read_trajectory(path, allow_truncated=True) reads them")
    if num_steps < 0:
        raise RecordingError(f"{path}: the recording holds no steps")
    return _trajectory(path, episode, end, rows, truncated=not has_footer)


def _step_rows(steps: dict[int, bytes], tf: dict[int, bytes], players: int) -> dict:
    """Per-step arrays from the /step and /tf messages of steps 0, 1, ... (in order, up
    to the first step that lacks either)."""
    records = []
    poses = []
    for t in sorted(steps):
        record = json.loads(steps[t])
        if record["step"] != len(records) or t not in tf:
            break
        transforms = FrameTransforms.FromString(tf[t]).transforms
        if len(transforms) != players:
            raise ValueError(f"step {record['step']} has {len(transforms)} transforms for "
                             f"{players} players")
        poses.append([(tr.translation.x, tr.translation.y, tr.translation.z,
                       2.0 * np.arctan2(tr.rotation.z, tr.rotation.w)) for tr in transforms])
        records.append(record)
    pose = np.asarray(poses, dtype=float).reshape(len(records), players, 4)

    def goal_array(key):
        return np.asarray([[-1 if g is None else g for g in r[key]] for r in records],
                          dtype=np.int64).reshape(len(records), players)

    yaws = pose[:, :, 3]
    return {
        "step": np.asarray([r["step"] for r in records], dtype=np.int64),
        "time": np.asarray([r["step"] for r in records], dtype=float)
        * dims.CONTROL_TIMESTEP,
        "positions": pose[:, :, :3].copy(),
        "yaws": np.where(yaws >= np.pi, yaws - 2 * np.pi, yaws),  # in [-pi, pi), as recorded
        "scores": np.asarray([r["scores"] for r in records], dtype=float).reshape(-1, players),
        "visible": np.asarray([r["visible"] for r in records], dtype=bool).reshape(-1, players),
        "crouched": np.asarray([r.get("crouched", [False] * players) for r in records],
                               dtype=bool).reshape(-1, players),
        "last_goal": goal_array("last_goal"),
        "goal_entered": goal_array("goals_entered"),
        "rewards": np.asarray([r["reward"] for r in records[1:]], dtype=float),
        "player_rewards": np.asarray([r["rewards"] for r in records[1:]],
                                     dtype=float).reshape(-1, players),
        # Actions are stored at float32 precision (9 significant digits).
        "actions": np.asarray([r["action"] for r in records[1:]], dtype=np.float32)
        .astype(float).reshape(-1, 5),
    }


def _belief_track(messages: dict[str, list[bytes]], states: int) -> BeliefTrack | None:
    """The beliefs of states 0..states-1 (a truncated file's later ones are dropped)."""
    if schemas.TOPIC_BELIEF_POLICY not in messages:
        return None
    policy = {}
    for data in messages[schemas.TOPIC_BELIEF_POLICY]:
        record = json.loads(data)
        if record["step"] < states:
            policy[record["step"]] = record
    neurons = {}
    for data in messages.get(schemas.TOPIC_BELIEF_NEURONS, []):
        record = json.loads(data)
        if record["step"] in policy:
            neurons[record["step"]] = record["activations"]
    order = sorted(policy)

    def column(key, width):
        out = np.full((len(order), width), np.nan)
        for k, step in enumerate(order):
            if policy[step][key] is not None:
                out[k] = policy[step][key]
        return out

    names = sorted({name for row in neurons.values() for name in row})
    return BeliefTrack(
        steps=_read_only(np.asarray(order, dtype=np.int64)),
        coplayer_positions=_read_only(column("coplayer_position", 3)),
        mean_actions=_read_only(column("mean_action", ACTION_SIZE)),
        values=_read_only(column("value", 1)[:, 0]),
        coplayer_errors=_read_only(column("coplayer_error", 1)[:, 0]),
        neurons={name: _read_only(np.asarray([neurons.get(step, {}).get(name, np.nan)
                                              for step in order], dtype=float))
                 for name in names})


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _trajectory(path: str, episode: dict[str, str], end: dict[str, str] | None, rows: dict,
                truncated: bool) -> Trajectory:
    def load(key: str) -> Any:
        try:
            return json.loads(episode[key])
        except (KeyError, json.JSONDecodeError) as error:
            raise RecordingError(f"{path}: episode metadata {key!r} is missing or not "
                                 f"JSON: {error}") from error

    seed = load("episode_seed")
    orders = load("orders")
    return Trajectory(
        path=path,
        steps=_read_only(rows["step"]),
        times=_read_only(rows["time"]),
        positions=_read_only(rows["positions"]),
        yaws=_read_only(rows["yaws"]),
        scores=_read_only(rows["scores"]),
        visible=_read_only(rows["visible"]),
        crouched=_read_only(rows["crouched"]),
        last_goal=_read_only(rows["last_goal"]),
        goal_entered=_read_only(rows["goal_entered"]),
        rewards=_read_only(rows["rewards"]),
        player_rewards=_read_only(rows["player_rewards"]),
        actions=_read_only(rows["actions"]),
        goal_positions=_read_only(np.asarray(load("goal_positions"), dtype=float)),
        goal_colors=_read_only(np.asarray(load("goal_colors"), dtype=float)),
        goal_radius=float(episode["goal_radius"]),
        params=_params(load("params"), path),
        episode_seed=None if seed is None else tuple(int(s) for s in seed),
        orders=(tuple(orders[0]), tuple(orders[1])),
        crossings=int(episode["crossings"]),
        num_players=int(episode["num_players"]),
        source=episode.get("source", ""),
        package_version=episode.get("package_version", "unknown"),
        complete=end is not None and end.get("complete") == "true",
        truncated=truncated,
        end_reason=None if end is None else end.get("reason"),
        metadata=episode,
        goal_moves=tuple((int(step), _read_only(np.asarray(goals, dtype=float)))
                         for step, goals in json.loads((end or {}).get("goal_moves", "[]"))),
        beliefs=rows["beliefs"],
    )
