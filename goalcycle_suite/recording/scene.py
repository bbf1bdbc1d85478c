"""Foxglove messages of a recording: the static world once, the players every step.

The per-step encoder keeps one protobuf message per topic and rewrites only the fields
that change (positions, times, texts), then serialises it: building messages anew each
step costs several times more. The terrain mesh is packed with numpy.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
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


class StepEncoder:
    """Serialises the per-step /scene, /tf and /lidar messages of `num_players` players."""

    POINT_STRIDE = 16  # x, y, z float32; red, green, blue, alpha uint8

    def __init__(self, num_players: int):
        self.num_players = num_players
        self._scene = SceneUpdate()
        self._avatar_refs = []
        self._texts: list[str | None] = [None] * num_players
        self._visible: list[bool | None] = [None] * num_players
        self._crouched: list[bool | None] = [None] * num_players
        for i in range(num_players):
            rgba = FOCAL_RGBA if i == 0 else COPLAYER_RGBA
            e = self._scene.entities.add(frame_id=WORLD_FRAME, id=f"player_{i}")
            sphere = e.spheres.add()
            sphere.pose.orientation.w = 1.0
            arrow = e.arrows.add(shaft_length=0.6, shaft_diameter=0.08, head_length=0.3,
                                 head_diameter=0.2)
            _set_color(arrow.color, (1.0, 1.0, 1.0, 1.0))
            text = e.texts.add(billboard=True, font_size=14, scale_invariant=True)
            text.pose.orientation.w = 1.0
            _set_color(text.color, TEXT_RGBA)
            self._avatar_refs.append((e.timestamp, sphere, arrow, text, rgba))
        self._tf = FrameTransforms()
        self._tf_refs = []
        for i in range(num_players):
            tr = self._tf.transforms.add(parent_frame_id=WORLD_FRAME, child_frame_id=f"player_{i}")
            tr.rotation.w = 1.0
            self._tf_refs.append((tr.timestamp, tr.translation, tr.rotation))
        self._cloud = PointCloud(frame_id=WORLD_FRAME, point_stride=self.POINT_STRIDE)
        for name, offset, kind in [("x", 0, PackedElementField.FLOAT32),
                                   ("y", 4, PackedElementField.FLOAT32),
                                   ("z", 8, PackedElementField.FLOAT32),
                                   ("red", 12, PackedElementField.UINT8),
                                   ("green", 13, PackedElementField.UINT8),
                                   ("blue", 14, PackedElementField.UINT8),
                                   ("alpha", 15, PackedElementField.UINT8)]:
            self._cloud.fields.add(name=name, offset=offset, type=kind)
        self._cloud_time = self._cloud.timestamp
        self._cloud_position = self._cloud.pose.position
        self._cloud_rotation = self._cloud.pose.orientation
        self._directions = np.ascontiguousarray(local_ray_directions())
        self._class_rgba = np.asarray(LIDAR_CLASS_RGBA, dtype=np.uint8)
        self._points = np.zeros((len(self._directions), 4), dtype=np.float32)
        self._point_bytes = self._points.view(np.uint8)

    @staticmethod
    def label(player: int, score: float, visible: bool) -> str:
        name = "focal" if player == 0 else f"co-player {player}"
        text = f"{name}: {score:g}"
        return text if visible else text + " (hidden)"

    def encode(self, step: int, positions, yaws, scores, visible, crouched, lidar):
        """(scene, tf, lidar) message bytes; `lidar` is the (196, 9) float32 reading."""
        seconds, nanos = divmod(time_ns(step), 1_000_000_000)
        for i, (stamp, sphere, arrow, text, rgba) in enumerate(self._avatar_refs):
            x, y, z = positions[i]
            qz, qw = math.sin(yaws[i] / 2.0), math.cos(yaws[i] / 2.0)
            stamp.seconds = seconds
            stamp.nanos = nanos
            p = sphere.pose.position
            p.x, p.y, p.z = x, y, z
            pose = arrow.pose
            p = pose.position
            p.x, p.y, p.z = x, y, z
            q = pose.orientation
            q.z, q.w = qz, qw
            p = text.pose.position
            p.x, p.y, p.z = x, y, z + 1.2
            label = self.label(i, scores[i], visible[i])
            if label != self._texts[i]:
                text.text = label
                self._texts[i] = label
            if visible[i] != self._visible[i]:
                alpha = 1.0 if visible[i] else HIDDEN_ALPHA
                _set_color(sphere.color, (*rgba[:3], alpha))
                arrow.color.a = alpha
                text.color.a = 1.0 if visible[i] else 0.6
                self._visible[i] = visible[i]
            if crouched[i] != self._crouched[i]:
                d = 2 * (dims.CROUCH_RADIUS if crouched[i] else dims.AVATAR_RADIUS)
                s = sphere.size
                s.x = s.y = s.z = d
                self._crouched[i] = crouched[i]
        scene = self._scene.SerializeToString()

        for i, (stamp, translation, rotation) in enumerate(self._tf_refs):
            stamp.seconds = seconds
            stamp.nanos = nanos
            x, y, z = positions[i]
            translation.x, translation.y, translation.z = x, y, z
            rotation.z, rotation.w = math.sin(yaws[i] / 2.0), math.cos(yaws[i] / 2.0)
        tf = self._tf.SerializeToString()

        n = _lidar_points(lidar, self._directions, self._class_rgba, dims.VIEW_DISTANCE,
                          LIDAR_QUANTUM, self._points, self._point_bytes)
        self._cloud_time.seconds = seconds
        self._cloud_time.nanos = nanos
        p = self._cloud_position
        p.x, p.y, p.z = positions[0]
        q = self._cloud_rotation
        q.z, q.w = math.sin(yaws[0] / 2.0), math.cos(yaws[0] / 2.0)
        self._cloud.data = self._point_bytes[:n].tobytes()
        cloud = self._cloud.SerializeToString()
        return scene, tf, cloud
