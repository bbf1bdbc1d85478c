"""Hand-built scenes for the avatar and LIDAR tests."""

import dataclasses

import numpy as np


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
