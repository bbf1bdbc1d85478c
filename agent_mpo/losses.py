"""Loss functions of the MEDAL MPO agent (pure JAX, no I/O).

Reimplements, in the style of Acme's JAX MPO (`acme/jax/losses/mpo.py`,
`acme/agents/jax/mpo/learning.py`), the pieces of the learner described in
"Learning Robust Real-Time Cultural Transmission without Human Data"
(appendix "Maximum a Posteriori Policy Optimization", table "Training
hyperparameters"):

* diagonal Gaussian helpers (log-prob, sampling, analytic and decoupled KLs);
* the decoupled MPO policy loss with learned dual variables
  (temperature, one alpha per action dimension for the mean and the stddev);
* Retrace critic targets and the critic regression loss;
* the attention (co-player relative position) auxiliary loss.

Shape letters used below:
  N: number of action samples per state (paper: 100),
  B: number of states (a flattened batch, e.g. time x batch),
  D: action dimensionality,
  T: sequence length (time-major arrays are [T, B, ...]).
"""

import functools
from typing import Dict, NamedTuple, Tuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import rlax

from agent_mpo.config import MPOConfig

Array = chex.Array

# The paper's constants (table "Training hyperparameters", MPO section) are MPOConfig's
# defaults, the defaults of the functions below: MPOConfig.epsilon (the E-step's KL
# bound), epsilon_mean ("Epsilon Alpha KL mean"), epsilon_stddev ("Epsilon Alpha KL cov"),
# temperature_init ("Temperature Init"), alpha_init ("Alpha Init", for both the mean and
# the covariance multipliers).

# As in Acme: duals are value = softplus(param) + 1e-8 and the params are
# clipped from below after each update (see `clip_duals`).
MPO_FLOAT_EPSILON = 1e-8
MIN_LOG_TEMPERATURE = -18.0
MIN_LOG_ALPHA = -18.0

_LOG_2PI = float(np.log(2.0 * np.pi))


# --------------------------------------------------------------------------
# Diagonal Gaussian helpers.
# --------------------------------------------------------------------------
def gaussian_log_prob(mean: Array, stddev: Array, x: Array) -> Array:
    """Log-density of `x` under the diagonal Gaussian N(mean, diag(stddev**2)).

    Args:
      mean: [..., D] means.
      stddev: [..., D] standard deviations (> 0).
      x: [..., D] points; broadcast against `mean`/`stddev` (e.g. samples of
        shape [N, B, D] against parameters of shape [B, D]).

    Returns:
      [...] log-densities, summed over the last (action) dimension.
    """
    z = (x - mean) / stddev
    per_dim = -0.5 * jnp.square(z) - jnp.log(stddev) - 0.5 * _LOG_2PI
    return jnp.sum(per_dim, axis=-1)


def gaussian_sample(key: chex.PRNGKey, mean: Array, stddev: Array, num_samples: int) -> Array:
    """Draws `num_samples` reparameterised samples from N(mean, diag(stddev**2)).

    The samples are the raw Gaussian actions; any squashing (the paper's "action
    embedding: tanh") is applied by the caller when feeding them to the critic
    or the environment.

    Args:
      key: a JAX PRNG key.
      mean: [..., D] means.
      stddev: [..., D] standard deviations.
      num_samples: N, the number of samples per distribution.

    Returns:
      [N, ..., D] samples (mean + stddev * standard normal noise).
    """
    mean, stddev = jnp.broadcast_arrays(mean, stddev)
    noise = jax.random.normal(key, (num_samples,) + mean.shape, dtype=mean.dtype)
    return mean + stddev * noise


def gaussian_kl(
    mean_p: Array, stddev_p: Array, mean_q: Array, stddev_q: Array, per_dim: bool = False
) -> Array:
    """Analytic KL(p || q) between diagonal Gaussians p and q.

    Per dimension:
      KL = log(sq / sp) + (sp**2 + (mp - mq)**2) / (2 sq**2) - 1/2.

    Args:
      mean_p: [..., D] mean of p.
      stddev_p: [..., D] stddev of p.
      mean_q: [..., D] mean of q.
      stddev_q: [..., D] stddev of q.
      per_dim: if True return the per-dimension KLs [..., D], otherwise their sum
        over the last axis (the KL of the joint diagonal Gaussians), [...].

    Returns:
      [..., D] if `per_dim` else [...].
    """
    var_ratio = jnp.square(stddev_p / stddev_q)
    mahalanobis = jnp.square((mean_p - mean_q) / stddev_q)
    kl = 0.5 * (var_ratio + mahalanobis - 1.0 - jnp.log(var_ratio))
    return kl if per_dim else jnp.sum(kl, axis=-1)


def decoupled_kls(
    online_mean: Array,
    online_stddev: Array,
    target_mean: Array,
    target_stddev: Array,
    per_dim: bool = True,
) -> Tuple[Array, Array]:
    """The decoupled KLs of MPO (Abdolmaleki et al., 2018, arXiv:1812.02256).

      kl_mean   = KL(N(mu_target, sigma_target) || N(mu_online, sigma_target))
      kl_stddev = KL(N(mu_target, sigma_target) || N(mu_target, sigma_online))

    `kl_mean` only depends on the online mean, `kl_stddev` only on the online
    stddev.

    Args:
      online_mean: [..., D].
      online_stddev: [..., D].
      target_mean: [..., D].
      target_stddev: [..., D].
      per_dim: Acme's `per_dim_constraining`: if True (default) return [..., D]
        per-dimension KLs (one constraint / multiplier per action dimension);
        otherwise return the KLs summed over dimensions, [...].

    Returns:
      (kl_mean, kl_stddev), each [..., D] if `per_dim` else [...].
    """
    kl_mean = gaussian_kl(target_mean, target_stddev, online_mean, target_stddev, per_dim=per_dim)
    kl_stddev = gaussian_kl(target_mean, target_stddev, target_mean, online_stddev, per_dim=per_dim)
    return kl_mean, kl_stddev


# --------------------------------------------------------------------------
# Dual variables.
# --------------------------------------------------------------------------
class MPODuals(NamedTuple):
    """Trainable MPO dual variables (a pytree), in softplus-parameter space.

    The actual multipliers are `softplus(param) + 1e-8` (see `dual_values`).

    Attributes:
      log_temperature: [] E-step temperature parameter.
      log_alpha_mean: [D] (or [1] without per-dim constraining) parameters of the
        Lagrange multipliers of the mean KL constraints.
      log_alpha_stddev: [D] (or [1]) parameters of the multipliers of the
        stddev (covariance) KL constraints.
      log_penalty_temperature: [] the temperature of MO-MPO's action-penalty
        objective, or None without action penalisation.
    """

    log_temperature: Array
    log_alpha_mean: Array
    log_alpha_stddev: Array
    log_penalty_temperature: Array | None = None


def inverse_softplus(value: float) -> float:
    """Param p such that softplus(p) + 1e-8 == value (computed in float64)."""
    v = np.float64(value) - MPO_FLOAT_EPSILON
    if v <= 0:
        raise ValueError(f"value must exceed {MPO_FLOAT_EPSILON}, got {value}")
    # log(expm1(v)) written stably for large v: v + log(1 - exp(-v)).
    return float(v + np.log(-np.expm1(-v)))


def init_duals(
    action_dim: int,
    temperature_init: float = MPOConfig.temperature_init,
    alpha_init: float = MPOConfig.alpha_init,
    per_dim_constraining: bool = True,
    dtype=jnp.float32,
    action_penalisation: bool = False,
) -> MPODuals:
    """Initial duals: temperature 0.325 and alphas 1 (the paper's values).

    Args:
      action_dim: D.
      temperature_init: initial temperature value (not parameter).
      alpha_init: initial value of every mean and stddev multiplier.
      per_dim_constraining: one multiplier per action dimension (shape [D]) if
        True, else a single one (shape [1]).
      dtype: dtype of the parameters.
      action_penalisation: also a penalty temperature (initialised as the
        temperature, as Acme does).

    Returns:
      `MPODuals` whose softplus-values equal the requested initial values.
    """
    shape = (action_dim,) if per_dim_constraining else (1,)
    return MPODuals(
        log_temperature=jnp.asarray(inverse_softplus(temperature_init), dtype),
        log_alpha_mean=jnp.full(shape, inverse_softplus(alpha_init), dtype),
        log_alpha_stddev=jnp.full(shape, inverse_softplus(alpha_init), dtype),
        log_penalty_temperature=(jnp.asarray(inverse_softplus(temperature_init), dtype)
                                 if action_penalisation else None),
    )


def dual_values(duals: MPODuals) -> Tuple[Array, Array, Array]:
    """(temperature [], alpha_mean [D], alpha_stddev [D]) = softplus + 1e-8."""
    to_value = lambda p: jax.nn.softplus(p) + MPO_FLOAT_EPSILON
    return (
        to_value(duals.log_temperature),
        to_value(duals.log_alpha_mean),
        to_value(duals.log_alpha_stddev),
    )


def clip_duals(duals: MPODuals) -> MPODuals:
    """Clips the dual parameters from below, as Acme's `clip_mpo_params`.

    Apply after each optimiser step on the duals.
    """
    penalty = duals.log_penalty_temperature
    return MPODuals(
        log_temperature=jnp.maximum(MIN_LOG_TEMPERATURE, duals.log_temperature),
        log_alpha_mean=jnp.maximum(MIN_LOG_ALPHA, duals.log_alpha_mean),
        log_alpha_stddev=jnp.maximum(MIN_LOG_ALPHA, duals.log_alpha_stddev),
        log_penalty_temperature=(None if penalty is None
                                 else jnp.maximum(MIN_LOG_TEMPERATURE, penalty)),
    )


# --------------------------------------------------------------------------
# MPO policy loss.
# --------------------------------------------------------------------------
def _identity(x: Array) -> Array:
    return x


def mpo_loss(
    online_mean: Array,
    online_stddev: Array,
    target_mean: Array,
    target_stddev: Array,
    sampled_actions: Array,
    sampled_q: Array,
    duals: MPODuals,
    epsilon: float = MPOConfig.epsilon,
    epsilon_mean: float = MPOConfig.epsilon_mean,
    epsilon_stddev: float = MPOConfig.epsilon_stddev,
    per_dim_constraining: bool = True,
    penalty_epsilon: float = 0.0,
    penalty_bound: float = 1.0,
) -> Tuple[Array, Dict[str, Array]]:
    """Decoupled MPO loss (policy, KL penalties and dual losses), as in Acme.

    loss = loss_policy + loss_kl + loss_alpha + loss_temperature, where

    * E-step (temperature eta, Q treated as a constant):
        w[i, b] = softmax_i(Q[i, b] / eta)                      (stop-gradient)
        loss_temperature = eta * epsilon
                           + eta * mean_b(logsumexp_i(Q[i, b] / eta) - log N)
      i.e. eta * (epsilon + mean_b log mean_i exp(Q / eta)).
    * M-step with decoupled policies (weights are constants):
        pi_mean(a)   = N(mu_online, sigma_target)  -> learns the mean,
        pi_stddev(a) = N(mu_target, sigma_online)  -> learns the stddev,
        loss_policy = -mean_b sum_i w[i, b] (log pi_mean(a_i) + log pi_stddev(a_i))
    * Lagrangian terms for the decoupled KL constraints (per dimension d):
        loss_kl    = sum_d sg(alpha_d) * mean_b KL_d           (policy gradient)
        loss_alpha = sum_d alpha_d * (epsilon_d - sg(mean_b KL_d))  (dual grad)
      for both the mean (alpha_mean, epsilon_mean) and the stddev
      (alpha_stddev, epsilon_stddev) constraints.

    Gradient flow: the policy (online mean/stddev) only receives gradients from
    loss_policy + loss_kl; the duals only from loss_temperature + loss_alpha.
    Sampled actions, Q values and the target distribution are constants.

    MO-MPO action penalisation (Acme's `action_penalization`), when
    `duals.log_penalty_temperature` is set and `penalty_epsilon` > 0: a second
    objective whose value is the cost -||a_i - clip(a_i, -bound, bound)|| of each
    pre-tanh sample gets its own E-step (temperature, KL bound penalty_epsilon);
    its weights are added to the task's before the M-step, and its temperature
    loss to the temperature loss. The paper squashes actions with tanh, so they
    are never out of bounds; the penalty keeps the pre-tanh mean where tanh
    still tells samples apart (an unbounded mean saturates: every sample then
    maps to the same action and the E-step has nothing to choose between).

    Args:
      online_mean: [B, D] mean of the online policy (any leading batch shape
        [..., D] is accepted and flattened to B).
      online_stddev: [B, D] stddev of the online policy.
      target_mean: [B, D] mean of the target policy (the one actions were sampled
        from).
      target_stddev: [B, D] stddev of the target policy.
      sampled_actions: [N, B, D] actions sampled from the target policy.
      sampled_q: [N, B] target-critic Q values of those actions.
      duals: `MPODuals` (softplus parameters).
      epsilon: KL bound of the E-step (temperature); paper 2e-2.
      epsilon_mean: per-dimension bound of the mean KL; paper 2.4e-2.
      epsilon_stddev: per-dimension bound of the stddev KL; paper 7e-5.
      per_dim_constraining: Acme's option (default True): constrain each action
        dimension's KL separately with its own multiplier; else constrain the
        summed KL with one multiplier (duals of shape [1]).

    Returns:
      (loss [], stats) where stats holds scalar diagnostics: the dual values
      (`temperature`, `alpha_mean`, `alpha_stddev`, means over D), the loss
      components, `kl_mean`/`kl_stddev` (mean over B of the KL summed over D),
      `kl_mean_rel`/`kl_stddev_rel` (mean over B and D of the constrained KL
      divided by its bound), `kl_q_rel` (KL(w || uniform) / epsilon),
      `weights_entropy`, `weights_ess` (1 / sum_i w_i^2) and `weights_ess_frac`
      (ESS / N) averaged over B, `q_min`, `q_max`, `pi_stddev_min/max`.
    """
    action_dim = online_mean.shape[-1]
    num_samples = sampled_q.shape[0]
    # Flatten any leading batch dims to B.
    online_mean = online_mean.reshape(-1, action_dim)
    online_stddev = online_stddev.reshape(-1, action_dim)
    target_mean = jax.lax.stop_gradient(target_mean.reshape(-1, action_dim))
    target_stddev = jax.lax.stop_gradient(target_stddev.reshape(-1, action_dim))
    batch = online_mean.shape[0]
    sampled_actions = jax.lax.stop_gradient(sampled_actions.reshape(num_samples, batch, action_dim))
    sampled_q = jax.lax.stop_gradient(sampled_q.reshape(num_samples, batch))
    chex.assert_equal_shape([online_mean, online_stddev, target_mean, target_stddev])

    temperature, alpha_mean, alpha_stddev = dual_values(duals)

    # ---- E-step: rlax computes, per state b,
    #   eta * epsilon + eta * (logsumexp_i(Q / eta) - log N)   -> [B]
    # and the normalised weights softmax_i(Q / eta)             -> [N, B].
    # Q is already a constant; the weights are made constants for the M-step.
    # Projection is the identity because `temperature` is already positive.
    temperature_loss_per_state, weights, _ = rlax.mpo_compute_weights_and_temperature_loss(
        sampled_q,
        rlax.LagrangePenalty(alpha=temperature, epsilon=epsilon),
        projection_operator=_identity,
        sample_axis=0,
    )
    weights = jax.lax.stop_gradient(weights)
    loss_temperature = jnp.mean(temperature_loss_per_state)
    task_weights = weights  # the diagnostics below describe the task objective's E-step
    penalised = duals.log_penalty_temperature is not None and penalty_epsilon > 0
    if penalised:
        penalty_temperature = jax.nn.softplus(duals.log_penalty_temperature) + MPO_FLOAT_EPSILON
        out_of_bound = sampled_actions - jnp.clip(sampled_actions, -penalty_bound, penalty_bound)
        cost = -jnp.linalg.norm(out_of_bound, axis=-1)  # [N, B]
        penalty_loss_per_state, penalty_weights, _ = rlax.mpo_compute_weights_and_temperature_loss(
            cost,
            rlax.LagrangePenalty(alpha=penalty_temperature, epsilon=penalty_epsilon),
            projection_operator=_identity,
            sample_axis=0,
        )
        weights = weights + jax.lax.stop_gradient(penalty_weights)
        loss_temperature = loss_temperature + jnp.mean(penalty_loss_per_state)

    # ---- M-step: weighted maximum likelihood with decoupled policies.
    # Fixed stddev (target) -> gradient reaches the online mean only.
    log_prob_fixed_stddev = gaussian_log_prob(online_mean, target_stddev, sampled_actions)  # [N, B]
    # Fixed mean (target) -> gradient reaches the online stddev only.
    log_prob_fixed_mean = gaussian_log_prob(target_mean, online_stddev, sampled_actions)  # [N, B]
    loss_policy_mean = -jnp.mean(jnp.sum(weights * log_prob_fixed_stddev, 0))
    loss_policy_stddev = -jnp.mean(jnp.sum(weights * log_prob_fixed_mean, 0))
    loss_policy = loss_policy_mean + loss_policy_stddev

    # ---- Decoupled KL constraints, [B, D] (or [B] when not per-dim).
    kl_mean, kl_stddev = decoupled_kls(
        online_mean, online_stddev, target_mean, target_stddev, per_dim=per_dim_constraining
    )
    if not per_dim_constraining:
        alpha_mean = jnp.squeeze(alpha_mean, -1)
        alpha_stddev = jnp.squeeze(alpha_stddev, -1)
    # rlax returns per state b: sum_d sg(alpha_d) KL[b, d] (the policy's KL
    # penalty) and sum_d alpha_d (epsilon - sg(KL[b, d])) (the duals' loss);
    # their means over b equal Acme's sum_d alpha_d * (.. mean_b KL_d ..).
    kl_loss_per_state, alpha_loss_per_state = rlax.compute_parametric_kl_penalty_and_dual_loss(
        [
            (kl_mean, rlax.LagrangePenalty(alpha_mean, epsilon_mean, per_dim_constraining)),
            (kl_stddev, rlax.LagrangePenalty(alpha_stddev, epsilon_stddev, per_dim_constraining)),
        ],
        projection_operator=_identity,
        use_stop_gradient=True,
    )
    loss_kl = jnp.mean(kl_loss_per_state)
    loss_alpha = jnp.mean(alpha_loss_per_state)

    loss = loss_policy + loss_kl + loss_alpha + loss_temperature

    # ---- Diagnostics (no gradients needed).
    safe_w = jnp.maximum(task_weights, 1e-30)
    weights_entropy = -jnp.sum(task_weights * jnp.log(safe_w), axis=0)  # [B]
    # KL(w || uniform) = log N - H(w), the realised E-step KL (Acme's kl_q).
    kl_nonparametric = jnp.log(float(num_samples)) - weights_entropy
    ess = 1.0 / jnp.sum(jnp.square(task_weights), axis=0)  # [B]
    kl_mean_total = kl_mean.sum(-1) if per_dim_constraining else kl_mean
    kl_stddev_total = kl_stddev.sum(-1) if per_dim_constraining else kl_stddev
    stats = {
        "temperature": temperature,
        "alpha_mean": jnp.mean(alpha_mean),
        "alpha_stddev": jnp.mean(alpha_stddev),
        "loss": loss,
        "loss_policy": loss_policy,
        "loss_policy_mean": loss_policy_mean,
        "loss_policy_stddev": loss_policy_stddev,
        "loss_kl": loss_kl,
        "loss_alpha": loss_alpha,
        "loss_temperature": loss_temperature,
        "kl_mean": jnp.mean(kl_mean_total),
        "kl_stddev": jnp.mean(kl_stddev_total),
        "kl_mean_rel": jnp.mean(kl_mean) / epsilon_mean,
        "kl_stddev_rel": jnp.mean(kl_stddev) / epsilon_stddev,
        "kl_q_rel": jnp.mean(kl_nonparametric) / epsilon,
        "weights_entropy": jnp.mean(weights_entropy),
        "weights_ess": jnp.mean(ess),
        "weights_ess_frac": jnp.mean(ess) / num_samples,
        "q_min": jnp.mean(jnp.min(sampled_q, axis=0)),
        "q_max": jnp.mean(jnp.max(sampled_q, axis=0)),
        "pi_stddev_min": jnp.mean(jnp.min(online_stddev, axis=-1)),
        "pi_stddev_max": jnp.mean(jnp.max(online_stddev, axis=-1)),
    }
    if penalised:
        stats["penalty_temperature"] = penalty_temperature
        stats["out_of_bound_samples"] = jnp.mean(jnp.any(out_of_bound != 0, axis=-1))
    return loss, stats


# --------------------------------------------------------------------------
# Critic: Retrace targets and regression loss.
# --------------------------------------------------------------------------
def retrace_targets(
    q_taken: Array,
    v: Array,
    rewards: Array,
    discounts: Array,
    log_rhos: Array,
    lambda_: float = 1.0,
) -> Array:
    """Retrace targets for a time-major batch of sequences.

    Index convention (Acme's, e.g. `acme/agents/jax/mpo/learning.py`), for each
    time index t = 0..T-1 of the sequence:
      q_taken[t]   = Q_target(s_t, a_t), target critic at the action taken;
      v[t]         = E_{a ~ pi_target(.|s_t)} Q_target(s_t, a);
      rewards[t]   = r_t, the reward received after taking a_t in s_t;
      discounts[t] = d_t, the discount applied after a_t, *including* gamma
                     (pass gamma * env_discount); d_t = 0 when a_t ends the
                     episode (s_{t+1} terminal, or not part of this episode);
      log_rhos[t]  = log pi_target(a_t|s_t) - log mu(a_t|s_t), mu = behaviour.

    With c_t = lambda_ * min(1, exp(log_rhos[t])), the returned targets G_t,
    t = 0..T-2, follow (rlax.general_off_policy_returns_from_q_and_v)
      G_{T-2} = r_{T-2} + d_{T-2} * v_{T-1},
      G_t     = r_t + d_t * (v_{t+1} - c_{t+1} q_{t+1} + c_{t+1} G_{t+1}),
    equivalently (Munos et al. 2016)
      G_t = q_t + sum_{s=t}^{T-2} (prod_{j=t+1}^{s} d_{j-1} c_j) delta_s,
      delta_s = r_s + d_s v_{s+1} - q_s.
    Entries q_taken[0], v[0], log_rhos[0] and the last step's r, d, q, log_rho
    are not used; G_t is the regression target of Q_online(s_t, a_t).
    With log_rhos = 0 and lambda_ = 1 this is the n-step return bootstrapped by
    v[T-1]; with lambda_ = 0 it is the one-step expected-SARSA target.

    Args:
      q_taken: [T, B].
      v: [T, B].
      rewards: [T, B].
      discounts: [T, B].
      log_rhos: [T, B].
      lambda_: Retrace lambda.

    Returns:
      [T-1, B] targets (gradients stopped).
    """
    chex.assert_rank([q_taken, v, rewards, discounts, log_rhos], 2)
    chex.assert_equal_shape([q_taken, v, rewards, discounts, log_rhos])
    # min(1, pi/mu) computed in log space so large ratios cannot overflow.
    c = lambda_ * jnp.exp(jnp.minimum(log_rhos, 0.0))
    # rlax works on one sequence with its own (shifted) indexing: output i is
    # G_i, computed from its r_t[i], discount_t[i] (our step i: reward and
    # discount following a_i), v_t[i], q_t[i], c_t[i] (our step i+1), so
    # r, d -> steps 0..T-2; v -> steps 1..T-1; q, c -> steps 1..T-2.
    # Batched over axis 1 with vmap.
    fn = jax.vmap(
        functools.partial(rlax.general_off_policy_returns_from_q_and_v, stop_target_gradients=True),
        in_axes=1,
        out_axes=1,
    )
    return fn(q_taken[1:-1], v[1:], rewards[:-1], discounts[:-1], c[1:-1])


def critic_loss(q_online_taken: Array, targets: Array, mask: Array | None = None) -> Array:
    """0.5 * mean squared error between Q_online(s_t, a_t) and the targets.

    Args:
      q_online_taken: [T-1, B] online critic at the actions taken, t = 0..T-2.
      targets: [T-1, B] e.g. from `retrace_targets` (treated as constants).
      mask: optional [T-1, B], 1 where a target exists (0: e.g. a step kept only
        to bootstrap from); the mean is then over the masked-in steps.

    Returns:
      [] loss, averaged over time and batch.
    """
    chex.assert_equal_shape([q_online_taken, targets])
    td = jax.lax.stop_gradient(targets) - q_online_taken
    if mask is None:
        return jnp.mean(0.5 * jnp.square(td))
    mask = jnp.asarray(mask, td.dtype)
    return jnp.sum(mask * 0.5 * jnp.square(td)) / jnp.maximum(jnp.sum(mask), 1.0)


# --------------------------------------------------------------------------
# Attention auxiliary loss.
# --------------------------------------------------------------------------
def attention_loss(predicted: Array, target: Array, visible: Array) -> Array:
    """Masked L1 loss on the predicted co-player relative position.

    loss = sum_{t,b} visible[t,b] * sum_k |predicted[t,b,k] - target[t,b,k]|
           / (T * B)

    Dividing by T*B (not by the number of visible steps) makes the loss exactly
    zero when no co-player is visible. Targets at invisible steps may hold any
    value, even NaN: they are masked before the difference is taken, so they
    affect neither the value nor the gradient. Unweighted: the caller applies
    the paper's weight (10).

    Args:
      predicted: [T, B, 3] predicted relative position.
      target: [T, B, 3] true relative position (constant).
      visible: [T, B] bool (or 0/1) mask, True where a co-player is visible.

    Returns:
      [] loss.
    """
    chex.assert_rank([predicted, target, visible], [3, 3, 2])
    chex.assert_equal_shape([predicted, target])
    mask = jnp.asarray(visible).astype(bool)[..., None]  # [T, B, 1]
    safe_target = jnp.where(mask, jax.lax.stop_gradient(target), 0.0)
    diff = jnp.where(mask, predicted - safe_target, 0.0)
    per_step = jnp.sum(jnp.abs(diff), axis=-1)  # [T, B]
    return jnp.sum(per_step) / per_step.size


def masked_cross_entropy(logits: Array, labels: Array, mask: Array) -> Array:
    """Masked cross-entropy of class `labels` under `logits` (the next-goal head's
    colour target).

    loss = sum_{t,b} mask[t,b] * -log softmax(logits[t,b])[labels[t,b]] / (T * B)

    Divided by T*B as attention_loss is, so a batch with nothing known gives exactly 0.
    Labels where the mask is off may hold anything (-1: unknown); they reach neither the
    value nor the gradient.

    Args:
      logits: [T, B, K] unnormalised log-probabilities.
      labels: [T, B] integer classes in [0, K) where mask is on.
      mask: [T, B] bool (or 0/1).

    Returns:
      [] loss.
    """
    chex.assert_rank([logits, labels, mask], [3, 2, 2])
    on = jnp.asarray(mask).astype(bool)
    safe = jnp.where(on, labels, 0).astype(jnp.int32)
    per_step = optax.softmax_cross_entropy_with_integer_labels(logits, safe)
    return jnp.sum(jnp.where(on, per_step, 0.0)) / per_step.size


def masked_accuracy(logits: Array, labels: Array, mask: Array) -> Array:
    """The share of masked-in steps whose most likely class is the label (0 with none)."""
    on = jnp.asarray(mask).astype(bool)
    hits = jnp.where(on, jnp.argmax(logits, axis=-1) == labels, False)
    return jnp.sum(hits) / jnp.maximum(jnp.sum(on), 1)
