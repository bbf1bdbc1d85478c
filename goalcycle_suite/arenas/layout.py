"""Procedural world and game layout (pure numpy, no MuJoCo).

One call of `sample_layout(params, rng, num_players)` draws everything that is new each
episode: terrain, pillars, logs, goal positions and colours, the rewarding order and
the players' spawn points. The MuJoCo arena only copies these numbers into its model.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas.terrain import Terrain, generate_terrain
from goalcycle_suite.params import TaskParams
from goalcycle_suite.rules import game, topology

# Room kept free around an obstacle for a goal centre or a spawn point.
_CLEARANCE = dims.AVATAR_RADIUS + 0.25
_MAX_GOAL_ATTEMPTS = 20_000
_MAX_SPAWN_ATTEMPTS = 5_000


@dataclasses.dataclass(frozen=True, eq=False)
class WorldLayout:
    """Everything one episode's world and game consist of.

    pillars: (k, 4) rows of x, y, ground height, radius.
    logs: (m, 6) rows of x, y, z of the axis, yaw, half length, raised (0/1); the
      16 m log is cut where it meets the barrier, so half length can be under 8 m.
    goal_positions: (n, 3) sphere centres; goal_color_ids index GOAL_PALETTE.
    orders: (sigma, sigma^-1); crossings: of the path in order sigma.
    spawn_positions: (players, 3) sphere centres; spawn_yaws: (players,).
    """

    params: TaskParams
    terrain: Terrain
    pillars: np.ndarray
    logs: np.ndarray
    goal_positions: np.ndarray
    goal_color_ids: np.ndarray
    orders: tuple[tuple[int, ...], tuple[int, ...]]
    crossings: int
    spawn_positions: np.ndarray
    spawn_yaws: np.ndarray

    @property
    def goal_radius(self) -> float:
        return self.params.goal_radius

    @property
    def goal_colors(self) -> np.ndarray:
        return np.asarray(dims.GOAL_PALETTE, dtype=float)[self.goal_color_ids]


def expected_obstacle_count(density: float, world_size: float) -> float:
    """The paper's densities are obstacles per square metre of playable terrain."""
    return density * world_size * world_size


def obstacle_capacity(density: float, world_size: float) -> int:
    """Upper bound on the Poisson count used to size the arena's pools (p < 1e-9 over it)."""
    lam = expected_obstacle_count(density, world_size)
    return 0 if lam == 0 else int(np.ceil(lam + 7.0 * np.sqrt(lam) + 10))


def _sample_count(density: float, world_size: float, rng: np.random.Generator) -> int:
    """Poisson with mean density x area, capped at the arena's pool size."""
    return min(rng.poisson(expected_obstacle_count(density, world_size)),
               obstacle_capacity(density, world_size))


def _sample_pillars(params: TaskParams, terrain: Terrain, rng: np.random.Generator) -> np.ndarray:
    w = params.world_size
    count = _sample_count(params.vertical_obstacle_density, w, rng)
    rows = []
    for _ in range(count):
        radius = rng.uniform(*dims.PILLAR_DIAMETER_RANGE) / 2.0
        x, y = rng.uniform(-w / 2, w / 2, size=2)
        # Candidates on steep ground are dropped, not moved: bumpier worlds hold fewer.
        if terrain.max_slope_deg_over(x, y, radius) >= dims.VERTICAL_MAX_SLOPE_DEG:
            continue
        rows.append((x, y, float(terrain.height_at(x, y)), radius))
    return np.asarray(rows, dtype=float).reshape(-1, 4)


def _clip_segment_to_square(p0: np.ndarray, p1: np.ndarray, half: float):
    """Liang-Barsky clip of segment p0-p1 to [-half, half]^2; None when outside."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for axis in range(2):
        for sign in (-1.0, 1.0):
            q = half - sign * p0[axis]
            p = sign * d[axis]
            if p == 0.0:
                if q < 0.0:
                    return None
                continue
            t = q / p
            if p > 0.0:
                t1 = min(t1, t)
            else:
                t0 = max(t0, t)
    if t0 >= t1:
        return None
    return p0 + t0 * d, p0 + t1 * d


def _sample_logs(params: TaskParams, terrain: Terrain, rng: np.random.Generator) -> np.ndarray:
    w = params.world_size
    count = _sample_count(params.horizontal_obstacle_density, w, rng)
    rows = []
    for _ in range(count):
        x, y = rng.uniform(-w / 2, w / 2, size=2)
        yaw = rng.uniform(0.0, np.pi)
        raised = rng.random() < dims.RAISED_LOG_FRACTION
        direction = np.array([np.cos(yaw), np.sin(yaw)])
        half = dims.LOG_LENGTH / 2.0
        clipped = _clip_segment_to_square(np.array([x, y]) - half * direction,
                                          np.array([x, y]) + half * direction, w / 2)
        if clipped is None:
            continue
        a, b = clipped
        centre = (a + b) / 2.0
        half_length = float(np.linalg.norm(b - a)) / 2.0
        if half_length < 1.0 or terrain.slope_deg_at(*centre) >= dims.HORIZONTAL_MAX_SLOPE_DEG:
            continue
        # The log rests on the highest ground under its axis.
        ts = np.linspace(0.0, 1.0, max(2, int(2 * half_length / terrain.cell) + 2))
        axis_points = a[None] + ts[:, None] * (b - a)[None]
        ground = float(terrain.height_at(axis_points[:, 0], axis_points[:, 1]).max())
        z = ground + dims.log_radius(raised) + (dims.RAISED_LOG_CLEARANCE if raised else 0.0)
        rows.append((centre[0], centre[1], z, yaw, half_length, float(raised)))
    return np.asarray(rows, dtype=float).reshape(-1, 6)


def _distance_to_logs(xy: np.ndarray, logs: np.ndarray) -> float:
    if len(logs) == 0:
        return np.inf
    centres = logs[:, :2]
    directions = np.stack([np.cos(logs[:, 3]), np.sin(logs[:, 3])], axis=1)
    rel = xy[None] - centres
    along = np.clip(np.sum(rel * directions, axis=1), -logs[:, 4], logs[:, 4])
    nearest = centres + along[:, None] * directions
    # Distance to each log's surface, so thick raised logs keep their room too.
    radii = np.where(logs[:, 5] == 1, dims.RAISED_LOG_RADIUS, dims.LOG_RADIUS)
    return float(np.min(np.linalg.norm(xy[None] - nearest, axis=1) - radii + dims.LOG_RADIUS))


def _clear_of_obstacles(xy: np.ndarray, pillars: np.ndarray, logs: np.ndarray,
                        margin: float) -> bool:
    if len(pillars) and np.any(
            np.linalg.norm(pillars[:, :2] - xy[None], axis=1) < pillars[:, 3] + margin):
        return False
    return _distance_to_logs(xy, logs) >= dims.LOG_RADIUS + margin


def _sample_goal_positions(params: TaskParams, terrain: Terrain, pillars: np.ndarray,
                           logs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Rejection sampling: spheres inside the world, never overlapping, centres clear."""
    w, r, n = params.world_size, params.goal_radius, params.num_goals
    for _ in range(_MAX_GOAL_ATTEMPTS):
        centres: list[np.ndarray] = []
        for _ in range(200):
            xy = rng.uniform(-w / 2 + r, w / 2 - r, size=2)
            if any(np.linalg.norm(xy - c) < 2 * r for c in centres):
                continue
            if not _clear_of_obstacles(xy, pillars, logs, _CLEARANCE):
                continue
            centres.append(xy)
            if len(centres) == n:
                xy_all = np.asarray(centres)
                # Centres sit one avatar radius above the ground, where a standing
                # avatar's centre is, so the entry disc is the sphere's full radius.
                z = terrain.height_at(xy_all[:, 0], xy_all[:, 1]) + dims.AVATAR_RADIUS
                return np.column_stack([xy_all, z])
    raise RuntimeError(
        f"could not place {n} non-overlapping goals of radius {r:.2f} m in a "
        f"{w} m world with {len(pillars)} pillars and {len(logs)} logs")


def _sample_spawns(params: TaskParams, terrain: Terrain, pillars: np.ndarray, logs: np.ndarray,
                   goals: np.ndarray, num_players: int, rng: np.random.Generator):
    w, r = params.world_size, params.goal_radius
    margin = 1.0 + dims.AVATAR_RADIUS
    positions: list[np.ndarray] = []
    for _ in range(_MAX_SPAWN_ATTEMPTS):
        xy = rng.uniform(-w / 2 + margin, w / 2 - margin, size=2)
        if np.any(np.linalg.norm(goals[:, :2] - xy[None], axis=1) < r + dims.AVATAR_RADIUS):
            continue
        if not _clear_of_obstacles(xy, pillars, logs, _CLEARANCE + 0.25):
            continue
        if any(np.linalg.norm(xy - p[:2]) < 4 * dims.AVATAR_RADIUS for p in positions):
            continue
        z = float(terrain.height_at(xy[0], xy[1])) + dims.AVATAR_RADIUS + 0.02
        positions.append(np.array([xy[0], xy[1], z]))
        if len(positions) == num_players:
            yaws = rng.uniform(-np.pi, np.pi, size=num_players)
            return np.asarray(positions), yaws
    raise RuntimeError(f"could not place {num_players} avatars clear of goals and obstacles")


def _sample_game(params: TaskParams, terrain: Terrain, pillars: np.ndarray, logs: np.ndarray,
                 rng: np.random.Generator):
    n = params.num_goals
    if params.uniform_topology:
        # Draw the topology first, then layouts until one admits it: uniform over topologies.
        target = int(rng.choice(topology.possible_crossings(n)))
        for _ in range(_MAX_GOAL_ATTEMPTS):
            goals = _sample_goal_positions(params, terrain, pillars, logs, rng)
            order = topology.sample_order_with_crossings(goals[:, :2], target, rng)
            if order is not None:
                return goals, order
        raise RuntimeError(f"no layout with {target} crossings for {n} goals")
    goals = _sample_goal_positions(params, terrain, pillars, logs, rng)
    return goals, game.sample_order(n, rng)


def sample_layout(params: TaskParams, rng: np.random.Generator, num_players: int) -> WorldLayout:
    """Draws one episode's world, game and spawn points from `rng`."""
    terrain = generate_terrain(params.world_size, params.terrain_amplitude,
                               params.terrain_frequency, seed=int(rng.integers(2**31 - 1)))
    pillars = _sample_pillars(params, terrain, rng)
    logs = _sample_logs(params, terrain, rng)
    goals, order = _sample_game(params, terrain, pillars, logs, rng)
    color_ids = rng.choice(len(dims.GOAL_PALETTE), size=params.num_goals, replace=False)
    spawns, yaws = _sample_spawns(params, terrain, pillars, logs, goals, num_players, rng)
    orders = game.rewarding_orders(order)
    for array in (pillars, logs, goals, color_ids, spawns, yaws):
        array.setflags(write=False)
    return WorldLayout(
        params=params, terrain=terrain, pillars=pillars, logs=logs,
        goal_positions=goals, goal_color_ids=color_ids, orders=orders,
        crossings=topology.crossings(goals[:, :2], orders[0]),
        spawn_positions=spawns, spawn_yaws=yaws)


_RELOCATION_ATTEMPTS = 2_000


def _cycle_edges(order) -> frozenset:
    order = tuple(int(g) for g in order)
    return frozenset(zip(order, order[1:] + order[:1]))


def _relocation_permutation(layout: WorldLayout, rng: np.random.Generator) -> np.ndarray:
    """perm[i]: the old position goal i moves to. A derangement whose relabelling of
    sigma's cycle is no rewarding order (so the old path does not pay), when there is
    one (with 3 goals every derangement is a rotation of the cycle, and is taken)."""
    n = len(layout.goal_positions)
    rewarding = {_cycle_edges(o) for o in layout.orders}
    fallback = None
    for _ in range(_RELOCATION_ATTEMPTS):
        perm = rng.permutation(n)
        if np.any(perm == np.arange(n)):
            continue
        fallback = perm if fallback is None else fallback
        # Replaying the old path visits old position p_k, where goal inverse[k] now is.
        inverse = np.argsort(perm)
        if _cycle_edges(inverse[list(layout.orders[0])]) not in rewarding:
            return perm
    if fallback is None:  # n < 2 cannot happen (num_goals >= 2), but be explicit
        raise RuntimeError(f"no derangement of {n} goals")
    return fallback


def _fresh_goal_positions(layout: WorldLayout, avoid_xy: np.ndarray,
                          rng: np.random.Generator) -> np.ndarray:
    """n new sphere centres: inside the world, apart from each other and from the
    obstacles, clear of the players in `avoid_xy` and (when there is room) of every old
    sphere; else of their own old sphere only."""
    params = layout.params
    w, r, n = params.world_size, params.goal_radius, len(layout.goal_positions)
    old = np.asarray(layout.goal_positions)[:, :2]
    player_margin = r + dims.AVATAR_RADIUS + 0.5
    for strict in (True, False):
        for _ in range(_RELOCATION_ATTEMPTS // 4):
            centres: list[np.ndarray] = []
            for _ in range(400):
                xy = rng.uniform(-w / 2 + r, w / 2 - r, size=2)
                k = len(centres)
                away = np.linalg.norm(old - xy[None], axis=1)
                if (strict and np.any(away < 2 * r)) or away[k] < 2 * r:
                    continue
                if any(np.linalg.norm(xy - c) < 2 * r for c in centres):
                    continue
                if len(avoid_xy) and np.any(
                        np.linalg.norm(avoid_xy - xy[None], axis=1) < player_margin):
                    continue
                if not _clear_of_obstacles(xy, layout.pillars, layout.logs, _CLEARANCE):
                    continue
                centres.append(xy)
                if len(centres) == n:
                    xy_all = np.asarray(centres)
                    z = layout.terrain.height_at(xy_all[:, 0], xy_all[:, 1]) + dims.AVATAR_RADIUS
                    return np.column_stack([xy_all, z])
    raise RuntimeError(f"could not place {n} relocated goals of radius {r:.2f} m in a {w} m "
                       f"world clear of their old places and the players")


def relocate_goals(layout: WorldLayout, mode: str, avoid_xy, rng: np.random.Generator
                   ) -> WorldLayout:
    """`layout` with its goals moved (TaskParams.relocation): each goal keeps its colour
    and its place in the rewarding orders and goes to a fresh position ("new_positions")
    or to another goal's position ("permuted_colours"). `avoid_xy` (k, 2): the players'
    positions, kept out of the new spheres. Pure: the caller writes it into the world."""
    if mode == "new_positions":
        goals = _fresh_goal_positions(layout, np.asarray(avoid_xy, dtype=float).reshape(-1, 2),
                                      rng)
    elif mode == "permuted_colours":
        goals = np.asarray(layout.goal_positions)[_relocation_permutation(layout, rng)].copy()
    else:
        raise ValueError(f"relocation mode={mode!r} is not one of 'new_positions', "
                         "'permuted_colours'")
    goals.setflags(write=False)
    return dataclasses.replace(layout, goal_positions=goals,
                               crossings=topology.crossings(goals[:, :2], layout.orders[0]))
