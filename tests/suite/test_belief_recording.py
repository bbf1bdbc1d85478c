"""What the agent believes, in Foxglove (issue 15 item 4): evaluation recordings of an
agent carry its belief on /belief/attention, /belief/policy and /belief/neurons."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from goalcycle_suite import suite
from goalcycle_suite.recording import Belief, RecordingEnvironment, read_trajectory, schemas
from goalcycle_suite.avatar import ACTION_NAMES
from goalcycle_suite.recording.belief import ACTION_SIZE

BELIEF_TOPICS = {schemas.TOPIC_BELIEF_ATTENTION, schemas.TOPIC_BELIEF_POLICY,
                 schemas.TOPIC_BELIEF_NEURONS}


@pytest.fixture(scope="module")
def smoke_checkpoint(make_smoke_checkpoint, tmp_path_factory):
    """A smoke-preset MEDAL checkpoint (an untrained network, N(0, 0.3^2) weights)."""
    return make_smoke_checkpoint(tmp_path_factory.mktemp("smoke_agent"), scale=0.3)


def _messages(path):
    with open(path, "rb") as f:
        return list(make_reader(f, validate_crcs=True).iter_messages())


def _topics(path):
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return {c.topic: (c, summary.schemas[c.schema_id]) for c in summary.channels.values()}


class _Beliefs:
    """An observer keeping what the actor had at each decision."""

    def __init__(self):
        self.rows = []

    def started(self, env, actor):
        pass

    def reset(self, env, timestep):
        pass

    def acted(self, env, actor, step):
        self.rows.append((step, actor.belief, actor.mean_action, actor.action))

    def stepped(self, env, timestep, step):
        pass


def _agent_episode(path, tmp_path, neurons=(1, 3), steps=40, seed=3):
    from eval.common import PolicySpec
    from eval.episodes import run_episode
    policy = PolicySpec("checkpoint", path, "smoke", belief_neurons=neurons)
    env = suite.load("goalcycle", "four_goals",
                     task_kwargs={"random": seed, "episode_length": steps})
    observer = _Beliefs()
    played = run_episode(policy, env, observer, record=str(tmp_path / "agent.mcap"))
    return played.recording, observer.rows


def test_eval_recordings_of_an_agent_carry_its_belief(smoke_checkpoint, tmp_path):
    import jax.numpy as jnp

    import agent_mpo
    from agent_mpo.belief import egocentric_to_world
    recording, rows = _agent_episode(smoke_checkpoint, tmp_path)
    networks, params = agent_mpo.load_params(smoke_checkpoint)
    config = networks.config
    trajectory = read_trajectory(recording)
    beliefs = trajectory.beliefs
    assert beliefs is not None and config.action_repeat == 1
    np.testing.assert_array_equal(beliefs.steps, np.arange(trajectory.num_steps))
    belief = np.stack([r[1] for r in rows])
    mean = np.stack([r[2] for r in rows])
    # The deterministic actor acts with the mean: the recorded actions are the mean actions.
    np.testing.assert_allclose(beliefs.mean_actions, mean, atol=1e-6)
    np.testing.assert_allclose(beliefs.mean_actions, trajectory.actions, atol=1e-6)
    assert np.ptp(beliefs.mean_actions, axis=0).max() > 1e-3  # it is not constant
    # The value: the critic at the mean action, as the learner's networks compute it.
    q = np.asarray(networks.critic(params, jnp.asarray(belief), jnp.asarray(mean, jnp.float32)))
    np.testing.assert_allclose(beliefs.values, q, rtol=1e-4, atol=1e-4)
    # The co-player marker: the attention head's egocentric offset x attention_scale,
    # turned into the world frame by the focal pose of the state the belief acted on.
    offset = np.asarray(networks.attention(params, jnp.asarray(belief),
                                           jnp.asarray(np.stack([r[3] for r in rows]),
                                                       jnp.float32))) * config.attention_scale
    expected = np.array([egocentric_to_world(offset[k], trajectory.positions[k, 0],
                                             trajectory.yaws[k, 0]) for k in range(len(rows))])
    np.testing.assert_allclose(beliefs.coplayer_positions, expected, atol=1e-4)
    errors = np.linalg.norm(expected - trajectory.positions[:-1, 1], axis=1)
    np.testing.assert_allclose(beliefs.coplayer_errors, errors, atol=1e-4)
    # The chosen units, by name.
    assert sorted(beliefs.neurons) == ["unit_1", "unit_3"]
    np.testing.assert_allclose(beliefs.neurons["unit_3"], belief[:, 3], atol=1e-6)


def test_the_belief_topics_are_valid_foxglove_messages(smoke_checkpoint, tmp_path):
    recording, _ = _agent_episode(smoke_checkpoint, tmp_path, steps=20)
    topics = _topics(recording)
    assert BELIEF_TOPICS <= set(topics)
    channel, schema = topics[schemas.TOPIC_BELIEF_ATTENTION]
    assert channel.message_encoding == "protobuf" and schema.name == "foxglove.SceneUpdate"
    for topic in (schemas.TOPIC_BELIEF_POLICY, schemas.TOPIC_BELIEF_NEURONS):
        channel, schema = topics[topic]
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
    json_schemas = {topic: json.loads(topics[topic][1].data)
                    for topic in (schemas.TOPIC_BELIEF_POLICY, schemas.TOPIC_BELIEF_NEURONS)}
    beliefs = read_trajectory(recording).beliefs
    markers = {}
    for _, channel, message in _messages(recording):
        if channel.topic in json_schemas:
            record = json.loads(message.data)
            jsonschema.validate(record, json_schemas[channel.topic])
            assert message.log_time == round(record["step"] * 1e9 / 30)
        elif channel.topic == schemas.TOPIC_BELIEF_ATTENTION:
            update = SceneUpdate.FromString(message.data)
            [entity] = update.entities
            assert entity.frame_id == "world" and entity.id == schemas.BELIEF_ENTITY
            assert entity.timestamp.ToNanoseconds() == message.log_time
            p = entity.spheres[0].pose.position
            markers[message.log_time] = (p.x, p.y, p.z)
    assert len(markers) == len(beliefs)
    marked = np.array([markers[t] for t in sorted(markers)])
    np.testing.assert_allclose(marked, beliefs.coplayer_positions, atol=1e-9)


def test_a_perfect_predictor_puts_the_marker_on_the_true_coplayer(small_env, smoke_checkpoint,
                                                                  tmp_path, monkeypatch):
    """The conversion to world coordinates, checked where the prediction is exact: the
    attention head replaced by the AVATAR sensor's own reading / attention_scale (its
    training target) gives the co-player's true position, as /scene shows it."""
    import agent_mpo
    from agent_mpo import belief as belief_module
    networks, _ = agent_mpo.load_params(smoke_checkpoint)
    scale = networks.config.attention_scale
    env = small_env(8, 60)
    actor = agent_mpo.load_actor(smoke_checkpoint)
    sensed = {}
    monkeypatch.setattr(belief_module, "attention_offset",
                        lambda weights, belief, action: sensed["avatar"] / scale)
    with RecordingEnvironment(env, str(tmp_path / "ep_{episode}.mcap")) as recorder:
        timestep = recorder.reset()
        actor.observe_first(timestep)
        while not timestep.last():
            action = actor.select_action(timestep.observation)
            sensed["avatar"] = timestep.observation["avatar"].astype(np.float64)
            recorder.record_belief(agent_mpo.belief_of(actor, env.task.snapshot(env.physics)))
            timestep = recorder.step(action)
            actor.observe(action, timestep)
        path = recorder.paths[-1]
    trajectory = read_trajectory(path)
    beliefs = trajectory.beliefs
    assert trajectory.visible[:-1, 1].all()
    yaw_turned = np.ptp(trajectory.yaws[:, 0])
    assert yaw_turned > 0.1  # the focal player turned: the yaw matters
    # AVATAR is float32: a few micrometres at most.
    np.testing.assert_allclose(beliefs.coplayer_positions, trajectory.positions[:-1, 1],
                               atol=1e-5)
    assert np.nanmax(beliefs.coplayer_errors) < 1e-5


def test_without_beliefs_the_recording_is_unchanged(small_env, tmp_path):
    """No belief: no belief topics, and the same bytes as the same episode recorded
    before (two recordings of one episode are byte for byte equal)."""
    def record(folder):
        env = small_env(2, 15)
        with RecordingEnvironment(env, str(tmp_path / folder / "ep_{episode}.mcap"),
                                  source="x") as recorder:
            timestep = recorder.reset()
            while not timestep.last():
                timestep = recorder.step(np.full(5, 0.5))
            return recorder.paths[-1]
    a, b = record("a"), record("b")
    assert open(a, "rb").read() == open(b, "rb").read()
    assert set(_topics(a)) == {"/world", "/scene", "/tf", "/lidar", "/step"}
    assert read_trajectory(a).beliefs is None


def test_a_reference_policys_eval_recording_has_no_beliefs(small_env, tmp_path):
    from eval.common import PolicySpec
    from eval.episodes import run_episode
    env = small_env(1, 10)
    played = run_episode(PolicySpec("reference", "random", "random"), env,
                         record=str(tmp_path / "random.mcap"))
    assert read_trajectory(played.recording).beliefs is None
    assert not BELIEF_TOPICS & set(_topics(played.recording))


def _record_beliefs(tmp_path, steps=40, flush_every=150, beliefs=None):
    env = suite.load("goalcycle", "four_goals", task_kwargs={"random": 4, "episode_length": steps})
    recorder = RecordingEnvironment(env, str(tmp_path / "b_{episode}.mcap"),
                                    flush_every=flush_every)
    timestep = recorder.reset()
    k = 0
    while not timestep.last():
        if beliefs is None:
            position = env.task.snapshot(env.physics).players[1].position
            recorder.record_belief(Belief(coplayer_position=None if k % 4 == 3 else position,
                                          mean_action=[0.1 * k % 1.0] * 5, value=k,
                                          neurons={"a": -k}))
        timestep = recorder.step(np.zeros(5))
        k += 1
    recorder.close()
    return recorder.paths[-1]


def test_a_missing_prediction_deletes_the_marker_and_reads_as_nan(tmp_path):
    path = _record_beliefs(tmp_path, steps=12)
    beliefs = read_trajectory(path).beliefs
    assert np.isnan(beliefs.coplayer_positions[3]).all() and np.isnan(beliefs.coplayer_errors[3])
    np.testing.assert_array_equal(beliefs.values, np.arange(12))
    np.testing.assert_array_equal(beliefs.neurons["a"], -np.arange(12))
    updates = [SceneUpdate.FromString(m.data) for _, c, m in _messages(path)
               if c.topic == schemas.TOPIC_BELIEF_ATTENTION]
    assert [len(u.deletions) for u in updates] == [0, 0, 0, 1] * 3
    assert updates[3].deletions[0].id == schemas.BELIEF_ENTITY


def test_a_truncated_recording_keeps_the_beliefs_of_its_complete_steps(tmp_path):
    path = _record_beliefs(tmp_path, steps=60, flush_every=10)
    data = open(path, "rb").read()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    trajectory = read_trajectory(cut, allow_truncated=True)
    assert trajectory.truncated and 0 < trajectory.num_steps < 60
    beliefs = trajectory.beliefs
    assert len(beliefs) >= 1 and beliefs.steps.max() <= trajectory.num_steps
    np.testing.assert_array_equal(beliefs.values, beliefs.steps)


@pytest.mark.parametrize("kwargs,message", [
    ({"mean_action": [0.0] * 4}, r"Belief.mean_action=\[0.0, 0.0, 0.0, 0.0\] has shape \(4,\); "
                                 r"expected None or 5 finite numbers in \[-1, 1\]"),
    ({"mean_action": [0.0, 0.0, 2.0, 0.0, 0.0]}, r"mean_action\[2\]=2.0 is outside \[-1, 1\]"),
    ({"value": float("nan")}, r"Belief.value=nan is not a finite number; expected None or a "
                              r"finite number"),
    ({"value": "high"}, r"Belief.value='high' is not a number"),
    ({"coplayer_position": (0.0, np.inf, 1.0)}, r"coplayer_position\[1\]=inf is not a finite "
                                                r"number; expected None or 3 finite numbers"),
    ({"coplayer_position": (1.0, 2.0)}, r"coplayer_position=\(1.0, 2.0\) has shape \(2,\)"),
    ({"neurons": {"unit 1": 0.0}}, r"Belief.neurons has the name 'unit 1'; expected"),
    ({"neurons": {"unit_1": float("inf")}}, r"neurons\['unit_1'\]=inf is not a finite number"),
])
def test_bad_beliefs_are_refused_with_the_field_and_what_is_allowed(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Belief(**kwargs)


def test_record_belief_checks_its_calls(small_env, tmp_path):
    env = small_env(4, 5)
    recorder = RecordingEnvironment(env, str(tmp_path / "c_{episode}.mcap"))
    with pytest.raises(ValueError, match="no episode is being recorded"):
        recorder.record_belief(Belief(value=1.0))
    recorder.reset()
    with pytest.raises(ValueError, match="expected a goalcycle_suite.recording.Belief"):
        recorder.record_belief({"value": 1.0})
    recorder.record_belief(Belief(value=1.0, neurons={"a": 1.0}))
    with pytest.raises(ValueError, match="state 0 already has a belief"):
        recorder.record_belief(Belief(value=2.0))
    recorder.step(np.zeros(5))
    with pytest.raises(ValueError, match=r"names \['b'\] in state 1; expected this episode's "
                                         r"names \['a'\]"):
        recorder.record_belief(Belief(neurons={"b": 1.0}))
    recorder.close()


def test_belief_of_checks_the_units_and_skips_repeated_actions(small_env, smoke_checkpoint):
    import dataclasses

    import agent_mpo
    from agent_mpo.actor import Actor
    networks, params = agent_mpo.load_params(smoke_checkpoint)
    env = small_env(4, 9)
    repeat = type(networks)(dataclasses.replace(networks.config, action_repeat=3), 5)
    actor = Actor(repeat, params, deterministic=True)
    timestep = env.reset()
    actor.observe_first(timestep)
    assert agent_mpo.belief_of(actor, env.task.snapshot(env.physics)) is None  # not acted
    decided = []
    for _ in range(6):
        action = actor.select_action(timestep.observation)
        decided.append(agent_mpo.belief_of(actor, env.task.snapshot(env.physics)) is not None)
        timestep = env.step(action)
        actor.observe(action, timestep)
    assert decided == [True, False, False, True, False, False]
    actor.select_action(timestep.observation)
    with pytest.raises(ValueError, match=r"unit 16 is not a belief unit; expected integers in "
                                         r"\[0, 16\)"):
        agent_mpo.belief_of(actor, env.task.snapshot(env.physics), neurons=(16,))
    env.close()


def test_policy_spec_belief_neurons_are_for_checkpoints():
    from eval.common import PolicySpec
    with pytest.raises(ValueError, match="only an agent checkpoint has belief units"):
        PolicySpec("reference", "random", "random", belief_neurons=(1,))
    with pytest.raises(ValueError, match="integers >= 0"):
        PolicySpec("checkpoint", "x", "x", belief_neurons=(-1,))


def test_the_action_size_is_the_tasks():
    assert ACTION_SIZE == len(ACTION_NAMES)
