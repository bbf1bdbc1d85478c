"""Videos (MP4 from the offscreen renderer) and trajectory plots of recorded episodes."""

from __future__ import annotations

import types

import numpy as np
import pytest

pytest.importorskip("imageio_ffmpeg")
pytest.importorskip("matplotlib")

from goalcycle_suite import suite  # noqa: E402
from goalcycle_suite.bots.expert import ExpertBot  # noqa: E402
from goalcycle_suite.coplayers import PrivilegedActor  # noqa: E402
from goalcycle_suite.recording import RecordingEnvironment, read_trajectory  # noqa: E402
from goalcycle_suite.viewing import plots  # noqa: E402
from goalcycle_suite.viewing.video import (  # noqa: E402
    camera_names, read_video, record_video, render_video, replay_video)

SIZE = (48, 64)


def test_camera_names():
    assert camera_names("top_down") == ("top_down",)
    assert camera_names("follow") == ("focal/third_person",)
    assert camera_names("top_down+follow") == ("top_down", "focal/third_person")
    assert camera_names(["first_person", "overview"]) == ("focal/first_person", "overview")
    with pytest.raises(ValueError, match="names no camera"):
        camera_names("top_down+")


def test_record_video_has_one_frame_per_state(small_env, tmp_path):
    env = small_env(0, 30)
    result = record_video(env, tmp_path / "live.mp4",
                          policy=lambda observation: np.array([1.0, 0.0, 0.5, 0.0, 0.0]),
                          camera="top_down", size=SIZE)
    assert result["steps"] == 30 and result["frames"] == 31
    frames = read_video(tmp_path / "live.mp4")
    assert frames.shape == (31, *SIZE, 3)
    assert frames.std() > 5  # not a blank picture
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.1  # it moved


def test_replay_video_matches_the_live_episode_side_by_side(tmp_path):
    env = suite.load("goalcycle", "complex_four_goals",
                     task_kwargs={"random": 3, "episode_length": 20})
    with RecordingEnvironment(env, str(tmp_path / "ep_{episode}.mcap")) as recorder:
        live = render_video(recorder, tmp_path / "live.mp4",
                            policy=lambda observation: np.array([1.0, 0.3, -0.4, 0.2, 0.0]),
                            camera="top_down+follow", size=SIZE, overlay=False)
        path = recorder.paths[-1]
    replay = render_video(path, tmp_path / "replay.mp4", camera="top_down+follow", size=SIZE,
                          overlay=False)
    assert live["frames"] == replay["frames"] == 21
    live_frames, replay_frames = read_video(live["path"]), read_video(replay["path"])
    assert replay_frames.shape == (21, SIZE[0], 2 * SIZE[1], 3)
    # The kinematic replay poses the players where the simulation had them.
    difference = np.abs(live_frames.astype(int) - replay_frames.astype(int)).mean()
    assert difference < 6.0, difference
    # Every other state, from a Trajectory, first-person with the overlay.
    subset = replay_video(read_trajectory(path), tmp_path / "eyes.mp4", camera="first_person",
                          size=SIZE, every=2)
    assert subset["frames"] == 11 and read_video(subset["path"]).shape == (11, *SIZE, 3)


def fake_trajectory(entered, rewards):
    """The fields goal_events reads, for one player."""
    entered = np.asarray(entered)[:, None]
    steps = np.arange(len(entered))
    return types.SimpleNamespace(
        num_players=1, goal_entered=entered, player_rewards=np.asarray(rewards, float)[:, None],
        steps=steps, positions=np.stack([steps, -steps, 0 * steps], axis=1)[:, None, :] * 1.0)


def test_goal_events_finds_entries_and_wrong_goals():
    #          state: 0   1   2   3   4   5   6   7
    entered = [-1, -1, 2, -1, 3, -1, 1, 3]
    rewards = [0, 1, 0, 1, 0, -1, 0]  # step t leads to state t + 1
    events = plots.goal_events(fake_trajectory(entered, rewards))
    assert [(e.step, e.goal, e.kind) for e in events] == [
        (2, 2, "correct"), (4, 3, "correct"), (6, 1, "wrong"), (7, 3, "repeat")]
    assert events[2].position == (6.0, -6.0, 0.0) and events[2].reward == -1
    assert [e.step for e in plots.wrong_goals(fake_trajectory(entered, rewards))] == [6]


@pytest.fixture(scope="module")
def mistaken_recording(tmp_path_factory):
    """The focal player follows an incorrect route beside the expert bot."""
    tmp = tmp_path_factory.mktemp("plots")
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 4, "episode_length": 400, "bot_speed": 14})
    snapshot_orders = None
    with RecordingEnvironment(env, str(tmp / "ep_{episode}.mcap")) as recorder:
        timestep = recorder.reset()
        snapshot_orders = env.task.snapshot(env.physics).orders
        sigma = snapshot_orders[0]
        wrong = (sigma[0], sigma[2], sigma[1], sigma[3])  # neither sigma nor its reverse
        actor = PrivilegedActor(recorder, ExpertBot(speed=14, route=wrong), seed=0)
        actor.observe_first(timestep)
        while not timestep.last():
            timestep = recorder.step(actor.select_action(timestep.observation))
    return read_trajectory(recorder.paths[-1])


def test_goal_events_agree_with_the_recorded_rewards(mistaken_recording):
    trajectory = mistaken_recording
    for player in range(trajectory.num_players):
        events = plots.goal_events(trajectory, player)
        paid = trajectory.player_rewards[:, player]
        assert sum(e.reward for e in events) == trajectory.scores[-1, player]
        assert len([e for e in events if e.kind == "wrong"]) == int((paid < 0).sum())
        assert len([e for e in events if e.kind == "correct"]) == int((paid > 0).sum())
    assert plots.wrong_goals(trajectory, 0), "the incorrect route should cost a goal"
    assert not plots.wrong_goals(trajectory, 1)


@pytest.mark.parametrize("color_by", ["time", "goal"])
def test_plot_trajectory_writes_a_png(mistaken_recording, tmp_path, color_by):
    from PIL import Image
    out = plots.plot_trajectory(mistaken_recording, tmp_path / "sub" / "plot.png",
                                color_by=color_by)
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape[0] > 300 and image.shape[1] > 400
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 100  # goals, paths, text
    # Goal colours are drawn: some pixel is near each goal's palette colour (blended).
    for color in mistaken_recording.goal_colors:
        target = 255 * (0.45 * np.asarray(color) + 0.55 * np.array([0.957, 0.965, 0.937]))
        assert np.abs(image - target).sum(axis=-1).min() < 30
    with pytest.raises(ValueError, match="color_by"):
        plots.plot_trajectory(mistaken_recording, tmp_path / "x.png", color_by="speed")


def test_plot_complex_world_from_a_path(tmp_path):
    env = suite.load("goalcycle", "complex_five_goals",
                     task_kwargs={"random": 2, "episode_length": 60})
    with RecordingEnvironment(env, str(tmp_path / "ep_{episode}.mcap")) as recorder:
        timestep = recorder.reset()
        while not timestep.last():
            timestep = recorder.step(np.array([1.0, 0.0, 0.2, 0.0, 1.0]))
    figure = plots.plot_trajectory(recorder.paths[-1])
    axes = figure.axes[0]
    trajectory = read_trajectory(recorder.paths[-1])
    layout = trajectory.world_layout()
    # pillars + logs + goals + the world's square
    assert len(axes.patches) == len(layout.pillars) + len(layout.logs) + 5 + 1
    assert plots.plot_trajectory(recorder.paths[-1], tmp_path / "c.png") == str(tmp_path / "c.png")
