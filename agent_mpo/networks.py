"""The MEDAL agent's networks (Flax linen), as pure functions of a parameter tree.

    LIDAR (14,14,9) --conv 24 2x2, relu--> flatten ++ prev_reward --linear 128, LayerNorm,
    tanh, linear 256, elu, linear 256--> encoded --LSTM (or equally sized MLP)--> belief
    belief --> policy head: diagonal Gaussian over pre-tanh actions (actions = tanh(u))
    belief, tanh(u) --> critic head: Q
    belief, tanh(u) --> attention head: MLP 32, 64 (relu) --> the co-player's egocentric
    position / attention_scale (the AVATAR reading is a target, never an input)

Flax linen rather than Haiku: it is maintained, and its init/apply functions keep the
parameters a plain tree, which the target networks, the optimisers' partition and the
checkpoints all use as is. Parameter tree: {"torso", "policy", "critic", "attention"},
and "next_goal" with config.next_goal_weight > 0 (belief --> MLP 32, 64 --> the next
goal's egocentric position / next_goal_scale, or logits over its colour: a PRIVILEGED
target, never an input), and "recent_goals" with config.recent_goals_weight > 0 (belief
--> MLP 32, 64 --> 3 x 8 logits over the colours of the player's own last 3 goal entries).
The paper's critic optimiser is "applied only to the critic network" and its actor
optimiser to "policy, encoder, RNN and attention loss networks": the critic's loss also
trains the shared encoder and LSTM, with the actor's optimiser. (Cutting that gradient
leaves the belief to the policy and attention losses alone, and the agent then fails to
learn even a bandit whose answer is in the LIDAR: tests/agent/test_agent_learning.py.)

The learner evaluates the same functions in a faster arrangement (tests/agent/test_agent_core.py
checks values and gradients against the plain one): `unroll` encodes all T x B steps at
once and runs the LSTM through `lstm_unroll`, a fused unroll of OptimizedLSTMCell's own
parameters with a hand-written backward pass; `sampled_critic` evaluates the critic on N
actions per belief in cache-sized chunks, projecting each belief once.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agent_mpo.config import MPOConfig
from goalcycle_suite.dimensions import GOAL_PALETTE
from goalcycle_suite.wrappers import RECENT_GOALS

Params = Any
Carry = tuple[jax.Array, jax.Array]  # (cell, hidden) for the LSTM; the MLP carries zeros


class _DenseOfConcat(nn.Module):
    """nn.Dense(features) applied to concatenate([x, extra], -1), without building the
    concatenation: x @ kernel[:n] + extra @ kernel[n:] + bias. The same parameters (names,
    shapes, initialisers) and function as the Dense layer; the concatenated copy of the
    13 x 13 x 24 convolution output is never written, and the large matmul keeps an
    even contraction length (4056 rather than 4057: about 1.4x faster on XLA's CPU)."""

    features: int

    @nn.compact
    def __call__(self, x, extra):
        width = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (width + extra.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return x @ kernel[:width] + extra @ kernel[width:] + bias


class Encoder(nn.Module):
    """LIDAR and previous reward -> encoded observation, over any leading dimensions.

    Every layer runs on a 2-D (samples, features) array: XLA's CPU backend computes the
    weight gradients of a dot with several batch-like leading dimensions (the learner's
    (T, B, 13, 13)) about twice as slowly as the same contraction flattened.
    """

    config: MPOConfig

    @nn.compact
    def __call__(self, lidar: jax.Array, prev_reward: jax.Array):
        c = self.config
        lead = lidar.shape[:-3]
        lidar = lidar.reshape((-1,) + lidar.shape[-3:])
        n = lidar.shape[0]
        # The 2x2 "valid" convolution as one dense layer over each cell's 2x2 patch: the
        # same function and parameter count, about 3x faster than XLA's CPU convolution.
        patches = jnp.concatenate([lidar[:, :-1, :-1, :], lidar[:, 1:, :-1, :],
                                   lidar[:, :-1, 1:, :], lidar[:, 1:, 1:, :]], axis=-1)
        x = nn.relu(nn.Dense(c.conv_channels, name="conv")(
            patches.reshape(-1, patches.shape[-1])))
        x = _DenseOfConcat(c.torso_sizes[0], name="linear_0")(x.reshape(n, -1),
                                                             prev_reward.reshape(n, 1))
        x = jnp.tanh(nn.LayerNorm(name="norm")(x))
        x = nn.elu(nn.Dense(c.torso_sizes[1], name="linear_1")(x))
        return nn.Dense(c.torso_sizes[2], name="linear_2")(x).reshape(lead + (-1,))


class Core(nn.Module):
    """The memory: an LSTM, or for the -EDAL ablation an MLP of the same width."""

    config: MPOConfig

    @nn.compact
    def __call__(self, carry: Carry, encoded: jax.Array):
        c = self.config
        if c.memory == "lstm":
            return nn.OptimizedLSTMCell(c.core_size, name="lstm")(carry, encoded)
        return carry, nn.elu(nn.Dense(c.core_size, name="mlp")(encoded))


class Torso(nn.Module):
    """Encoder then core. `encode` and `core` are also applied apart: the learner encodes
    a whole (T, B) sequence in one batch and scans only the core over time."""

    config: MPOConfig

    def setup(self):
        self.encoder = Encoder(self.config)
        self.memory = Core(self.config)

    def __call__(self, carry: Carry, lidar: jax.Array, prev_reward: jax.Array):
        return self.memory(carry, self.encoder(lidar, prev_reward))

    def encode(self, lidar, prev_reward):
        return self.encoder(lidar, prev_reward)

    def core(self, carry, encoded):
        return self.memory(carry, encoded)


_GATES = ("i", "f", "g", "o")


def lstm_weights(lstm_params):
    """OptimizedLSTMCell's parameters as one input kernel, one recurrent kernel, one bias
    (gate order i, f, g, o), so that the fused unroll needs no parameters of its own."""
    wx = jnp.concatenate([lstm_params["i" + g]["kernel"] for g in _GATES], axis=-1)
    wh = jnp.concatenate([lstm_params["h" + g]["kernel"] for g in _GATES], axis=-1)
    b = jnp.concatenate([lstm_params["h" + g]["bias"] for g in _GATES], axis=-1)
    return wx, wh, b


def _lstm_scan(wx, wh, b, c0, h0, xs, keep, residuals):
    """The LSTM over (T, B, I) inputs; the state is multiplied by keep (T, B) first."""
    size = wh.shape[0]
    t, batch = xs.shape[:2]
    # The input projection of every step in one matmul; only h @ wh stays in the loop.
    gates_x = (xs.reshape(t * batch, -1) @ wx + b).reshape(t, batch, 4 * size)

    def step(carry, inputs):
        c, h = carry
        gx, k = inputs
        c, h = c * k, h * k
        z = gx + h @ wh
        i = jax.nn.sigmoid(z[:, :size])
        f = jax.nn.sigmoid(z[:, size:2 * size])
        g = jnp.tanh(z[:, 2 * size:3 * size])
        o = jax.nn.sigmoid(z[:, 3 * size:])
        c = f * c + i * g
        h = o * jnp.tanh(c)
        return (c, h), ((h, jnp.concatenate([i, f, g, o], -1), c) if residuals else h)

    return jax.lax.scan(step, (c0, h0), (gates_x, keep[..., None]))


@jax.custom_vjp
def lstm_unroll(wx, wh, b, c0, h0, xs, keep):
    """Fused LSTM unroll: (hidden states (T, B, H), final cell, final hidden).

    The same function as nn.OptimizedLSTMCell stepped under lax.scan (gate order i, f,
    g, o; c' = f c + i g, h' = o tanh c'), with the state reset where keep is 0. The
    hand-written backward pass runs only the recurrence (dz @ wh^T) step by step and
    computes the weight and input gradients afterwards as three large matmuls over all
    T x B steps, instead of accumulating outer products of B rows at every step.
    """
    (c, h), hs = _lstm_scan(wx, wh, b, c0, h0, xs, keep, residuals=False)
    return hs, c, h


def _lstm_unroll_fwd(wx, wh, b, c0, h0, xs, keep):
    (c, h), (hs, gates, cs) = _lstm_scan(wx, wh, b, c0, h0, xs, keep, residuals=True)
    return (hs, c, h), (wx, wh, c0, h0, xs, keep, hs, gates, cs)


def _lstm_unroll_bwd(saved, cotangents):
    wx, wh, c0, h0, xs, keep, hs, gates, cs = saved
    dhs, dc_last, dh_last = cotangents
    size = wh.shape[0]
    k = keep[..., None]
    c_prev = jnp.concatenate([c0[None], cs[:-1]], axis=0) * k   # each step's (reset) input
    h_prev = jnp.concatenate([h0[None], hs[:-1]], axis=0) * k
    wh_t = wh.T

    def step(carry, inputs):
        dc, dh = carry
        dh_out, gate, c, cp, kt = inputs
        i, f = gate[:, :size], gate[:, size:2 * size]
        g, o = gate[:, 2 * size:3 * size], gate[:, 3 * size:]
        tc = jnp.tanh(c)
        dh = dh + dh_out
        dc = dc + dh * o * (1.0 - tc * tc)
        dz = jnp.concatenate([dc * g * i * (1.0 - i), dc * cp * f * (1.0 - f),
                              dc * i * (1.0 - g * g), dh * tc * o * (1.0 - o)], axis=-1)
        return ((dc * f) * kt, (dz @ wh_t) * kt), dz

    (dc0, dh0), dz = jax.lax.scan(step, (dc_last, dh_last), (dhs, gates, cs, c_prev, k),
                                  reverse=True)
    flat = lambda x: x.reshape(-1, x.shape[-1])
    dz2 = flat(dz)
    dwx = flat(xs).T @ dz2
    dwh = flat(h_prev).T @ dz2
    dxs = (dz2 @ wx.T).reshape(xs.shape)
    return dwx, dwh, dz2.sum(axis=0), dc0, dh0, dxs, jnp.zeros_like(keep)


lstm_unroll.defvjp(_lstm_unroll_fwd, _lstm_unroll_bwd)


class PolicyHead(nn.Module):
    config: MPOConfig
    action_dim: int

    @nn.compact
    def __call__(self, belief):
        c = self.config
        x = nn.elu(nn.Dense(c.head_size)(belief))
        x = nn.elu(nn.Dense(c.head_size)(x))
        mean = nn.Dense(self.action_dim, kernel_init=nn.initializers.variance_scaling(
            1e-4, "fan_in", "truncated_normal"), name="mean")(x)
        raw = nn.Dense(self.action_dim, bias_init=nn.initializers.constant(
            float(np.log(np.expm1(c.init_stddev)))), name="stddev")(x)
        return mean, jax.nn.softplus(raw) + c.min_stddev


class CriticHead(nn.Module):
    """Q(belief, action) = MLP(LayerNorm(W_b belief + W_a action + c)).

    The first layer is split into its belief and action parts so that the learner can
    project each belief once and reuse it for all N sampled actions: the same function,
    several times cheaper at the paper's 100 samples.
    """

    config: MPOConfig

    def setup(self):
        size = self.config.head_size
        self.belief_projection = nn.Dense(size)
        self.action_projection = nn.Dense(size, use_bias=False)
        self.norm = nn.LayerNorm()
        self.hidden = nn.Dense(size)
        self.value = nn.Dense(1)

    def project(self, belief):
        return self.belief_projection(belief)

    def from_projection(self, projected, action):
        x = nn.elu(self.norm(projected + self.action_projection(action)))
        x = nn.elu(self.hidden(x))
        return self.value(x)[..., 0]

    def __call__(self, belief, action):
        return self.from_projection(self.project(belief), action)


def _relu_trunk(x, sizes):
    """The auxiliary heads' shared shape: ReLU Dense layers of `sizes`, created in the
    calling module's scope (their parameters are its Dense_0, Dense_1, ...)."""
    for size in sizes:
        x = nn.relu(nn.Dense(size)(x))
    return x


class AttentionHead(nn.Module):
    config: MPOConfig

    @nn.compact
    def __call__(self, belief, action):
        x = _relu_trunk(jnp.concatenate([belief, action], axis=-1), self.config.attention_sizes)
        return nn.Dense(3)(x)


class NextGoalHead(nn.Module):
    """belief -> the goal that pays next (config.next_goal_weight > 0 only), a PRIVILEGED
    auxiliary target, never an input: its egocentric position / next_goal_scale
    (next_goal_target "position", 3 numbers) or logits over its colour (next_goal_target
    "colour", one per dimensions.GOAL_PALETTE entry)."""

    config: MPOConfig

    @nn.compact
    def __call__(self, belief):
        x = _relu_trunk(belief, self.config.attention_sizes)
        outputs = 3 if self.config.next_goal_target == "position" else len(GOAL_PALETTE)
        return nn.Dense(outputs)(x)


class RecentGoalsHead(nn.Module):
    """belief -> logits (..., RECENT_GOALS, len(GOAL_PALETTE)) over the colours of the
    player's own last goal entries, most recent first (config.recent_goals_weight > 0
    only; a training target read from the game's state, never an input)."""

    config: MPOConfig

    @nn.compact
    def __call__(self, belief):
        x = _relu_trunk(belief, self.config.attention_sizes)
        logits = nn.Dense(RECENT_GOALS * len(GOAL_PALETTE))(x)
        return logits.reshape(logits.shape[:-1] + (RECENT_GOALS, len(GOAL_PALETTE)))


@dataclasses.dataclass(frozen=True)
class Networks:
    """The agent's functions; every one is pure in `params`."""

    config: MPOConfig
    action_dim: int

    @property
    def _torso(self):
        return Torso(self.config)

    def init(self, key: jax.Array) -> Params:
        c = self.config
        k1, k2, k3, k4 = jax.random.split(key, 4)
        carry = self.initial_state(1)
        lidar = jnp.zeros((1, 14, 14, 9))
        reward = jnp.zeros((1,))
        belief = jnp.zeros((1, c.core_size))
        action = jnp.zeros((1, self.action_dim))
        params = {
            "torso": self._torso.init(k1, carry, lidar, reward)["params"],
            "policy": PolicyHead(c, self.action_dim).init(k2, belief)["params"],
            "critic": CriticHead(c).init(k3, belief, action)["params"],
            "attention": AttentionHead(c).init(k4, belief, action)["params"],
        }
        if c.next_goal_weight > 0:
            # Its own key, folded from the first: the other heads start as without it.
            params["next_goal"] = NextGoalHead(c).init(jax.random.fold_in(key, 0x6E67),
                                                       belief)["params"]
        if c.recent_goals_weight > 0:
            params["recent_goals"] = RecentGoalsHead(c).init(
                jax.random.fold_in(key, 0x7267), belief)["params"]
        return params

    def initial_state(self, batch: int) -> Carry:
        zeros = jnp.zeros((batch, self.config.core_size))
        return (zeros, zeros)

    def torso_step(self, params: Params, carry: Carry, lidar, prev_reward):
        return self._torso.apply({"params": params["torso"]}, carry, lidar, prev_reward)

    def unroll(self, params: Params, carry: Carry, lidar, prev_reward, is_first):
        """Beliefs over a (T, B, ...) sequence; the state resets where is_first (T, B).

        The same function as `torso_step` applied step by step (tests/agent/test_agent_core.py):
        the encoder runs on all T x B observations at once and the LSTM through the
        fused `lstm_unroll`; the MLP core (-EDAL) has no recurrence to scan.
        """
        variables = {"params": params["torso"]}
        encoded = self._torso.apply(variables, lidar, prev_reward, method=Torso.encode)
        keep = 1.0 - is_first.astype(jnp.float32)
        if self.config.memory == "lstm":
            wx, wh, b = lstm_weights(params["torso"]["memory"]["lstm"])
            beliefs, c, h = lstm_unroll(wx, wh, b, carry[0], carry[1], encoded, keep)
            return beliefs, (c, h)
        t, batch = encoded.shape[:2]
        _, beliefs = self._torso.apply(variables, carry, encoded.reshape(t * batch, -1),
                                       method=Torso.core)
        beliefs = beliefs.reshape(t, batch, -1)
        # The scan of the step function would multiply the (unchanged) state by keep at
        # every step: zero where the sequence holds an episode start, else as it was.
        alive = jnp.prod(keep, axis=0)[:, None]
        return beliefs, jax.tree.map(lambda s: s * alive, carry)

    def policy(self, params: Params, belief):
        return PolicyHead(self.config, self.action_dim).apply({"params": params["policy"]}, belief)

    def critic(self, params: Params, belief, embedded_action):
        return CriticHead(self.config).apply({"params": params["critic"]}, belief, embedded_action)

    def critic_projection(self, params: Params, belief):
        """The belief's part of the critic's first layer, to reuse across sampled actions."""
        return CriticHead(self.config).apply({"params": params["critic"]}, belief,
                                             method=CriticHead.project)

    def critic_from_projection(self, params: Params, projected, embedded_action):
        return CriticHead(self.config).apply({"params": params["critic"]}, projected,
                                             embedded_action, method=CriticHead.from_projection)

    def sampled_critic(self, params: Params, belief, raw_actions, rows_per_chunk: int = 1024):
        """Q(belief, tanh(u_i)) for N raw actions per belief: belief (..., C), raw_actions
        (N, ..., D) -> (N, ...). No gradient is meant to flow (the learner's target critic).

        The belief projection is computed once per belief; the rest of the critic runs on
        chunks of about `rows_per_chunk` (belief, action) rows, every sample of a few
        beliefs at a time, whose activations stay in the CPU's cache (about 2x faster
        than one pass over all N x T x B rows, and bounded in memory).
        """
        lead, n, d = belief.shape[:-1], raw_actions.shape[0], raw_actions.shape[-1]
        projected = self.critic_projection(params, belief.reshape(-1, belief.shape[-1]))
        states = projected.shape[0]
        per_chunk = max(1, min(states, rows_per_chunk // n))
        chunks = -(-states // per_chunk)
        pad = chunks * per_chunk - states
        actions = embed_action(raw_actions.reshape(n, states, d))
        projected = jnp.pad(projected, ((0, pad), (0, 0))).reshape(chunks, 1, per_chunk, -1)
        actions = jnp.pad(actions, ((0, 0), (0, pad), (0, 0)))
        actions = actions.reshape(n, chunks, per_chunk, d).transpose(1, 0, 2, 3)
        q = jax.lax.map(lambda xs: self.critic_from_projection(params, *xs),
                        (projected, actions))                          # (chunks, N, per_chunk)
        q = q.transpose(1, 0, 2).reshape(n, chunks * per_chunk)[:, :states]
        return q.reshape((n,) + lead)

    def next_goal(self, params: Params, belief):
        return NextGoalHead(self.config).apply({"params": params["next_goal"]}, belief)

    def recent_goals(self, params: Params, belief):
        return RecentGoalsHead(self.config).apply({"params": params["recent_goals"]}, belief)

    def attention(self, params: Params, belief, embedded_action):
        return AttentionHead(self.config).apply({"params": params["attention"]}, belief,
                                                embedded_action)


def embed_action(raw_action):
    """The paper's action embedding: environment actions are tanh of the Gaussian sample."""
    return jnp.tanh(raw_action)
