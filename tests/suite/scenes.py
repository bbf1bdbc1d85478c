"""Hand-built scenes for the avatar and LIDAR tests."""

import dataclasses

import numpy as np

from goalcycle_suite import dimensions as dims

# The constants of the LIDAR and perception tests' scenes.
W = 16.0
R = dims.AVATAR_RADIUS
STAND_Z = R + 0.02
VIEW = dims.VIEW_DISTANCE
ROWS, COLS = dims.LIDAR_ROWS, dims.LIDAR_COLS
VERTICAL, HORIZONTAL, GOAL, AVATAR, TERRAIN = range(5)
FAR_GOALS = np.array([[-5.0, -5.0, 1000.0], [5.0, -5.0, 1000.0],
                      [5.0, 5.0, 1000.0], [-5.0, 5.0, 1000.0]])


def ray_silhouette(origin, direction, centre, scale=1.0) -> float:
    """Distance along a unit ray to the side or top/bottom of an avatar's silhouette, the
    vertical cylinder centred on `centre` that the LIDAR sees, `scale` times its standing
    size (nan when it misses)."""
    radius, half = dims.SILHOUETTE_RADIUS * scale, dims.SILHOUETTE_HALF_HEIGHT * scale
    oc = np.asarray(origin, dtype=float) - centre
    hits = []
    a = direction[:2] @ direction[:2]
    if a > 0:  # the side
        b = oc[:2] @ direction[:2]
        disc = b * b - a * (oc[:2] @ oc[:2] - radius * radius)
        if disc >= 0:
            t = (-b - np.sqrt(disc)) / a
            if t >= 0 and abs(oc[2] + t * direction[2]) <= half:
                hits.append(t)
    if direction[2] != 0:  # the caps
        for z in (half, -half):
            t = (z - oc[2]) / direction[2]
            if t >= 0 and np.hypot(*(oc[:2] + t * direction[:2])) <= radius:
                hits.append(t)
    return min(hits) if hits else np.nan


def stage(env, pillars, logs, spawns, yaws, goals):
    """Plays the next episodes of `env` in a scene built from its current layout;
    returns the reset TimeStep. Rows as in WorldLayout (pillars x, y, ground, radius;
    logs x, y, z, yaw, half length, raised)."""
    layout = env.task.layout
    layout = dataclasses.replace(
        layout,
        pillars=np.asarray(pillars, dtype=float).reshape(-1, 4),
        logs=np.asarray(logs, dtype=float).reshape(-1, 6),
        goal_positions=np.asarray(goals, dtype=float)[:layout.params.num_goals],
        spawn_positions=np.asarray(spawns, dtype=float).reshape(-1, 3),
        spawn_yaws=np.asarray(yaws, dtype=float))
    env.task.use_layout(layout)
    return env.reset()
