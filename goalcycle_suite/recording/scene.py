"""Foxglove messages of a recording: the static world once, the players every step.

The static world is built with Foxglove's protobuf classes (its terrain mesh packed with
numpy). The per-step messages are assembled from cached wire bytes (see StepEncoder):
building them with the classes each step would cost a fifth of a step.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas.goalcycle_arena import (
    BARRIER_RGBA, LOG_RGBA, PILLAR_RGBA, RAISED_LOG_RGBA, TERRAIN_RGBA)
from goalcycle_suite.avatar import player_rgba
from goalcycle_suite.lidar import local_ray_directions
from goalcycle_suite.recording.schemas import (
    BELIEF_ENTITY, BELIEF_RGBA, LIDAR_CLASS_RGBA, WORLD_FRAME)

TERRAIN_LOW_RGBA = (0.30, 0.45, 0.25, 1.0)
TERRAIN_HIGH_RGBA = (0.70, 0.65, 0.45, 1.0)
GOAL_ALPHA = 0.35
HIDDEN_ALPHA = 0.2
TEXT_RGBA = (1.0, 1.0, 1.0, 1.0)
LIDAR_QUANTUM = 1.0 / 1024.0  # metres: hit points are rounded to ~1 mm (compresses better)


def time_ns(step: int) -> int:
    """Simulation time of a control step in nanoseconds (episode starts at 0)."""
    return int(round(step * dims.CONTROL_TIMESTEP * 1e9))


def _set(message, values) -> None:
    for name, value in zip("xyz", values):
        setattr(message, name, float(value))


def _set_color(color, rgba) -> None:
    color.r, color.g, color.b, color.a = (float(v) for v in rgba)


def _set_pose(pose, position, quaternion=(0.0, 0.0, 0.0, 1.0)) -> None:
    _set(pose.position, position)
    q = pose.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in quaternion)


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _repeated_doubles(field_number: int, values: np.ndarray) -> bytes:
    """Wire bytes of a repeated sub-message field whose messages hold k doubles in fields
    1..k (foxglove.Point3, foxglove.Color), all rows at once."""
    values = np.asarray(values, dtype="<f8")
    k = values.shape[1]
    layout = [("tag", "u1"), ("length", "u1")]
    for j in range(k):
        layout += [(f"t{j}", "u1"), (f"v{j}", "<f8")]
    rows = np.empty(len(values), dtype=np.dtype(layout))
    rows["tag"] = (field_number << 3) | 2
    rows["length"] = 9 * k
    for j in range(k):
        rows[f"t{j}"] = ((j + 1) << 3) | 1
        rows[f"v{j}"] = values[:, j]
    return rows.tobytes()


def _packed_fixed32(field_number: int, values: np.ndarray) -> bytes:
    data = np.asarray(values, dtype="<u4").tobytes()
    return bytes([(field_number << 3) | 2]) + _varint(len(data)) + data


def terrain_mesh_bytes(terrain) -> bytes:
    """A foxglove.TriangleListPrimitive's points, colors and indices (wire bytes) for a
    heightfield, triangulated as MuJoCo does (see arenas/terrain.py)."""
    h = np.asarray(terrain.heights, dtype=float)
    n = h.shape[0]
    axis = terrain.origin + terrain.cell * np.arange(n)
    xs, ys = np.meshgrid(axis, axis)  # row i at y = axis[i], column j at x = axis[j]
    points = np.column_stack([xs.ravel(), ys.ravel(), h.ravel()])
    span = max(float(h.max() - h.min()), 1e-9)
    t = ((h.ravel() - h.min()) / span)[:, None]
    colors = (1 - t) * np.asarray(TERRAIN_LOW_RGBA) + t * np.asarray(TERRAIN_HIGH_RGBA)
    v = np.arange(n * n).reshape(n, n)
    v00, v10, v01, v11 = v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]  # 10: +x, 01: +y
    # Each cell splits along its (low x, low y)-(high x, high y) diagonal; counter-clockwise
    # seen from above.
    lower = np.stack([v00, v10, v11], axis=-1).reshape(-1, 3)
    upper = np.stack([v00, v11, v01], axis=-1).reshape(-1, 3)
    indices = np.concatenate([lower, upper], axis=1).reshape(-1)
    return (_repeated_doubles(2, points) + _repeated_doubles(4, colors)
            + _packed_fixed32(5, indices))


def world_update(layout) -> bytes:
    """The static world as one foxglove.SceneUpdate (lifetime 0: kept until replaced)."""
    params = layout.params
    w = params.world_size
    update = SceneUpdate()

    def entity(name: str):
        e = update.entities.add(frame_id=WORLD_FRAME, id=name)
        return e

    terrain = entity("terrain")
    if layout.terrain.flat:
        cube = terrain.cubes.add()
        _set_pose(cube.pose, (0.0, 0.0, -0.05))
        _set(cube.size, (w, w, 0.1))
        _set_color(cube.color, TERRAIN_RGBA)
    else:
        tri = terrain.triangles.add()
        tri.MergeFromString(terrain_mesh_bytes(layout.terrain))
        _set_pose(tri.pose, (0.0, 0.0, 0.0))

    barrier = entity("barrier")
    half, t = w / 2, dims.BARRIER_THICKNESS
    z_low = -params.terrain_amplitude - 1.0
    z_high = params.terrain_amplitude + dims.BARRIER_HEIGHT
    zc, zh = (z_low + z_high) / 2, z_high - z_low
    for x, y, sx, sy in [(half + t, 0, 2 * t, w + 4 * t), (-half - t, 0, 2 * t, w + 4 * t),
                         (0, half + t, w + 4 * t, 2 * t), (0, -half - t, w + 4 * t, 2 * t)]:
        cube = barrier.cubes.add()
        _set_pose(cube.pose, (x, y, zc))
        _set(cube.size, (sx, sy, zh))
        _set_color(cube.color, BARRIER_RGBA)

    if len(layout.pillars):
        pillars = entity("pillars")
        for x, y, ground, radius in layout.pillars:
            cylinder = pillars.cylinders.add(bottom_scale=1.0, top_scale=1.0)
            _set_pose(cylinder.pose, (x, y, ground + dims.PILLAR_HEIGHT / 2))
            _set(cylinder.size, (2 * radius, 2 * radius, dims.PILLAR_HEIGHT))
            _set_color(cylinder.color, PILLAR_RGBA)

    if len(layout.logs):
        logs = entity("logs")
        for x, y, z, yaw, half_length, raised in layout.logs:
            radius = dims.log_radius(bool(raised))
            # A cylinder's axis is its z: turn it to horizontal (about y), then to the yaw.
            cz, sz = math.cos(yaw / 2), math.sin(yaw / 2)
            s = math.sqrt(0.5)
            cylinder = logs.cylinders.add(bottom_scale=1.0, top_scale=1.0)
            _set_pose(cylinder.pose, (x, y, z), (-sz * s, cz * s, sz * s, cz * s))
            _set(cylinder.size, (2 * radius, 2 * radius, 2 * half_length))
            _set_color(cylinder.color, RAISED_LOG_RGBA if raised else LOG_RGBA)

    names = np.asarray(dims.GOAL_PALETTE_NAMES)[layout.goal_color_ids]
    r = layout.goal_radius
    for i, (position, rgb) in enumerate(zip(layout.goal_positions, layout.goal_colors)):
        goal = entity(f"goal_{i}")
        sphere = goal.spheres.add()
        _set_pose(sphere.pose, position)
        _set(sphere.size, (2 * r, 2 * r, 2 * r))
        _set_color(sphere.color, (*rgb, GOAL_ALPHA))
        text = goal.texts.add(billboard=True, font_size=16, scale_invariant=True,
                              text=f"goal {i} ({names[i]})")
        _set_pose(text.pose, (position[0], position[1], position[2] + r + 0.5))
        _set_color(text.color, (*rgb, 1.0))
    return update.SerializeToString()


def belief_update(time: int, position, nearest, error) -> bytes:
    """The /belief/attention SceneUpdate at `time` (ns): the believed co-player position
    as a translucent yellow sphere in frame "world" with a text, and a line to the
    nearest visible co-player (`nearest`, None: none visible) at distance `error`; with
    no `position`, the deletion of that entity. Lifetime 0: kept until replaced."""
    update = SceneUpdate()
    if position is None:
        deletion = update.deletions.add(id=BELIEF_ENTITY)
        deletion.timestamp.FromNanoseconds(time)
        deletion.type = deletion.MATCHING_ID
        return update.SerializeToString()
    entity = update.entities.add(frame_id=WORLD_FRAME, id=BELIEF_ENTITY)
    entity.timestamp.FromNanoseconds(time)
    sphere = entity.spheres.add()
    _set_pose(sphere.pose, position)
    d = 2 * dims.AVATAR_RADIUS
    _set(sphere.size, (d, d, d))
    _set_color(sphere.color, BELIEF_RGBA)
    label = "believed co-player" if error is None else f"believed co-player ({error:.1f} m off)"
    text = entity.texts.add(billboard=True, font_size=12, scale_invariant=True, text=label)
    _set_pose(text.pose, (position[0], position[1], position[2] + 0.9))
    _set_color(text.color, (*BELIEF_RGBA[:3], 1.0))
    if nearest is not None:
        line = entity.lines.add(thickness=2.0, scale_invariant=True)
        line.type = line.LINE_STRIP
        _set_pose(line.pose, (0.0, 0.0, 0.0))
        for point in (position, nearest):
            _set(line.points.add(), point)
        _set_color(line.color, (*BELIEF_RGBA[:3], 0.8))
    return update.SerializeToString()


# ---- per-step messages --------------------------------------------------------------
#
# Each step's messages are assembled from cached wire bytes: the parts that never change
# (frame names, primitives' sizes and colours, point cloud fields) are serialised once
# by the protobuf classes, and only the timestamp, the poses and the point data are
# packed per step. Fields are written once each and in field-number order, so any
# protobuf decoder (Foxglove's included) reads them as the protobuf classes would.


_LENGTH = [bytes([n]) for n in range(128)]  # one-byte varints


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited field (sub-message, string or bytes)."""
    return _varint((number << 3) | 2) + _varint(len(payload)) + payload


@numba.njit(cache=True)
def _lidar_points(lidar, directions, class_rgba, view, quantum, xyz, rgba, counts):
    """For each step b of a batch: writes the ray hits' points (avatar frame, metres,
    rounded to `quantum`) and class colours into row b, and their count into counts[b]."""
    for b in range(lidar.shape[0]):
        n = 0
        for i in range(lidar.shape[1]):
            cls = -1
            for c in range(5):
                if lidar[b, i, c] > 0.5:
                    cls = c
                    break
            if cls < 0:
                continue
            d = lidar[b, i, 5] * view
            for k in range(3):
                xyz[b, n, k] = np.round(directions[i, k] * d / quantum) * quantum
            for k in range(4):
                rgba[b, n, 12 + k] = class_rgba[cls, k]
            n += 1
        counts[b] = n


# A FrameTransform's translation (field 4, Vector3) and rotation (field 5, Quaternion),
# 67 bytes; x and y of the rotation are explicit zeros.
_POSE_DTYPE = np.dtype([
    ("t4", "u1"), ("l4", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"), ("y", "<f8"),
    ("tz", "u1"), ("z", "<f8"), ("t5", "u1"), ("l5", "u1"), ("tqx", "u1"), ("qx", "<f8"),
    ("tqy", "u1"), ("qy", "<f8"), ("tqz", "u1"), ("qz", "<f8"), ("tqw", "u1"), ("qw", "<f8")])
_POSE_TEMPLATE = np.zeros((), dtype=_POSE_DTYPE)
for _name, _value in [("t4", 0x22), ("l4", 27), ("tx", 0x09), ("ty", 0x11), ("tz", 0x19),
                      ("t5", 0x2A), ("l5", 36), ("tqx", 0x09), ("tqy", 0x11), ("tqz", 0x19),
                      ("tqw", 0x21)]:
    _POSE_TEMPLATE[_name] = _value


def player_frame(player: int) -> str:
    return f"player_{player}"


def avatar_label(player: int, score: float, visible: bool) -> str:
    name = "focal" if player == 0 else f"co-player {player}"
    text = f"{name}: {score:g}"
    return text if visible else text + " (hidden)"


def _avatar_entity_body(player: int, label: str, visible: bool, crouched: bool) -> bytes:
    """A player's SceneEntity without its timestamp: a sphere, a heading arrow and a
    score text in the player's own frame (frame-locked, so /tf moves them)."""
    entity = SceneEntity(frame_id=player_frame(player), id=player_frame(player),
                         frame_locked=True)
    rgba = player_rgba(player)
    alpha = 1.0 if visible else HIDDEN_ALPHA
    arrow = entity.arrows.add(shaft_length=0.6, shaft_diameter=0.08, head_length=0.3,
                              head_diameter=0.2)
    _set_pose(arrow.pose, (0.0, 0.0, 0.0))
    _set_color(arrow.color, (1.0, 1.0, 1.0, alpha))
    sphere = entity.spheres.add()
    _set_pose(sphere.pose, (0.0, 0.0, 0.0))
    d = 2 * (dims.CROUCH_RADIUS if crouched else dims.AVATAR_RADIUS)
    _set(sphere.size, (d, d, d))
    _set_color(sphere.color, (*rgba[:3], alpha))
    text = entity.texts.add(billboard=True, font_size=14, scale_invariant=True, text=label)
    _set_pose(text.pose, (0.0, 0.0, 1.2))
    _set_color(text.color, (*TEXT_RGBA[:3], 1.0 if visible else 0.6))
    return entity.SerializeToString()


class StepEncoder:
    """Serialises the per-step /scene, /tf and /lidar messages of `num_players` players.

    /scene: each player's entity lives in frame player_<i> and is frame-locked, so the
    transforms on /tf move it; the entity itself changes only with its score text,
    visibility or crouch, and its bytes are cached per such state.
    /lidar: a PointCloud in frame player_0 (the focal avatar's frame, x forward).
    """

    POINT_STRIDE = 16  # x, y, z float32; red, green, blue, alpha uint8

    def __init__(self, num_players: int):
        self.num_players = num_players
        self._bodies: dict[tuple, bytes] = {}
        self._seconds_part: dict[int, bytes] = {}
        self._nanos_part: dict[int, bytes] = {}
        self._last_state = None
        self._frames = [_field(2, WORLD_FRAME.encode()) + _field(3, player_frame(i).encode())
                        for i in range(num_players)]
        cloud = PointCloud(frame_id=player_frame(0), point_stride=self.POINT_STRIDE)
        _set_pose(cloud.pose, (0.0, 0.0, 0.0))
        for name, offset, kind in [("x", 0, PackedElementField.FLOAT32),
                                   ("y", 4, PackedElementField.FLOAT32),
                                   ("z", 8, PackedElementField.FLOAT32),
                                   ("red", 12, PackedElementField.UINT8),
                                   ("green", 13, PackedElementField.UINT8),
                                   ("blue", 14, PackedElementField.UINT8),
                                   ("alpha", 15, PackedElementField.UINT8)]:
            cloud.fields.add(name=name, offset=offset, type=kind)
        self._cloud_body = cloud.SerializeToString()  # fields 2-5
        self._directions = np.ascontiguousarray(local_ray_directions())
        self._class_rgba = np.asarray(LIDAR_CLASS_RGBA, dtype=np.uint8)
        self._points = np.zeros((0, len(self._directions), 4), dtype=np.float32)
        self._counts = np.zeros(0, dtype=np.int64)
        # Field 6 (data) headers for every point count.
        self._data_heads = [b"\x32" + _varint(n * self.POINT_STRIDE)
                            for n in range(len(self._directions) + 1)]
        self._transform_heads: dict[int, list[bytes]] = {}

    def timestamps(self, times_ns) -> list[bytes]:
        """The `timestamp` field (field 1) of SceneEntity, FrameTransform and PointCloud
        for each time (cached: the nanoseconds of control steps repeat every second)."""
        seconds_part, nanos_part = self._seconds_part, self._nanos_part
        out = []
        for t in times_ns:
            seconds, nanos = divmod(t, 1_000_000_000)
            a = seconds_part.get(seconds)
            if a is None:
                a = seconds_part[seconds] = b"\x08" + _varint(seconds) if seconds else b""
            b = nanos_part.get(nanos)
            if b is None:
                b = nanos_part[nanos] = b"\x10" + _varint(nanos) if nanos else b""
            out.append(b"\x0a" + _LENGTH[len(a) + len(b)] + a + b)
        return out

    def scene(self, stamp: bytes, scores, visible, crouched) -> bytes | None:
        """The players' entities, or None when none of them changed since the last call
        (the frame-locked entities follow /tf meanwhile)."""
        state = (scores, visible, crouched)
        if state == self._last_state:
            return None
        self._last_state = state
        out = []
        for i in range(self.num_players):
            key = (i, scores[i], visible[i], crouched[i])
            body = self._bodies.get(key)
            if body is None:
                body = self._bodies[key] = _avatar_entity_body(
                    i, avatar_label(i, scores[i], visible[i]), visible[i], crouched[i])
            out.append(_field(2, stamp + body))
        return b"".join(out)

    def transforms(self, stamps, positions: np.ndarray, yaws: np.ndarray) -> list[bytes]:
        """Each step's FrameTransforms: `stamps` from `timestamps`, `positions` (B, P, 3),
        `yaws` (B, P)."""
        rows = np.empty(yaws.shape, dtype=_POSE_DTYPE)
        rows[...] = _POSE_TEMPLATE
        rows["x"], rows["y"], rows["z"] = positions[..., 0], positions[..., 1], positions[..., 2]
        rows["qz"], rows["qw"] = np.sin(0.5 * yaws), np.cos(0.5 * yaws)
        raw = rows.tobytes()
        size = _POSE_DTYPE.itemsize
        step_size = size * self.num_players
        frames = self._frames
        heads = self._transform_heads
        out = []
        for k, stamp in enumerate(stamps):
            head = heads.get(len(stamp))
            if head is None:
                head = heads[len(stamp)] = [
                    b"\x0a" + _varint(len(stamp) + len(f) + size) for f in frames]
            offset = k * step_size
            out.append(b"".join([part for i, (h, f) in enumerate(zip(head, frames))
                                 for part in (h, stamp, f, raw[offset + i * size:
                                                               offset + (i + 1) * size])]))
        return out

    def lidar(self, stamps, lidar: np.ndarray) -> list[bytes]:
        """Each step's PointCloud; `lidar` is (B, 196, 9) float32."""
        batch = len(lidar)
        if len(self._points) < batch:
            self._points = np.zeros((batch, lidar.shape[1], 4), dtype=np.float32)
            self._counts = np.zeros(batch, dtype=np.int64)
        points, counts = self._points[:batch], self._counts[:batch]
        _lidar_points(lidar, self._directions, self._class_rgba, dims.VIEW_DISTANCE,
                      LIDAR_QUANTUM, points, points.view(np.uint8), counts)
        raw = memoryview(points).cast("B")  # sliced without copying the whole batch
        row = points.shape[1] * self.POINT_STRIDE
        body, heads = self._cloud_body, self._data_heads
        return [b"".join((stamp, body, heads[n], raw[k * row:k * row + n * self.POINT_STRIDE]))
                for k, (stamp, n) in enumerate(zip(stamps, counts.tolist()))]
