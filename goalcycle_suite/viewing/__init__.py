"""Viewing GoalCycle3D episodes: MP4 videos, trajectory plots and human play.

- `record_video(env, path, policy)`, `replay_video(recording, path)`,
  `render_video(env_or_recording, path)`: MP4s from MuJoCo's offscreen renderer
  (`goalcycle_suite.viewing.video`).
- `plot_trajectory(recording, out_png)`: the paper's trajectory plots
  (`goalcycle_suite.viewing.plots`).
- `python -m goalcycle_suite.viewing.play`: a person plays from the keyboard and is
  recorded to MCAP (`goalcycle_suite.viewing.play`).

Submodules import their optional dependencies (imageio, matplotlib, glfw) lazily.
"""

from goalcycle_suite.viewing.video import (
    FrameRenderer, VideoWriter, read_video, record_video, render_video, replay_video)

__all__ = ["FrameRenderer", "VideoWriter", "read_video", "record_video", "render_video",
           "replay_video", "plot_trajectory", "goal_events"]


def __getattr__(name):
    if name in ("plot_trajectory", "goal_events"):
        from goalcycle_suite.viewing import plots
        return getattr(plots, name)
    raise AttributeError(name)
