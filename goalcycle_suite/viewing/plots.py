"""Trajectory plots in the style of the paper's figures (matplotlib, Agg backend).

    from goalcycle_suite.viewing.plots import plot_trajectory
    plot_trajectory("runs/ep_0000.mcap", "runs/ep_0000.png")

The world is drawn from above: the barrier's square, the bumps as faint height
contours, pillars as brown discs, logs as bars (raised logs darker and hatched), and
the goals as circles in their palette colours. Each player's x-y path is a line whose
opacity grows with time (`color_by="time"`: the agent blue, co-players red, as in the
paper) or whose colour is that of the goal the player most recently entered
(`color_by="goal"`). A dot in the goal's colour marks every goal entry and a black
cross every wrong goal (an entry that paid -1).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Sequence

import numpy as np

from goalcycle_suite import dimensions as dims

PLAYER_COLORS = ("#1f4fe0", "#d62020", "#e08a00", "#7a2ad6", "#0a8f6a")  # agent, co-players
PLAYER_NAMES = ("agent", "expert", "co-player 2", "co-player 3", "co-player 4")
_PILLAR_COLOR = "#7b4a2a"
_LOG_COLOR = "#a0703c"
_RAISED_LOG_COLOR = "#5a3a1a"


@dataclasses.dataclass(frozen=True)
class GoalEvent:
    """A goal entry: after `step` steps player `player` was in `goal` for the first step.

    reward: what the entry paid (+1, 0 for re-entering the goal just left, -1);
    kind: "correct" (+1), "repeat" (0) or "wrong" (-1); position: (x, y, z) at entry.
    """

    step: int
    player: int
    goal: int
    reward: float
    kind: str
    position: tuple[float, float, float]


def goal_events(trajectory, player: int | None = None) -> list[GoalEvent]:
    """Every goal entry of `player` (all players when None), in time order."""
    players = range(trajectory.num_players) if player is None else [int(player)]
    events = []
    entered = np.asarray(trajectory.goal_entered)
    rewards = np.asarray(trajectory.player_rewards)
    for p in players:
        for t in np.flatnonzero(entered[1:, p] >= 0) + 1:
            reward = float(rewards[t - 1, p])
            kind = "correct" if reward > 0 else "wrong" if reward < 0 else "repeat"
            events.append(GoalEvent(step=int(trajectory.steps[t]), player=p,
                                    goal=int(entered[t, p]), reward=reward, kind=kind,
                                    position=tuple(float(v) for v in trajectory.positions[t, p])))
    events.sort(key=lambda e: (e.step, e.player))
    return events


def wrong_goals(trajectory, player: int | None = None) -> list[GoalEvent]:
    """The entries that paid -1 (the crosses of the plot)."""
    return [e for e in goal_events(trajectory, player) if e.kind == "wrong"]


def _layout_record(trajectory) -> dict:
    try:
        record = json.loads(trajectory.metadata.get("layout", "null"))
    except (TypeError, json.JSONDecodeError):
        record = None
    return record or {}


def _terrain(trajectory, record):
    if record.get("terrain_flat", True):
        return None
    try:
        return trajectory.world_layout().terrain
    except Exception:  # a hand-built world: draw it without its bumps
        return None


def draw_world(ax, trajectory, *, goal_alpha: float = 0.45, label_goals: bool = True) -> None:
    """The recorded world from above on matplotlib Axes `ax`."""
    from matplotlib import patches
    w = float(trajectory.params.world_size)
    half = w / 2
    record = _layout_record(trajectory)
    terrain = _terrain(trajectory, record)
    if terrain is not None:
        xs = np.linspace(-half, half, 97)
        gx, gy = np.meshgrid(xs, xs)
        heights = np.asarray(terrain.height_at(gx, gy), dtype=float)
        ax.contour(gx, gy, heights, levels=8, colors="#6b8e4e", linewidths=0.5, alpha=0.5,
                   zorder=0)
    ax.add_patch(patches.Rectangle((-half, -half), w, w, fill=True, facecolor="#f4f6ef",
                                   edgecolor="#333333", linewidth=1.5, zorder=-1))
    for x, y, _, radius in record.get("pillars", []):
        ax.add_patch(patches.Circle((x, y), radius, facecolor=_PILLAR_COLOR,
                                    edgecolor="#3d2412", linewidth=0.6, zorder=2))
    for x, y, _, yaw, half_length, raised in record.get("logs", []):
        radius = dims.log_radius(bool(raised))
        c, s = np.cos(yaw), np.sin(yaw)
        corner = np.array([x, y]) - half_length * np.array([c, s]) - radius * np.array([-s, c])
        ax.add_patch(patches.Rectangle(
            tuple(corner), 2 * half_length, 2 * radius, angle=float(np.degrees(yaw)),
            facecolor=_RAISED_LOG_COLOR if raised else _LOG_COLOR, edgecolor="#3d2412",
            linewidth=0.6, hatch="//" if raised else None, zorder=2))
    radius = float(trajectory.goal_radius)
    for g, (position, color) in enumerate(zip(trajectory.goal_positions,
                                              trajectory.goal_colors)):
        rgb = tuple(float(c) for c in color)
        ax.add_patch(patches.Circle(tuple(position[:2]), radius, facecolor=rgb + (goal_alpha,),
                                    edgecolor=tuple(0.7 * c for c in rgb), linewidth=2.0,
                                    zorder=1))
        if label_goals:
            ax.text(position[0], position[1], str(g), ha="center", va="center", fontsize=8,
                    color="#222222", alpha=0.7, zorder=1.5)
    margin = 0.5
    ax.set_xlim(-half - margin, half + margin)
    ax.set_ylim(-half - margin, half + margin)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _path_segments(xy: np.ndarray) -> np.ndarray:
    return np.stack([xy[:-1], xy[1:]], axis=1)


def draw_paths(ax, trajectory, players: Sequence[int] | None = None, color_by: str = "time",
               linewidth: float = 1.6) -> None:
    """Every player's path, its goal entries and its wrong goals on `ax`."""
    from matplotlib import colors as mcolors
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    if color_by not in ("time", "goal"):
        raise ValueError(f"color_by={color_by!r} must be 'time' or 'goal'")
    players = range(trajectory.num_players) if players is None else players
    positions = np.asarray(trajectory.positions)
    handles = []
    for p in players:
        xy = positions[:, p, :2]
        visible = np.asarray(trajectory.visible[:, p], dtype=bool)
        base = np.array(mcolors.to_rgba(PLAYER_COLORS[p % len(PLAYER_COLORS)]))
        n = len(xy) - 1
        if n >= 1:
            segments = _path_segments(xy)
            if color_by == "time":
                rgba = np.tile(base, (n, 1))
                rgba[:, 3] = np.linspace(0.12, 1.0, n)
            else:
                last = np.asarray(trajectory.last_goal[1:, p])
                palette = np.vstack([np.asarray(trajectory.goal_colors, dtype=float),
                                     [[0.55, 0.55, 0.55]]])
                rgba = np.ones((n, 4))
                rgba[:, :3] = palette[np.where(last >= 0, last, len(palette) - 1)]
            rgba[~visible[1:], 3] *= 0.3  # dropped out: faint
            if color_by == "goal":  # a rim in the player's colour tells the players apart
                rim = np.tile(base, (n, 1))
                rim[:, 3] = 0.5
                ax.add_collection(LineCollection(segments, colors=rim,
                                                 linewidths=linewidth + 2.2, zorder=2.9,
                                                 capstyle="round"))
            ax.add_collection(LineCollection(segments, colors=rgba, linewidths=linewidth,
                                             zorder=3, capstyle="round"))
        ax.plot(*xy[0], marker="o", markersize=7, markerfacecolor="white",
                markeredgecolor=base, markeredgewidth=2, zorder=5)
        ax.plot(*xy[-1], marker="s", markersize=6, color=base, zorder=5)
        name = PLAYER_NAMES[p] if p < len(PLAYER_NAMES) else f"player {p}"
        handles.append(Line2D([], [], color=base, linewidth=2,
                              label=f"{name} ({trajectory.scores[-1, p]:+g})"))
        for event in goal_events(trajectory, p):
            x, y = event.position[:2]
            if event.kind == "wrong":
                ax.plot(x, y, marker="X", markersize=11, color="black",
                        markeredgecolor="white", markeredgewidth=0.8, zorder=7)
            else:
                color = tuple(float(c) for c in trajectory.goal_colors[event.goal])
                ax.plot(x, y, marker="o", markersize=5, markerfacecolor=color,
                        markeredgecolor=base, markeredgewidth=1.0, zorder=6)
    handles.append(Line2D([], [], linestyle="none", marker="o", markerfacecolor="white",
                          markeredgecolor="black", label="start"))
    handles.append(Line2D([], [], linestyle="none", marker="o", markerfacecolor="#999999",
                          markeredgecolor="black", markersize=5, label="goal entry"))
    handles.append(Line2D([], [], linestyle="none", marker="X", color="black",
                          markersize=9, label="wrong goal"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
              frameon=False)


def _load(source):
    from goalcycle_suite.recording import Trajectory, read_trajectory
    if isinstance(source, Trajectory):
        return source
    return read_trajectory(source)


def plot_trajectory(source, out_png=None, *, players: Sequence[int] | None = None,
                    color_by: str = "time", title: str | None = None, ax=None,
                    dpi: int = 120, steps: slice | None = None):
    """Plots a recorded episode (a `Trajectory` or an MCAP path).

    out_png: where to write the PNG (its folder is created); None returns the Figure.
    players: which players to draw (default all); color_by: "time" or "goal".
    ax: draw into these matplotlib Axes instead of a new figure (then nothing is saved).
    Returns out_png, or the Figure / Axes when nothing is saved.
    """
    if ax is None:
        # A bare Figure renders with Agg whatever pyplot's backend is (no window opens).
        from matplotlib.figure import Figure
        figure = Figure(figsize=(7.2, 5.6), dpi=dpi)
        axes = figure.add_subplot(1, 1, 1)
    else:
        figure, axes = None, ax
    trajectory = _load(source)
    draw_world(axes, trajectory)
    draw_paths(axes, trajectory, players, color_by)
    if title is None:
        order = "-".join(str(g) for g in trajectory.orders[0])
        title = (f"{os.path.basename(trajectory.path)}: {len(trajectory.goal_positions)} goals, "
                 f"{trajectory.crossings} crossings, order {order}, "
                 f"{trajectory.num_steps} steps")
    axes.set_title(title, fontsize=9)
    if figure is None:
        return axes
    figure.tight_layout()
    if out_png is None:
        return figure
    out_png = os.fspath(out_png)
    directory = os.path.dirname(out_png)
    if directory:
        os.makedirs(directory, exist_ok=True)
    figure.savefig(out_png, dpi=dpi)
    return out_png


def main(argv=None) -> int:
    """python -m goalcycle_suite.viewing.plots RECORDING.mcap OUT.png [--color-by goal]"""
    import argparse
    parser = argparse.ArgumentParser(description="Plot a recorded episode's trajectories")
    parser.add_argument("recording")
    parser.add_argument("out")
    parser.add_argument("--color-by", choices=["time", "goal"], default="time")
    args = parser.parse_args(argv)
    print(plot_trajectory(args.recording, args.out, color_by=args.color_by))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
