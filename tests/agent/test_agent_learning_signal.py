"""The learning signal: tests that would have caught the shipped run's dead agent.

The toy is a corridor with a sparse, delayed reward whose best action lies at the bound
of tanh's range: the position x in [0, 1] starts uniformly in [0, 1), action[0] moves it
by SPEED * action[0] per step, and reaching 1 pays +1 and puts x back uniformly in
[0, 0.5). Driving at full speed (action[0] = 1) pays every 4-8 steps, about 8 per 48-step
episode; the initial policy, u ~ N(~0, 0.5), a = tanh(u), a random walk, gets about 0.5.
The LIDAR's distance channel holds x. An unbounded Gaussian mean in pre-tanh space runs off towards +inf here (every
sample then maps to a = 1 and the E-step has nothing to choose between: the shipped run's
failure); with MO-MPO's action penalisation the mean must stay where tanh still separates
samples while the return rises towards the optimum.

Below them, each piece of the fix alone: the action repeat, bootstrapping at the time
limit, burn-in, the penalty's gradient and the saturation diagnostic.
"""

from __future__ import annotations

import dm_env
import jax
import numpy as np
import pytest
from dm_env import specs

from agent_mpo.actor import Actor
from agent_mpo.config import get_config
from agent_mpo.networks import Networks
from agent_mpo.replay import make_adder
from tests.agent import learning_loop

jax.config.update("jax_platform_name", "cpu")

SPEED = 1.0 / 8.0
EPISODE = 48



class Corridor(dm_env.Environment):
    def __init__(self, seed: int = 0):
        self._rng = np.random.default_rng(seed)
        self._x, self._t = 0.0, 0

    def _observation(self, prev_reward):
        lidar = np.zeros((14, 14, 9), np.float32)
        lidar[7:, :, 4] = 1.0
        lidar[..., 5] = self._x
        return {"lidar": lidar, "prev_reward": np.float32(prev_reward),
                "avatar": np.zeros(3, np.float32), "avatar_visible": np.float32(0.0)}

    def reset(self):
        self._x, self._t = float(self._rng.uniform(0.0, 1.0)), 0
        return dm_env.restart(self._observation(0.0))

    def step(self, action):
        self._x = min(max(self._x + SPEED * float(action[0]), 0.0), 1.0)
        reward = 0.0
        if self._x >= 1.0 - 1e-9:
            reward, self._x = 1.0, float(self._rng.uniform(0.0, 1.0))
        self._t += 1
        if self._t >= EPISODE:
            return dm_env.truncation(reward, self._observation(reward))
        return dm_env.transition(reward, self._observation(reward))

    def observation_spec(self):
        return {"lidar": specs.Array((14, 14, 9), np.float32, "lidar"),
                "prev_reward": specs.Array((), np.float32, "prev_reward"),
                "avatar": specs.Array((3,), np.float32, "avatar"),
                "avatar_visible": specs.Array((), np.float32, "avatar_visible")}

    def action_spec(self):
        return specs.BoundedArray((5,), np.float64, -1.0, 1.0)


def mean_return(policy, episodes: int = 200, seed: int = 1) -> float:
    env, total = Corridor(seed), 0.0
    for _ in range(episodes):
        timestep = env.reset()
        while not timestep.last():
            timestep = env.step(policy())
            total += timestep.reward
    return total / episodes


OPTIMAL_RETURN = mean_return(lambda: np.ones(5))  # full speed: about 8


def corridor_config(**changes):
    """The smoke networks with the cpu preset's learning-signal fixes."""
    fixes = dict(action_penalty_epsilon=1e-3, action_penalty_bound=2.0,
                 bootstrap_time_limit=True, burn_in=4, discount=0.95, replay_capacity=512,
                 min_replay_size=8, batch_size=8, num_samples=16)
    return get_config("smoke").replace(**{**fixes, **changes})


def train(config, seed: int, env_steps: int, env=None):
    return learning_loop.train(config, env or Corridor(seed), seed, env_steps)


class Throttle(Corridor):
    """A dense bandit whose best action is the bound: reward action[0] every step, so Q
    grows with u until tanh flattens it. (Without the penalty the mean had not reached
    saturation within these 1,500 updates either: in the shipped run it drifted there over
    some 100,000 updates, in dimensions the critic hardly cared about.)"""

    def step(self, action):
        self._t += 1
        reward = float(action[0])
        make = dm_env.truncation if self._t >= 10 else dm_env.transition
        return make(reward, self._observation(reward))


@pytest.fixture(scope="module")
def penalised_run():
    return train(corridor_config(), seed=0, env_steps=3360)


def test_corridor_is_solved_with_the_best_action_at_the_bound(penalised_run):
    returns, _, learner = penalised_run
    assert returns[:5].mean() < 1.5, returns[:5]          # the initial policy gets nowhere
    late = returns[-10:].mean()
    assert late > 0.5 * OPTIMAL_RETURN, returns[-20:]
    metrics = {k: float(v) for k, v in learner.last_metrics.items()}
    assert all(np.isfinite(v) for v in metrics.values()), metrics


def test_action_penalisation_keeps_saturation_low(penalised_run):
    _, saturation, _ = penalised_run
    assert saturation.max() < 0.1, saturation.max()      # across the whole run


def test_saturation_stays_low_on_a_bandit_whose_best_action_is_the_bound():
    """With the penalty the mean stays below saturation across the run and still drives
    near the bound (tanh(2) = 0.96 of full throttle)."""
    returns, saturation, _ = train(corridor_config(), seed=0, env_steps=1500, env=Throttle())
    assert saturation.max() < 0.1, saturation.max()
    assert returns[-10:].mean() > 0.85 * 10, returns[-10:]


# ------------------------------------------------------------- the pieces, one at a time
def _observation(rng, prev_reward=0.0):
    return {"lidar": rng.random((14, 14, 9), dtype=np.float32),
            "prev_reward": np.float32(prev_reward),
            "avatar": rng.normal(size=3).astype(np.float32),
            "avatar_visible": np.float32(1.0)}


class _ListReplay:
    """Collects an adder's sequences (stands in for SequenceReplay)."""

    def __init__(self, length):
        self.length, self.sequences = length, []

    def insert(self, sequence, initial_state):
        self.sequences.append((sequence, initial_state))


@pytest.fixture(scope="module")
def smoke_params():
    networks = Networks(get_config("smoke"), 5)
    return networks.init(jax.random.PRNGKey(5))


def test_action_repeat_holds_the_action_and_sums_the_rewards(smoke_params):
    config = get_config("smoke").replace(action_repeat=3, discount=0.9, unroll_length=2)
    networks = Networks(config, 5)
    replay = _ListReplay(config.sequence_length)
    actor = Actor(networks, smoke_params, adder=make_adder(replay, config), seed=0)
    rng = np.random.default_rng(0)
    rewards = [1.0, 0.0, 2.0, 0.0, 0.0, 1.0]
    timestep = dm_env.restart(_observation(rng))
    actor.observe_first(timestep)
    actions = []
    for reward in rewards:
        action = actor.select_action(timestep.observation)
        actions.append(action)
        timestep = dm_env.transition(reward, _observation(rng, reward))
        actor.observe(action, timestep)
    # One decision every 3 steps: the same action is held in between.
    np.testing.assert_array_equal(actions[0], actions[2])
    np.testing.assert_array_equal(actions[3], actions[5])
    assert np.abs(actions[0] - actions[3]).max() > 1e-4
    (sequence, _), = replay.sequences
    # Stored rewards: discounted per environment step within the decision.
    np.testing.assert_allclose(sequence["reward"], [1.0 + 0.81 * 2.0, 0.81 * 1.0], rtol=1e-6)
    # What the second decision saw as its previous reward: the first window's plain sum.
    np.testing.assert_allclose(sequence["prev_reward"], [0.0, 3.0])
    assert config.decision_discount == pytest.approx(0.9 ** 3)


def test_time_limit_bootstraps_from_the_final_observation(smoke_params):
    rng = np.random.default_rng(1)
    for bootstrap in (True, False):
        config = get_config("smoke").replace(bootstrap_time_limit=bootstrap, unroll_length=4)
        networks = Networks(config, 5)
        replay = _ListReplay(config.sequence_length)
        actor = Actor(networks, smoke_params, adder=make_adder(replay, config), seed=0)
        observations = [_observation(rng) for _ in range(4)]
        timestep = dm_env.restart(observations[0])
        actor.observe_first(timestep)
        for i in range(3):
            action = actor.select_action(timestep.observation)
            ending = i == 2
            timestep = (dm_env.truncation if ending else dm_env.transition)(0.5, observations[i + 1])
            actor.observe(action, timestep)
        final_state = np.stack(actor.core_state)[:, 0]
        if not bootstrap:
            assert replay.sequences == []       # three steps: no sequence of four yet
            continue
        (sequence, _), = replay.sequences
        np.testing.assert_array_equal(sequence["acted"], [True, True, True, False])
        np.testing.assert_array_equal(sequence["discount"], [1, 1, 1, 0])
        np.testing.assert_array_equal(sequence["reward"], [0.5, 0.5, 0.5, 0.0])
        np.testing.assert_allclose(sequence["lidar"][3], observations[3]["lidar"], atol=1e-3)
        assert final_state.shape == (2, config.core_size)


def test_a_bootstrap_step_ends_the_trace_and_trains_no_q():
    """Retrace at the step before a bootstrap-only step is r + d v(final), whatever its
    stored action; and its Q takes no loss."""
    from agent_mpo import losses
    rng = np.random.default_rng(2)
    t, b = 5, 3
    q = rng.normal(size=(t, b)).astype(np.float32)
    v = rng.normal(size=(t, b)).astype(np.float32)
    r = rng.normal(size=(t, b)).astype(np.float32)
    d = np.full((t, b), 0.9, np.float32)
    d[2, 0] = 0.0                              # the bootstrap step's own discount
    log_rhos = np.zeros((t, b), np.float32)
    log_rhos[2, 0] = -1e30                     # what the learner writes where acted = 0
    targets = np.asarray(losses.retrace_targets(q, v, r, d, log_rhos, 0.95))
    assert targets[1, 0] == pytest.approx(r[1, 0] + 0.9 * v[2, 0], rel=1e-5)
    mask = np.ones((t - 1, b), np.float32)
    mask[2, 0] = 0.0
    online = targets + 1.0
    online[2, 0] += 100.0                      # a masked-out step cannot move the loss
    assert float(losses.critic_loss(online, targets, mask)) == pytest.approx(0.5, rel=1e-5)


def test_burn_in_refreshes_the_state_before_the_trained_steps():
    """The loss over burn_in + T steps equals the loss over the last T steps started from
    the state the burn-in unroll ends in."""
    from tests.agent.test_agent_core import synthetic_batch
    from agent_mpo import losses
    from agent_mpo.learner import _actor_part, make_loss
    burned = get_config("smoke").replace(burn_in=3)
    plain = get_config("smoke")
    networks, plain_networks = Networks(burned, 5), Networks(plain, 5)
    params = networks.init(jax.random.PRNGKey(7))
    target = jax.tree.map(lambda x: x * 0.9, params)
    duals = losses.init_duals(5, burned.temperature_init, burned.alpha_init)
    batch, state = synthetic_batch(burned, seed=3, length=burned.sequence_length)
    batch = jax.tree.map(jax.numpy.asarray, batch)
    carry = tuple(jax.numpy.asarray(s) for s in state)
    key = jax.random.PRNGKey(1)
    total, _ = make_loss(networks)(_actor_part(params), params["critic"], duals, target,
                                   batch, carry, key)
    head = {k: v[:3] for k, v in batch.items()}
    _, online_carry = networks.unroll(params, carry, head["lidar"], head["prev_reward"],
                                      head["is_first"])
    tail = {k: v[3:] for k, v in batch.items()}
    # The target torso burns in on its own parameters; with target == online in the
    # online part and different ones here the two carries differ, so compare with both.
    _, target_carry = networks.unroll(target, carry, head["lidar"], head["prev_reward"],
                                      head["is_first"])
    assert np.abs(np.asarray(online_carry[1]) - np.asarray(target_carry[1])).max() > 1e-4
    same_target = jax.tree.map(lambda x: x, params)
    total_same, _ = make_loss(networks)(_actor_part(params), params["critic"], duals,
                                        same_target, batch, carry, key)
    expected, _ = make_loss(plain_networks)(_actor_part(params), params["critic"], duals,
                                            same_target, tail, online_carry, key)
    np.testing.assert_allclose(total_same, expected, rtol=1e-5, atol=1e-6)
    assert abs(float(total) - float(total_same)) > 1e-6  # the target's burn-in counts


def test_action_penalty_pulls_an_out_of_bound_mean_back():
    """With every sample worth the same to the critic, the task's E-step is uniform and
    only the penalty objective moves the mean: towards the bound from outside it."""
    from agent_mpo import losses
    rng = np.random.default_rng(3)
    n, b, dim = 64, 8, 5
    mean = np.full((b, dim), 3.0, np.float32)
    stddev = np.full((b, dim), 0.5, np.float32)
    samples = (mean + stddev * rng.normal(size=(n, b, dim))).astype(np.float32)
    q = np.zeros((n, b), np.float32)
    duals = losses.init_duals(dim, action_penalisation=True)

    def mean_gradient(penalty_epsilon):
        loss = lambda m: losses.mpo_loss(m, stddev, mean, stddev, samples, q, duals,
                                         penalty_epsilon=penalty_epsilon,
                                         penalty_bound=2.0)[0]
        return np.asarray(jax.grad(loss)(jax.numpy.asarray(mean)))

    penalised, free = mean_gradient(1e-3), mean_gradient(0.0)
    # What the penalty adds lowers every mean under gradient descent; the task's uniform
    # weights alone only fit the samples' own noise (no direction on average).
    assert (penalised - free > 0).all()
    assert penalised.mean() > 5 * abs(free.mean())
    _, stats = losses.mpo_loss(mean, stddev, mean, stddev, samples, q, duals,
                               penalty_epsilon=1e-3, penalty_bound=2.0)
    assert float(stats["out_of_bound_samples"]) > 0.9


def test_saturation_diagnostic_counts_states_per_dimension():
    from agent_mpo.learner import learning_signal
    mean = np.zeros((10, 5), np.float32)
    mean[:3, 1] = 3.0      # tanh(3) = 0.995: saturated
    mean[:5, 4] = -2.0     # tanh(2) = 0.964: not
    samples = np.zeros((4, 10, 5), np.float32)
    lidar = np.zeros((2, 5, 14, 14, 9), np.float32)
    lidar[0, :, 7, 3, 3] = 1.0   # a co-player in one ray at the first time step
    signal = learning_signal(mean, samples, np.zeros((4, 10)), np.zeros((1, 10)),
                             np.ones((1, 10)), np.ones((1, 10)), lidar)
    assert float(signal["saturation/strafe"]) == pytest.approx(0.3)
    assert float(signal["saturation/jump"]) == 0.0
    assert float(signal["coplayer_in_lidar"]) == pytest.approx(0.5)
    assert float(signal["td_error"]) == pytest.approx(1.0)


def test_rate_limiter_keeps_samples_per_insert_within_its_buffer():
    from agent_mpo.replay import RateLimiter
    limiter = RateLimiter(samples_per_insert=4.0, min_size=2, buffer=8.0)
    assert not limiter.can_sample(size=1, inserted=1, batch_size=2)   # below min_size
    assert limiter.can_insert(size=1, inserted=1)                     # never blocks filling
    inserted, size = 2, 2
    for _ in range(8):                      # 4 x 2 inserted + buffer 8 = 16 samples
        assert limiter.can_sample(size, inserted, batch_size=2)
        limiter.sampled += 2
    assert not limiter.can_sample(size, inserted, batch_size=2)       # the learner waits
    assert limiter.can_insert(size, inserted)
    inserted, size = 6, 6                   # 4 x 6 = 24 owed: 24 + 4 - 16 > 8
    assert not limiter.can_insert(size, inserted)                     # the actor waits
    free = RateLimiter(samples_per_insert=0.0, min_size=2, buffer=0.0)
    free.sampled = 10 ** 6
    assert free.can_sample(2, 0, 2) and free.can_insert(10 ** 6, 10 ** 6)


def test_upper_bound_shaping_is_potential_based_and_only_while_the_expert_is_visible():
    import importlib.util
    import pathlib
    path = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "upper_bound.py"
    spec = importlib.util.spec_from_file_location("upper_bound", path)
    upper_bound = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(upper_bound)

    def observation(distance, visible=1.0):
        return {"avatar": np.array([distance, 0.0, 0.0], np.float32),
                "avatar_visible": np.float32(visible)}

    class Scripted(dm_env.Environment):
        """Distances 5, 3, 3 (hidden), 2 and rewards 0, 1, 0."""
        def __init__(self):
            self.observations = [observation(5), observation(3), observation(3, 0.0),
                                 observation(2)]
            self.rewards, self.t = [0.0, 1.0, 0.0], 0

        def reset(self):
            self.t = 0
            return dm_env.restart(self.observations[0])

        def step(self, action):
            self.t += 1
            return dm_env.transition(self.rewards[self.t - 1], self.observations[self.t])

        def observation_spec(self):
            return {}

        def action_spec(self):
            return specs.BoundedArray((5,), np.float64, -1.0, 1.0)

    env = upper_bound.ShapedTowardsExpert(Scripted(), gamma=0.9, scale=0.5)
    assert env.reset().observation["shaping_bonus"] == 0.0
    steps = [env.step(np.zeros(5)) for _ in range(3)]
    # The game's rewards stay as they are: the bonus travels beside them (never in the
    # previous-reward input): 0.5 * (0.9 * -3 - -5); then nothing (hidden), then nothing
    # (seen again only now).
    assert [t.reward for t in steps] == [0.0, 1.0, 0.0]
    assert [float(t.observation["shaping_bonus"]) for t in steps] == pytest.approx(
        [0.5 * (0.9 * -3.0 + 5.0), 0.0, 0.0])
