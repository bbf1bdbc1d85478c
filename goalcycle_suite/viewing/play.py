"""Human play: a person drives the focal avatar from the keyboard, recorded to MCAP.

    python -m goalcycle_suite.viewing.play --task four_goals --record runs/me.mcap
    python -m goalcycle_suite.viewing.play --probe empty_4goal_c0_a \\
        --record data/probes/empty_4goal_c0_a.mcap          # replace a synthetic demo
    python -m goalcycle_suite.viewing.play --task five_goals --coplayer bot
    python -m goalcycle_suite.viewing.play --task five_goals \\
        --agent agent_mpo:load_actor --agent-path runs/medal_cpu_four_goals

Keys (the paper's discretised actions, -1, 0 or +1 per dimension; both keys of a pair
cancel): W / S forward / back, A / D strafe left / right, Left / Right arrows turn,
Up / Down arrows look up / down, Space jump, C or Ctrl crouch (held), Escape quits.

The window (GLFW, drawn by MuJoCo) shows the first-person view beside the third-person
follow view, with the step, the time left and every player's score. The game runs at
its real rate (30 steps per second). The episode is recorded with `source="human"`;
`--record PATH` writes exactly PATH (a path with an `{episode}` field records every
episode to its own file).

The loop is built around an injectable `KeySource` (`GlfwKeys` for the window,
`ScriptedKeys` for tests and scripted sessions) and an optional display, so it runs
headless: `PlaySession(env, ScriptedKeys([...]), display=None, realtime=False)`.
The command line's world is a `goalcycle_suite.world.WorldSpec` (`world_spec(args)`),
built by `goalcycle_suite.world.build_env`, as the browser study builds its trials'.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from typing import Protocol, Sequence

import numpy as np

from goalcycle_suite import dimensions as dims
from goalcycle_suite.wrappers import EnvironmentWrapper

# The keys and the first-person eye are the suite's (goalcycle_suite.first_person, shared
# with the browser study), re-exported here: play.KEYMAP, play.keys_to_action.
from goalcycle_suite.first_person import HELP, KEYMAP, QUIT_KEYS, keys_to_action  # noqa: F401
# The world is described by goalcycle_suite.world (a WorldSpec, built by build_env);
# AgentCoPlayer is re-exported here (play.AgentCoPlayer).
from goalcycle_suite.world import AgentCoPlayer, WorldSpec, WorldSpecError, build_env  # noqa: F401


class KeySource(Protocol):
    """Where key presses come from: `poll()` is called once per control step."""

    def poll(self) -> set[str]:
        """The key names held down now."""

    @property
    def closed(self) -> bool:
        """True once the player asked to stop (window closed, Escape)."""


class ScriptedKeys:
    """Keys from a script: a sequence of per-step key sets, or (steps, keys) segments.

        ScriptedKeys([(30, {"w"}), (10, {"w", "left"}), (5, {"space"})])
    Once the script is spent it reports `closed`.
    """

    def __init__(self, script: Sequence):
        steps: list[set[str]] = []
        for item in script:
            if isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], int):
                steps.extend({k.lower() for k in item[1]} for _ in range(item[0]))
            else:
                steps.append({k.lower() for k in item})
        self._steps = steps
        self._next = 0
        self._spent = False

    def poll(self) -> set[str]:
        if self._next >= len(self._steps):
            self._spent = True
            return set(QUIT_KEYS)
        keys = self._steps[self._next]
        self._next += 1
        return keys

    @property
    def closed(self) -> bool:
        """True once a poll found the script spent."""
        return self._spent


class GlfwWindow:
    """A GLFW window in which MuJoCo draws the views; also the keyboard (`KeySource`)."""

    _KEYS = None

    def __init__(self, env, size=(480, 1280), title="GoalCycle3D"):
        import glfw
        import mujoco
        self._glfw, self._mujoco = glfw, mujoco
        if not glfw.init():
            raise RuntimeError("GLFW could not start: is there a display (DISPLAY/WAYLAND)?")
        height, width = size
        self._window = glfw.create_window(width, height, title, None, None)
        if not self._window:
            glfw.terminate()
            raise RuntimeError("GLFW could not open a window")
        glfw.make_context_current(self._window)
        glfw.swap_interval(0)
        self._env = env
        model = env.physics.model.ptr
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._option = mujoco.MjvOption()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        self._follow = mujoco.MjvCamera()
        self._follow.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._follow.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA,
                                                    "focal/third_person")
        self._eye = mujoco.MjvCamera()
        self._pressed: set[str] = set()
        self._codes = {name: getattr(glfw, "KEY_" + name.upper()) for name in
                       ("w", "a", "s", "d", "left", "right", "up", "down", "space", "c",
                        "left_control", "right_control", "escape")}

    # KeySource
    def poll(self) -> set[str]:
        glfw = self._glfw
        glfw.poll_events()
        return {name for name, code in self._codes.items()
                if glfw.get_key(self._window, code) == glfw.PRESS}

    @property
    def closed(self) -> bool:
        return bool(self._glfw.window_should_close(self._window))

    def show(self, env, lines: Sequence[str]) -> None:
        from goalcycle_suite.first_person import eye_camera, focal_pitch
        mujoco, glfw = self._mujoco, self._glfw
        model, data = env.physics.model.ptr, env.physics.data.ptr
        width, height = glfw.get_framebuffer_size(self._window)
        half = width // 2
        cameras = [eye_camera(model, data, "focal/first_person", focal_pitch(env), self._eye),
                   self._follow]
        for k, camera in enumerate(cameras):
            viewport = mujoco.MjrRect(k * half, 0, half, height)
            mujoco.mjv_updateScene(model, data, self._option, None, camera,
                                   mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            mujoco.mjr_render(viewport, self._scene, self._context)
        rect = mujoco.MjrRect(0, 0, width, height)
        status, help_text = [l for l in lines if l != HELP], [l for l in lines if l == HELP]
        mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT,
                           rect, "\n".join(status), "", self._context)
        if help_text:
            mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL,
                               mujoco.mjtGridPos.mjGRID_BOTTOMLEFT, rect, help_text[0], "",
                               self._context)
        glfw.swap_buffers(self._window)

    def close(self) -> None:
        if self._window is not None:
            self._context.free()
            self._glfw.destroy_window(self._window)
            self._glfw.terminate()
            self._window = None


class FrameDisplay:
    """A headless display: renders every `every`-th step offscreen and keeps the frames."""

    def __init__(self, env, size=(96, 128), cameras="first_person+follow", every: int = 1):
        from goalcycle_suite.viewing.video import FrameRenderer
        self._renderer = FrameRenderer(env.physics, cameras, size)
        self.frames: list[np.ndarray] = []
        self.lines: list[Sequence[str]] = []
        self._every = int(every)

    def show(self, env, lines: Sequence[str]) -> None:
        from goalcycle_suite.first_person import focal_pitch
        if len(self.lines) % self._every == 0:
            self.frames.append(self._renderer.render(focal_pitch(env)))
        self.lines.append(list(lines))

    def close(self) -> None:
        self._renderer.close()


def status_lines(env, steps_left: int | None = None) -> list[str]:
    snapshot = env.task.snapshot(env.physics)
    names = ["you"] + ["co-player" if len(snapshot.players) == 2 else f"co-player {i}"
                       for i in range(1, len(snapshot.players))]
    scores = "   ".join(f"{n}: {p.score:+g}" + ("" if p.visible or i == 0 else " (hidden)")
                        for i, (n, p) in enumerate(zip(names, snapshot.players)))
    left = "" if steps_left is None else f"   {steps_left * dims.CONTROL_TIMESTEP:4.1f} s left"
    return [f"step {snapshot.step}{left}", scores, HELP]


class _Borrowed(EnvironmentWrapper):
    """The caller's environment, lent to a recorder: closing the recorder leaves it open."""

    def close(self):
        pass


class PlaySession:
    """One episode of human play: keys -> discretised actions -> env (-> MCAP).

    env: a suite environment (focal player 0 is the person). keys: a `KeySource`.
    display: an object with show(env, lines) (`GlfwWindow`, `FrameDisplay`) or None.
    record: an MCAP path (exact, or a template with `{episode}`) or None.
    realtime: pace the loop at the control rate (30 steps per second).
    """

    def __init__(self, env, keys: KeySource, display=None, record: str | None = None,
                 source: str = "human", metadata: dict | None = None, realtime: bool = True):
        self._base_env = env
        self.keys = keys
        self.display = display
        self.realtime = realtime
        self.actions: list[np.ndarray] = []
        self.path: str | None = None
        self._record = None if record is None else os.fspath(record)
        self._source = source
        self._metadata = {"input": "keyboard", "actions": "discretised {-1,0,+1}",
                          **(metadata or {})}

    def run(self, max_steps: int | None = None) -> dict:
        from goalcycle_suite.recording import RecordingEnvironment
        env, tmpdir, template = self._base_env, None, None
        if self._record is not None:
            if "{episode" in self._record:
                template = self._record
            else:
                folder = os.path.dirname(os.path.abspath(self._record))
                os.makedirs(folder, exist_ok=True)
                tmpdir = tempfile.mkdtemp(prefix=".play_", dir=folder)
                template = os.path.join(tmpdir, "episode_{episode}.mcap")
            env = RecordingEnvironment(_Borrowed(self._base_env), template, source=self._source,
                                       metadata=self._metadata)
        steps, quit_early = 0, False
        try:
            timestep = env.reset()
            length = self._base_env.task.params.episode_length
            tick = time.perf_counter()
            while not timestep.last() and (max_steps is None or steps < max_steps):
                if self.display is not None:
                    self.display.show(self._base_env, status_lines(self._base_env,
                                                                   length - steps))
                pressed = self.keys.poll()
                if self.keys.closed or any(k in pressed for k in QUIT_KEYS):
                    quit_early = True
                    break
                action = keys_to_action(pressed)
                self.actions.append(action)
                timestep = env.step(action)
                steps += 1
                if self.realtime:
                    tick += dims.CONTROL_TIMESTEP
                    delay = tick - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    else:
                        tick = time.perf_counter()
            if self.display is not None and not quit_early:  # the last state
                self.display.show(self._base_env, status_lines(self._base_env, length - steps))
        finally:
            if isinstance(env, RecordingEnvironment):
                env.close()
                recorded = env.paths[-1] if env.paths else None
                if tmpdir is not None:
                    if recorded is not None:
                        shutil.move(recorded, self._record)
                        recorded = self._record
                    shutil.rmtree(tmpdir, ignore_errors=True)
                self.path = recorded
        snapshot = self._base_env.task.snapshot(self._base_env.physics)
        return {"steps": steps, "quit": quit_early, "path": self.path,
                "scores": [p.score for p in snapshot.players]}


# ---- command line ---------------------------------------------------------------------


def world_spec(args) -> WorldSpec:
    """The world the command line describes (`--task`/`--probe`, `--seed`,
    `--episode-length`, `--coplayer`, `--agent`/`--agent-path`, `--dropout`): `--agent`
    makes the co-player the agent (whatever `--coplayer` says); alone by default."""
    if args.agent:
        coplayer = "agent"
    else:
        coplayer = args.coplayer or "none"
    return WorldSpec(task=None if args.probe else args.task, probe=args.probe or None,
                     seed=args.seed, episode_length=args.episode_length, coplayer=coplayer,
                     dropout=args.dropout or None, agent=args.agent or None,
                     agent_path=(args.agent_path or None) if args.agent else None)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Play GoalCycle3D from the keyboard. " + HELP)
    parser.add_argument("--task", default="four_goals", help="a suite task (suite.ALL_TASKS)")
    parser.add_argument("--probe", default=None, help="play a probe world (goalcycle_suite.probes)")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--episode-length", type=int, default=None)
    parser.add_argument("--coplayer", choices=["none", "bot", "replay"], default=None,
                        help="alone (default), beside the expert bot, or (probes) its demo")
    parser.add_argument("--agent", default=None,
                        help="a trained agent as co-player: module:function returning an "
                             "actor, e.g. agent_mpo:load_actor")
    parser.add_argument("--agent-path", default=None, help="argument of --agent's function")
    parser.add_argument("--dropout", choices=["no", "full", "half", "probabilistic"])
    parser.add_argument("--record", default=None, help="MCAP path to record to")
    parser.add_argument("--name", default="", help="player label stored in the metadata")
    parser.add_argument("--size", type=int, nargs=2, default=(480, 1280), metavar=("H", "W"))
    args = parser.parse_args(argv)
    if args.probe and args.seed is not None:
        parser.error("--seed would change a probe's world; a probe has its own seed")
    try:
        spec = world_spec(args)
    except WorldSpecError as error:
        parser.error(str(error))
    env = build_env(spec)  # not reset here: a probe's world is its first episode
    task_name = spec.name
    window = GlfwWindow(env, size=tuple(args.size), title=f"GoalCycle3D: {task_name}")
    metadata = {"task": task_name, "player_name": args.name}
    if args.probe:
        metadata["probe"] = args.probe
    session = PlaySession(env, window, display=window, record=args.record, metadata=metadata)
    try:
        result = session.run()
    finally:
        window.close()
    print(f"{result['steps']} steps, scores {result['scores']}"
          + (f", recorded to {result['path']}" if result["path"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
