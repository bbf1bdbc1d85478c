"""Tests of the neural section: the attention-map probe (eval/attention_probe.py) on
synthetic features (no social neurons where nothing encodes the expert; the encoding
units where a few do, with the interventions behaving), the goal-neuron search
(eval/goal_neurons.py), and belief recording on a smoke checkpoint (eval/neural.py,
agent_mpo.actor.Actor.belief)."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from eval import attention_probe, goal_neurons, neural
from eval.common import PolicySpec, Settings


D = 64
INFORMATIVE = (3, 17, 40)


def synthetic(seed, n=6000, d=D, informative=(), strength=2.0):
    """Units with random scales and offsets; `informative` ones are +-strength (in units
    of their noise) with the label. Labels come in runs, like an episode's dropout."""
    rng = np.random.default_rng(seed)
    labels = (np.repeat(rng.integers(0, 2, n // 20), 20)).astype(np.int8)
    scale = rng.uniform(0.2, 3.0, d)
    features = rng.normal(size=(n, d)) * scale + rng.normal(0.0, 2.0, d)
    for u in informative:
        features[:, u] = scale[u] * (strength * (2 * labels - 1) + rng.normal(size=n))
    return features.astype(np.float32), labels


# ------------------------------------------------------------------ the probe
@pytest.mark.parametrize("seed", [0, 1])
def test_no_social_neurons_in_features_without_information_about_the_expert(seed):
    features, labels = synthetic(10 + seed, n=4000)
    labels = np.random.default_rng(seed).permutation(labels)  # unrelated to the features
    probe = attention_probe.fit_probe(features, labels, seed)
    assert probe.social == () and probe.social_mass == 0.0
    assert probe.attention.max() < 3.0 / D  # nothing singled out: near uniform 1/D
    assert abs(probe.accuracy["test"] - 0.5) < 0.05
    assert abs(probe.accuracy["all_replaced"] - 0.5) < 0.05


def test_the_probe_finds_the_units_that_encode_the_experts_presence():
    features, labels = synthetic(20, informative=INFORMATIVE)
    probe = attention_probe.fit_probe(features, labels, 0)
    assert probe.social and set(probe.social) <= set(INFORMATIVE)
    assert probe.social_mass > 0.5
    assert all(probe.attention[u] < 0.05 for u in range(D) if u not in INFORMATIVE)
    acc = probe.accuracy
    assert acc["test"] > 0.95
    assert acc["social_replaced"] < 0.6        # without the social neurons: chance
    assert acc["others_replaced"] > acc["test"] - 0.02  # the social neurons suffice
    assert acc["all_replaced"] < 0.6
    assert 0.45 < probe.chance < 0.55
    # logits() on raw features reproduces the test accuracy.
    _, test = attention_probe.split(len(labels), 0)
    predicted = np.argmax(probe.logits(features[test]), axis=1)
    assert np.mean(predicted == labels[test]) == pytest.approx(acc["test"])


def test_the_probe_is_deterministic_for_a_seed():
    features, labels = synthetic(30, n=1500, d=32, informative=(5,))
    a, b = (attention_probe.fit_probe(features, labels, 4) for _ in range(2))
    np.testing.assert_array_equal(a.attention, b.attention)
    assert a.accuracy == b.accuracy and a.social == b.social and a.social[0] == 5
    c = attention_probe.fit_probe(features, labels, 5)
    assert not np.array_equal(a.attention, c.attention)  # another split and draws
    summary = attention_probe.summarise_probes([a, c])
    assert summary["social_neuron_counts"][5] == 2 and summary["seeds"] == [4, 5]
    json.dumps(summary)


def test_the_objectives_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(200, 8)).astype(np.float32)
    onehot = np.eye(2)[rng.integers(0, 2, 200)]
    f = attention_probe.objective(z.astype(np.float64), onehot, 1e-2, 1e-2)
    x = rng.normal(0.0, 0.5, 8 * 3 + 2)
    _, grad = f(x)
    eps = 1e-6
    numeric = np.array([(f(x + eps * e)[0] - f(x - eps * e)[0]) / (2 * eps)
                        for e in np.eye(len(x))])
    np.testing.assert_allclose(grad, numeric, rtol=1e-4, atol=1e-7)


def test_probe_arguments_are_checked():
    features, labels = synthetic(0, n=100)
    with pytest.raises(ValueError, match="labels must be 0 or 1"):
        attention_probe.fit_probe(features, labels + 1)
    with pytest.raises(ValueError, match=r"must be \(N, D\) and \(N,\)"):
        attention_probe.fit_probe(features[:50], labels)
    with pytest.raises(ValueError, match="non-finite"):
        attention_probe.fit_probe(np.where(features > 3, np.nan, features), labels)
    with pytest.raises(ValueError, match="threshold=1.5"):
        attention_probe.fit_probe(features, labels, threshold=1.5)
    with pytest.raises(ValueError, match="train_fraction"):
        attention_probe.split(10, 0, 1.0)


# ------------------------------------------------------------------ goal neurons
def test_goal_neuron_search_by_variance_and_correlation():
    rng = np.random.default_rng(0)
    n = 3000
    inside = np.zeros(n, dtype=bool)
    for start in range(40, n, 150):
        inside[start:start + 30] = True
    features = rng.normal(size=(n, 12))
    features[:, 5] = 3.0 * inside + 0.5 * rng.normal(size=n)  # fires inside goals
    features[:, 9] *= 10.0                                      # loud, but unrelated
    features[:, 2] = 0.7                                        # constant
    episodes = np.repeat(np.arange(3), n // 3)
    found = goal_neurons.goal_neuron_search(features, inside, episodes)
    assert found["goal_neuron"] == 5 and found["goal_neuron_correlation"] > 0.85
    for u in (5, 9):
        assert found["correlation"][u] == pytest.approx(
            np.corrcoef(features[:, u], inside)[0, 1], abs=1e-9)
    assert found["top_by_variance"][0]["unit"] == 9
    assert abs(found["top_by_variance"][0]["correlation"]) < 0.1
    assert found["goal_neuron_variance_rank"] == 2
    assert np.isnan(found["correlation"][2])  # a constant unit has no correlation
    assert found["inside_share"] == pytest.approx(inside.mean())
    never = goal_neurons.goal_neuron_search(features, np.zeros(n, bool), episodes)
    assert never["goal_neuron"] is None and never["top_by_correlation"] == []


# ------------------------------------------------------------------ policies
def test_reference_policies_have_no_belief_state(tmp_path):
    result = neural.run(PolicySpec("reference", "remember", "follow-and-remember"),
                        Settings(progress=False), str(tmp_path))
    assert result.numbers == {"applicable": False, "reason": neural.NOT_APPLICABLE,
                              "policy": "follow-and-remember"}
    assert neural.NOT_APPLICABLE in result.markdown and result.figures == []
    assert not os.listdir(tmp_path)  # nothing was run or written


@pytest.fixture(scope="module")
def smoke_checkpoint(tmp_path_factory):
    """A freshly initialised smoke-preset agent saved as a checkpoint (no training)."""
    from agent_mpo import checkpoint
    from agent_mpo.config import get_config
    from agent_mpo.learner import init_state
    from agent_mpo.networks import Networks
    config = get_config("smoke")
    state = jax.jit(init_state, static_argnums=0)(Networks(config, 5), jax.random.PRNGKey(1))
    directory = str(tmp_path_factory.mktemp("smoke_agent"))
    checkpoint.save(directory, jax.device_get(state), config, {})
    return PolicySpec("checkpoint", directory, "smoke agent"), config


def test_beliefs_are_recorded_with_the_experts_presence(smoke_checkpoint):
    spec, config = smoke_checkpoint
    seed = Settings().seed_base + neural.SEED_OFFSET
    episode = neural.record_episode(spec, "four_goals", seed, 100, 37)
    beliefs, visible, inside = episode["beliefs"], episode["visible"], episode["inside"]
    assert beliefs.shape == (100, config.core_size) and beliefs.dtype == np.float32
    assert np.isfinite(beliefs).all() and beliefs.std(axis=0).max() > 1e-3
    # The expert is visible in states 0..37 and gone from state 38 on.
    np.testing.assert_array_equal(visible, np.arange(100) <= 37)
    assert inside.shape == (100,) and set(np.unique(inside)) <= set(range(-1, 4))
    again = neural.record_episode(spec, "four_goals", seed, 100, 37)
    np.testing.assert_array_equal(again["beliefs"], beliefs)  # deterministic


def test_the_section_runs_on_a_smoke_checkpoint(smoke_checkpoint, tmp_path):
    spec, config = smoke_checkpoint
    settings = Settings(workers=1, progress=False, recordings_per_section=1)
    result = neural.run(spec, settings, str(tmp_path), episodes=2, episode_length=100,
                        probe_seeds=2)
    n = result.numbers
    assert n["applicable"] and n["steps"] == 200 and n["probe"]["units"] == config.core_size
    assert n["probe"]["train_size"] == 140 and n["probe"]["test_size"] == 60
    assert len(n["attention"]) == config.core_size
    assert n["dropout_steps"] == [neural.dropout_step_for(s, 100) for s in
                                  (n["seeds"][0], n["seeds"][0] + 1)]
    json.dumps(n)
    assert {os.path.basename(f).split("_", 3)[-1] for f in result.figures} >= {
        "attention.png", "accuracy.png", "social_neuron.png"}
    for path in result.figures + result.recordings:
        assert os.path.getsize(tmp_path / path) > 1000, path
    assert len(result.recordings) == 1
    # 16 units: the uniform weight 1/16 is above the paper's threshold, and the report says so.
    assert not n["probe"]["threshold_above_uniform"]
    assert "does not single units out" in result.markdown


@pytest.mark.parametrize("ablation", ["MEDAL", "-EDAL"])
def test_actor_belief_is_the_torso_output_of_the_last_step(ablation):
    from agent_mpo.actor import Actor
    from agent_mpo.config import get_config
    from agent_mpo.networks import Networks
    import dm_env
    config = get_config("smoke", ablation=ablation)
    networks = Networks(config, 5)
    params = jax.jit(networks.init)(jax.random.PRNGKey(0))
    torso_step = jax.jit(networks.torso_step)
    actor = Actor(networks, params, deterministic=True)
    rng = np.random.default_rng(0)
    observations = [{"lidar": rng.random((14, 14, 9), dtype=np.float32),
                     "prev_reward": np.float32(i % 2)} for i in range(3)]
    actor.observe_first(dm_env.restart(observations[0]))
    assert actor.belief is None
    carry = networks.initial_state(1)
    for obs in observations:
        actor.select_action(obs)
        carry, expected = torso_step(params, carry, obs["lidar"][None],
                                     obs["prev_reward"][None])
        # NumPy acting against the XLA networks: the tolerance of test_agent_core's check.
        np.testing.assert_allclose(actor.belief, np.asarray(expected[0]), rtol=1e-4, atol=2e-5)
    assert actor.belief.shape == (config.core_size,)
    actor.observe_first(dm_env.restart(observations[0]))
    assert actor.belief is None  # a new episode has no belief yet
