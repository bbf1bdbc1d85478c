"""Tests of agent_mpo's networks, actor, replay and learner (CPU, the "smoke" preset).

Compilation dominates the run time on the 2-core machine (4-8 s per configuration for
the learner's update, about as long again to initialise a state op by op), so the
learners of one configuration share one compiled update and a jit-compiled initial
state (see `_learner`), and compiled executables go to a per-session persistent cache.
"""

from __future__ import annotations

import dataclasses
import functools

import dm_env
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agent_mpo import losses
from agent_mpo.actor import Actor, ActorGroup, acting_step, acting_weights
from agent_mpo.config import ABLATIONS, PRESETS, get_config
from agent_mpo.learner import Learner, init_state
from agent_mpo.networks import Networks, embed_action
from agent_mpo.replay import FIELDS, SequenceAdder, SequenceReplay

jax.config.update("jax_platform_name", "cpu")





SMOKE = get_config("smoke")
ACTION_DIM = 5


# ------------------------------------------------------------------ helpers
def random_observation(rng, visible=1.0, avatar=None):
    return {"lidar": rng.random((14, 14, 9), dtype=np.float32),
            "prev_reward": np.float32(rng.integers(0, 2)),
            "avatar": (rng.normal(size=3).astype(np.float32) * 5 if avatar is None
                       else np.asarray(avatar, np.float32)),
            "avatar_visible": np.float32(visible)}


def play(actor, observations, episode_length, rewards=None):
    """Drives `actor` through `observations` in episodes of `episode_length` steps.

    Observation i is acted on at step i; the first of each episode comes with a
    restart, the others with a transition, and every `episode_length`-th step ends the
    episode with a time-limit truncation (discount 1 from the environment).
    Returns the env actions, the actor's core states before and after every step.
    """
    actions, before, after = [], [], []
    for i, observation in enumerate(observations):
        if i % episode_length == 0:
            actor.observe_first(dm_env.restart(observation))
        before.append(jax.tree.map(np.asarray, actor.core_state))
        action = actor.select_action(observation)
        after.append(jax.tree.map(np.asarray, actor.core_state))
        actions.append(action)
        reward = 0.0 if rewards is None else rewards[i]
        nxt = observations[i + 1] if i + 1 < len(observations) else observation
        if (i + 1) % episode_length == 0:
            timestep = dm_env.truncation(reward, nxt)
        else:
            timestep = dm_env.transition(reward, nxt)
        actor.observe(action, timestep)
    return np.stack(actions), before, after


_UPDATES = {}
_init_state = jax.jit(init_state, static_argnums=0)  # ~3x faster than op-by-op the first time


def _learner(networks, replay, seed=0):
    """A Learner whose jit-compiled update is shared by every learner of its configuration.

    (Learner.__init__ wraps a new closure in jax.jit, which would recompile.)"""
    # The initial state depends on the memory core only, not on the other switches.
    same_tree = Networks(networks.config.replace(
        ablation="MEDAL" if networks.config.memory == "lstm" else "-EDAL"), networks.action_dim)
    learner = Learner(networks, replay, seed=seed,
                      state=_init_state(same_tree, jax.random.PRNGKey(seed)))
    if networks in _UPDATES:
        learner._update = _UPDATES[networks]
    else:
        _UPDATES[networks] = learner._update
    return learner


def synthetic_batch(config, seed=0, visible=1.0, batch_size=None, length=None):
    """A replay-shaped batch (T, B, ...) with episode boundaries, and initial states."""
    rng = np.random.default_rng(seed)
    t, b = length or config.unroll_length, batch_size or config.batch_size
    batch = {
        "lidar": rng.random((t, b, 14, 14, 9)).astype(np.float32),
        "prev_reward": rng.integers(0, 2, (t, b)).astype(np.float32),
        "avatar": rng.normal(size=(t, b, 3)).astype(np.float32) * 5,
        "avatar_visible": np.full((t, b), visible, np.float32),
        "is_first": np.zeros((t, b), bool),
        "action": rng.normal(size=(t, b, ACTION_DIM)).astype(np.float32) * 0.5,
        "behaviour_log_prob": np.full((t, b), -3.0, np.float32),
        "reward": rng.integers(0, 2, (t, b)).astype(np.float32),
        "discount": np.ones((t, b), np.float32),
    }
    batch["is_first"][t // 2, 0] = True
    batch["discount"][t // 2 - 1, 0] = 0.0
    state = rng.normal(size=(2, b, config.core_size)).astype(np.float32) * 0.1
    return batch, state


class FixedReplay:
    """Stands in for SequenceReplay in learner tests: sample() returns one fixed batch."""

    def __init__(self, batch, state):
        self.batch, self.state = batch, state

    def sample(self, batch_size):
        return {k: v.copy() for k, v in self.batch.items()}, self.state.copy()

    def __len__(self):
        return 1


def tree_equal(a, b):
    leaves = jax.tree.leaves(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x),
                                                                      np.asarray(y)), a, b))
    return all(leaves)


def tree_any_equal_leaf(a, b):
    return any(jax.tree.leaves(jax.tree.map(
        lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), a, b)))


@pytest.fixture(scope="module")
def smoke():
    networks = Networks(SMOKE, ACTION_DIM)
    params = jax.device_get(_init_state(networks, jax.random.PRNGKey(3)).params)
    return networks, params


@pytest.fixture(scope="module")
def unroll(smoke):
    return jax.jit(smoke[0].unroll)


@pytest.fixture(scope="module")
def env_observations():
    """18 observations from the real task (episodes of 6 steps, with a co-player)."""
    from goalcycle_suite import suite
    env = suite.load("goalcycle", SMOKE.task,
                     task_kwargs={"random": 1, **SMOKE.task_kwargs(), "episode_length": 6})
    rng = np.random.default_rng(0)
    observations = []
    for _ in range(3):
        timestep = env.reset()
        while True:
            observations.append({k: np.array(v) for k, v in timestep.observation.items()})
            if timestep.last():
                break
            timestep = env.step(rng.uniform(-1, 1, 5))
    env.close()
    return observations  # 3 episodes x 7 observations (the last of each is never acted on)


# ------------------------------------------- 1. acting and the learner's unroll agree
def test_unroll_matches_step_by_step_acting_across_an_episode_boundary(
        smoke, unroll, env_observations):
    networks, params = smoke
    # Acted-on observations: the first 6 of each episode (the 7th is the final one).
    obs = [o for i, o in enumerate(env_observations) if i % 7 != 6]
    assert len(obs) == 18
    replay = SequenceReplay(16, 8, SMOKE.core_size)
    actor = Actor(networks, params, adder=SequenceAdder(replay, period=4), seed=1,
                  deterministic=True)
    actions, before, after = play(actor, obs, episode_length=6)
    assert len(replay) == 3  # sequences start at steps 0, 4 and 8

    for k, start in enumerate((0, 4, 8)):
        steps = slice(start, start + 8)
        initial = replay._state[k]
        # The recorded initial state is the actor's state before the sequence's first step.
        np.testing.assert_array_equal(initial[0], before[start][0][0])
        np.testing.assert_array_equal(initial[1], before[start][1][0])
        if start == 4:  # mid-episode: a non-trivial state
            assert np.abs(initial).max() > 1e-3
        lidar = jnp.asarray(np.stack([o["lidar"] for o in obs[steps]])[:, None])
        reward = jnp.asarray(np.stack([o["prev_reward"] for o in obs[steps]])[:, None])
        is_first = jnp.asarray((np.arange(start, start + 8) % 6 == 0)[:, None])
        np.testing.assert_array_equal(replay._data["is_first"][k], is_first[:, 0])
        carry = (jnp.asarray(initial[0])[None], jnp.asarray(initial[1])[None])
        beliefs, final = unroll(params, carry, lidar, reward, is_first)
        hidden = np.stack([a[1][0] for a in after[steps]])
        cells = np.stack([a[0][0] for a in after[steps]])
        np.testing.assert_allclose(beliefs[:, 0], hidden, atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose(final[0][0], cells[-1], atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose(final[1][0], hidden[-1], atol=1e-5, rtol=1e-5)
        # ... and the policy on the unrolled beliefs picks the actions the actor took.
        mean, _ = jax.jit(networks.policy)(params, beliefs)
        np.testing.assert_allclose(embed_action(mean)[:, 0], actions[steps], atol=1e-5)

    # The unroll from a wrong state (zeros) mid-episode differs: the test can fail.
    lidar = jnp.asarray(np.stack([o["lidar"] for o in obs[4:12]])[:, None])
    reward = jnp.asarray(np.stack([o["prev_reward"] for o in obs[4:12]])[:, None])
    is_first = jnp.asarray((np.arange(4, 12) % 6 == 0)[:, None])
    wrong, _ = unroll(params, networks.initial_state(1), lidar, reward, is_first)
    hidden = np.stack([a[1][0] for a in after[4:12]])
    assert np.abs(np.asarray(wrong[0, 0]) - hidden[0]).max() > 1e-4
    # After the reset at step 6 the state no longer matters.
    np.testing.assert_allclose(wrong[2:, 0], hidden[2:], atol=1e-5, rtol=1e-5)


def test_actor_resets_its_state_at_each_episode_start(smoke):
    networks, params = smoke
    rng = np.random.default_rng(1)
    obs = [random_observation(rng) for _ in range(8)]
    actor = Actor(networks, params, seed=0, deterministic=True)
    a1, before1, _ = play(actor, obs[:4], episode_length=4)
    assert np.abs(before1[2][1]).max() > 0
    # A second episode with the same observations gives the same actions.
    a2, before2, _ = play(actor, obs[:4], episode_length=4)
    np.testing.assert_array_equal(a1, a2)
    assert all(np.array_equal(b, np.zeros_like(b)) for b in before2[0])


@pytest.mark.parametrize("preset,ablation", [("smoke", "MEDAL"), ("smoke", "-EDAL"),
                                             ("cpu", "MEDAL")])
def test_numpy_acting_step_equals_the_networks_torso_step_and_policy(preset, ablation,
                                                                     env_observations):
    """The actor's NumPy step is the networks' function: belief, carry, mean and stddev
    as Networks.torso_step and Networks.policy give them, over several steps."""
    networks = Networks(get_config(preset, ablation), ACTION_DIM)
    params = jax.device_get(networks.init(jax.random.PRNGKey(5)))
    # Larger weights than at initialisation, so that every nonlinearity is exercised.
    params = jax.tree.map(lambda x: x * 3.0 if x.ndim == 2 else x + 0.1, params)
    weights = acting_weights(networks, params)
    torso_step = jax.jit(networks.torso_step)
    policy = jax.jit(networks.policy)
    carry = networks.initial_state(1)
    np_carry = tuple(np.zeros((1, networks.config.core_size), np.float32) for _ in range(2))
    for observation in env_observations[:7]:
        carry, belief = torso_step(params, carry, observation["lidar"][None],
                                   observation["prev_reward"][None])
        mean, stddev = policy(params, belief)
        np_carry, np_belief, np_mean, np_stddev = acting_step(
            weights, networks.config.min_stddev, np_carry, observation["lidar"][None],
            observation["prev_reward"][None])
        np.testing.assert_allclose(np_belief, belief, atol=2e-5, rtol=1e-4)
        np.testing.assert_allclose(np_carry[0], carry[0], atol=2e-5, rtol=1e-4)
        np.testing.assert_allclose(np_mean, mean, atol=2e-5, rtol=1e-4)
        np.testing.assert_allclose(np_stddev, stddev, atol=2e-5, rtol=1e-4)
    assert np.abs(np_belief).max() > 0.05 and np.ptp(np_stddev) > 0


def test_an_actor_group_acts_as_its_actors_would_one_by_one(smoke):
    """Batched acting (ActorGroup) over worlds at different points of their episodes and
    of their action repeats: the same actions, states and replay as each actor alone."""
    networks, params = smoke
    networks = Networks(SMOKE.replace(action_repeat=3), ACTION_DIM)
    rng = np.random.default_rng(11)
    worlds, steps = 3, 14
    observations = [[random_observation(rng) for _ in range(steps)] for _ in range(worlds)]
    rewards = rng.integers(-1, 2, size=(worlds, steps)).astype(float)
    episode_lengths = (5, 7, 14)  # the worlds' episodes end at different steps

    def drive(select, actors, replays):
        out = []
        for i in range(steps):
            for w, actor in enumerate(actors):
                if i % episode_lengths[w] == 0:
                    actor.observe_first(dm_env.restart(observations[w][i]))
            actions = select([observations[w][i] for w in range(worlds)])
            for w, actor in enumerate(actors):
                nxt = observations[w][min(i + 1, steps - 1)]
                end = (i + 1) % episode_lengths[w] == 0
                step = (dm_env.truncation if end else dm_env.transition)(rewards[w][i], nxt)
                actor.observe(actions[w], step)
            out.append(np.stack(actions))
        return np.stack(out), replays

    def actors_and_replays():
        replays = [SequenceReplay(32, 4, SMOKE.core_size) for _ in range(worlds)]
        actors = [Actor(networks, params, adder=SequenceAdder(r), seed=20 + w)
                  for w, r in enumerate(replays)]
        return actors, replays

    alone, alone_replays = actors_and_replays()
    expected, expected_data = drive(
        lambda obs: [a.select_action(o) for a, o in zip(alone, obs)], alone, alone_replays)
    together, together_replays = actors_and_replays()
    group = ActorGroup(together)
    actions, data = drive(group.select_actions, together, together_replays)
    np.testing.assert_allclose(actions, expected, atol=1e-5)
    assert np.abs(np.diff(actions, axis=0)).max() > 1e-3  # it acted, and changed its mind
    for got, want in zip(data, expected_data):
        assert len(got) == len(want) > 0
        np.testing.assert_allclose(got._state[:len(got)], want._state[:len(want)], atol=1e-4)
        for field in ("action", "prev_reward", "reward", "discount", "behaviour_log_prob",
                      "acted"):
            np.testing.assert_allclose(got._data[field], want._data[field], atol=1e-4,
                                       err_msg=field)
    with pytest.raises(ValueError, match="observations: 2 given for 3 actors"):
        group.select_actions(observations[0][:2])
    with pytest.raises(ValueError, match="at least one actor"):
        ActorGroup([])


def test_sampled_actions_carry_their_log_probability_and_depend_on_the_seed(smoke):
    networks, params = smoke
    rng = np.random.default_rng(4)
    obs = [random_observation(rng) for _ in range(6)]
    replay = SequenceReplay(16, 6, SMOKE.core_size)
    actor = Actor(networks, params, adder=SequenceAdder(replay), seed=3)
    actions, _, _ = play(actor, obs, episode_length=6)
    raw = replay._data["action"][0]
    np.testing.assert_allclose(np.tanh(raw), actions, atol=1e-6)
    beliefs, _ = jax.jit(networks.unroll)(
        params, networks.initial_state(1), jnp.asarray(np.stack([o["lidar"] for o in obs]))[:, None],
        jnp.asarray(np.stack([o["prev_reward"] for o in obs]))[:, None],
        jnp.asarray((np.arange(6) == 0)[:, None]))
    mean, stddev = networks.policy(params, beliefs[:, 0])
    np.testing.assert_allclose(replay._data["behaviour_log_prob"][0],
                               losses.gaussian_log_prob(mean, stddev, raw), atol=1e-4)
    again, _, _ = play(Actor(networks, params, seed=3), obs, episode_length=6)
    other, _, _ = play(Actor(networks, params, seed=4), obs, episode_length=6)
    np.testing.assert_array_equal(actions, again)
    assert np.abs(actions - other).max() > 1e-3


# ------------------------------------------------------ 2. the sequence adder and replay
def test_adder_cuts_sequences_with_period_and_overlap():
    length, period, core = 6, 4, 3
    replay = SequenceReplay(capacity=100, length=length, core_size=core)
    adder = SequenceAdder(replay, period=period)
    rng = np.random.default_rng(0)
    episode = 5
    n = 22
    for i in range(n):
        obs = random_observation(rng)
        obs["prev_reward"] = np.float32(i)  # labels the step
        last = (i + 1) % episode == 0
        adder.add(obs, is_first=(i % episode == 0), state=np.full((2, core), i, np.float32),
                  action=np.full(5, i, np.float32), behaviour_log_prob=-float(i),
                  reward=float(i) + 0.5, discount=0.0 if last else 1.0)
    starts = list(range(0, n - length + 1, period))  # 0, 4, 8, 12, 16
    assert len(replay) == len(starts) == replay.inserted
    for k, start in enumerate(starts):
        steps = np.arange(start, start + length)
        np.testing.assert_array_equal(replay._data["prev_reward"][k], steps)
        np.testing.assert_array_equal(replay._data["reward"][k], steps + 0.5)
        np.testing.assert_array_equal(replay._data["action"][k][:, 0], steps)
        np.testing.assert_array_equal(replay._data["behaviour_log_prob"][k], -steps)
        np.testing.assert_array_equal(replay._state[k], np.full((2, core), start))
        np.testing.assert_array_equal(replay._data["is_first"][k], steps % episode == 0)
        np.testing.assert_array_equal(replay._data["discount"][k],
                                      ((steps + 1) % episode != 0).astype(np.float32))
    # Without a period the sequences do not overlap.
    replay2 = SequenceReplay(capacity=100, length=length, core_size=core)
    adder2 = SequenceAdder(replay2)
    for i in range(n):
        obs = random_observation(rng)
        obs["prev_reward"] = np.float32(i)
        adder2.add(obs, False, np.zeros((2, core)), np.zeros(5), 0.0, 0.0, 1.0)
    assert len(replay2) == n // length
    np.testing.assert_array_equal(replay2._data["prev_reward"][1], np.arange(6, 12))
    with pytest.raises(ValueError):
        SequenceAdder(replay2, period=length + 1)


def test_actor_writes_sequences_with_its_states_first_flags_and_discounts(smoke, unroll):
    networks, params = smoke
    rng = np.random.default_rng(2)
    length, period, episode = 8, 3, 5
    replay = SequenceReplay(capacity=64, length=length, core_size=SMOKE.core_size)
    actor = Actor(networks, params, adder=SequenceAdder(replay, period=period), seed=0,
                  )
    obs = [random_observation(rng) for _ in range(23)]
    rewards = np.arange(23, dtype=np.float32) / 10
    actions, before, _ = play(actor, obs, episode_length=episode, rewards=rewards)
    starts = list(range(0, len(obs) - length + 1, period))
    assert len(replay) == len(starts)
    for k, start in enumerate(starts):
        steps = np.arange(start, start + length)
        np.testing.assert_array_equal(replay._state[k], np.concatenate(before[start]))
        np.testing.assert_array_equal(replay._data["is_first"][k], steps % episode == 0)
        np.testing.assert_array_equal(replay._data["discount"][k],
                                      ((steps + 1) % episode != 0).astype(np.float32))
        np.testing.assert_array_equal(replay._data["reward"][k], rewards[steps])
        np.testing.assert_allclose(replay._data["lidar"][k],
                                   np.stack([obs[i]["lidar"] for i in steps]), atol=1e-3)
        np.testing.assert_array_equal(replay._data["avatar"][k],
                                      np.stack([obs[i]["avatar"] for i in steps]))
        # The stored action is the pre-tanh sample; the env got its tanh.
        np.testing.assert_allclose(np.tanh(replay._data["action"][k]), actions[steps],
                                   atol=1e-6)
    # The behaviour log-probability is that of the stored sample under the actor's policy.
    k = 1
    start = starts[k]
    lidar = jnp.asarray(replay._data["lidar"][k].astype(np.float32))[:, None]
    reward = jnp.asarray(replay._data["prev_reward"][k])[:, None]
    is_first = jnp.asarray(replay._data["is_first"][k])[:, None]
    carry = tuple(jnp.asarray(s)[None] for s in replay._state[k])
    beliefs, _ = unroll(params, carry, lidar, reward, is_first)
    mean, stddev = jax.jit(networks.policy)(params, beliefs)
    log_prob = losses.gaussian_log_prob(mean, stddev, replay._data["action"][k][:, None])
    np.testing.assert_allclose(log_prob[:, 0], replay._data["behaviour_log_prob"][k],
                               atol=2e-3)
    assert start > 0 and not replay._data["is_first"][k][0]


def test_replay_sampling_shapes_and_capacity_wraps():
    length, core, capacity = 4, 3, 3
    replay = SequenceReplay(capacity=capacity, length=length, core_size=core, seed=0)
    with pytest.raises(ValueError):
        replay.sample(2)
    rng = np.random.default_rng(0)
    for s in range(5):
        sequence = {name: np.zeros((length,) + shape, dtype)
                    for name, (shape, dtype) in FIELDS.items()}
        sequence["prev_reward"][:] = s
        sequence["lidar"][:] = rng.random((length, 14, 14, 9))
        replay.insert(sequence, np.full((2, core), s, np.float32))
        assert len(replay) == min(s + 1, capacity)
    assert replay.inserted == 5
    batch, state = replay.sample(7)
    assert set(batch) == set(FIELDS)
    for name, (shape, _) in FIELDS.items():
        assert batch[name].shape == (length, 7) + shape, name
    assert batch["lidar"].dtype == np.float32
    assert state.shape == (2, 7, core)
    # Only the newest `capacity` sequences remain (2, 3, 4); state and data stay paired.
    seen = set()
    for _ in range(20):
        batch, state = replay.sample(5)
        labels = batch["prev_reward"][0]
        assert set(labels.tolist()) <= {2.0, 3.0, 4.0}
        np.testing.assert_array_equal(state[0, :, 0], labels)
        np.testing.assert_array_equal(batch["prev_reward"], np.broadcast_to(labels, (length, 5)))
        seen |= set(labels.tolist())
    assert seen == {2.0, 3.0, 4.0}


# ---------------------------------------------------------------- learner fixtures
@pytest.fixture(scope="module")
def smoke_networks():
    return Networks(SMOKE, ACTION_DIM)


# ------------------------------------------------- 3. attention loss when alone / off
def test_attention_loss_zero_when_alone_and_attention_head_gets_no_gradient(smoke_networks):
    batch, state = synthetic_batch(SMOKE, seed=1, visible=0.0)
    learner = _learner(smoke_networks, FixedReplay(batch, state))
    before = jax.device_get(learner.state.params)
    metrics = jax.device_get(learner.step())
    assert float(metrics["attention_loss"]) == 0.0
    after = jax.device_get(learner.state.params)
    # Adam's first moment is (1 - b1) * gradient after one step: zero for the attention head.
    mu = learner.state.actor_opt[1][0].mu
    assert all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(mu["attention"]))
    assert any(np.any(np.asarray(x) != 0) for x in jax.tree.leaves(mu["torso"]))
    assert tree_equal(before["attention"], after["attention"])
    assert not tree_any_equal_leaf(before["policy"], after["policy"])

    # With a co-player in view the same batch gives a positive loss and a gradient.
    batch["avatar_visible"][:] = 1.0
    learner = _learner(smoke_networks, FixedReplay(batch, state))
    metrics = jax.device_get(learner.step())
    assert float(metrics["attention_loss"]) > 0.0
    mu = learner.state.actor_opt[1][0].mu
    assert all(np.any(np.asarray(x) != 0) for x in jax.tree.leaves(mu["attention"]))


def test_med_ablation_has_no_attention_loss_and_frozen_attention_head():
    config = get_config("smoke", "MED--")
    assert not config.attention
    networks = Networks(config, ACTION_DIM)
    batch, state = synthetic_batch(config, seed=2, visible=1.0)
    learner = _learner(networks, FixedReplay(batch, state))
    initial = jax.device_get(learner.state.params)
    for _ in range(3):
        metrics = jax.device_get(learner.step())
        assert float(metrics["attention_loss"]) == 0.0
    final = jax.device_get(learner.state.params)
    assert tree_equal(initial["attention"], final["attention"])
    assert not tree_any_equal_leaf(initial["torso"], final["torso"])


# ------------------------------------------------------ 4. each ablation's switches
def test_each_ablation_changes_only_its_switches():
    expected = {
        #         memory  coplayer  dropout          attention
        "MEDAL": ("lstm", "bot", "probabilistic", True),
        "ME-AL": ("lstm", "bot", "no", True),
        "MED--": ("lstm", "bot", "probabilistic", False),
        "-EDAL": ("mlp", "bot", "probabilistic", True),
        "M----": ("lstm", "none", "no", False),
    }
    assert set(expected) == set(ABLATIONS)
    for preset in PRESETS:
        base = get_config(preset, "MEDAL")
        base_fields = dataclasses.asdict(base)
        base_kwargs = base.task_kwargs()
        for ablation, (memory, coplayer, dropout, attention) in expected.items():
            config = get_config(preset, ablation)
            fields = dataclasses.asdict(config)
            assert fields.pop("ablation") == ablation
            assert fields == {k: v for k, v in base_fields.items() if k != "ablation"}
            assert (config.memory, config.attention) == (memory, attention)
            assert config.expert == (coplayer == "bot")
            kwargs = config.task_kwargs()
            assert kwargs["coplayer"] == coplayer and kwargs["dropout"] == dropout
            rest = lambda kw: {k: v for k, v in kw.items() if k not in ("coplayer", "dropout")}
            assert rest(kwargs) == rest(base_kwargs)
    with pytest.raises(ValueError):
        get_config("smoke", "MEDA-")


def _module_names(tree):
    """Every dict key on any path of a parameter tree."""
    names = set()
    for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]:
        names |= {getattr(k, "key", None) for k in path}
    return names


def _without(tree, names):
    if isinstance(tree, dict):
        return {k: _without(v, names) for k, v in tree.items() if k not in names}
    return tree.shape


def test_ablation_memory_core_and_parameter_tree():
    shapes = {}
    for ablation in ABLATIONS:
        config = get_config("smoke", ablation)
        networks = Networks(config, ACTION_DIM)
        shapes[ablation] = jax.eval_shape(networks.init, jax.random.PRNGKey(0))
    c = SMOKE
    for ablation, tree in shapes.items():
        assert set(tree) == {"torso", "policy", "critic", "attention"}
        names = _module_names(tree["torso"])
        if ablation == "-EDAL":
            assert "lstm" not in names and "mlp" in names
            kernels = [x.shape for p, x in jax.tree_util.tree_flatten_with_path(tree["torso"])[0]
                       if "mlp" in jax.tree_util.keystr(p) and x.ndim == 2]
            assert kernels == [(c.torso_sizes[2], c.core_size)]
        else:
            assert "lstm" in names and "mlp" not in names
        # Everything but the memory core is the same network.
        assert _without(tree, {"lstm", "mlp"}) == _without(shapes["MEDAL"], {"lstm", "mlp"})

    # The MLP core has no memory: a belief depends on the current step only.
    config = get_config("smoke", "-EDAL")
    networks = Networks(config, ACTION_DIM)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda x: rng.normal(size=x.shape).astype(x.dtype) * 0.3,
                          shapes["-EDAL"])
    batch, state = synthetic_batch(config, seed=0, batch_size=1, length=4)
    beliefs, _ = jax.jit(networks.unroll)(params, tuple(jnp.asarray(state)),
                                          batch["lidar"], batch["prev_reward"],
                                          batch["is_first"])
    lidar2 = batch["lidar"].copy()
    lidar2[0] = 0.0
    beliefs2, _ = jax.jit(networks.unroll)(params, tuple(jnp.asarray(state)), lidar2,
                                           batch["prev_reward"], batch["is_first"])
    np.testing.assert_array_equal(beliefs[1:], beliefs2[1:])
    assert not np.allclose(beliefs[0], beliefs2[0])


def test_ablation_task_kwargs_build_the_right_environment():
    from goalcycle_suite import suite
    for ablation, players in (("MEDAL", 2), ("M----", 1)):
        config = get_config("smoke", ablation)
        env = suite.load("goalcycle", config.task,
                         task_kwargs={"random": 0, **config.task_kwargs(),
                                      "episode_length": 3})
        env.reset()
        assert len(env.task.snapshot(env.physics).players) == players, ablation
        env.close()


# ---------------------------------------- 5. the AVATAR reading is never a network input
def test_avatar_is_not_an_input_of_the_actor(smoke):
    networks, params = smoke
    rng = np.random.default_rng(5)
    obs = [random_observation(rng) for _ in range(10)]
    other = [{**o, "avatar": rng.normal(size=3).astype(np.float32) * 9,
              "avatar_visible": np.float32(1 - o["avatar_visible"])} for o in obs]
    for deterministic in (True, False):
        runs = []
        for observations in (obs, other):
            actor = Actor(networks, params, seed=7, deterministic=deterministic,
                          )
            runs.append(play(actor, observations, episode_length=6))
        np.testing.assert_array_equal(runs[0][0], runs[1][0])
        for a, b in zip(runs[0][2], runs[1][2]):
            np.testing.assert_array_equal(a[0], b[0])
            np.testing.assert_array_equal(a[1], b[1])
    # Whereas the LIDAR is an input.
    changed = [{**o, "lidar": o["lidar"][::-1].copy()} for o in obs]
    actor = Actor(networks, params, seed=7, deterministic=True)
    actor_ref = Actor(networks, params, seed=7, deterministic=True)
    assert not np.array_equal(play(actor, changed, 6)[0], play(actor_ref, obs, 6)[0])


def test_avatar_changes_only_the_attention_loss_in_the_learner(smoke_networks):
    batch, state = synthetic_batch(SMOKE, seed=3, visible=1.0)
    moved = {**batch, "avatar": batch["avatar"] + 3.0}
    results = []
    for b in (batch, moved):
        learner = _learner(smoke_networks, FixedReplay(b, state), seed=4)
        results.append((jax.device_get(learner.step()), jax.device_get(learner.state)))
    (m1, s1), (m2, s2) = results
    assert float(m1["attention_loss"]) != float(m2["attention_loss"])
    for key in ("policy_loss", "critic_loss", "q_mean", "target_mean", "temperature",
                "kl_mean", "kl_stddev"):
        assert float(m1[key]) == float(m2[key]), key
    # The critic (its own optimiser, stop-gradient belief input) is updated identically.
    assert tree_equal(s1.params["critic"], s2.params["critic"])
    assert not tree_equal(s1.params["attention"], s2.params["attention"])


# -------------------------------------------------------------------- 6. learner step
def test_learner_step_on_replay_and_target_update_period(smoke_networks, smoke):
    networks = smoke_networks
    config = SMOKE
    # Fill a real replay through an actor.
    replay = SequenceReplay(config.replay_capacity, config.unroll_length, config.core_size)
    rng = np.random.default_rng(6)
    actor = Actor(*smoke, adder=SequenceAdder(replay), seed=0)
    obs = [random_observation(rng, visible=float(i % 3 == 0)) for i in range(40)]
    play(actor, obs, episode_length=12, rewards=rng.random(40))
    assert len(replay) == 5
    learner = _learner(networks, replay, seed=0)
    initial = jax.device_get(learner.state)
    assert tree_equal(initial.params, initial.target_params)
    period = config.target_update_period
    assert period >= 3
    previous = initial.params
    for step in range(1, 2 * period + 1):
        metrics = jax.device_get(learner.step())
        assert learner.steps == step and int(learner.state.steps) == step
        state = jax.device_get(learner.state)
        for key, value in metrics.items():
            assert np.all(np.isfinite(value)), (step, key, value)
        for leaf in jax.tree.leaves(state.duals):
            assert np.all(np.isfinite(leaf))
        # Every part of the online network moves at every step.
        for part in ("torso", "policy", "critic", "attention"):
            assert not tree_equal(state.params[part], previous[part]), (step, part)
        previous = state.params
        if step % period == 0:
            assert tree_equal(state.target_params, state.params), step
        else:
            assert not tree_equal(state.target_params, state.params), step
            expected = initial.params if step < period else last_sync
            assert tree_equal(state.target_params, expected), step
        if step == period:
            last_sync = state.params
    # The published parameters are the online ones, as host arrays, after publish().
    assert tree_equal(learner.get_variables(), initial.params)
    learner.publish()
    assert tree_equal(learner.get_variables(), jax.device_get(learner.state.params))
    assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(learner.get_variables()))
    assert not tree_equal(jax.device_get(learner.state.duals), initial.duals)


def test_critic_loss_trains_the_torso_too(smoke, smoke_networks):
    networks, params = smoke
    batch, state = synthetic_batch(SMOKE, seed=8)
    carry = tuple(jnp.asarray(s) for s in state)
    targets = jnp.asarray(np.random.default_rng(0).normal(size=(SMOKE.unroll_length - 1,
                                                                 SMOKE.batch_size)))

    def critic_only(p):
        beliefs, _ = networks.unroll(p, carry, batch["lidar"], batch["prev_reward"],
                                     batch["is_first"])
        q = networks.critic(p, beliefs, embed_action(batch["action"]))
        return losses.critic_loss(q[:-1], targets)

    def attention_only(p):
        beliefs, _ = networks.unroll(p, carry, batch["lidar"], batch["prev_reward"],
                                     batch["is_first"])
        predicted = networks.attention(p, beliefs, embed_action(batch["action"]))
        return losses.attention_loss(predicted, batch["avatar"] / 16, batch["avatar_visible"])

    grads = jax.device_get(jax.jit(jax.grad(critic_only))(params))
    # The critic's loss reaches the shared encoder and LSTM (the actor optimiser applies
    # it there) as well as the critic head; it never touches the policy or attention heads.
    lstm = [g for path, g in jax.tree_util.tree_flatten_with_path(grads["torso"])[0]
            if "lstm" in jax.tree_util.keystr(path)]
    assert lstm and all(np.any(g != 0) for g in lstm)
    assert all(np.any(g != 0) for g in jax.tree.leaves(grads["critic"]))
    assert all(np.all(g == 0) for g in jax.tree.leaves(grads["policy"]))
    assert all(np.all(g == 0) for g in jax.tree.leaves(grads["attention"]))
    # Control: another head's loss does reach the torso through the same unroll.
    grads = jax.device_get(jax.jit(jax.grad(attention_only))(params))
    lstm = [g for path, g in jax.tree_util.tree_flatten_with_path(grads["torso"])[0]
            if "lstm" in jax.tree_util.keystr(path)]
    assert lstm and all(np.any(g != 0) for g in lstm)


# ------------------------------- 7. the optimised learner computes the plain formulation
def _random_params(networks, seed, scale=0.3):
    """Parameters with every weight and bias away from its initial value (zeros, ones)."""
    shapes = jax.eval_shape(networks.init, jax.random.PRNGKey(0))
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape).astype(np.float32)
                                              * scale), shapes)


def _plain_unroll(networks, params, carry, lidar, prev_reward, is_first):
    """The unroll as first written: Torso.core (nn.OptimizedLSTMCell) stepped by lax.scan."""
    from agent_mpo.networks import Torso
    variables = {"params": params["torso"]}
    torso = Torso(networks.config)
    encoded = torso.apply(variables, lidar, prev_reward, method=Torso.encode)

    def step(carry, inputs):
        encoded_t, first_t = inputs
        keep = (1.0 - first_t.astype(jnp.float32))[:, None]
        carry = jax.tree.map(lambda s: s * keep, carry)
        return torso.apply(variables, carry, encoded_t, method=Torso.core)

    final, beliefs = jax.lax.scan(step, carry, (encoded, is_first))
    return beliefs, final


def test_fused_lstm_unroll_matches_the_flax_cell_in_values_and_gradients():
    from agent_mpo.networks import lstm_weights
    config = SMOKE
    networks = Networks(config, ACTION_DIM)
    params = _random_params(networks, seed=11)
    t, b, size = 9, 3, config.core_size
    batch, _ = synthetic_batch(config, seed=12, batch_size=b, length=t)
    batch["is_first"][[2, 6], [1, 2]] = True
    rng = np.random.default_rng(13)
    carry = tuple(jnp.asarray(rng.normal(size=(b, size)).astype(np.float32)) for _ in range(2))
    weights = [jnp.asarray(rng.normal(size=s).astype(np.float32))
               for s in ((t, b, size), (b, size), (b, size))]

    def objective(unroll, params, carry):
        beliefs, (c, h) = unroll(networks, params, carry, batch["lidar"], batch["prev_reward"],
                                 batch["is_first"])
        return (jnp.sum(beliefs * weights[0]) + jnp.sum(c * weights[1])
                + jnp.sum(jnp.tanh(h) * weights[2]))

    fused = lambda networks, *args: networks.unroll(*args)
    plain_out = jax.jit(lambda p, s: _plain_unroll(networks, p, s, batch["lidar"],
                                                   batch["prev_reward"], batch["is_first"]))(
        params, carry)
    fused_out = jax.jit(lambda p, s: networks.unroll(p, s, batch["lidar"], batch["prev_reward"],
                                                     batch["is_first"]))(params, carry)
    for a, b_ in zip(jax.tree.leaves(plain_out), jax.tree.leaves(fused_out)):
        np.testing.assert_allclose(a, b_, atol=1e-5, rtol=1e-5)
    g_plain = jax.jit(jax.grad(functools.partial(objective, _plain_unroll), argnums=(0, 1)))(
        params, carry)
    g_fused = jax.jit(jax.grad(functools.partial(objective, fused), argnums=(0, 1)))(
        params, carry)
    for path, a in jax.tree_util.tree_flatten_with_path(g_plain)[0]:
        b_ = dict(jax.tree_util.tree_flatten_with_path(g_fused)[0])[path]
        scale = float(np.abs(a).max()) + 1e-6
        np.testing.assert_allclose(b_, a, atol=1e-5 * scale, rtol=1e-4,
                                   err_msg=jax.tree_util.keystr(path))
    # The gradient reaches every LSTM weight, the encoder and the initial state.
    assert all(np.any(np.asarray(g) != 0) for g in jax.tree.leaves((g_fused[0]["torso"],
                                                                   g_fused[1])))
    # The fused function reads OptimizedLSTMCell's own parameters (no copy to keep in sync).
    wx, wh, bias = lstm_weights(params["torso"]["memory"]["lstm"])
    assert wx.shape == (config.torso_sizes[-1], 4 * size) and wh.shape == (size, 4 * size)


def test_sampled_critic_matches_the_critic_on_each_sample():
    networks = Networks(SMOKE, ACTION_DIM)
    params = _random_params(networks, seed=21)
    rng = np.random.default_rng(22)
    n, t, b = 6, 5, 3
    belief = jnp.asarray(rng.normal(size=(t, b, SMOKE.core_size)).astype(np.float32))
    raw = jnp.asarray(rng.normal(size=(n, t, b, ACTION_DIM)).astype(np.float32))
    plain = jax.jit(networks.critic)(params, jnp.broadcast_to(belief, (n,) + belief.shape),
                                     embed_action(raw))
    # Chunks of 1, 2 and 4 states (the last padded) and one chunk of all 15.
    for rows in (1, 12, 24, 1024):
        q = jax.jit(functools.partial(networks.sampled_critic, rows_per_chunk=rows))(
            params, belief, raw)
        assert q.shape == (n, t, b)
        np.testing.assert_allclose(q, plain, atol=1e-5, rtol=1e-5)


def _plain_loss(networks):
    """The learner's loss as first written: (T, B)-shaped heads, the flax LSTM cell under
    lax.scan, and the target critic evaluated on all N samples at once."""
    config = networks.config
    n = config.num_samples

    def loss_fn(actor_params, critic_params, duals, target_params, batch, carry, key):
        params = {**actor_params, "critic": critic_params}
        beliefs, _ = _plain_unroll(networks, params, carry, batch["lidar"],
                                   batch["prev_reward"], batch["is_first"])
        target_beliefs, _ = _plain_unroll(networks, target_params, carry, batch["lidar"],
                                          batch["prev_reward"], batch["is_first"])
        target_beliefs = jax.lax.stop_gradient(target_beliefs)
        actions = batch["action"]
        embedded = embed_action(actions)
        target_mean, target_stddev = networks.policy(target_params, target_beliefs)
        samples = losses.gaussian_sample(key, target_mean, target_stddev, n)
        sampled_q = jax.lax.stop_gradient(networks.critic(
            target_params, jnp.broadcast_to(target_beliefs, (n,) + target_beliefs.shape),
            embed_action(samples)))
        v = sampled_q.mean(axis=0)
        q_taken_target = networks.critic(target_params, target_beliefs, embedded)
        log_rhos = (losses.gaussian_log_prob(target_mean, target_stddev, actions)
                    - batch["behaviour_log_prob"])
        targets = losses.retrace_targets(q_taken_target, v, batch["reward"],
                                         config.discount * batch["discount"], log_rhos,
                                         config.retrace_lambda)
        q_online = networks.critic(params, beliefs, embedded)
        critic_loss = losses.critic_loss(q_online[:-1], jax.lax.stop_gradient(targets))
        online_mean, online_stddev = networks.policy(params, beliefs)
        flat = lambda x: x.reshape((-1,) + x.shape[2:])
        policy_loss, stats = losses.mpo_loss(
            flat(online_mean), flat(online_stddev), flat(target_mean), flat(target_stddev),
            samples.reshape((n, -1, ACTION_DIM)), sampled_q.reshape((n, -1)), duals,
            config.epsilon, config.epsilon_mean, config.epsilon_stddev)
        if config.attention:
            predicted = networks.attention(params, beliefs, embedded)
            attention = losses.attention_loss(predicted, batch["avatar"] / config.attention_scale,
                                              batch["avatar_visible"])
        else:
            attention = jnp.zeros(())
        total = policy_loss + critic_loss + config.attention_weight * attention
        from agent_mpo.learner import learning_signal
        signal = learning_signal(flat(online_mean), samples.reshape((n, -1, ACTION_DIM)),
                                 sampled_q.reshape((n, -1)), q_online[:-1], targets,
                                 jnp.ones(targets.shape), batch["lidar"])
        return total, {"critic_loss": critic_loss, "policy_loss": policy_loss,
                       "attention_loss": attention, "q_mean": q_online.mean(),
                       "target_mean": targets.mean(), **stats, **signal}

    return loss_fn


@pytest.mark.parametrize("ablation", ["MEDAL", "-EDAL"])
def test_learner_loss_and_gradients_equal_the_plain_formulation(ablation):
    from agent_mpo.learner import _actor_part, make_loss
    config = get_config("smoke", ablation)
    networks = Networks(config, ACTION_DIM)
    params = _random_params(networks, seed=31)
    target = jax.tree.map(lambda x: x * 0.9 + 0.01, params)   # a target unlike the online net
    duals = losses.init_duals(ACTION_DIM, config.temperature_init, config.alpha_init)
    batch, state = synthetic_batch(config, seed=32)
    batch["avatar_visible"][::3] = 0.0
    carry = tuple(jnp.asarray(s) for s in state)
    args = (_actor_part(params), params["critic"], duals, target,
            jax.tree.map(jnp.asarray, batch), carry, jax.random.PRNGKey(33))
    results = []
    for loss_fn in (_plain_loss(networks), make_loss(networks)):
        grad_fn = jax.jit(jax.value_and_grad(loss_fn, argnums=(0, 1, 2), has_aux=True))
        (total, metrics), grads = grad_fn(*args)
        results.append(jax.device_get((total, metrics, grads)))
    (total0, metrics0, grads0), (total1, metrics1, grads1) = results
    np.testing.assert_allclose(total1, total0, rtol=1e-5, atol=1e-6)
    assert set(metrics0) == set(metrics1)
    for key in metrics0:
        np.testing.assert_allclose(metrics1[key], metrics0[key], rtol=1e-4, atol=1e-6,
                                   err_msg=key)
    flat0 = jax.tree_util.tree_flatten_with_path(grads0)[0]
    flat1 = dict(jax.tree_util.tree_flatten_with_path(grads1)[0])
    assert len(flat0) == len(flat1)
    for path, g0 in flat0:
        g1 = flat1[path]
        scale = float(np.abs(g0).max()) + 1e-8
        np.testing.assert_allclose(g1, g0, atol=1e-4 * scale, rtol=1e-3,
                                   err_msg=jax.tree_util.keystr(path))
    # Not a vacuous comparison: the losses and gradients are non-trivial.
    assert float(metrics0["critic_loss"]) > 0 and float(metrics0["attention_loss"]) > 0
    assert np.abs(np.asarray(grads0[0]["torso"]["encoder"]["linear_0"]["kernel"])).max() > 0
