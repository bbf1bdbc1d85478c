"""The MPO learner: Retrace critic, decoupled-KL policy improvement, attention loss.

One `step()` samples a batch of sequences and runs one jit-compiled update:
  1. unroll the online and target torsos over the sequences from the recorded states;
  2. Retrace targets from the target critic and target policy (N samples per state);
  3. critic loss on Q_online(belief, tanh(a_t)) (the critic optimiser updates the critic
     head; the loss also trains the shared encoder and LSTM through the actor optimiser);
  4. MPO E-step over N actions from the target policy, M-step on the online policy
     with decoupled mean/stddev KL constraints (actor optimiser: torso, policy head and
     attention head), dual losses for the temperature and KL multipliers;
  5. the attention loss: L1 between the attention head's prediction and the AVATAR
     reading / attention_scale, masked where no co-player is visible, weight 10 (and,
     with config.next_goal_weight > 0, the same loss for the next-goal head's
     prediction of the PRIVILEGED next goal, masked until its direction is fixed; with
     config.recent_goals_weight > 0, a masked cross-entropy for the recent-goals head's
     colours of the player's own last 3 entries);
  6. every `target_update_period` steps the target networks take the online weights.
`make_loss` arranges the computation for speed (flattened heads, the fused LSTM unroll,
the chunked N-sample critic, no backward pass through the target networks); the plain
formulation it must equal, value and gradients, is in tests/agent/test_agent_core.py.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from agent_mpo import losses
from agent_mpo.config import MPOConfig
from agent_mpo.networks import Networks, Params, embed_action
from agent_mpo.replay import SequenceReplay
from goalcycle_suite.dimensions import ACTION_NAMES


class TrainingState(NamedTuple):
    params: Params
    target_params: Params
    duals: losses.MPODuals
    actor_opt: Any
    critic_opt: Any
    dual_opt: Any
    steps: jax.Array
    key: jax.Array


def _actor_part(params):
    return {k: v for k, v in params.items() if k != "critic"}


def make_optimisers(config: MPOConfig):
    clip = optax.clip_by_global_norm(config.max_grad_norm)
    return (optax.chain(clip, optax.adam(config.actor_lr)),
            optax.chain(clip, optax.adam(config.critic_lr)),
            optax.adam(config.dual_lr))


def init_state(networks: Networks, key: jax.Array) -> TrainingState:
    config = networks.config
    key, init_key = jax.random.split(key)
    params = networks.init(init_key)
    duals = losses.init_duals(networks.action_dim, config.temperature_init, config.alpha_init,
                              action_penalisation=config.action_penalty_epsilon > 0)
    actor_tx, critic_tx, dual_tx = make_optimisers(config)
    # A copy, not the same buffers: the update donates its input state.
    target_params = jax.tree.map(jnp.copy, params)
    return TrainingState(params=params, target_params=target_params, duals=duals,
                         actor_opt=actor_tx.init(_actor_part(params)),
                         critic_opt=critic_tx.init(params["critic"]),
                         dual_opt=dual_tx.init(duals), steps=jnp.zeros((), jnp.int32), key=key)


def make_loss(networks: Networks):
    """The loss (actor_params, critic_params, duals, target_params, batch, carry, key) ->
    (total, metrics) whose gradients the update applies.

    Arranged for speed without changing the function (tests/agent/test_agent_core.py compares
    it, value and gradients, with a plain formulation): every head runs on the flattened
    T x B states, the LSTM through the fused `lstm_unroll`, and the target critic's N
    samples through `Networks.sampled_critic`. The target networks' torso and heads take
    no gradient, so their unroll is a forward pass only.
    """
    config = networks.config
    n = config.num_samples

    def loss_fn(actor_params, critic_params, duals, target_params, batch, carry, key,
                loss_weights=(1.0, 1.0, 1.0)):
        params = {**actor_params, "critic": critic_params}
        target_carry = carry
        if config.burn_in:
            # R2D2's burn-in: refresh the stored state over the first steps, no gradient.
            burn = {k: v[:config.burn_in] for k, v in batch.items()}
            _, carry = networks.unroll(params, carry, burn["lidar"], burn["prev_reward"],
                                       burn["is_first"])
            _, target_carry = networks.unroll(target_params, target_carry, burn["lidar"],
                                              burn["prev_reward"], burn["is_first"])
            carry = jax.lax.stop_gradient(carry)
            target_carry = jax.lax.stop_gradient(target_carry)
            batch = {k: v[config.burn_in:] for k, v in batch.items()}
        t, b = batch["reward"].shape
        flat = lambda x: x.reshape((t * b,) + x.shape[2:])
        unflat = lambda x: x.reshape((t, b) + x.shape[1:])
        beliefs, _ = networks.unroll(params, carry, batch["lidar"], batch["prev_reward"],
                                     batch["is_first"])
        target_beliefs, _ = networks.unroll(target_params, target_carry, batch["lidar"],
                                            batch["prev_reward"], batch["is_first"])
        beliefs = flat(beliefs)                                        # (T*B, H)
        target_beliefs = jax.lax.stop_gradient(flat(target_beliefs))
        actions = flat(batch["action"])                                # (T*B, D), pre-tanh
        embedded = embed_action(actions)
        acted = batch["acted"] if "acted" in batch else jnp.ones((t, b), bool)

        # Target policy and critic: N samples per state for v and for the E-step.
        target_mean, target_stddev = networks.policy(target_params, target_beliefs)
        samples = losses.gaussian_sample(key, target_mean, target_stddev, n)  # (N, T*B, D)
        sampled_q = jax.lax.stop_gradient(
            networks.sampled_critic(target_params, target_beliefs, samples))  # (N, T*B)
        v = sampled_q.mean(axis=0)
        q_taken_target = networks.critic(target_params, target_beliefs, embedded)
        log_rhos = (losses.gaussian_log_prob(target_mean, target_stddev, actions)
                    - flat(batch["behaviour_log_prob"]))
        # A bootstrap-only step (no action) cuts the trace: c = 0 there.
        log_rhos = jnp.where(flat(acted), log_rhos, -1e30)
        targets = losses.retrace_targets(
            unflat(q_taken_target), unflat(v), batch["reward"],
            config.decision_discount * batch["discount"], unflat(log_rhos),
            config.retrace_lambda)                                     # (T-1, B)

        q_online = unflat(networks.critic(params, beliefs, embedded))
        critic_mask = acted[:-1]
        critic_loss = losses.critic_loss(q_online[:-1], jax.lax.stop_gradient(targets),
                                         critic_mask)

        online_mean, online_stddev = networks.policy(params, beliefs)
        policy_loss, mpo_stats = losses.mpo_loss(
            online_mean, online_stddev,
            jax.lax.stop_gradient(target_mean), jax.lax.stop_gradient(target_stddev),
            samples, sampled_q, duals, config.epsilon, config.epsilon_mean,
            config.epsilon_stddev, penalty_epsilon=config.action_penalty_epsilon,
            penalty_bound=config.action_penalty_bound)

        if config.attention:
            predicted = unflat(networks.attention(params, beliefs, embedded))
            attention = losses.attention_loss(predicted, batch["avatar"] / config.attention_scale,
                                              batch["avatar_visible"])
        else:
            attention = jnp.zeros(())
        w_policy, w_critic, w_attention = loss_weights[:3]
        total = (w_policy * policy_loss + w_critic * critic_loss
                 + w_attention * config.attention_weight * attention)
        extra = {}
        if config.next_goal_weight > 0:
            # PRIVILEGED: the goal that pays next (wrappers.GoalSensor), masked until the
            # direction is fixed: its position, the same masked L1 as the attention loss,
            # or its colour, a masked cross-entropy.
            predicted = unflat(networks.next_goal(params, beliefs))
            known = batch["next_goal_known"]
            extra = {"next_goal_known": jnp.mean(known)}
            if config.next_goal_target == "position":
                next_goal = losses.attention_loss(
                    predicted, batch["next_goal"] / config.next_goal_scale, known)
            else:
                next_goal = losses.masked_cross_entropy(predicted, batch["next_goal_colour"],
                                                        known)
                extra["next_goal_accuracy"] = losses.masked_accuracy(
                    predicted, batch["next_goal_colour"], known)
            w_next_goal = loss_weights[3] if len(loss_weights) > 3 else 1.0
            total = total + w_next_goal * config.next_goal_weight * next_goal
            extra["next_goal_loss"] = next_goal
        if config.recent_goals_weight > 0:
            # The colours of the player's own last entries (read from the game's state):
            # every (step, slot) is one masked classification, a slot known once entered;
            # summed over the K slots, so each weighs as the colour target's one does.
            logits = unflat(networks.recent_goals(params, beliefs))        # (T, B, K, C)
            labels = batch["recent_goal_colours"]                           # (T, B, K)
            t_, b_, k_ = labels.shape
            logits = logits.reshape(t_, b_ * k_, logits.shape[-1])
            labels = labels.reshape(t_, b_ * k_)
            made = labels >= 0
            recent = k_ * losses.masked_cross_entropy(logits, labels, made)
            w_recent = loss_weights[4] if len(loss_weights) > 4 else 1.0
            total = total + w_recent * config.recent_goals_weight * recent
            extra["recent_goals_loss"] = recent
            extra["recent_goals_accuracy"] = losses.masked_accuracy(logits, labels, made)
        metrics = {"critic_loss": critic_loss, "policy_loss": policy_loss,
                   "attention_loss": attention, **extra, "q_mean": q_online.mean(),
                   "target_mean": targets.mean(), **mpo_stats,
                   **learning_signal(online_mean, samples, sampled_q, q_online[:-1], targets,
                                     critic_mask, batch["lidar"])}
        return total, metrics

    return loss_fn


# The action's dimensions as the diagnostics name them: the suite's ACTION_NAMES without
# their direction ("strafe_left" -> "strafe"), the keys saturation/<name> of the log.
SATURATION_NAMES = tuple(name.split("_")[0] for name in ACTION_NAMES)
SATURATED = 0.99  # |tanh(mean)| above this: the dimension's samples all act alike


def learning_signal(online_mean, samples, sampled_q, q_online, targets, mask, lidar):
    """Diagnostics of whether the learner can still tell actions apart, per batch:
    saturation/<dim>: share of states whose |tanh(mean)| > 0.99; action_spread: the
    stddev over the N samples of tanh(u) (what exploration the environment sees);
    q_spread: the stddev of Q over the samples, beside td_error, the mean |target - Q|;
    coplayer_in_lidar: share of steps with a co-player in some LIDAR ray."""
    mask = jnp.asarray(mask, jnp.float32)
    out = {f"saturation/{name}": jnp.mean(jnp.abs(jnp.tanh(online_mean[:, d])) > SATURATED)
           for d, name in enumerate(SATURATION_NAMES[:online_mean.shape[-1]])}
    out["action_spread"] = jnp.mean(jnp.std(jnp.tanh(samples), axis=0))
    out["q_spread"] = jnp.mean(jnp.std(sampled_q, axis=0))
    out["td_error"] = (jnp.sum(mask * jnp.abs(targets - q_online))
                       / jnp.maximum(jnp.sum(mask), 1.0))
    out["coplayer_in_lidar"] = jnp.mean(jnp.max(lidar[..., 3], axis=(-2, -1)) > 0.5)
    return jax.lax.stop_gradient(out)


def make_gradient_norms(networks: Networks):
    """(state, batch, carry) -> the global gradient norm of each loss alone (policy,
    critic, attention x weight) over all parameters, and over the shared torso."""
    loss_fn = make_loss(networks)
    grad_fn = jax.grad(loss_fn, argnums=(0, 1), has_aux=True)

    def norms(state: TrainingState, batch, carry):
        _, key = jax.random.split(state.key)
        out = {}
        # Weights (policy, critic, attention, next goal, recent goals): one loss at a time.
        losses_alone = [("policy", (1.0, 0.0, 0.0, 0.0, 0.0)),
                        ("critic", (0.0, 1.0, 0.0, 0.0, 0.0)),
                        ("attention", (0.0, 0.0, 1.0, 0.0, 0.0))]
        if networks.config.next_goal_weight > 0:
            losses_alone.append(("next_goal", (0.0, 0.0, 0.0, 1.0, 0.0)))
        if networks.config.recent_goals_weight > 0:
            losses_alone.append(("recent_goals", (0.0, 0.0, 0.0, 0.0, 1.0)))
        for name, weights in losses_alone:
            (g_actor, g_critic), _ = grad_fn(_actor_part(state.params), state.params["critic"],
                                             state.duals, state.target_params, batch, carry,
                                             key, weights)
            out[f"grad_norm/{name}"] = optax.tree.norm((g_actor, g_critic))
            out[f"grad_norm/{name}_torso"] = optax.tree.norm(g_actor["torso"])
        return out

    return norms


def make_update(networks: Networks):
    """The pure update function (state, batch, initial_state) -> (state, metrics)."""
    config = networks.config
    actor_tx, critic_tx, dual_tx = make_optimisers(config)
    loss_fn = make_loss(networks)

    grad_fn = jax.grad(loss_fn, argnums=(0, 1, 2), has_aux=True)

    def update(state: TrainingState, batch, carry):
        key, sample_key = jax.random.split(state.key)
        actor_params = _actor_part(state.params)
        (g_actor, g_critic, g_duals), metrics = grad_fn(
            actor_params, state.params["critic"], state.duals, state.target_params, batch,
            carry, sample_key)
        actor_updates, actor_opt = actor_tx.update(g_actor, state.actor_opt, actor_params)
        critic_updates, critic_opt = critic_tx.update(g_critic, state.critic_opt,
                                                      state.params["critic"])
        dual_updates, dual_opt = dual_tx.update(g_duals, state.dual_opt, state.duals)
        params = {**optax.apply_updates(actor_params, actor_updates),
                  "critic": optax.apply_updates(state.params["critic"], critic_updates)}
        duals = losses.clip_duals(optax.apply_updates(state.duals, dual_updates))
        steps = state.steps + 1
        target_params = jax.lax.cond(steps % config.target_update_period == 0,
                                     lambda: params, lambda: state.target_params)
        metrics = {**metrics, "grad_norm/actor": optax.tree.norm(g_actor),
                   "grad_norm/critic_head": optax.tree.norm(g_critic)}
        return state._replace(params=params, target_params=target_params, duals=duals,
                              actor_opt=actor_opt, critic_opt=critic_opt, dual_opt=dual_opt,
                              steps=steps, key=key), metrics

    return update


class Learner:
    """Acme's learner shape: step(), get_variables(), save()/restore() via checkpoint.py."""

    def __init__(self, networks: Networks, replay: SequenceReplay, seed: int = 0,
                 state: TrainingState | None = None):
        self.networks = networks
        self._replay = replay
        self.state = state if state is not None else init_state(networks, jax.random.PRNGKey(seed))
        self._update = jax.jit(make_update(networks), donate_argnums=0)
        self._gradient_norms = jax.jit(make_gradient_norms(networks))
        self._last_gradient_norms: dict = {}
        self._published = jax.device_get(self.state.params)
        self.last_metrics: dict[str, float] = {}
        # A host-side count: other threads may read it while an update donates the state.
        self._steps = int(self.state.steps)

    def step(self) -> dict[str, float]:
        batch, carry = self._replay.sample(self.networks.config.batch_size)
        carry = (jnp.asarray(carry[0]), jnp.asarray(carry[1]))
        # Not on the first step: its own compilation would delay the first update.
        period = self.networks.config.diagnostics_period
        if self._steps % period == period - 1:
            self._last_gradient_norms = self._gradient_norms(self.state, batch, carry)
        self.state, metrics = self._update(self.state, batch, carry)
        metrics = {**metrics, **self._last_gradient_norms}
        self.last_metrics = metrics
        self._steps += 1
        return metrics

    def publish(self) -> None:
        """Copies the online parameters to host memory for the actors (numpy arrays)."""
        self._published = jax.device_get(self.state.params)

    def get_variables(self) -> Params:
        return self._published

    @property
    def steps(self) -> int:
        return self._steps

    def save(self, directory: str, counters: dict | None = None) -> str:
        """Checkpoints the whole training state (see checkpoint.py); returns the file."""
        from agent_mpo import checkpoint
        return checkpoint.save(directory, jax.device_get(self.state), self.networks.config,
                               counters or {})

    def restore(self, path: str) -> dict:
        """Loads a checkpoint file into this learner; returns its counters."""
        from agent_mpo import checkpoint
        self.state, _, counters = checkpoint.load(path, jax.device_get(self.state))
        self.state = jax.device_put(self.state)
        self._steps = int(self.state.steps)
        self.publish()
        return counters
