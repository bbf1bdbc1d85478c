"""MCAP recording and replay: round trip, Foxglove schemas, integrity, replay fidelity."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from goalcycle_suite import dimensions as dims
from goalcycle_suite import suite
from goalcycle_suite.arenas.layout import sample_layout
from goalcycle_suite.bots.replay import ReplayCoPlayer
from goalcycle_suite.lidar import local_ray_directions
from goalcycle_suite.recording import RecordingEnvironment, RecordingError, read_trajectory
from goalcycle_suite.recording import schemas
from goalcycle_suite.recording.scene import time_ns

PROTOBUF_TYPES = {
    "/world": "foxglove.SceneUpdate",
    "/scene": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransforms",
    "/lidar": "foxglove.PointCloud",
}


def record(path_template, task="five_goals", steps=60, seed=0, actions=None, **task_kwargs):
    """Plays one episode through a RecordingEnvironment; returns (path, what the env
    reported: snapshots, rewards, applied actions, lidar observations)."""
    env = suite.load("goalcycle", task,
                     task_kwargs={"random": seed, "episode_length": steps, **task_kwargs})
    rng = np.random.default_rng(seed)
    with RecordingEnvironment(env, str(path_template)) as recorder:
        timestep = recorder.reset()
        snapshots = [env.task.snapshot(env.physics)]
        lidars = [timestep.observation["lidar"]]
        rewards, applied = [], []
        while not timestep.last():
            action = rng.uniform(-1.3, 1.3, size=5) if actions is None else actions(env)
            timestep = recorder.step(action)
            applied.append(np.clip(action, -1, 1))
            rewards.append(timestep.reward)
            snapshots.append(env.task.snapshot(env.physics))
            lidars.append(timestep.observation["lidar"])
        path = recorder.paths[-1]
    return path, dict(snapshots=snapshots, rewards=np.array(rewards),
                      actions=np.array(applied), lidars=lidars, seed=env.task.episode_seed)


def message_classes(path):
    """Message classes built from the schemas stored in the file itself."""
    classes = {}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    for schema in summary.schemas.values():
        if schema.encoding != "protobuf":
            continue
        pool = descriptor_pool.DescriptorPool()
        for proto in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
            pool.Add(proto)
        classes[schema.id] = message_factory.GetMessageClass(
            pool.FindMessageTypeByName(schema.name))
    return summary, classes


def messages(path):
    with open(path, "rb") as f:
        return list(make_reader(f, validate_crcs=True).iter_messages())


@pytest.fixture(scope="module")
def flat(tmp_path_factory):
    return record(tmp_path_factory.mktemp("flat") / "ep_{episode:03d}.mcap", steps=90)


@pytest.fixture(scope="module")
def bumpy(tmp_path_factory):
    return record(tmp_path_factory.mktemp("bumpy") / "ep_{episode:03d}.mcap",
                  task="complex_five_goals", steps=40, seed=3)


def test_round_trip_equals_what_the_env_reported(flat):
    path, seen = flat
    assert os.path.basename(path) == "ep_000.mcap"
    trajectory = read_trajectory(path)
    snapshots = seen["snapshots"]
    assert trajectory.num_steps == 90 and trajectory.complete and not trajectory.truncated
    np.testing.assert_array_equal(trajectory.steps, np.arange(91))
    np.testing.assert_array_equal(
        trajectory.positions, [[p.position for p in s.players] for s in snapshots])
    np.testing.assert_allclose(trajectory.yaws, [[p.yaw for p in s.players] for s in snapshots],
                               atol=1e-12)
    np.testing.assert_array_equal(trajectory.scores,
                                  [[p.score for p in s.players] for s in snapshots])
    np.testing.assert_array_equal(trajectory.visible,
                                  [[p.visible for p in s.players] for s in snapshots])
    np.testing.assert_array_equal(
        trajectory.last_goal,
        [[-1 if p.last_goal is None else p.last_goal for p in s.players] for s in snapshots])
    np.testing.assert_array_equal(trajectory.rewards, seen["rewards"])
    # Actions are recorded at float32 precision.
    np.testing.assert_array_equal(trajectory.actions, seen["actions"].astype(np.float32))
    np.testing.assert_array_equal(trajectory.player_rewards[:, 0], seen["rewards"])
    np.testing.assert_array_equal(trajectory.player_rewards.sum(axis=0), trajectory.scores[-1])
    last = snapshots[-1]
    np.testing.assert_array_equal(trajectory.goal_positions, last.goal_positions)
    np.testing.assert_array_equal(trajectory.goal_colors, last.goal_colors)
    assert trajectory.goal_radius == last.goal_radius
    assert trajectory.orders == last.orders and trajectory.crossings == last.crossings
    assert trajectory.params == suite.task_params("five_goals", episode_length=90)
    assert trajectory.episode_seed == seen["seed"] and len(trajectory.episode_seed) == 4
    assert trajectory.num_players == 2 and trajectory.source == "synthetic"
    # The focal player's goal entries: where its score moved, a goal was entered.
    moved = np.flatnonzero(trajectory.player_rewards[:, 0] != 0) + 1
    assert np.all(trajectory.goal_entered[moved, 0] >= 0)


def test_episode_seed_rebuilds_the_world(flat):
    trajectory = read_trajectory(flat[0])
    layout = trajectory.world_layout()
    np.testing.assert_array_equal(layout.goal_positions, trajectory.goal_positions)
    rng = np.random.default_rng(list(trajectory.episode_seed))
    again = sample_layout(trajectory.params, rng, 2)
    np.testing.assert_array_equal(again.spawn_positions, trajectory.positions[0])


def test_metadata_record(flat):
    with open(flat[0], "rb") as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    episode = records[schemas.METADATA_EPISODE]
    assert episode["format"] == schemas.FORMAT and episode["source"] == "synthetic"
    assert json.loads(episode["params"])["num_goals"] == 5
    assert json.loads(episode["episode_seed"]) == list(flat[1]["seed"])
    assert json.loads(episode["orders"]) == [list(o) for o in flat[1]["snapshots"][0].orders]
    assert episode["num_players"] == "2" and episode["package_version"]
    end = records[schemas.METADATA_END]
    assert end["complete"] == "true" and end["steps"] == "90"


def test_log_times_are_simulation_time(flat):
    per_topic = {}
    for schema, channel, message in messages(flat[0]):
        assert message.publish_time == message.log_time
        per_topic.setdefault(channel.topic, []).append(message.log_time)
        if channel.topic == "/step":
            step = json.loads(message.data)["step"]
            assert message.log_time == round(step * dims.CONTROL_TIMESTEP * 1e9)
    expected = [round(step * dims.CONTROL_TIMESTEP * 1e9) for step in range(91)]
    for topic in ("/tf", "/lidar", "/step"):
        assert per_topic[topic] == expected
    assert per_topic["/world"] == [0]
    assert per_topic["/scene"][0] == 0 and set(per_topic["/scene"]) <= set(expected)


@pytest.mark.parametrize("world", ["flat", "bumpy"])
def test_every_topic_decodes_with_foxglove_schemas(world, request):
    path, seen = request.getfixturevalue(world)
    summary, classes = message_classes(path)
    topics = {channel.topic: channel for channel in summary.channels.values()}
    assert set(topics) == set(PROTOBUF_TYPES) | {"/step"}
    for topic, type_name in PROTOBUF_TYPES.items():
        channel = topics[topic]
        assert channel.message_encoding == "protobuf"
        assert summary.schemas[channel.schema_id].name == type_name
    step_channel = topics["/step"]
    assert step_channel.message_encoding == "json"
    assert summary.schemas[step_channel.schema_id].encoding == "jsonschema"
    step_schema = json.loads(summary.schemas[step_channel.schema_id].data)

    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    packaged = {"foxglove.SceneUpdate": SceneUpdate, "foxglove.FrameTransforms": FrameTransforms,
                "foxglove.PointCloud": PointCloud}
    decoded: dict[str, list] = {}
    for schema, channel, message in messages(path):
        if channel.message_encoding == "json":
            record = json.loads(message.data)
            assert set(step_schema["required"]) <= set(record) <= set(step_schema["properties"])
            decoded.setdefault(channel.topic, []).append(record)
            continue
        ours = classes[schema.id].FromString(message.data)
        theirs = packaged[schema.name].FromString(message.data)
        assert ours.SerializeToString(deterministic=True) == \
            theirs.SerializeToString(deterministic=True)
        decoded.setdefault(channel.topic, []).append(theirs)
    snapshots = seen["snapshots"]

    # The static world, once.
    [world_update] = decoded["/world"]
    entities = {e.id: e for e in world_update.entities}
    assert {"terrain", "barrier"} <= set(entities)
    assert all(e.frame_id == "world" and e.lifetime.ToNanoseconds() == 0
               for e in world_update.entities)
    assert len(entities["barrier"].cubes) == 4
    half = snapshots[0].world_size / 2
    assert all(min(abs(c.pose.position.x), abs(c.pose.position.y)) == 0 and
               max(abs(c.pose.position.x), abs(c.pose.position.y)) > half
               for c in entities["barrier"].cubes)
    layout = snapshots[0].layout
    for i, goal in enumerate(layout.goal_positions):
        sphere = entities[f"goal_{i}"].spheres[0]
        assert (sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z) == \
            tuple(goal)
        assert sphere.size.x == pytest.approx(2 * layout.goal_radius) and sphere.color.a < 1
        assert (sphere.color.r, sphere.color.g, sphere.color.b) == tuple(layout.goal_colors[i])
    if layout.terrain.flat:
        assert len(entities["terrain"].cubes) == 1
    else:
        mesh = entities["terrain"].triangles[0]
        heights = layout.terrain.heights
        n = heights.shape[0]
        assert len(mesh.points) == n * n and len(mesh.indices) == 6 * (n - 1) ** 2
        zs = np.array([p.z for p in mesh.points]).reshape(n, n)
        np.testing.assert_array_equal(zs, heights)
        assert mesh.points[1].x - mesh.points[0].x == pytest.approx(layout.terrain.cell)
        assert mesh.points[n].y - mesh.points[0].y == pytest.approx(layout.terrain.cell)
    if len(layout.pillars):
        cylinders = entities["pillars"].cylinders
        assert len(cylinders) == len(layout.pillars)
        for (x, y, ground, radius), cylinder in zip(layout.pillars, cylinders):
            assert cylinder.size.x == pytest.approx(2 * radius)
            assert cylinder.pose.position.z - cylinder.size.z / 2 == pytest.approx(ground)
            assert cylinder.size.z == dims.PILLAR_HEIGHT
    else:
        assert "pillars" not in entities
    if len(layout.logs):
        assert len(entities["logs"].cylinders) == len(layout.logs)
        for log, cylinder in zip(layout.logs, entities["logs"].cylinders):
            q = cylinder.pose.orientation
            # The cylinder's axis (its local z) lies horizontal, along the log's yaw.
            axis = (2 * (q.x * q.z + q.w * q.y), 2 * (q.y * q.z - q.w * q.x),
                    1 - 2 * (q.x ** 2 + q.y ** 2))
            np.testing.assert_allclose(axis, (math.cos(log[3]), math.sin(log[3]), 0),
                                       atol=1e-12)
            assert cylinder.size.z == pytest.approx(2 * log[4])

    # Players: transforms every step, entities in their frames.
    assert len(decoded["/tf"]) == len(snapshots)
    for tf, snapshot in zip(decoded["/tf"], snapshots):
        assert [t.child_frame_id for t in tf.transforms] == ["player_0", "player_1"]
        for t, player in zip(tf.transforms, snapshot.players):
            assert t.parent_frame_id == "world"
            assert (t.translation.x, t.translation.y, t.translation.z) == tuple(player.position)
            assert 2 * math.atan2(t.rotation.z, t.rotation.w) == pytest.approx(player.yaw)
            assert t.timestamp.ToNanoseconds() == time_ns(snapshot.step)
    first_scene = decoded["/scene"][0]
    assert [e.id for e in first_scene.entities] == ["player_0", "player_1"]
    for e in first_scene.entities:
        assert e.frame_id == e.id and e.frame_locked
        assert len(e.spheres) == 1 and len(e.texts) == 1 and len(e.arrows) == 1
    assert first_scene.entities[0].spheres[0].color.b > first_scene.entities[0].spheres[0].color.r
    assert first_scene.entities[1].spheres[0].color.r > first_scene.entities[1].spheres[0].color.b
    assert first_scene.entities[0].texts[0].text.startswith("focal")

    # LIDAR: hit points in the focal frame; in the world they are origin + direction * d.
    assert len(decoded["/lidar"]) == len(snapshots)
    directions = local_ray_directions()
    for cloud, snapshot, lidar in list(zip(decoded["/lidar"], snapshots, seen["lidars"]))[::7]:
        assert cloud.frame_id == "player_0" and cloud.point_stride == 16
        fields = {f.name: (f.offset, f.type) for f in cloud.fields}
        assert set(fields) == {"x", "y", "z", "red", "green", "blue", "alpha"}
        points = np.frombuffer(cloud.data, dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
        rays = lidar.reshape(-1, 9)
        hit = rays[:, :5].max(axis=1) > 0.5
        assert len(points) == hit.sum()
        distance = rays[hit, 5] * dims.VIEW_DISTANCE
        player = snapshot.players[0]
        c, s = math.cos(player.yaw), math.sin(player.yaw)
        rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        world = player.position + (directions[hit] * distance[:, None]) @ rotation.T
        np.testing.assert_allclose(points["xyz"] @ rotation.T + player.position, world,
                                   atol=2e-3)
        classes_hit = rays[hit, :5].argmax(axis=1)
        np.testing.assert_array_equal(points["rgba"],
                                      np.array(schemas.LIDAR_CLASS_RGBA)[classes_hit])


def test_hidden_coplayer_is_marked(tmp_path):
    path, _ = record(tmp_path / "ep_{episode}.mcap", steps=5, dropout="full")
    trajectory = read_trajectory(path)
    assert not trajectory.visible[:, 1].any() and trajectory.visible[:, 0].all()
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    scene = [SceneUpdate.FromString(m.data) for _, c, m in messages(path) if c.topic == "/scene"]
    focal, coplayer = scene[0].entities
    assert "(hidden)" in coplayer.texts[0].text and "(hidden)" not in focal.texts[0].text
    assert coplayer.spheres[0].color.a < 0.5 and focal.spheres[0].color.a == 1.0


def chunk_offsets(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_crc_catches_a_flipped_byte_in_a_chunk(tmp_path, compression):
    env = suite.load("goalcycle", "five_goals", task_kwargs={"random": 1, "episode_length": 40})
    with RecordingEnvironment(env, str(tmp_path / "ep_{episode}.mcap"),
                              compression=compression) as recorder:
        timestep = recorder.reset()
        while not timestep.last():
            timestep = recorder.step(np.full(5, 0.3))
        path = recorder.paths[0]
    read_trajectory(path)  # intact
    chunk = chunk_offsets(path)[-1]
    data = bytearray(open(path, "rb").read())
    data[chunk.chunk_start_offset + chunk.chunk_length - chunk.compressed_size // 2] ^= 0x20
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="corrupt") as error:
        read_trajectory(corrupt)
    assert str(corrupt) in str(error.value)
    with pytest.raises(RecordingError, match="corrupt"):
        read_trajectory(corrupt, allow_truncated=True)


def test_truncated_file_gives_a_clear_error_or_its_complete_part(flat, tmp_path):
    path = flat[0]
    full = read_trajectory(path)
    data = open(path, "rb").read()
    chunks = chunk_offsets(path)
    # Cut inside the last chunk: the chunks before it are whole.
    cut = chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 2
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[:cut])
    with pytest.raises(RecordingError, match="truncated") as error:
        read_trajectory(truncated)
    assert str(truncated) in str(error.value) and "allow_truncated=True" in str(error.value)
    part = read_trajectory(truncated, allow_truncated=True)
    assert part.truncated and not part.complete
    assert 0 <= part.num_steps < full.num_steps
    np.testing.assert_array_equal(part.positions, full.positions[:part.num_steps + 1])
    np.testing.assert_array_equal(part.actions, full.actions[:part.num_steps])
    # Cut inside the metadata at the start: nothing to read.
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(data[:40])
    for allow in (False, True):
        with pytest.raises(RecordingError, match="tiny.mcap"):
            read_trajectory(tiny, allow_truncated=allow)


def test_foreign_files_give_a_clear_error(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    with pytest.raises(RecordingError, match="notes.mcap is not an MCAP file"):
        read_trajectory(text)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="empty.mcap is not an MCAP file"):
        read_trajectory(empty)
    from mcap.writer import Writer
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        writer = Writer(f)
        writer.start()
        channel = writer.register_channel("/chatter", "json", 0)
        writer.add_message(channel, 0, b'{"hello": 1}', 0)
        writer.finish()
    with pytest.raises(RecordingError, match="other.mcap is an MCAP file but not a goalcycle"):
        read_trajectory(other)
    assert issubclass(RecordingError, ValueError)


def test_exception_in_with_block_leaves_a_readable_file(tmp_path):
    env = suite.load("goalcycle", "five_goals", task_kwargs={"random": 2, "episode_length": 500})
    with pytest.raises(RuntimeError, match="policy crashed"):
        with RecordingEnvironment(env, str(tmp_path / "runs" / "ep_{episode}.mcap")) as recorder:
            recorder.reset()
            for _ in range(170):
                recorder.step(np.zeros(5))
            raise RuntimeError("policy crashed")
    trajectory = read_trajectory(tmp_path / "runs" / "ep_0.mcap")
    assert trajectory.num_steps == 170 and not trajectory.complete
    assert "RuntimeError: policy crashed" in trajectory.end_reason


def test_episodes_get_their_own_files(small_env, tmp_path):
    env = small_env(4, 5)
    recorder = RecordingEnvironment(env, str(tmp_path / "a" / "b" / "ep_{episode:02d}.mcap"),
                                    source="test", metadata={"policy": "zeros"})
    assert recorder.action_spec() == env.action_spec() and recorder.task is env.task
    timestep = recorder.step(np.zeros(5))  # a step before any reset starts an episode
    assert timestep.first()
    for _ in range(13):  # 5-step episodes: the step after the last one resets
        timestep = recorder.step(np.zeros(5))
    recorder.reset()  # abandons the third episode after 1 step
    recorder.close()
    assert [os.path.basename(p) for p in recorder.paths] == \
        ["ep_00.mcap", "ep_01.mcap", "ep_02.mcap", "ep_03.mcap"]
    trajectories = [read_trajectory(p) for p in recorder.paths]
    assert [t.num_steps for t in trajectories] == [5, 5, 1, 0]
    assert [t.complete for t in trajectories] == [True, True, False, False]
    assert trajectories[2].end_reason == "reset" and trajectories[3].end_reason == "close"
    assert trajectories[0].source == "test" and trajectories[0].metadata["policy"] == "zeros"
    assert trajectories[0].episode_seed != trajectories[1].episode_seed
    with pytest.raises(ValueError, match="episode"):
        RecordingEnvironment(env, str(tmp_path / "same.mcap"))


def bot_recording(tmp_path, steps=300):
    """An episode with the expert bot as the co-player (player 1)."""
    path, _ = record(tmp_path / "bot_{episode}.mcap", task="four_goals", steps=steps, seed=5,
                     actions=lambda env: np.array([0.4, 0.0, 0.2, 0.0, 0.0]))
    return read_trajectory(path), path


def test_replay_coplayer_reproduces_the_recorded_bot(tmp_path):
    recorded, path = bot_recording(tmp_path)
    assert recorded.scores[-1, 1] >= 2  # the bot played
    replay = ReplayCoPlayer(recorded, player=1)
    assert replay.kinematic and replay.num_steps == recorded.num_steps
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 9, "episode_length": recorded.num_steps + 20,
                                  "coplayer_controllers": [replay]})
    env.task.use_layout(recorded.world_layout())
    timestep = env.reset()
    positions, yaws, scores = [], [], []
    while True:
        player = env.task.snapshot(env.physics).players[1]
        positions.append(player.position.copy())
        yaws.append(player.yaw)
        scores.append(player.score)
        if timestep.last():
            break
        timestep = env.step(np.zeros(5))
    positions = np.array(positions)
    n = recorded.num_steps + 1
    np.testing.assert_allclose(positions[:n], recorded.positions[:, 1], atol=1e-9, rtol=0)
    np.testing.assert_allclose(yaws[:n], recorded.yaws[:, 1], atol=1e-9)
    np.testing.assert_array_equal(scores[:n], recorded.scores[:, 1])
    # After the recording ends the replayed player holds its last pose.
    np.testing.assert_allclose(positions[n:], np.broadcast_to(recorded.positions[-1, 1],
                                                              positions[n:].shape), atol=1e-9)
    assert scores[-1] == recorded.scores[-1, 1]


def test_replay_task_kwargs_rebuild_the_recorded_world(tmp_path):
    recorded, path = bot_recording(tmp_path, steps=240)
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 11, "episode_length": 240, "coplayer": "replay",
                                  "replay_path": path, "replay_player": 1})
    timestep = env.reset()
    np.testing.assert_array_equal(env.task.snapshot(env.physics).goal_positions,
                                  recorded.goal_positions)
    positions = [env.task.snapshot(env.physics).players[1].position.copy()]
    while not timestep.last():
        timestep = env.step(np.zeros(5))
        positions.append(env.task.snapshot(env.physics).players[1].position.copy())
    np.testing.assert_allclose(positions, recorded.positions[:, 1], atol=1e-9, rtol=0)
    assert env.task.snapshot(env.physics).players[1].score == recorded.scores[-1, 1]
    with pytest.raises(ValueError, match="another world"):
        suite.load("goalcycle", "five_goals",
                   task_kwargs={"coplayer": "replay", "replay_path": path})


def test_replay_coplayer_checks_the_world(tmp_path):
    recorded, _ = bot_recording(tmp_path, steps=10)
    replay = ReplayCoPlayer(recorded, 1)
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": 12, "coplayer_controllers": [replay]})
    with pytest.raises(ValueError, match="goals are not those of the recording"):
        env.reset()
    with pytest.raises(ValueError, match="player=2"):
        ReplayCoPlayer(recorded, player=2)


def test_file_size_scales_under_the_budget(tmp_path):
    """An 1800-step episode must fit in 5 MB; 300 steps get a sixth of that (the
    benchmark checks full episodes: benchmarks/recording_cost.py)."""
    path, _ = record(tmp_path / "size_{episode}.mcap", task="complex_five_goals", steps=300,
                     seed=6)
    assert os.path.getsize(path) <= 5e6 * 300 / 1800


CRASH_SCRIPT = """
import os, sys
import numpy as np
from goalcycle_suite import suite
from goalcycle_suite.recording import RecordingEnvironment
env = suite.load("goalcycle", "four_goals", task_kwargs={"random": 7, "episode_length": 1000})
recorder = RecordingEnvironment(env, sys.argv[1], flush_every=50)
recorder.reset()
for _ in range(180):
    recorder.step(np.full(5, 0.5))
if sys.argv[2] == "exit":
    sys.exit(0)  # no close(): the finaliser finishes the file at interpreter exit
os._exit(1)  # a hard crash: no finaliser runs
"""


@pytest.mark.parametrize("how", ["exit", "crash"])
def test_interpreter_exit_and_crash(tmp_path, how):
    import subprocess
    import sys
    template = str(tmp_path / "ep_{episode}.mcap")
    subprocess.run([sys.executable, "-c", CRASH_SCRIPT, template, how], check=how == "exit",
                   timeout=120, env={**os.environ, "MUJOCO_GL": "osmesa"})
    path = tmp_path / "ep_0.mcap"
    if how == "exit":
        trajectory = read_trajectory(path)
        assert trajectory.num_steps == 180 and trajectory.end_reason == "finalizer"
    else:
        with pytest.raises(RecordingError, match="truncated"):
            read_trajectory(path)
        trajectory = read_trajectory(path, allow_truncated=True)
        # Chunks of 50 steps: everything up to the last whole chunk survives.
        assert trajectory.truncated and 100 <= trajectory.num_steps <= 150
