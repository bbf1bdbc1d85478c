"""The GoalCycle3D arena: terrain, barrier, obstacle pools and goal spheres.

The MJCF is compiled once per environment. Each episode `apply_layout` writes the new
world into `physics.model` (positions, sizes, colours, heightfield samples) instead of
recompiling: obstacles come from pools sized to the densities, and the pool members an
episode does not use are parked out of sight with collisions and sensing disabled.
"""

from __future__ import annotations

import numpy as np
from dm_control import composer
from dm_control.mujoco.wrapper.mjbindings import mjlib

from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas.layout import WorldLayout, obstacle_capacity
from goalcycle_suite.params import TaskParams

# Geom groups. Renders show groups 0-2 by default; the LIDAR casts against 0 (flat
# terrain only), 1 and 4. The barrier is in 2: drawn for people, invisible to sensors.
# Group 4 holds the avatars' silhouettes (goalcycle_suite.avatar): seen by the LIDAR,
# never drawn, never collided with.
GROUP_TERRAIN = 0
GROUP_SENSED = 1
GROUP_UNSENSED = 2
GROUP_HIDDEN = 3
GROUP_SILHOUETTE = 4

# Collision bits: the world collides with everything; visible avatars also with each other.
WORLD_BITS = 1
AVATAR_BITS = 2
# The avatars' silhouettes have contype 0 and this conaffinity, which no geom has in its
# contype, so they collide with nothing. It is not 0 because MuJoCo builds a body's
# bounding volume from its colliding geoms only (contype or conaffinity non-zero) and
# mj_multiRay culls rays by that volume: a silhouette with both 0 would be missed
# wherever it reaches beyond the collision sphere's box.
SILHOUETTE_BITS = 4

_PARKED_Z = -1000.0
# Colours, shared with the recordings' scenes.
TERRAIN_RGBA = (0.45, 0.55, 0.35, 1.0)
PILLAR_RGBA = (0.45, 0.33, 0.22, 1.0)
LOG_RGBA = (0.55, 0.40, 0.25, 1.0)
RAISED_LOG_RGBA = (0.35, 0.25, 0.15, 1.0)
BARRIER_RGBA = (0.7, 0.8, 1.0, 0.25)
GOAL_ALPHA = 0.6

# Object classes reported by the LIDAR, in channel order.
CLASS_VERTICAL, CLASS_HORIZONTAL, CLASS_GOAL, CLASS_AVATAR, CLASS_TERRAIN = range(5)
CLASS_NONE = -1


def _cylinder_bounds(radius: float, half_height: float):
    return np.hypot(radius, half_height), (radius, radius, half_height)


def _capsule_bounds(radius: float, half_length: float):
    return radius + half_length, (radius, radius, radius + half_length)


def existing_render_contexts(physics):
    """dm_control's rendering contexts of `physics` when it has made some, else None.

    `Physics.contexts` makes them on first use (an OpenGL context: slow, and it fails
    where no GL backend exists) and dm_control offers no public way to ask whether they
    exist; this asks its `_contexts` slot, the one place the suite reads dm_control's
    private state. A renderer holds its own copy of the heightfield, so a new layout must
    be uploaded to it (`GoalCycleArena.apply_layout`); MuJoCo renderers made after the
    layout (`mujoco.Renderer`, the viewers') upload it themselves.
    """
    return getattr(physics, "_contexts", None)


class GoalCycleArena(composer.Arena):
    """Square world of side `params.world_size` centred on the origin."""

    def _build(self, params: TaskParams, name: str = "goalcycle"):
        super()._build(name=name)
        self._params = params
        root = self.mjcf_model
        w = params.world_size
        root.option.timestep = dims.PHYSICS_TIMESTEP
        root.option.gravity = (0, 0, -9.81)
        # Obstacles move at run time (written into the model each episode), but MuJoCo's
        # midphase prunes the world body's geoms with boxes computed at compile time, and
        # would miss their contacts. Without it, broadphase boxes are always current.
        root.option.flag.midphase = "disable"
        root.visual.headlight.ambient = (0.4, 0.4, 0.4)
        root.visual.map.zfar = 400.0
        root.statistic.extent = w
        root.statistic.center = (0, 0, 0)
        getattr(root.visual, "global").offwidth = 640
        getattr(root.visual, "global").offheight = 480
        root.default.geom.contype = WORLD_BITS
        root.default.geom.conaffinity = WORLD_BITS
        root.default.geom.condim = 1
        root.asset.add("texture", name="grid", type="2d", builtin="checker", width=256,
                       height=256, rgb1=(0.42, 0.52, 0.33), rgb2=(0.38, 0.48, 0.30))
        root.asset.add("material", name="ground", texture="grid", texrepeat=(w / 2, w / 2))
        wb = root.worldbody
        wb.add("light", pos=(0, 0, 30), dir=(0, 0, -1), directional=True)
        wb.add("camera", name="overview", pos=(0, -0.85 * w, 1.1 * w),
               xyaxes=(1, 0, 0, 0, 0.79, 0.62))
        wb.add("camera", name="top_down", pos=(0, 0, 1.35 * w), xyaxes=(1, 0, 0, 0, 1, 0))

        if params.flat:
            self._hfield = None
            self.terrain = wb.add("geom", name="terrain", type="plane", size=(w / 2, w / 2, 0.1),
                                  material="ground", group=GROUP_TERRAIN)
        else:
            samples = int(round(w / dims.TERRAIN_CELL)) + 1
            # Heights lie in [-A, A]: a fixed elevation range of 2A keeps the model's
            # sizes constant, so only the samples change from episode to episode.
            amplitude = params.terrain_amplitude
            self._hfield = root.asset.add("hfield", name="terrain", nrow=samples, ncol=samples,
                                          size=(w / 2, w / 2, 2 * amplitude, 1.0))
            self.terrain = wb.add("geom", name="terrain", type="hfield", hfield=self._hfield,
                                  pos=(0, 0, -amplitude), material="ground",
                                  group=GROUP_TERRAIN)

        # The barrier spans from below the lowest ground to well above a jump.
        half, t = w / 2, dims.BARRIER_THICKNESS
        z_low, z_high = -params.terrain_amplitude - 1.0, params.terrain_amplitude + dims.BARRIER_HEIGHT
        zc, zh = (z_low + z_high) / 2, (z_high - z_low) / 2
        for i, (x, y, sx, sy) in enumerate([(half + t, 0, t, half + 2 * t), (-half - t, 0, t, half + 2 * t),
                                            (0, half + t, half + 2 * t, t), (0, -half - t, half + 2 * t, t)]):
            wb.add("geom", name=f"barrier_{i}", type="box", pos=(x, y, zc), size=(sx, sy, zh),
                   rgba=BARRIER_RGBA, group=GROUP_UNSENSED)

        self.pillars = [
            wb.add("geom", name=f"pillar_{i}", type="cylinder", size=(0.5, 1.0),
                   pos=(0, 0, _PARKED_Z), rgba=PILLAR_RGBA, group=GROUP_HIDDEN)
            for i in range(obstacle_capacity(params.vertical_obstacle_density, w))]
        self.logs = [
            wb.add("geom", name=f"log_{i}", type="capsule", size=(dims.LOG_RADIUS, 1.0),
                   pos=(0, 0, _PARKED_Z), zaxis=(1, 0, 0), rgba=LOG_RGBA, group=GROUP_HIDDEN)
            for i in range(obstacle_capacity(params.horizontal_obstacle_density, w))]
        self.goals = [
            wb.add("geom", name=f"goal_{i}", type="sphere", size=(params.goal_radius,),
                   pos=(0, 0, _PARKED_Z), rgba=(1, 1, 1, GOAL_ALPHA), contype=0, conaffinity=0,
                   group=GROUP_SENSED)
            for i in range(params.num_goals)]

    @property
    def params(self) -> TaskParams:
        return self._params

    def geom_classes(self, physics) -> dict[int, int]:
        """Geom id -> LIDAR class for the arena's geoms (the barrier has none)."""
        classes = {physics.bind(self.terrain).element_id: CLASS_TERRAIN}
        for g in self.pillars:
            classes[physics.bind(g).element_id] = CLASS_VERTICAL
        for g in self.logs:
            classes[physics.bind(g).element_id] = CLASS_HORIZONTAL
        for g in self.goals:
            classes[physics.bind(g).element_id] = CLASS_GOAL
        return classes

    def goal_geom_ids(self, physics) -> np.ndarray:
        return np.array([physics.bind(g).element_id for g in self.goals], dtype=np.int64)

    def apply_layout(self, physics, layout: WorldLayout) -> None:
        """Writes one episode's world into the compiled model."""
        model = physics.model
        if self._hfield is not None:
            a = self._params.terrain_amplitude
            hid = physics.bind(self._hfield).element_id
            normalised = (np.asarray(layout.terrain.heights) + a) / (2 * a)
            start = model.hfield_adr[hid]
            model.hfield_data[start:start + normalised.size] = normalised.ravel()
            contexts = existing_render_contexts(physics)
            if contexts:  # a renderer exists: it holds its own copy of the samples
                with contexts.gl.make_current() as ctx:
                    ctx.call(mjlib.mjr_uploadHField, model.ptr, contexts.mujoco.ptr, hid)

        half_pillar = (dims.PILLAR_HEIGHT + dims.PILLAR_BURY) / 2
        for i, geom in enumerate(self.pillars):
            gid = physics.bind(geom).element_id
            if i < len(layout.pillars):
                x, y, ground, radius = layout.pillars[i]
                z = ground - dims.PILLAR_BURY + half_pillar
                self._place(model, gid, (x, y, z), (1, 0, 0, 0), (radius, half_pillar),
                            _cylinder_bounds(radius, half_pillar), PILLAR_RGBA)
            else:
                self._park(model, gid)
        for i, geom in enumerate(self.logs):
            gid = physics.bind(geom).element_id
            if i < len(layout.logs):
                x, y, z, yaw, half_length, raised = layout.logs[i]
                # A capsule's axis is its local z: turn it horizontal about the world's y,
                # then yaw it about the world's z (upper case: extrinsic axes).
                quat = np.empty(4)
                mjlib.mju_euler2Quat(quat, np.array([0.0, np.pi / 2, yaw]), "XYZ")
                radius = dims.log_radius(bool(raised))
                size = (radius, max(half_length - radius, 0.05))
                self._place(model, gid, (x, y, z), quat, size, _capsule_bounds(*size),
                            RAISED_LOG_RGBA if raised else LOG_RGBA)
            else:
                self._park(model, gid)
        colors = layout.goal_colors
        for i, geom in enumerate(self.goals):
            gid = physics.bind(geom).element_id
            model.geom_pos[gid] = layout.goal_positions[i]
            model.geom_rgba[gid] = (*colors[i], GOAL_ALPHA)

    @staticmethod
    def _place(model, gid, pos, quat, size, bounds, rgba) -> None:
        rbound, aabb_half = bounds
        model.geom_pos[gid] = pos
        model.geom_quat[gid] = quat
        model.geom_size[gid, :2] = size
        # Resizing a geom at run time must also resize the bounds MuJoCo culls with.
        model.geom_rbound[gid] = rbound
        model.geom_aabb[gid] = (0, 0, 0, *aabb_half)
        model.geom_rgba[gid] = rgba
        model.geom_group[gid] = GROUP_SENSED
        model.geom_contype[gid] = WORLD_BITS
        model.geom_conaffinity[gid] = WORLD_BITS

    @staticmethod
    def _park(model, gid) -> None:
        model.geom_pos[gid] = (0, 0, _PARKED_Z)
        model.geom_group[gid] = GROUP_HIDDEN
        model.geom_contype[gid] = 0
        model.geom_conaffinity[gid] = 0
