"""Tests of agent_mpo.losses (fast, CPU)."""

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agent_mpo import losses
from agent_mpo.config import MPOConfig

jax.config.update("jax_platform_name", "cpu")


# Jitted once per shape: eager op-by-op dispatch would dominate the run time.
def _jgrad(fn, **kw):
    return jax.jit(jax.grad(fn, **kw))


_mpo = jax.jit(losses.mpo_loss, static_argnames=("per_dim_constraining",))


def _rng(seed=0):
    return np.random.default_rng(seed)


def _duals(temperature=MPOConfig.temperature_init, alpha=MPOConfig.alpha_init, d=2):
    return losses.init_duals(d, temperature_init=temperature, alpha_init=alpha)


# ----------------------------------------------------------------- Gaussians
def test_gaussian_log_prob_and_kl_scalar_by_hand():
    # p = N(0, 1), q = N(1, 2**2), one action dimension.
    lp = losses.gaussian_log_prob(jnp.array([1.0]), jnp.array([2.0]), jnp.array([0.0]))
    np.testing.assert_allclose(lp, -0.5 * np.log(2 * np.pi) - np.log(2.0) - 1 / 8, rtol=1e-6)
    kl = losses.gaussian_kl(jnp.array([0.0]), jnp.array([1.0]), jnp.array([1.0]), jnp.array([2.0]))
    # log(2/1) + (1 + (0-1)^2) / (2 * 4) - 1/2
    np.testing.assert_allclose(kl, np.log(2.0) + 0.25 - 0.5, rtol=1e-6)
    assert kl.shape == ()


def test_gaussian_against_distrax():
    r = _rng(1)
    b, d = 5, 4
    m1, m2 = (r.normal(size=(2, b, d))).astype(np.float32)
    s1, s2 = r.uniform(0.2, 2.0, size=(2, b, d)).astype(np.float32)
    x = (r.normal(size=(7, b, d)) * 2.0).astype(np.float32)
    p = distrax.MultivariateNormalDiag(m1, s1)
    q = distrax.MultivariateNormalDiag(m2, s2)
    np.testing.assert_allclose(
        losses.gaussian_log_prob(m1, s1, x), p.log_prob(x), rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(
        losses.gaussian_kl(m1, s1, m2, s2), p.kl_divergence(q), rtol=1e-5, atol=1e-6
    )
    per_dim = losses.gaussian_kl(m1, s1, m2, s2, per_dim=True)
    assert per_dim.shape == (b, d)
    np.testing.assert_allclose(
        per_dim, distrax.Normal(m1, s1).kl_divergence(distrax.Normal(m2, s2)), rtol=1e-5, atol=1e-6
    )


def test_decoupled_kls():
    r = _rng(2)
    om, tm = r.normal(size=(3, 2)), r.normal(size=(3, 2))
    os_, ts = r.uniform(0.3, 1.5, (3, 2)), r.uniform(0.3, 1.5, (3, 2))
    kl_mean, kl_std = losses.decoupled_kls(om, os_, tm, ts)
    assert kl_mean.shape == kl_std.shape == (3, 2)
    np.testing.assert_allclose(kl_mean, 0.5 * (tm - om) ** 2 / ts**2, rtol=1e-5)
    np.testing.assert_allclose(
        kl_std, np.log(os_ / ts) + ts**2 / (2 * os_**2) - 0.5, rtol=1e-4, atol=1e-7
    )
    kl_mean_sum, kl_std_sum = losses.decoupled_kls(om, os_, tm, ts, per_dim=False)
    np.testing.assert_allclose(kl_mean_sum, kl_mean.sum(-1), rtol=1e-6)
    np.testing.assert_allclose(kl_std_sum, kl_std.sum(-1), rtol=1e-6)


def test_gaussian_sample_shape_and_moments():
    mean = jnp.array([[1.0, -2.0], [0.0, 3.0]])
    std = jnp.array([[0.5, 2.0], [1.0, 0.1]])
    x = losses.gaussian_sample(jax.random.PRNGKey(0), mean, std, 20000)
    assert x.shape == (20000, 2, 2)
    np.testing.assert_allclose(x.mean(0), mean, atol=0.05)
    np.testing.assert_allclose(x.std(0), std, rtol=0.03)


# --------------------------------------------------------------------- duals
def test_init_duals_values():
    duals = losses.init_duals(3)
    assert duals.log_temperature.shape == ()
    assert duals.log_alpha_mean.shape == duals.log_alpha_stddev.shape == (3,)
    t, am, asd = losses.dual_values(duals)
    np.testing.assert_allclose(t, 0.325, rtol=1e-6)
    np.testing.assert_allclose(am, np.ones(3), rtol=1e-6)
    np.testing.assert_allclose(asd, np.ones(3), rtol=1e-6)
    assert losses.init_duals(3, per_dim_constraining=False).log_alpha_mean.shape == (1,)
    clipped = losses.clip_duals(duals._replace(log_temperature=jnp.array(-50.0)))
    assert float(clipped.log_temperature) == losses.MIN_LOG_TEMPERATURE
    # A pytree: jax.tree maps over it.
    assert len(jax.tree_util.tree_leaves(duals)) == 3


# ------------------------------------------------------------------- MPO loss
def _policy_inputs(seed=0, n=8, b=4, d=2):
    r = _rng(seed)
    tm = r.normal(size=(b, d)).astype(np.float32)
    ts = r.uniform(0.3, 1.0, (b, d)).astype(np.float32)
    actions = (tm + ts * r.normal(size=(n, b, d))).astype(np.float32)
    q = r.normal(size=(n, b)).astype(np.float32)
    return tm, ts, actions, q


def test_estep_weights_and_temperature_loss_by_hand():
    q = np.array([[1.0], [2.0], [3.0]], np.float32)  # N=3, B=1
    temp, eps = 0.5, 0.1
    d = 1
    mean = np.zeros((1, d), np.float32)
    std = np.ones((1, d), np.float32)
    actions = np.array([[[-1.0]], [[0.0]], [[1.0]]], np.float32)
    duals = _duals(temperature=temp, d=d)
    _, stats = _mpo(mean, std, mean, std, actions, q, duals, epsilon=eps)
    z = q[:, 0] / temp
    w = np.exp(z - z.max()) / np.exp(z - z.max()).sum()
    lse = z.max() + np.log(np.exp(z - z.max()).sum())
    expected_temp_loss = temp * eps + temp * (lse - np.log(3.0))
    np.testing.assert_allclose(stats["loss_temperature"], expected_temp_loss, rtol=1e-5)
    np.testing.assert_allclose(stats["temperature"], temp, rtol=1e-6)
    # Weights enter through the policy loss: online == target here, so
    # loss_policy = -2 * sum_i w_i log N(a_i; 0, 1).
    logp = -0.5 * actions[:, 0, 0] ** 2 - 0.5 * np.log(2 * np.pi)
    np.testing.assert_allclose(stats["loss_policy"], -2 * np.sum(w * logp), rtol=1e-5)
    np.testing.assert_allclose(stats["weights_entropy"], -np.sum(w * np.log(w)), rtol=1e-5)
    np.testing.assert_allclose(stats["weights_ess"], 1 / np.sum(w**2), rtol=1e-5)
    np.testing.assert_allclose(
        stats["kl_q_rel"], (np.log(3) + np.sum(w * np.log(w))) / eps, rtol=1e-4
    )
    # Online == target: no KL.
    assert float(stats["kl_mean"]) == 0.0 and float(stats["kl_stddev"]) == 0.0
    assert float(stats["loss_kl"]) == 0.0
    # loss_alpha = sum_d alpha_d * (eps_d - 0).
    np.testing.assert_allclose(
        stats["loss_alpha"], MPOConfig.epsilon_mean + MPOConfig.epsilon_stddev, rtol=1e-5
    )
    total = (
        stats["loss_policy"] + stats["loss_kl"] + stats["loss_alpha"] + stats["loss_temperature"]
    )
    np.testing.assert_allclose(stats["loss"], total, rtol=1e-6)


def test_mpo_loss_matches_acme_formula_in_numpy():
    """Whole loss vs a float64 numpy transcription of Acme's decoupled MPO."""
    tm, ts, actions, q = _policy_inputs(seed=9, n=6, b=5, d=3)
    om, os_ = tm + 0.05, ts * 1.1
    temp, alpha = 0.4, np.array([0.5, 1.0, 2.0])
    duals = losses.MPODuals(
        jnp.float32(losses.inverse_softplus(temp)),
        jnp.asarray([losses.inverse_softplus(a) for a in alpha], jnp.float32),
        jnp.asarray([losses.inverse_softplus(a) for a in alpha[::-1]], jnp.float32),
    )
    eps, eps_m, eps_s = 0.02, 0.024, 7e-5
    loss, stats = _mpo(om, os_, tm, ts, actions, q, duals, eps, eps_m, eps_s)

    x64 = lambda a: np.asarray(a, np.float64)
    om, os_, tm, ts, actions, q = map(x64, (om, os_, tm, ts, actions, q))
    z = q / temp
    zmax = z.max(0)
    lse = zmax + np.log(np.exp(z - zmax).sum(0))
    w = np.exp(z - lse)
    loss_temp = temp * (eps + np.mean(lse) - np.log(q.shape[0]))

    def logp(m, sd):
        return np.sum(-0.5 * ((actions - m) / sd) ** 2 - np.log(sd) - 0.5 * np.log(2 * np.pi), -1)

    loss_pol = -np.mean(np.sum(w * logp(om, ts), 0)) - np.mean(np.sum(w * logp(tm, os_), 0))
    kl_m = np.mean(0.5 * (tm - om) ** 2 / ts**2, 0)  # [D]
    kl_s = np.mean(np.log(os_ / ts) + ts**2 / (2 * os_**2) - 0.5, 0)
    loss_kl = np.sum(alpha * kl_m) + np.sum(alpha[::-1] * kl_s)
    loss_alpha = np.sum(alpha * (eps_m - kl_m)) + np.sum(alpha[::-1] * (eps_s - kl_s))
    np.testing.assert_allclose(stats["loss_temperature"], loss_temp, rtol=1e-5)
    np.testing.assert_allclose(stats["loss_policy"], loss_pol, rtol=1e-5)
    np.testing.assert_allclose(stats["loss_kl"], loss_kl, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(stats["loss_alpha"], loss_alpha, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(loss, loss_temp + loss_pol + loss_kl + loss_alpha, rtol=1e-5)
    np.testing.assert_allclose(stats["kl_mean"], kl_m.sum(), rtol=1e-4)
    np.testing.assert_allclose(stats["kl_stddev"], kl_s.sum(), rtol=1e-3)
    np.testing.assert_allclose(stats["alpha_mean"], alpha.mean(), rtol=1e-5)


def test_mstep_mean_gradient_points_to_best_sample():
    tm, ts, actions, q = _policy_inputs(seed=3, n=16, b=1, d=3)
    best = int(np.argmax(q[:, 0]))
    q = q.copy()
    q[best, 0] += 5.0  # one clearly best sample
    duals = _duals(temperature=0.05, d=3)
    grad = _jgrad(lambda m: _mpo(m, ts, tm, ts, actions, q, duals)[0])(jnp.asarray(tm))
    step = -np.asarray(grad)[0]
    direction = actions[best, 0] - tm[0]
    # Descent moves the mean toward the best sample, in every coordinate ...
    assert step @ direction > 0
    np.testing.assert_array_equal(np.sign(step), np.sign(direction))
    # ... and, preconditioned by sigma^2, exactly along a_best - mu.
    pre = step * ts[0] ** 2
    cos = pre @ direction / (np.linalg.norm(pre) * np.linalg.norm(direction))
    assert cos > 0.999
    # At online == target the KL penalty (and its gradient) is zero, so the
    # mean gradient is exactly -(a_best - mu) / sigma^2 (weight ~ 1 on best).
    np.testing.assert_allclose(step, direction / ts[0] ** 2, rtol=1e-3, atol=1e-4)


def test_kl_penalty_zero_when_online_equals_target():
    tm, ts, actions, q = _policy_inputs(seed=4)
    _, stats = _mpo(tm, ts, tm, ts, actions, q, _duals())
    assert float(stats["loss_kl"]) == 0.0
    _, stats = _mpo(tm + 0.1, ts * 1.1, tm, ts, actions, q, _duals())
    assert float(stats["loss_kl"]) > 0.0
    assert float(stats["kl_mean"]) > 0.0 and float(stats["kl_stddev"]) > 0.0


def test_gradient_separation_between_policy_and_duals():
    tm, ts, actions, q = _policy_inputs(seed=5)
    om, os_ = tm + 0.2, ts * 1.3  # online != target so every term is active
    duals = _duals(temperature=0.7, alpha=2.0)

    def stat(name, policy, duals_):
        return _mpo(policy[0], policy[1], tm, ts, actions, q, duals_)[1][name]

    policy = (jnp.asarray(om), jnp.asarray(os_))
    policy_part = lambda p, du: stat("loss_policy", p, du) + stat("loss_kl", p, du)
    dual_part = lambda p, du: stat("loss_temperature", p, du) + stat("loss_alpha", p, du)
    # Policy terms give no gradient to the duals ...
    g = _jgrad(policy_part, argnums=1)(policy, duals)
    for leaf in jax.tree_util.tree_leaves(g):
        np.testing.assert_array_equal(leaf, 0.0)
    # ... but do to the policy.
    g = _jgrad(policy_part, argnums=0)(policy, duals)
    assert all(np.abs(leaf).sum() > 0 for leaf in g)
    # Dual terms give no gradient to the policy ...
    g = _jgrad(dual_part, argnums=0)(policy, duals)
    for leaf in jax.tree_util.tree_leaves(g):
        np.testing.assert_array_equal(leaf, 0.0)
    # ... but do to every dual.
    g = _jgrad(dual_part, argnums=1)(policy, duals)
    assert all(np.abs(leaf).sum() > 0 for leaf in jax.tree_util.tree_leaves(g))
    # The total loss' gradient splits exactly into the two parts.
    total = lambda p, du: _mpo(p[0], p[1], tm, ts, actions, q, du)[0]
    g_tot = _jgrad(total, argnums=(0, 1))(policy, duals)
    g_pol = _jgrad(policy_part, argnums=0)(policy, duals)
    g_dual = _jgrad(dual_part, argnums=1)(policy, duals)
    for a, b in zip(jax.tree_util.tree_leaves(g_tot), jax.tree_util.tree_leaves((g_pol, g_dual))):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    # Q values and sampled actions are constants.
    gq = _jgrad(lambda qq, aa: _mpo(om, os_, tm, ts, aa, qq, duals)[0], argnums=(0, 1))(
        jnp.asarray(q), jnp.asarray(actions)
    )
    for leaf in gq:
        np.testing.assert_array_equal(leaf, 0.0)


def test_alpha_dual_gradient_sign():
    tm, ts, actions, q = _policy_inputs(seed=6)
    duals = _duals()
    far = (tm + 1.0, ts * 3.0)  # KLs far above their bounds

    def alpha_grad(policy):
        return _jgrad(lambda du: _mpo(policy[0], policy[1], tm, ts, actions, q, du)[0])(duals)

    g = alpha_grad(far)
    assert np.all(np.asarray(g.log_alpha_mean) < 0)  # descent raises alpha
    assert np.all(np.asarray(g.log_alpha_stddev) < 0)
    g = alpha_grad((tm, ts))  # KL = 0 < bound
    assert np.all(np.asarray(g.log_alpha_mean) > 0)  # descent lowers alpha
    assert np.all(np.asarray(g.log_alpha_stddev) > 0)


@pytest.mark.parametrize("eps,sign", [(10.0, 1.0), (1e-6, -1.0)])
def test_temperature_gradient_sign(eps, sign):
    tm, ts, actions, q = _policy_inputs(seed=7, n=16)
    q = q * 3.0
    duals = _duals(temperature=1.0)

    def loss_t(du):
        return _mpo(tm, ts, tm, ts, actions, q, du, epsilon=eps)[0]

    g = float(_jgrad(loss_t)(duals).log_temperature)
    # Large KL budget: gradient > 0 so descent lowers the temperature (greedier
    # weights); small budget: gradient < 0 so descent raises it.
    assert np.sign(g) == sign
    # Exactly: dL/d(eta) = eps - mean_b KL(w_b || uniform); d(eta)/dp = sigmoid.
    _, stats = _mpo(tm, ts, tm, ts, actions, q, duals, epsilon=eps)
    kl_q = float(stats["kl_q_rel"]) * eps
    sig = float(jax.nn.sigmoid(duals.log_temperature))
    np.testing.assert_allclose(g, (eps - kl_q) * sig, rtol=1e-3, atol=1e-6)


def test_not_per_dim_and_leading_batch_dims():
    tm, ts, actions, q = _policy_inputs(seed=8, n=5, b=6, d=2)
    om, os_ = tm + 0.1, ts * 1.2
    du = losses.init_duals(2, per_dim_constraining=False)
    loss, stats = _mpo(om, os_, tm, ts, actions, q, du, per_dim_constraining=False)
    assert loss.shape == ()
    # With unit alphas the summed and per-dim KL penalties coincide.
    _, stats_pd = _mpo(om, os_, tm, ts, actions, q, _duals(d=2))
    np.testing.assert_allclose(stats["loss_kl"], stats_pd["loss_kl"], rtol=1e-5)
    # [T, B, D] inputs are flattened: same result as [T*B, D].
    loss_tb, _ = _mpo(
        om.reshape(2, 3, 2),
        os_.reshape(2, 3, 2),
        tm.reshape(2, 3, 2),
        ts.reshape(2, 3, 2),
        actions.reshape(5, 2, 3, 2),
        q.reshape(5, 2, 3),
        _duals(d=2),
    )
    loss_flat, _ = _mpo(om, os_, tm, ts, actions, q, _duals(d=2))
    np.testing.assert_allclose(loss_tb, loss_flat, rtol=1e-6)
    jax.jit(losses.mpo_loss)(om, os_, tm, ts, actions, q, _duals(d=2))


# -------------------------------------------------------------------- Retrace
def _retrace_reference(q, v, r, d, log_rhos, lam):
    """Plain loop: G_{T-2} = r_{T-2} + d_{T-2} v_{T-1};
    G_t = r_t + d_t (v_{t+1} - c_{t+1} q_{t+1} + c_{t+1} G_{t+1})."""
    t_len, b = q.shape
    c = lam * np.minimum(1.0, np.exp(log_rhos))
    g = np.zeros((t_len - 1, b))
    for j in range(b):
        g[t_len - 2, j] = r[t_len - 2, j] + d[t_len - 2, j] * v[t_len - 1, j]
        for t in range(t_len - 3, -1, -1):
            g[t, j] = r[t, j] + d[t, j] * (
                v[t + 1, j] - c[t + 1, j] * q[t + 1, j] + c[t + 1, j] * g[t + 1, j]
            )
    return g


def _retrace_munos(q, v, r, d, log_rhos, lam):
    """Munos et al. form: G_t = q_t + sum_s (prod_{j=t+1}^s d_{j-1} c_j) delta_s."""
    t_len, b = q.shape
    c = lam * np.minimum(1.0, np.exp(log_rhos))
    g = np.zeros((t_len - 1, b))
    for j in range(b):
        for t in range(t_len - 1):
            total, coef = q[t, j], 1.0
            for s in range(t, t_len - 1):
                if s > t:
                    coef *= d[s - 1, j] * c[s, j]
                delta = r[s, j] + d[s, j] * v[s + 1, j] - q[s, j]
                total += coef * delta
            g[t, j] = total
    return g


def _random_sequences(seed, t_len=6, b=3):
    r = _rng(seed)
    q = r.normal(size=(t_len, b))
    v = r.normal(size=(t_len, b))
    rew = r.normal(size=(t_len, b))
    disc = 0.9 * (r.uniform(size=(t_len, b)) > 0.2)  # some terminals
    log_rhos = r.normal(size=(t_len, b))
    return [x.astype(np.float32) for x in (q, v, rew, disc, log_rhos)]


@pytest.mark.parametrize("lam", [1.0, 0.95, 0.0])
def test_retrace_against_reference_loops(lam):
    q, v, rew, disc, log_rhos = _random_sequences(seed=11)
    got = losses.retrace_targets(q, v, rew, disc, log_rhos, lambda_=lam)
    assert got.shape == (5, 3)
    ref = _retrace_reference(q, v, rew, disc, log_rhos, lam)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        got, _retrace_munos(q, v, rew, disc, log_rhos, lam), rtol=1e-5, atol=1e-5
    )
    if lam == 0.0:  # one-step expected SARSA
        np.testing.assert_allclose(got, rew[:-1] + disc[:-1] * v[1:], rtol=1e-5, atol=1e-6)


def test_retrace_on_policy_is_n_step_return():
    q, v, rew, disc, _ = _random_sequences(seed=12)
    zeros = np.zeros_like(q)
    t_len = q.shape[0]

    def n_step(correction):
        # sum_s Gamma_{t,s} r_s + sum_{s>t} Gamma_{t,s} correction_s
        #   + Gamma_{t,T-1} v_{T-1},  Gamma_{t,s} = prod_{j=t}^{s-1} d_j.
        ref = np.zeros((t_len - 1, q.shape[1]))
        for t in range(t_len - 1):
            total, coef = np.zeros(q.shape[1]), np.ones(q.shape[1])
            for s in range(t, t_len - 1):
                if s > t:
                    total = total + coef * correction[s]
                total = total + coef * rew[s]
                coef = coef * disc[s]
            ref[t] = total + coef * v[t_len - 1]
        return ref

    # On-policy (c = 1) with q_taken == v (e.g. a deterministic target policy):
    # exactly the n-step return bootstrapped by v at the end of the sequence.
    got = losses.retrace_targets(v, v, rew, disc, zeros, lambda_=1.0)
    np.testing.assert_allclose(got, n_step(zeros), rtol=1e-5, atol=1e-5)
    # With q_taken != v the control variates d (v_s - q_s) remain; they have
    # zero mean on-policy, so the target is the n-step return in expectation.
    got = losses.retrace_targets(q, v, rew, disc, zeros, lambda_=1.0)
    np.testing.assert_allclose(got, n_step(v - q), rtol=1e-5, atol=1e-5)
    # log_rhos > 0 are truncated: c = min(1, rho) = 1.
    got2 = losses.retrace_targets(q, v, rew, disc, zeros + 3.0, lambda_=1.0)
    np.testing.assert_allclose(got, got2, rtol=1e-6, atol=1e-6)


def test_retrace_stops_gradients_and_critic_loss():
    q, v, rew, disc, log_rhos = _random_sequences(seed=13)
    g = _jgrad(
        lambda qq, vv: losses.retrace_targets(qq, vv, rew, disc, log_rhos).sum(), argnums=(0, 1)
    )(q, v)
    for leaf in g:
        np.testing.assert_array_equal(leaf, 0.0)
    targets = losses.retrace_targets(q, v, rew, disc, log_rhos)
    q_online = jnp.asarray(_rng(14).normal(size=(5, 3)), jnp.float32)
    loss = losses.critic_loss(q_online, targets)
    np.testing.assert_allclose(
        loss, np.mean(0.5 * (np.asarray(targets) - np.asarray(q_online)) ** 2), rtol=1e-6
    )
    grad = _jgrad(losses.critic_loss)(q_online, targets)
    np.testing.assert_allclose(grad, (q_online - targets) / q_online.size, rtol=1e-5, atol=1e-7)


# ------------------------------------------------------------------ attention
def test_attention_loss_zero_when_nothing_visible():
    r = _rng(20)
    pred = jnp.asarray(r.normal(size=(4, 2, 3)), jnp.float32)
    target = jnp.full((4, 2, 3), jnp.nan)  # garbage where invisible
    visible = jnp.zeros((4, 2), bool)
    assert float(losses.attention_loss(pred, target, visible)) == 0.0
    g = _jgrad(losses.attention_loss)(pred, target, visible)
    np.testing.assert_array_equal(g, 0.0)


def test_attention_loss_hand_computed():
    pred = np.zeros((2, 2, 3), np.float32)
    target = np.zeros((2, 2, 3), np.float32)
    target[0, 0] = [1.0, -2.0, 0.5]  # visible: contributes 3.5
    target[1, 1] = [0.0, 3.0, 0.0]  # visible: contributes 3.0
    target[0, 1] = [9.0, 9.0, 9.0]  # invisible: ignored
    visible = np.array([[True, False], [False, True]])
    got = losses.attention_loss(pred, target, visible)
    np.testing.assert_allclose(got, (3.5 + 3.0) / 4.0, rtol=1e-6)
    # Float masks work too.
    got = losses.attention_loss(pred, target, visible.astype(np.float32))
    np.testing.assert_allclose(got, (3.5 + 3.0) / 4.0, rtol=1e-6)
