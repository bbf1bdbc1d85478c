"""Episode videos: MuJoCo's offscreen renderer to MP4 (imageio + imageio-ffmpeg).

    from goalcycle_suite import suite
    from goalcycle_suite.viewing import record_video, replay_video

    env = suite.load("goalcycle", "five_goals", task_kwargs={"random": 0})
    record_video(env, "runs/play.mp4", policy=actor, camera="top_down+follow")
    replay_video("runs/ep_0000.mcap", "runs/replay.mp4", camera="follow")

Cameras (`camera=`): "top_down" (the world from above), "follow" (the focal player's
third-person camera, "focal/third_person"), "first_person" (the focal player's eyes,
tilted by its look actions when the task exposes them), "overview", any camera name of
the model, or several joined by "+" (or given as a tuple), which are rendered side by
side, each at `size` = (height, width). `overlay=True` writes the step and the scores
into the top-left corner (needs Pillow, which matplotlib installs).

A replay (`replay_video`) does not simulate: it rebuilds the recorded world
(`Trajectory.world_layout()`), then for every recorded step writes each player's
position, yaw, crouch and visibility into the model and renders. Rendering dominates
the cost: about 10-20 ms per 128x128 frame and 70-90 ms per 320x240 frame with OSMesa
on one CPU core (`MUJOCO_GL=osmesa`); EGL on a GPU is far faster.
"""

from __future__ import annotations

import os
from typing import Callable, Iterable, Sequence

import mujoco
import numpy as np

from goalcycle_suite import dimensions as dims
from goalcycle_suite.coplayers import CoPlayer
# The first-person eye is the suite's (shared with the browser study); re-exported here.
from goalcycle_suite.first_person import eye_camera, focal_pitch  # noqa: F401

CAMERA_ALIASES = {
    "top_down": "top_down",
    "overview": "overview",
    "follow": "focal/third_person",
    "third_person": "focal/third_person",
    "first_person": "focal/first_person",
}
DEFAULT_SIZE = (480, 640)


def camera_names(camera) -> tuple[str, ...]:
    """The model camera names for `camera` (an alias, a name, "a+b" or a sequence)."""
    if isinstance(camera, str):
        parts = [c.strip() for c in camera.split("+")]
    else:
        parts = [str(c) for c in camera]
    if not parts or any(not p for p in parts):
        raise ValueError(f"camera={camera!r} names no camera")
    return tuple(CAMERA_ALIASES.get(p, p) for p in parts)


def _check_size(size) -> tuple[int, int]:
    height, width = (int(s) for s in size)
    if height < 16 or width < 16 or height % 2 or width % 2:
        raise ValueError(f"size={tuple(size)!r} must be (height, width), both even and >= 16 "
                         "(H.264 needs even sizes)")
    return height, width


class FrameRenderer:
    """Renders RGB frames of a model from one or more cameras, side by side.

    `physics` is a dm_control Physics (or anything with `.model.ptr` / `.data.ptr`) or
    a pair (MjModel, MjData). First-person cameras are rendered as free cameras at the
    eye, tilted by `pitch` (radians, up positive) when given.
    """

    def __init__(self, physics, camera="top_down", size=DEFAULT_SIZE):
        self._model, self._data = _model_data(physics)
        self.size = _check_size(size)
        self.cameras = camera_names(camera)
        height, width = self.size
        for name in self.cameras:
            if mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_CAMERA, name) < 0:
                known = [mujoco.mj_id2name(self._model, mujoco.mjtObj.mjOBJ_CAMERA, i)
                         for i in range(self._model.ncam)]
                raise ValueError(f"unknown camera {name!r}; the model has {known} and the "
                                 f"aliases {sorted(CAMERA_ALIASES)}")
        vis = self._model.vis.global_
        vis.offwidth, vis.offheight = max(vis.offwidth, width), max(vis.offheight, height)
        self._renderer = mujoco.Renderer(self._model, height, width)
        self._free = mujoco.MjvCamera()
        self._free.type = mujoco.mjtCamera.mjCAMERA_FREE

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return self.size[0], self.size[1] * len(self.cameras), 3

    def render(self, pitch: float = 0.0) -> np.ndarray:
        """One (height, width * cameras, 3) uint8 frame of the current state."""
        panels = []
        for name in self.cameras:
            if name.endswith("/first_person"):
                self._renderer.update_scene(self._data, camera=self._eye_camera(name, pitch))
            else:
                self._renderer.update_scene(self._data, camera=name)
            panels.append(self._renderer.render())
        return panels[0] if len(panels) == 1 else np.concatenate(panels, axis=1)

    def _eye_camera(self, name: str, pitch: float) -> mujoco.MjvCamera:
        return eye_camera(self._model, self._data, name, pitch, self._free)

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _model_data(physics):
    if isinstance(physics, tuple):
        return physics
    return physics.model.ptr, physics.data.ptr


def draw_text(frame: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    """`frame` with `lines` written in its top-left corner (unchanged without Pillow)."""
    try:
        from PIL import Image, ImageDraw
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return frame
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    text = "\n".join(lines)
    box = draw.multiline_textbbox((6, 4), text)
    draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(0, 0, 0))
    draw.multiline_text((6, 4), text, fill=(255, 255, 255))
    return np.asarray(image)


def score_lines(step: int, scores: Sequence[float], visible: Sequence[bool] | None = None) -> list[str]:
    names = ["agent"] + [f"co-player {i}" if len(scores) > 2 else "co-player"
                         for i in range(1, len(scores))]
    parts = []
    for i, (name, score) in enumerate(zip(names, scores)):
        hidden = visible is not None and i > 0 and not visible[i]
        parts.append(f"{name} {score:+g}" + (" (hidden)" if hidden else ""))
    return [f"t {step * dims.CONTROL_TIMESTEP:5.1f} s  step {step}", "  ".join(parts)]


class VideoWriter:
    """Writes uint8 RGB frames to an MP4 (H.264, yuv420p) with imageio-ffmpeg."""

    def __init__(self, path, fps: float = 30.0, quality: float | None = 7.0):
        import imageio.v2 as imageio
        path = os.fspath(path)
        directory = os.path.dirname(path)
        if directory:
            os.makedirs(directory, exist_ok=True)
        self.path = path
        self.frames = 0
        self._writer = imageio.get_writer(path, fps=fps, codec="libx264", quality=quality,
                                          macro_block_size=2, pixelformat="yuv420p",
                                          ffmpeg_log_level="error")

    def append(self, frame: np.ndarray) -> None:
        self._writer.append_data(np.ascontiguousarray(frame, dtype=np.uint8))
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _as_policy(policy, env) -> tuple[Callable, Callable, Callable]:
    """(observe_first, select_action, observe) for an actor, a callable or None (zeros)."""
    if policy is None:
        zeros = np.zeros(5)
        return (lambda ts: None), (lambda obs: zeros), (lambda a, ts: None)
    if hasattr(policy, "select_action"):
        observe_first = getattr(policy, "observe_first", lambda ts: None)
        observe = getattr(policy, "observe", lambda a, ts: None)
        return observe_first, policy.select_action, observe
    if callable(policy):
        return (lambda ts: None), policy, (lambda a, ts: None)
    raise TypeError(f"policy must be an actor (select_action), a callable(observation) -> "
                    f"action or None, not {type(policy).__name__}")


def record_video(env, path, policy=None, *, camera="top_down", fps: float = 30.0,
                 size=DEFAULT_SIZE, max_steps: int | None = None, every: int = 1,
                 overlay: bool = True) -> dict:
    """Plays one episode of `env` with `policy` and writes it to the MP4 `path`.

    policy: an Acme-style actor (`observe_first`, `select_action`, `observe`), a
      callable(observation) -> action, or None (zero actions).
    every: render every `every`-th state (the reset included), with fps unchanged.
    Returns {"path", "frames", "steps", "scores"} (scores: every player's at the end).
    `env` may be a `RecordingEnvironment`, which then also writes the episode's MCAP.
    """
    observe_first, select_action, observe = _as_policy(policy, env)
    timestep = env.reset()
    observe_first(timestep)
    steps = 0
    with FrameRenderer(env.physics, camera, size) as renderer, VideoWriter(path, fps) as video:
        def frame():
            snapshot = env.task.snapshot(env.physics)
            image = renderer.render(focal_pitch(env))
            if overlay:
                image = draw_text(image, score_lines(snapshot.step,
                                                     [p.score for p in snapshot.players],
                                                     [p.visible for p in snapshot.players]))
            video.append(image)
        frame()
        while not timestep.last() and (max_steps is None or steps < max_steps):
            action = select_action(timestep.observation)
            timestep = env.step(action)
            observe(action, timestep)
            steps += 1
            if steps % every == 0:
                frame()
        frames = video.frames
    scores = [p.score for p in env.task.snapshot(env.physics).players]
    return {"path": os.fspath(path), "frames": frames, "steps": steps, "scores": scores}


# ---- replays ----------------------------------------------------------------------------


class _Still(CoPlayer):
    """A placeholder co-player for a replay scene: it is never simulated."""

    def act(self, snapshot, player):
        return np.zeros(5)


def scene_for(trajectory):
    """An environment holding the recorded world and one avatar per recorded player.

    Nothing is simulated in it by `replay_video`; it only lends its model to the renderer.
    """
    from goalcycle_suite import suite
    players = int(trajectory.num_players)
    params = trajectory.params.replace(
        coplayer="none" if players == 1 else "bot", num_coplayers=max(1, min(players - 1, 4)),
        replay_path=None, dropout="no")
    env = suite.build_environment(params, random_state=0,
                                  coplayer_controllers=[_Still() for _ in range(players - 1)])
    env.task.use_layout(trajectory.world_layout())
    env.reset()
    return env


class TrajectoryScene:
    """Poses a recorded episode's players in its rebuilt world, step by step."""

    def __init__(self, trajectory):
        self.trajectory = trajectory
        self.env = scene_for(trajectory)
        self._avatars = self.env.task.avatars
        self.physics = self.env.physics

    def pose(self, t: int) -> None:
        """Puts every player where the recording has it after `t` steps."""
        tr = self.trajectory
        physics = self.physics
        for p, avatar in enumerate(self._avatars):
            crouched = bool(tr.crouched[t, p])
            avatar.set_radius(physics, dims.CROUCH_RADIUS if crouched else dims.AVATAR_RADIUS)
            if p > 0:
                avatar.set_visible(physics, bool(tr.visible[t, p]), collides=False)
            avatar.place(physics, tr.positions[t, p], tr.yaws[t, p])
        model, data = physics.model.ptr, physics.data.ptr
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)

    def close(self) -> None:
        self.env.close()


def _load(trajectory_or_path):
    from goalcycle_suite.recording import Trajectory, read_trajectory
    if isinstance(trajectory_or_path, Trajectory):
        return trajectory_or_path
    return read_trajectory(trajectory_or_path)


def _replay_pitches(trajectory) -> np.ndarray:
    """The focal look angle at each state, integrated from the recorded look actions."""
    look = np.asarray(trajectory.actions, dtype=float)[:, 3] if len(trajectory.actions) else \
        np.zeros(0)
    pitch = np.zeros(trajectory.num_steps + 1)
    for t, a in enumerate(look):
        pitch[t + 1] = np.clip(pitch[t] + dims.MAX_LOOK_RATE * dims.CONTROL_TIMESTEP * a,
                               -dims.MAX_PITCH, dims.MAX_PITCH)
    return pitch


def replay_video(trajectory_or_path, path, *, camera="top_down", fps: float = 30.0,
                 size=DEFAULT_SIZE, steps: Iterable[int] | None = None, every: int = 1,
                 overlay: bool = True) -> dict:
    """Renders a recorded MCAP episode (a path or a `Trajectory`) to the MP4 `path`.

    steps: the recorded states to render (default: every `every`-th of 0..T).
    Returns {"path", "frames"}.
    """
    trajectory = _load(trajectory_or_path)
    indices = list(range(0, trajectory.num_steps + 1, every)) if steps is None else \
        [int(s) for s in steps]
    pitches = _replay_pitches(trajectory)
    scene = TrajectoryScene(trajectory)
    try:
        with FrameRenderer(scene.physics, camera, size) as renderer, \
                VideoWriter(path, fps) as video:
            for t in indices:
                scene.pose(t)
                image = renderer.render(pitches[t])
                if overlay:
                    image = draw_text(image, score_lines(int(trajectory.steps[t]),
                                                         trajectory.scores[t].tolist(),
                                                         trajectory.visible[t].tolist()))
                video.append(image)
            frames = video.frames
    finally:
        scene.close()
    return {"path": os.fspath(path), "frames": frames}


def render_video(source, path, policy=None, *, camera="top_down", fps: float = 30.0,
                 size=DEFAULT_SIZE, **kwargs) -> dict:
    """An MP4 of an environment's next episode (played by `policy`) or of a recording.

    source: an environment (see `record_video`), a `Trajectory` or an MCAP path (see
    `replay_video`).
    """
    from goalcycle_suite.recording import Trajectory
    if isinstance(source, (str, os.PathLike, Trajectory)):
        if policy is not None:
            raise ValueError("a recording replays what was recorded: it takes no policy")
        return replay_video(source, path, camera=camera, fps=fps, size=size, **kwargs)
    return record_video(source, path, policy, camera=camera, fps=fps, size=size, **kwargs)


def read_video(path) -> np.ndarray:
    """All frames of a video as a (frames, height, width, 3) uint8 array (for checks)."""
    import imageio.v2 as imageio
    reader = imageio.get_reader(os.fspath(path))
    try:
        return np.stack([np.asarray(f) for f in reader])
    finally:
        reader.close()


def main(argv=None) -> int:
    """python -m goalcycle_suite.viewing.video RECORDING.mcap OUT.mp4 [--camera ...]"""
    import argparse
    parser = argparse.ArgumentParser(description="Render a recorded episode to MP4")
    parser.add_argument("recording")
    parser.add_argument("out")
    parser.add_argument("--camera", default="top_down+follow")
    parser.add_argument("--size", type=int, nargs=2, default=DEFAULT_SIZE, metavar=("H", "W"))
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--no-overlay", action="store_true")
    args = parser.parse_args(argv)
    result = replay_video(args.recording, args.out, camera=args.camera, fps=args.fps,
                          size=tuple(args.size), every=args.every, overlay=not args.no_overlay)
    print(f"{result['frames']} frames -> {result['path']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
