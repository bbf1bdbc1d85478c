"""Viewing GoalCycle3D episodes: MP4 videos, trajectory plots and human play.

- `record_video(env, path, policy)`, `replay_video(recording, path)`,
  `render_video(env_or_recording, path)`: MP4s from MuJoCo's offscreen renderer
  (`goalcycle_suite.viewing.video`; `python -m goalcycle_suite.viewing.video`).
- `plot_trajectory(recording, out_png)`, `goal_events(trajectory)`: the paper's
  trajectory plots (`goalcycle_suite.viewing.plots`; `python -m ...viewing.plots`).
- `python -m goalcycle_suite.viewing.play`: a person plays from the keyboard and is
  recorded to MCAP (`goalcycle_suite.viewing.play`).

Names are loaded on first use, so importing the package pulls in neither imageio nor
matplotlib nor GLFW.
"""

_EXPORTS = {
    "FrameRenderer": "video", "VideoWriter": "video", "read_video": "video",
    "record_video": "video", "render_video": "video", "replay_video": "video",
    "plot_trajectory": "plots", "goal_events": "plots", "wrong_goals": "plots",
    "PlaySession": "play", "ScriptedKeys": "play", "keys_to_action": "play",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib
        module = importlib.import_module(f"goalcycle_suite.viewing.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'goalcycle_suite.viewing' has no attribute {name!r}")
