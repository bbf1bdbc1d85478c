"""The avatar: a frictionless sphere that moves, turns, looks, jumps and crouches.

Degrees of freedom: slides along world x, y, z and a hinge about z (yaw), in that order,
so qpos is (x, y, z, yaw) in the world frame. Ground movement goes through velocity
actuators: force = kv (v_target - v), its norm capped, which gives the paper's inertia
(with no input the speed decays as exp(-t / SPEED_TIME_CONSTANT)). Turning sets the yaw
rate directly; looking only tilts the first-person camera (the LIDAR covers the whole sphere).

What other players' LIDARs see is the avatar's silhouette, not its collision sphere: a
vertical cylinder (radius dims.SILHOUETTE_RADIUS, half-height dims.SILHOUETTE_HALF_HEIGHT)
centred on the body, in geom group GROUP_SILHOUETTE. The paper does not give the avatar's
size; a 1 m sphere would be hit by the 14x14 ray grid only within about 2 m (it slips
between the +-6.9 degree rows and the 25.7 degree columns), so players trailing each
other at 3-6 m would hardly ever see each other (benchmarks/coplayer_visibility.py).
The silhouette is massless and collides with nothing (contype 0, and a conaffinity bit
that no geom has in its contype: see SILHOUETTE_BITS), so physics, scoring and goal
entry are those of the sphere. Renders hide its group (they draw groups 0-2), so people
see the sphere. A player's own rays skip it with the rest of its body (mj_multiRay's
bodyexclude). It shrinks with the sphere when the avatar crouches, and a hidden
(dropped-out) avatar's silhouette is hidden with it. Its colour is translucent, not
transparent: mj_multiRay skips geoms whose alpha is 0.

As dm_control's walkers do, the avatar owns its observables (`AvatarObservables`: its
LIDAR and AVATAR sensors) and its action (`action_spec`, `validate_action`,
`apply_action`); the task composes the focal avatar's into the environment's
observation and applies every player's action.
"""

from __future__ import annotations

import functools
import math
import weakref
from typing import Sequence

import mujoco
import numba
import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable
from dm_env import specs

from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas.goalcycle_arena import (
    AVATAR_BITS, GROUP_HIDDEN, GROUP_SENSED, GROUP_SILHOUETTE, GROUP_UNSENSED,
    SILHOUETTE_BITS, WORLD_BITS)
from goalcycle_suite.lidar import NUM_RAYS
from goalcycle_suite.rules import geometry

FOCAL_RGBA = (0.15, 0.35, 0.95, 1.0)    # the paper's blue agent
COPLAYER_RGBA = (0.90, 0.15, 0.15, 1.0)  # and its red expert

ACTION_NAMES = dims.ACTION_NAMES  # the action's dimensions, in order
LIDAR_SHAPE = (dims.LIDAR_ROWS, dims.LIDAR_COLS, dims.LIDAR_CHANNELS)  # one LIDAR reading


def player_rgba(player: int) -> tuple[float, float, float, float]:
    """The colour of player `player`'s avatar: the focal player's (0) blue, the others' red."""
    return FOCAL_RGBA if player == 0 else COPLAYER_RGBA


def action_spec() -> specs.BoundedArray:
    """An avatar's action: (5,) float64 in [-1, 1], its dimensions ACTION_NAMES."""
    return specs.BoundedArray(shape=(5,), dtype=np.float64, minimum=-1.0, maximum=1.0,
                              name="\t".join(ACTION_NAMES))


def validate_action(action) -> np.ndarray:
    """A (5,) float array; non-finite entries raise ValueError, out-of-range ones are clipped."""
    array = np.asarray(action, dtype=np.float64)
    if array.shape != (5,):
        raise ValueError(f"action has shape {array.shape}; expected (5,) in [-1, 1]")
    clipped = np.empty(5)
    if not geometry.clip_action(array, clipped):
        finite = np.isfinite(array)
        bad = [f"action[{i}] ({ACTION_NAMES[i]})={array[i]}" for i in np.flatnonzero(~finite)]
        raise ValueError(f"non-finite action entries: {', '.join(bad)}; expected values in [-1, 1]")
    return clipped


class AvatarObservables(composer.Observables):
    """An avatar's sensors, as dm_control's `WalkerObservables` are a walker's.

    `lidar`: (14, 14, 9) float32, the LIDAR from the avatar's own viewpoint (its own body
    excluded); `avatar`: (3,) float32, the AVATAR sensor, the nearest other visible
    player's offset in the avatar's frame (x forward, y left, z up; zeros when no other
    player is visible); `avatar_visible`: () float32, whether one is. A hidden
    (dropped-out) avatar still senses the others.

    `read_lidar` is the one LIDAR reader (the task's "lidar" observation and
    `GoalCycleTask.cast_lidar` call it), `read_avatar` the AVATAR sensor. Both need the
    compiled world: its LIDAR caster, shared by every player, and the players the AVATAR
    sensor looks for, which the task hands over with `connect` after each compile.
    Like an entity's, these observables are disabled until enabled, and named after the
    avatar ("focal/lidar", "coplayer_0/avatar", ...); the environment's observation
    gives the focal avatar's under the task's names ("lidar", "avatar", ...).
    """

    def __init__(self, entity):
        super().__init__(entity)
        self._caster = None

    def connect(self, caster, players: Sequence["Avatar"]) -> None:
        """After each compile, once every avatar is bound: the world's LIDAR caster
        (`lidar.Lidar`) and every player's avatar, this one among them."""
        me = next(i for i, avatar in enumerate(players) if avatar.observables is self)
        handles = players[me].handles
        self._caster = caster
        self._xyz = handles.qpos[:3]
        self._yaw = handles.qpos_adr[3]
        self._body = handles.body_id
        # Proxies, as composer's Observables hold their entity: no reference cycle.
        self._players = tuple(weakref.proxy(avatar) for avatar in players)
        self._me = me
        self._players_xyz = np.stack([avatar.handles.qpos[:3] for avatar in players])

    def read_lidar(self, physics, out: np.ndarray | None = None) -> np.ndarray:
        """The (14, 14, 9) float32 LIDAR reading in the current state.

        out: a C-contiguous float32 array of that shape to write into (returned).
        """
        if out is None:
            out = np.empty(LIDAR_SHAPE, dtype=np.float32)  # every entry is written
        elif out.shape != LIDAR_SHAPE or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out has shape {out.shape} and dtype {out.dtype}; expected a "
                             f"C-contiguous float32 array of shape {LIDAR_SHAPE}")
        data = physics.data.ptr
        qpos = data.qpos
        self._caster.cast(physics.model.ptr, data, qpos[self._xyz], qpos[self._yaw], self._body,
                          out.reshape(NUM_RAYS, dims.LIDAR_CHANNELS))
        return out

    def read_avatar(self, physics) -> tuple[np.ndarray, bool]:
        """The AVATAR sensor in the current state: the offset (3,) float32 and whether
        another player is visible."""
        me = self._me
        rows = [me] + [i for i, avatar in enumerate(self._players)
                       if i != me and avatar.state.visible]
        out = np.zeros(3, dtype=np.float32)
        if len(rows) > 1:
            geometry.nearest_egocentric_in(physics.data.ptr.qpos, self._players_xyz[rows],
                                           self._yaw, out)
        return out, len(rows) > 1

    @composer.observable
    def lidar(self):
        return observable.Generic(self.read_lidar)

    @composer.observable
    def avatar(self):
        return observable.Generic(lambda physics: self.read_avatar(physics)[0])

    @composer.observable
    def avatar_visible(self):
        return observable.Generic(lambda physics: np.float32(self.read_avatar(physics)[1]))


class Avatar(composer.Entity):
    """One player's body, and what it carries between steps, as dm_control's walkers do.

    The entity owns its model handles (`handles`: indices into the compiled model, looked
    up by `bind` after each compile), its per-episode `state` (an `AvatarState`: crouch,
    look angle, visibility), its sensors (`observables`, an `AvatarObservables`), its
    `action_spec` and the way actions move it (`apply_action`). The task that holds it
    calls `bind` and `observables.connect` from its `after_compile`, `reset` at every
    episode start and `apply_action` at every step; tools pose it with `place`,
    `set_visible` and `set_radius`. An avatar is bound to one compiled physics at a time
    (its task's).
    """

    def _build_observables(self) -> AvatarObservables:
        return AvatarObservables(self)

    @property
    def action_spec(self) -> specs.BoundedArray:
        """The avatar's action (see the module's `action_spec`)."""
        return action_spec()

    def _build(self, name: str, rgba=FOCAL_RGBA, silhouette: bool = True):
        self._handles: AvatarHandles | None = None
        self.state = AvatarState()
        self._mjcf_root = mjcf.RootElement(model=name)
        body = self._mjcf_root.worldbody.add("body", name="body")
        self.joints = [
            body.add("joint", name="x", type="slide", axis=(1, 0, 0)),
            body.add("joint", name="y", type="slide", axis=(0, 1, 0)),
            body.add("joint", name="z", type="slide", axis=(0, 0, 1)),
            body.add("joint", name="yaw", type="hinge", axis=(0, 0, 1)),
        ]
        for joint in self.joints:
            joint.armature = 0.0
            joint.damping = 0.0
        self.body = body
        # priority makes the sphere's frictionless condim=1 win in every contact.
        self.geom = body.add("geom", name="sphere", type="sphere", size=(dims.AVATAR_RADIUS,),
                             mass=dims.AVATAR_MASS, rgba=rgba, condim=1, priority=1,
                             contype=AVATAR_BITS, conaffinity=WORLD_BITS | AVATAR_BITS,
                             group=GROUP_SENSED)
        # A small nose shows which way the avatar faces; it is not sensed and never collides.
        self.nose = body.add("geom", name="nose", type="sphere", size=(0.12,),
                             pos=(dims.AVATAR_RADIUS * 0.9, 0, 0.15), rgba=(1, 1, 1, 1),
                             mass=0.0, contype=0, conaffinity=0, group=GROUP_UNSENSED)
        # What other players' LIDARs see (see the module's docstring); never drawn (its
        # group is off in renders, and it is translucent where a viewer turns it on).
        # silhouette=False builds the bare sphere (tests compare the two).
        self.silhouette = None
        if silhouette:
            self.silhouette = body.add(
                "geom", name="silhouette", type="cylinder",
                size=(dims.SILHOUETTE_RADIUS, dims.SILHOUETTE_HALF_HEIGHT),
                rgba=(*rgba[:3], 0.15), mass=0.0, contype=0, conaffinity=SILHOUETTE_BITS,
                group=GROUP_SILHOUETTE)
        # Cameras look along their local -z: these look along the body's +x.
        self.first_person = body.add("camera", name="first_person", pos=(0.0, 0, 0.2),
                                     xyaxes=(0, -1, 0, 0, 0, 1), fovy=75)
        self.third_person = body.add("camera", name="third_person", pos=(-5.0, 0, 2.5),
                                     xyaxes=(0, -1, 0, 0.35, 0, 0.94), fovy=60)
        kv = dims.AVATAR_MASS / dims.SPEED_TIME_CONSTANT
        force = dims.AVATAR_MASS * dims.MAX_DRIVE_ACCEL
        self.drives = [
            self._mjcf_root.actuator.add(
                "velocity", name=f"drive_{axis}", joint=joint, kv=kv,
                ctrlrange=(-dims.MAX_SPEED, dims.MAX_SPEED), ctrllimited=True,
                forcerange=(-force, force), forcelimited=True)
            for axis, joint in zip("xy", self.joints[:2])]

    @property
    def mjcf_model(self):
        return self._mjcf_root

    # ---- state in a compiled model --------------------------------------------------

    def bind(self, physics) -> "AvatarHandles":
        """Looks up this avatar's indices in `physics` (once per compile); a fresh state."""
        self._handles = AvatarHandles(physics, self)
        self.state = AvatarState()
        return self._handles

    @property
    def handles(self) -> "AvatarHandles":
        """This avatar's indices into the compiled model (qpos, qvel, ctrl, geoms, body)."""
        if self._handles is None:
            raise RuntimeError(f"avatar {self.mjcf_model.model!r} is not bound to a compiled "
                               "model yet: its task binds it after compiling")
        return self._handles

    def reset(self, physics, position, yaw: float) -> None:
        """A new episode: standing, looking level, visible in `state`, at rest at
        `position` (3,) facing `yaw`. (Visibility in the model is the task's to set.)"""
        self.state = AvatarState()
        set_radius(physics.model.ptr, self._handles, dims.AVATAR_RADIUS)
        self.place(physics, position, yaw)

    def place(self, physics, position, yaw: float) -> None:
        """Puts the avatar at `position` (3,) facing `yaw`, at rest, its drives idle."""
        data, h = physics.data.ptr, self._handles
        data.qpos[h.qpos[:3]] = position
        data.qpos[h.qpos[3]] = yaw
        data.qvel[h.qvel] = 0.0
        data.ctrl[h.ctrl] = 0.0

    def set_visible(self, physics, visible: bool, collides: bool = True) -> None:
        """Shows or hides the avatar to every sensor and player (see `set_visible`)."""
        self.state.visible = visible
        set_visible(physics.model.ptr, self._handles, visible, collides=collides)

    def set_radius(self, physics, radius: float) -> None:
        """Resizes the sphere and its silhouette (see `set_radius`); `state` is unchanged."""
        set_radius(physics.model.ptr, self._handles, radius)

    def apply_action(self, physics, action: np.ndarray, random_state=None) -> None:
        """Turns one clipped action in [-1, 1]^5 into actuator targets and posture changes
        (the task validates and clips it with `validate_action`).
        `random_state` is unused (the signature of dm_control's walkers)."""
        apply_action(physics.model.ptr, physics.data.ptr, self._handles, self.state, action)

    def position(self, physics) -> np.ndarray:
        """The body's (x, y, z) in the world (a copy)."""
        return physics.data.ptr.qpos[self._handles.qpos[:3]]

    def yaw(self, physics) -> float:
        """The heading about world z, radians, as integrated (not wrapped)."""
        return float(physics.data.ptr.qpos[self._handles.qpos_adr[3]])


_GROUND_TYPES = (int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD))


class AvatarHandles:
    """Integer indices into the compiled model for one avatar, looked up once.

    The per-step code indexes numpy views with these instead of binding by name.
    """

    def __init__(self, physics, avatar: Avatar):
        bind = physics.bind
        self.body_id = bind(avatar.body).element_id
        self.geom_id = bind(avatar.geom).element_id
        self.nose_id = bind(avatar.nose).element_id
        # -1 for an avatar built without a silhouette.
        self.silhouette_id = (-1 if avatar.silhouette is None
                              else bind(avatar.silhouette).element_id)
        self.qpos = np.array([bind(j).qposadr for j in avatar.joints], dtype=np.int64).ravel()
        self.qvel = np.array([bind(j).dofadr for j in avatar.joints], dtype=np.int64).ravel()
        self.ctrl = np.array([bind(a).element_id for a in avatar.drives], dtype=np.int64)
        self.first_person_cam = bind(avatar.first_person).element_id
        # The same addresses as Python ints, for the per-step scalar reads and writes.
        self.qpos_adr = tuple(int(i) for i in self.qpos)
        self.qvel_adr = tuple(int(i) for i in self.qvel)
        self.ctrl_adr = tuple(int(i) for i in self.ctrl)
        # Geoms that could block standing up whatever the contact bits (they change with
        # visibility): not the avatar's own body, not the ground (see room_to_stand).
        model = physics.model
        self.stand_candidates = ((np.asarray(model.geom_bodyid) != self.body_id)
                                 & ~np.isin(model.geom_type, _GROUND_TYPES))
        self.stand_buffer = np.empty(len(self.stand_candidates), dtype=np.int64)


class AvatarState:
    """What an avatar carries between steps beyond MuJoCo's state."""

    def __init__(self):
        self.crouched = False
        self.pitch = 0.0
        self.visible = True


@functools.lru_cache(maxsize=8)
def _radius_rows(radius: float) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """What set_radius writes for `radius`: the sphere's aabb row, and the silhouette's
    (radius, half-height), bounding radius and aabb row (computed once per radius)."""
    scale = radius / dims.AVATAR_RADIUS
    r, h = dims.SILHOUETTE_RADIUS * scale, dims.SILHOUETTE_HALF_HEIGHT * scale
    rows = (np.array((0, 0, 0, radius, radius, radius), dtype=np.float64),
            np.array((r, h), dtype=np.float64), float(np.hypot(r, h)),
            np.array((0, 0, 0, r, r, h), dtype=np.float64))
    for row in rows:
        if isinstance(row, np.ndarray):
            row.setflags(write=False)
    return rows


def set_radius(model, handles: AvatarHandles, radius: float) -> None:
    """Resizes the collision sphere, with the bounds MuJoCo culls contacts and rays by,
    and the silhouette in proportion (a crouched avatar is half as big to the sensors)."""
    sphere_aabb, silhouette_size, silhouette_rbound, silhouette_aabb = _radius_rows(float(radius))
    size, rbound, aabb = model.geom_size, model.geom_rbound, model.geom_aabb
    g = handles.geom_id
    size[g, 0] = radius
    rbound[g] = radius
    aabb[g] = sphere_aabb
    s = handles.silhouette_id
    if s >= 0:
        size[s, :2] = silhouette_size
        rbound[s] = silhouette_rbound
        aabb[s] = silhouette_aabb


def set_visible(model, handles: AvatarHandles, visible: bool, collides: bool = True) -> None:
    """A hidden avatar is seen by no sensor and touches no player, but stands on the world.

    `collides=False` (a kinematically replayed avatar) touches nothing at all.
    """
    g = handles.geom_id
    model.geom_group[g] = GROUP_SENSED if visible else GROUP_HIDDEN
    model.geom_group[handles.nose_id] = GROUP_UNSENSED if visible else GROUP_HIDDEN
    if handles.silhouette_id >= 0:  # never collides, visible or not
        model.geom_group[handles.silhouette_id] = GROUP_SILHOUETTE if visible else GROUP_HIDDEN
    model.geom_contype[g] = AVATAR_BITS if visible and collides else 0
    model.geom_conaffinity[g] = ((WORLD_BITS | AVATAR_BITS) if visible else WORLD_BITS) if collides else 0


@numba.njit(cache=True)
def _pushes_up(geoms, frames, geom_id):
    """True when a contact of `geom_id` among the rows of `geoms` (geom1, geom2) and
    `frames` (the contact frame; its first row is the normal, from geom1 to geom2)
    pushes it upwards."""
    for i in range(geoms.shape[0]):
        if geoms[i, 1] == geom_id:
            up = frames[i, 2]
        elif geoms[i, 0] == geom_id:
            up = -frames[i, 2]
        else:
            continue
        if up > 0.3:
            return True
    return False


def is_grounded(data, geom_id: int) -> bool:
    """True when some contact of the sphere pushes it upwards (floor, log top, slope)."""
    ncon = data.ncon
    if ncon == 0:
        return False
    contact = data.contact
    return _pushes_up(contact.geom[:ncon], contact.frame[:ncon], geom_id)


@numba.njit(cache=True)
def _stand_candidates(contype, conaffinity, xpos, xmat, rbound, aabb, allowed, g, centre,
                      reach, out):
    """Writes into `out` the geoms (in order) that geom g collides with, that `allowed`
    admits and that come within `reach` (+ STAND_TOLERANCE) of `centre`: by their
    bounding spheres and by their boxes (`aabb` in the geom's frame, which holds the
    geom); returns how many. The others cannot overlap a sphere of radius `reach` there."""
    own_type, own_affinity = contype[g], conaffinity[g]
    limit = reach + STAND_TOLERANCE
    n = 0
    for i in range(contype.shape[0]):
        if not allowed[i] or ((contype[i] & own_affinity) | (conaffinity[i] & own_type)) == 0:
            continue
        dx = xpos[i, 0] - centre[0]
        dy = xpos[i, 1] - centre[1]
        dz = xpos[i, 2] - centre[2]
        if not math.sqrt(dx * dx + dy * dy + dz * dz) < rbound[i] + reach + STAND_TOLERANCE:
            continue
        # The centre in the geom's frame, relative to its box's centre.
        qx = centre[0] - xpos[i, 0]
        qy = centre[1] - xpos[i, 1]
        qz = centre[2] - xpos[i, 2]
        gap2 = 0.0
        for axis in range(3):
            local = (qx * xmat[i, axis] + qy * xmat[i, 3 + axis] + qz * xmat[i, 6 + axis]
                     - aabb[i, axis])
            excess = abs(local) - aabb[i, 3 + axis]
            if excess > 0.0:
                gap2 += excess * excess
        if gap2 >= limit * limit:
            continue
        out[n] = i
        n += 1
    return n


STAND_TOLERANCE = 0.01  # m of overlap a standing-up sphere may have (contact slop)


def room_to_stand(model, data, handles: AvatarHandles, position: np.ndarray) -> bool:
    """True when the standing sphere would overlap nothing the avatar collides with.

    The standing sphere has the full radius and its centre `AVATAR_RADIUS -
    CROUCH_RADIUS` above the crouched one (the feet stay put). Pillars, logs, the barrier
    and visible co-players count, wherever they touch it (above or beside); goals and
    other non-colliding geoms do not, nor does the ground under the feet. Standing up
    into an obstacle would leave a deep overlap that the contact solver resolves with a
    kick of the order of a metre.
    """
    g = handles.geom_id
    centre = np.array([position[0], position[1],
                       position[2] + dims.AVATAR_RADIUS - dims.CROUCH_RADIUS])
    found = handles.stand_buffer
    n = _stand_candidates(model.geom_contype, model.geom_conaffinity, data.geom_xpos,
                          data.geom_xmat, model.geom_rbound, model.geom_aabb,
                          handles.stand_candidates, g, centre, dims.AVATAR_RADIUS, found)
    if n == 0:
        return True
    candidates = found[:n].tolist()
    # Try the standing sphere in place, then put the crouched one back.
    saved_pos = data.geom_xpos[g].copy()
    saved_radius = float(model.geom_size[g, 0])
    data.geom_xpos[g] = centre
    set_radius(model, handles, dims.AVATAR_RADIUS)
    try:
        for other in candidates:
            if mujoco.mj_geomDistance(model, data, g, int(other), 1.0, None) < -STAND_TOLERANCE:
                return False
        return True
    finally:
        data.geom_xpos[g] = saved_pos
        set_radius(model, handles, saved_radius)


# Per-step constants, bound once (the same products the expressions below always gave).
_DRIVE_FORCE = dims.AVATAR_MASS * dims.MAX_DRIVE_ACCEL
_LOOK_STEP = dims.MAX_LOOK_RATE * dims.CONTROL_TIMESTEP
_CROUCH_DROP = dims.AVATAR_RADIUS - dims.CROUCH_RADIUS
_MAX_SPEED, _TURN_RATE, _MAX_PITCH = dims.MAX_SPEED, dims.MAX_TURN_RATE, dims.MAX_PITCH
_THRESHOLD = dims.ACTION_THRESHOLD


def limit_drive_force(model, handles: AvatarHandles, error_x: float, error_y: float) -> None:
    """Caps the drive force's norm, not each world axis, at AVATAR_MASS * MAX_DRIVE_ACCEL.

    Each velocity actuator drives one world axis and MuJoCo clamps each one to its own
    force range, which alone would make a square cap: up to sqrt(2) times the
    acceleration along the world diagonals, and a saturated drive pushing at 45 degrees
    whatever the heading. Splitting the cap between the axes in proportion to the
    velocity error (at the start of each control step) keeps the force along the error
    and its norm within the cap; below saturation the split changes nothing.
    """
    force = _DRIVE_FORCE
    error = math.hypot(error_x, error_y)
    if error > 0.0:
        cap_x, cap_y = force * abs(error_x) / error, force * abs(error_y) / error
    else:
        cap_x = cap_y = force
    ranges = model.actuator_forcerange
    ax, ay = handles.ctrl_adr
    ranges[ax, 0] = -cap_x
    ranges[ax, 1] = cap_x
    ranges[ay, 0] = -cap_y
    ranges[ay, 1] = cap_y


def apply_action(model, data, handles: AvatarHandles, state: AvatarState,
                 action: np.ndarray) -> None:
    """Turns one clipped action in [-1, 1]^5 into actuator targets and posture changes.

    The kernel behind `Avatar.apply_action`, on raw MuJoCo structures."""
    x, y, z, yaw_adr = handles.qpos_adr
    vx, vy, vz, vyaw = handles.qvel_adr
    qpos, qvel, ctrl = data.qpos, data.qvel, data.ctrl
    forward, strafe, turn, look, posture = action.tolist()
    yaw = float(qpos[yaw_adr])
    norm = math.hypot(forward, strafe)
    if norm > 1.0:  # diagonal input is no faster than straight input
        forward, strafe = forward / norm, strafe / norm
    c, s = math.cos(yaw), math.sin(yaw)
    target_x = _MAX_SPEED * (c * forward - s * strafe)
    target_y = _MAX_SPEED * (s * forward + c * strafe)
    cx, cy = handles.ctrl_adr
    ctrl[cx] = target_x
    ctrl[cy] = target_y
    limit_drive_force(model, handles, target_x - float(qvel[vx]), target_y - float(qvel[vy]))
    qvel[vyaw] = _TURN_RATE * turn
    pitch = state.pitch + _LOOK_STEP * look
    state.pitch = -_MAX_PITCH if pitch < -_MAX_PITCH else (
        _MAX_PITCH if pitch > _MAX_PITCH else pitch)

    if posture < -_THRESHOLD:
        if not state.crouched:  # shrink and lower the centre: the feet stay put
            state.crouched = True
            set_radius(model, handles, dims.CROUCH_RADIUS)
            qpos[z] -= _CROUCH_DROP
        return
    if state.crouched:
        if not room_to_stand(model, data, handles, qpos[handles.qpos[:3]]):
            return  # something in the way: stay crouched
        state.crouched = False
        set_radius(model, handles, dims.AVATAR_RADIUS)
        qpos[z] += _CROUCH_DROP
    if posture > _THRESHOLD and is_grounded(data, handles.geom_id):
        qvel[vz] = dims.JUMP_SPEED
