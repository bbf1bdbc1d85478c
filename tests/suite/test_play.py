"""Human play, headless: scripted keys -> discretised actions -> avatar motion -> MCAP."""

from __future__ import annotations

import argparse
import os

import numpy as np
import pytest

from goalcycle_suite import dimensions as dims
from goalcycle_suite import suite
from goalcycle_suite.recording import read_trajectory
from goalcycle_suite.viewing import play
from goalcycle_suite.world import build_env


@pytest.mark.parametrize("keys, expected", [
    (set(), [0, 0, 0, 0, 0]),
    ({"w"}, [1, 0, 0, 0, 0]),
    ({"s"}, [-1, 0, 0, 0, 0]),
    ({"w", "s"}, [0, 0, 0, 0, 0]),  # a pair cancels
    ({"a", "right", "up", "space"}, [0, 1, -1, 1, 1]),
    ({"d", "left", "down", "c"}, [0, -1, 1, -1, -1]),
    ({"left_control"}, [0, 0, 0, 0, -1]),
    ({"W", "Right_Control"}, [1, 0, 0, 0, -1]),
])
def test_keys_to_action(keys, expected):
    action = play.keys_to_action(keys)
    assert action.shape == (5,) and action.tolist() == expected
    assert set(np.unique(action)) <= {-1.0, 0.0, 1.0}


def test_scripted_keys():
    keys = play.ScriptedKeys([(2, {"w"}), {"space"}])
    assert [keys.poll(), keys.poll()] == [{"w"}, {"w"}] and not keys.closed
    assert keys.poll() == {"space"} and not keys.closed
    assert keys.poll() == {"escape"} and keys.closed


SCRIPT = [(30, {"w"}), (20, {"w", "left"}), (3, {"space"}), (25, set()), (10, {"c"}),
          (5, {"d", "up"})]


def test_play_session_drives_the_avatar_and_records(tmp_path):
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 3, "episode_length": 400, "coplayer": "none"})
    display = play.FrameDisplay(env, size=(32, 48), every=10)
    path = tmp_path / "human" / "me.mcap"
    session = play.PlaySession(env, play.ScriptedKeys(SCRIPT), display=display, record=str(path),
                               metadata={"player_name": "test"}, realtime=False)
    result = session.run()
    steps = sum(n for n, _ in SCRIPT)
    assert result["quit"] and result["steps"] == steps and result["path"] == str(path)
    assert os.listdir(tmp_path / "human") == ["me.mcap"]  # no leftovers
    expected = np.concatenate([np.tile(play.keys_to_action(k), (n, 1)) for n, k in SCRIPT])
    np.testing.assert_array_equal(np.asarray(session.actions), expected)
    display.close()
    assert len(display.lines) == steps + 1 and "you: +0" in display.lines[0][1]
    assert len(display.frames) == 10 and display.frames[0].shape == (32, 96, 3)

    trajectory = read_trajectory(path, allow_truncated=False)
    assert trajectory.source == "human" and trajectory.metadata["player_name"] == "test"
    assert trajectory.metadata["input"] == "keyboard"
    assert trajectory.num_steps == steps  # the episode was cut short by the quit key
    np.testing.assert_array_equal(trajectory.actions, expected)
    p, yaw = trajectory.positions[:, 0], trajectory.yaws[:, 0]
    # W moves it forward, along its heading.
    start = p[0, :2]
    heading = np.array([np.cos(yaw[0]), np.sin(yaw[0])])
    moved = p[30, :2] - start
    assert moved @ heading > 1.5 and moved @ heading > 0.9 * np.linalg.norm(moved)
    # Left turns it counter-clockwise at the full turn rate.
    turned = (yaw[50] - yaw[30] + np.pi) % (2 * np.pi) - np.pi
    assert turned == pytest.approx(20 * dims.CONTROL_TIMESTEP * dims.MAX_TURN_RATE, abs=0.05)
    # Space jumps; C crouches.
    assert p[50:78, 2].max() > p[50, 2] + 0.8
    assert trajectory.crouched[79:88, 0].all() and not trajectory.crouched[:78, 0].any()


def test_play_session_max_steps_and_templates(tmp_path):
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 4, "episode_length": 50, "coplayer": "bot"})
    session = play.PlaySession(env, play.ScriptedKeys([(100, {"w"})]),
                               record=str(tmp_path / "ep_{episode}.mcap"), realtime=False)
    result = session.run(max_steps=12)
    assert result["steps"] == 12 and not result["quit"]
    assert read_trajectory(result["path"], allow_truncated=False).num_steps == 12
    assert len(result["scores"]) == 2


class ForwardActor:
    def __init__(self):
        self.observations = []

    def observe_first(self, timestep):
        self.observations.append(timestep.observation)

    def select_action(self, observation):
        return np.array([1.0, 0.0, 0.0, 0.0, 0.0])

    def observe(self, action, next_timestep):
        self.observations.append(next_timestep.observation)


def test_agent_coplayer_sees_its_own_observations():
    actor = ForwardActor()
    coplayer = play.AgentCoPlayer(actor)
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 5, "episode_length": 20,
                                  "coplayer_controllers": [coplayer]})
    coplayer.bind(env)
    timestep = env.reset()
    start = env.task.snapshot(env.physics).players[1].position.copy()
    while not timestep.last():
        timestep = env.step(np.zeros(5))
    assert len(actor.observations) == 20
    spec = env.observation_spec()
    for key in ("lidar", "avatar", "avatar_visible", "prev_reward"):
        assert np.shape(actor.observations[-1][key]) == spec[key].shape
    assert np.linalg.norm(env.task.snapshot(env.physics).players[1].position[:2] - start[:2]) > 2
    # The focal avatar is in its view: the AVATAR sensor points at it.
    assert np.linalg.norm(actor.observations[-1]["avatar"]) > 0


def test_command_line_builds_a_probe_world():
    args = argparse.Namespace(task="four_goals", probe="empty_4goal_c0_a", seed=None,
                              episode_length=None, coplayer="replay", agent=None,
                              agent_path=None, dropout="half")
    spec = play.world_spec(args)
    env, name = build_env(spec), spec.name
    assert name == "empty_4goal_c0_a"
    assert env.task.params.coplayer == "replay" and env.task.params.dropout == "half"
    args.coplayer = None
    env = build_env(play.world_spec(args))
    assert env.task.params.coplayer == "none" and env.task.num_players == 1


@pytest.fixture
def display(monkeypatch):
    """A display for the GLFW window: the session's own, or a virtual one (Xvfb, which
    scripts/system_deps.sh installs) started for this test."""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        yield os.environ.get("DISPLAY")
        return
    import shutil
    import subprocess
    import time
    xvfb = shutil.which("Xvfb")
    assert xvfb, "Xvfb is missing: run scripts/system_deps.sh"
    number = f":{90 + os.getpid() % 500}"
    server = subprocess.Popen([xvfb, number, "-screen", "0", "640x480x24", "-nolisten", "tcp"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 10
        while not os.path.exists(f"/tmp/.X11-unix/X{number[1:]}") and time.time() < deadline:
            time.sleep(0.05)
        monkeypatch.setenv("DISPLAY", number)
        yield number
    finally:
        server.terminate()
        server.wait(timeout=10)


@pytest.mark.slow  # the Xvfb window
def test_glfw_window_draws_both_views(small_env, tmp_path, display):
    import mujoco
    env = small_env(1, 10)
    window = play.GlfwWindow(env, size=(120, 320))
    try:
        session = play.PlaySession(env, play.ScriptedKeys([(5, {"w"})]), display=window,
                                   record=str(tmp_path / "w.mcap"), realtime=False)
        assert session.run()["steps"] == 5
        pixels = np.zeros((120, 320, 3), np.uint8)
        mujoco.mjr_readPixels(pixels, None, mujoco.MjrRect(0, 0, 320, 120), window._context)
        assert pixels[:, :160].std() > 5 and pixels[:, 160:].std() > 5
        assert window.poll() == set() and not window.closed
    finally:
        window.close()
