"""Foxglove messages of a recording: the static world once, the players every step.

The static world is built with Foxglove's protobuf classes (its terrain mesh packed with
numpy). The per-step messages are assembled from cached wire bytes (see StepEncoder):
building them with the classes each step would cost a fifth of a step.
"""

from __future__ import annotations

import math
import struct

import numba
import numpy as np
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from goalcycle_suite import dimensions as dims
from goalcycle_suite.avatar import COPLAYER_RGBA, FOCAL_RGBA
from goalcycle_suite.lidar import local_ray_directions
from goalcycle_suite.recording.schemas import LIDAR_CLASS_RGBA, WORLD_FRAME

TERRAIN_LOW_RGBA = (0.30, 0.45, 0.25, 1.0)
TERRAIN_HIGH_RGBA = (0.70, 0.65, 0.45, 1.0)
FLAT_TERRAIN_RGBA = (0.45, 0.55, 0.35, 1.0)
BARRIER_RGBA = (0.7, 0.8, 1.0, 0.25)
PILLAR_RGBA = (0.45, 0.33, 0.22, 1.0)
LOG_RGBA = (0.55, 0.40, 0.25, 1.0)
RAISED_LOG_RGBA = (0.35, 0.25, 0.15, 1.0)
GOAL_ALPHA = 0.35
HIDDEN_ALPHA = 0.2
TEXT_RGBA = (1.0, 1.0, 1.0, 1.0)
LIDAR_QUANTUM = 1.0 / 1024.0  # metres: hit points are rounded to ~1 mm (compresses better)


def time_ns(step: int) -> int:
    """Simulation time of a control step in nanoseconds (episode starts at 0)."""
    return int(round(step * dims.CONTROL_TIMESTEP * 1e9))


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by `yaw` about +z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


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
        _set_color(cube.color, FLAT_TERRAIN_RGBA)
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


# ---- per-step messages --------------------------------------------------------------
#
# Each step's messages are assembled from cached wire bytes: the parts that never change
# (frame names, primitives' sizes and colours, point cloud fields) are serialised once
# by the protobuf classes, and only the timestamp, the poses and the point data are
# packed per step. Fields are written once each and in field-number order, so any
# protobuf decoder (Foxglove's included) reads them as the protobuf classes would.


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited field (sub-message, string or bytes)."""
    return _varint((number << 3) | 2) + _varint(len(payload)) + payload


def _timestamp_field(ns: int) -> bytes:
    """Field 1 (`timestamp`, a google.protobuf.Timestamp) of SceneEntity, FrameTransform
    and PointCloud."""
    seconds, nanos = divmod(ns, 1_000_000_000)
    payload = b""
    if seconds:
        payload += b"\x08" + _varint(seconds)
    if nanos:
        payload += b"\x10" + _varint(nanos)
    return _field(1, payload)


# translation (field 4, Vector3) and rotation (field 5, Quaternion) of a FrameTransform.
_POSE_FIELDS = struct.Struct("<BBBdBdBdBBBdBdBdBd")


def _pose_fields(x: float, y: float, z: float, qz: float, qw: float) -> bytes:
    return _POSE_FIELDS.pack(0x22, 27, 0x09, x, 0x11, y, 0x19, z,
                             0x2A, 36, 0x09, 0.0, 0x11, 0.0, 0x19, qz, 0x21, qw)


@numba.njit(cache=True)
def _lidar_points(lidar, directions, class_rgba, view, quantum, xyz, rgba):
    """Writes each ray hit's point (avatar frame) and class colour; returns the count."""
    n = 0
    for i in range(lidar.shape[0]):
        cls = -1
        for c in range(5):
            if lidar[i, c] > 0.5:
                cls = c
                break
        if cls < 0:
            continue
        d = lidar[i, 5] * view
        for k in range(3):
            xyz[n, k] = np.round(directions[i, k] * d / quantum) * quantum
        for k in range(4):
            rgba[n, 12 + k] = class_rgba[cls, k]
        n += 1
    return n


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
    rgba = FOCAL_RGBA if player == 0 else COPLAYER_RGBA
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
        self._last_state = None
        self._timestamps: dict[int, bytes] = {}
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
        self._points = np.zeros((len(self._directions), 4), dtype=np.float32)
        self._point_bytes = self._points.view(np.uint8)

    def timestamp(self, step: int) -> bytes:
        stamp = self._timestamps.get(step)
        if stamp is None:
            stamp = self._timestamps[step] = _timestamp_field(time_ns(step))
        return stamp

    def scene(self, step: int, scores, visible, crouched) -> bytes | None:
        """The players' entities, or None when none of them changed since the last call
        (the frame-locked entities follow /tf meanwhile)."""
        state = (scores, visible, crouched)
        if state == self._last_state:
            return None
        self._last_state = state
        stamp = self.timestamp(step)
        out = []
        for i in range(self.num_players):
            key = (i, scores[i], visible[i], crouched[i])
            body = self._bodies.get(key)
            if body is None:
                body = self._bodies[key] = _avatar_entity_body(
                    i, avatar_label(i, scores[i], visible[i]), visible[i], crouched[i])
            out.append(_field(2, stamp + body))
        return b"".join(out)

    def transforms(self, step: int, positions, yaws) -> bytes:
        stamp = self.timestamp(step)
        out = []
        for i in range(self.num_players):
            x, y, z = positions[i]
            half = 0.5 * yaws[i]
            transform = stamp + self._frames[i] + _pose_fields(x, y, z, math.sin(half),
                                                               math.cos(half))
            out.append(_field(1, transform))
        return b"".join(out)

    def lidar(self, step: int, lidar: np.ndarray) -> bytes:
        """`lidar` is the (196, 9) float32 reading."""
        n = _lidar_points(lidar, self._directions, self._class_rgba, dims.VIEW_DISTANCE,
                          LIDAR_QUANTUM, self._points, self._point_bytes)
        return (self.timestamp(step) + self._cloud_body
                + _field(6, self._point_bytes[:n].tobytes()))
