"""One participant's trial: its environment, its recording and its per-step state.

`TrialWorld` is synchronous and knows nothing of the web: the server builds it in a
worker thread, then calls `step(keys)` at the control rate from its event loop. A
trial's world is a `goalcycle_suite.world.WorldSpec` (`trial_spec`), built by
`goalcycle_suite.world.build_env` as the desktop window builds its own (with the agent
co-player loaded lazily through `module:function`), keys become actions through
`goalcycle_suite.first_person.keys_to_action` (the desktop window's keys), and the
episode is recorded by the suite's `RecordingEnvironment`, so a browser trial's MCAP is
like any other recording. Nothing here imports the viewer (`viewing/`).
"""

from __future__ import annotations

import json
import math
import os
from typing import Iterable, Mapping

import numpy as np
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.json_format import MessageToDict

from goalcycle_suite import dimensions as dims
from goalcycle_suite.avatar import COPLAYER_RGBA, FOCAL_RGBA
from goalcycle_suite.recording import RecordingEnvironment
from goalcycle_suite.recording.scene import world_update
from goalcycle_suite.first_person import KEYMAP, eye_camera, focal_pitch, keys_to_action
from goalcycle_suite.study.studyfile import Trial
from goalcycle_suite.world import WorldSpec, build_env

# The keys a page may report as held: those of the desktop window (first_person.KEYMAP),
# less Escape (a participant does not quit a trial).
KEY_NAMES = tuple(sorted({k for plus, minus in KEYMAP.values() for k in plus + minus}))
FLUSH_EVERY = 30  # steps per MCAP chunk: a crash or a dropped connection loses < 1 s


def _rounded(value, digits: int = 4):
    """A JSON-ready copy with floats rounded (the world is sent to the page once)."""
    if isinstance(value, float):
        return round(value, digits)
    if isinstance(value, dict):
        return {k: _rounded(v, digits) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v, digits) for v in value]
    return value


def world_description(layout) -> dict:
    """The static world exactly as a recording's /world topic holds it (a
    foxglove.SceneUpdate: terrain, barrier, pillars, logs, goals), as JSON."""
    update = SceneUpdate()
    update.ParseFromString(world_update(layout))
    return _rounded(MessageToDict(update))


def trial_spec(trial: Trial, seed: int | None) -> WorldSpec:
    """The world of a trial (`seed`: the task world's, `Trial.world_seed`; None for a
    probe): its task or probe, length, dropout and co-player, an agent's factory
    (`trial.agent`, module:function) and checkpoint, a replay's recording."""
    agent = trial.coplayer == "agent"
    return WorldSpec(task=trial.task, probe=trial.probe, seed=seed,
                     episode_length=trial.length, coplayer=trial.coplayer,
                     dropout=trial.dropout, recording=trial.recording,
                     agent=trial.agent if agent else None,
                     agent_path=trial.checkpoint if agent else None)


class TrialWorld:
    """A trial's world, stepped by the server, recorded to `path` (source "human").

    metadata: str -> str pairs for the recording (participant id, study and trial names).
    """

    def __init__(self, trial: Trial, path: str, metadata: Mapping[str, str],
                 seed: int | None = None, flush_every: int = FLUSH_EVERY):
        self.trial = trial
        self.path = os.fspath(path)
        self.steps = 0
        self.closed = False
        self._done = False
        env = build_env(trial_spec(trial, seed))  # not reset: a probe's world is its first episode
        self._base = env
        folder = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(folder, exist_ok=True)
        # The recorder names files by episode; there is one episode, renamed on close.
        stem = os.path.basename(self.path)
        self._template = os.path.join(folder, f".{stem}.{{episode}}.part")
        meta = {"input": "keyboard (browser)", "actions": "discretised {-1,0,+1}",
                "task": trial.world, **{str(k): str(v) for k, v in metadata.items()}}
        if trial.probe is not None:
            meta["probe"] = trial.probe
        self.env = RecordingEnvironment(env, self._template, source="human", metadata=meta,
                                        flush_every=flush_every)
        try:
            self.timestep = self.env.reset()
            self._partial = self.env.path
            snapshot = env.task.snapshot(env.physics)
            layout = snapshot.layout if snapshot.layout is not None else env.task.layout
            self.world = world_description(layout)
            self.goal_colors = np.asarray(snapshot.goal_colors).tolist()
            self.num_players = len(snapshot.players)
            self.final_scores = [float(p.score) for p in snapshot.players]
        except BaseException:
            self.env.close()
            raise

    @property
    def length(self) -> int:
        return int(self._base.task.params.episode_length)

    @property
    def done(self) -> bool:
        return self._done

    def trial_message(self) -> dict:
        """What the page needs to draw the trial: the /world description, the players'
        look and the first-person camera."""
        return {"world": self.world, "num_players": self.num_players,
                "length": self.length, "control_timestep": dims.CONTROL_TIMESTEP,
                "avatar": {"radius": dims.AVATAR_RADIUS, "crouch_radius": dims.CROUCH_RADIUS,
                           "colors": [list(FOCAL_RGBA)] + [list(COPLAYER_RGBA)]
                           * (self.num_players - 1)},
                "camera": {"fovy": 75.0, "near": 0.05, "far": 200.0},
                "state": self.state()}

    def _eye(self) -> tuple[list[float], float, float]:
        """The desktop window's first-person camera (first_person.eye_camera): position,
        yaw and pitch."""
        physics = self._base.physics
        model, data = physics.model.ptr, physics.data.ptr
        pitch = focal_pitch(self._base)
        camera = eye_camera(model, data, "focal/first_person", pitch)
        yaw, elevation = math.radians(camera.azimuth), math.radians(camera.elevation)
        direction = np.array([math.cos(elevation) * math.cos(yaw),
                              math.cos(elevation) * math.sin(yaw), math.sin(elevation)])
        eye = np.asarray(camera.lookat) - camera.distance * direction
        return [round(float(v), 4) for v in eye], yaw, elevation

    def state(self) -> dict:
        """The players' poses, scores and visibility, the eye and the time left."""
        env = self._base
        snapshot = env.task.snapshot(env.physics)
        eye, yaw, pitch = self._eye()
        # A dropped-out co-player's pose is not sent: the page could not show it, and a
        # participant reading the page's messages should not learn it either.
        players = [{"p": [round(float(v), 4) for v in p.position], "yaw": round(float(p.yaw), 4),
                    "score": float(p.score), "visible": bool(p.visible),
                    "crouched": bool(p.crouched)}
                   if p.visible or i == 0 else
                   {"score": float(p.score), "visible": False, "crouched": False}
                   for i, p in enumerate(snapshot.players)]
        left = max(self.length - self.steps, 0)
        return {"type": "state", "step": self.steps, "steps_left": left,
                "time_left": round(left * dims.CONTROL_TIMESTEP, 2),
                "eye": eye, "yaw": round(yaw, 4), "pitch": round(pitch, 4),
                "players": players}

    def step(self, keys: Iterable[str]) -> dict:
        """One control step with the keys held now; returns the state message."""
        if self._done:
            raise RuntimeError("the trial is over")
        action = keys_to_action(keys)
        self.timestep = self.env.step(action)
        self.steps += 1
        state = self.state()
        self.final_scores = [p["score"] for p in state["players"]]
        if self.timestep.last():
            self._done = True
            self.close()
        return state

    def close(self) -> str | None:
        """Finishes the recording (also mid-trial) and gives it its name; returns the
        path, or None when no step was played (the file is removed)."""
        if self.closed:
            return self.path if self.steps else None
        self.closed = True
        self.env.close()  # the recorder finishes the file, then closes the environment
        partial = self._partial
        if partial is None or not os.path.exists(partial):
            return None
        if self.steps == 0:
            os.remove(partial)
            return None
        os.replace(partial, self.path)
        return self.path

def trial_summary(path: str) -> dict:
    """Score and goals entered of a recorded trial, read back with `read_trajectory`
    (which checks the file)."""
    from goalcycle_suite.recording import read_trajectory
    trajectory = read_trajectory(path, allow_truncated=True)
    entered = np.asarray(trajectory.goal_entered)[:, 0]
    return {"steps": int(trajectory.num_steps),
            "score": float(trajectory.scores[-1, 0]),
            "goals_entered": int(np.count_nonzero(entered >= 0)),
            "complete": bool(trajectory.complete),
            "end_reason": trajectory.end_reason}


def dumps(message: dict) -> str:
    return json.dumps(message, separators=(",", ":"), allow_nan=False)
