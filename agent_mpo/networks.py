"""The MEDAL agent's networks (Flax linen), as pure functions of a parameter tree.

    LIDAR (14,14,9) --conv 24 2x2, relu--> flatten ++ prev_reward --linear 128, LayerNorm,
    tanh, linear 256, elu, linear 256--> encoded --LSTM (or equally sized MLP)--> belief
    belief --> policy head: diagonal Gaussian over pre-tanh actions (actions = tanh(u))
    belief, tanh(u) --> critic head: Q
    belief, tanh(u) --> attention head: MLP 32, 64 (relu) --> the co-player's egocentric
    position / attention_scale (the AVATAR reading is a target, never an input)

Flax linen rather than Haiku: it is maintained, and its init/apply functions keep the
parameters a plain tree, which the target networks, the optimisers' partition and the
checkpoints all use as is. Parameter tree: {"torso", "policy", "critic", "attention"}.
The paper's critic optimiser is "applied only to the critic network" and its actor
optimiser to "policy, encoder, RNN and attention loss networks": the critic's loss also
trains the shared encoder and LSTM, with the actor's optimiser. (Cutting that gradient
leaves the belief to the policy and attention losses alone, and the agent then fails to
learn even a bandit whose answer is in the LIDAR: tests/test_agent_learning.py.)
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agent_mpo.config import MPOConfig

Params = Any
Carry = tuple[jax.Array, jax.Array]  # (cell, hidden) for the LSTM; the MLP carries zeros

NETWORK_INPUTS = ("lidar", "prev_reward")   # what the networks read
LOSS_TARGETS = ("avatar", "avatar_visible")  # privileged: loss targets only


class Encoder(nn.Module):
    """LIDAR and previous reward -> encoded observation, over any leading dimensions."""

    config: MPOConfig

    @nn.compact
    def __call__(self, lidar: jax.Array, prev_reward: jax.Array):
        c = self.config
        # The 2x2 "valid" convolution as one dense layer over each cell's 2x2 patch: the
        # same function and parameter count, about 3x faster than XLA's CPU convolution.
        patches = jnp.concatenate([lidar[..., :-1, :-1, :], lidar[..., 1:, :-1, :],
                                   lidar[..., :-1, 1:, :], lidar[..., 1:, 1:, :]], axis=-1)
        x = nn.relu(nn.Dense(c.conv_channels, name="conv")(patches))
        x = x.reshape(x.shape[:-3] + (-1,))
        x = jnp.concatenate([x, prev_reward[..., None]], axis=-1)
        x = jnp.tanh(nn.LayerNorm(name="norm")(nn.Dense(c.torso_sizes[0], name="linear_0")(x)))
        x = nn.elu(nn.Dense(c.torso_sizes[1], name="linear_1")(x))
        return nn.Dense(c.torso_sizes[2], name="linear_2")(x)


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


class AttentionHead(nn.Module):
    config: MPOConfig

    @nn.compact
    def __call__(self, belief, action):
        x = jnp.concatenate([belief, action], axis=-1)
        for size in self.config.attention_sizes:
            x = nn.relu(nn.Dense(size)(x))
        return nn.Dense(3)(x)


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
        return {
            "torso": self._torso.init(k1, carry, lidar, reward)["params"],
            "policy": PolicyHead(c, self.action_dim).init(k2, belief)["params"],
            "critic": CriticHead(c).init(k3, belief, action)["params"],
            "attention": AttentionHead(c).init(k4, belief, action)["params"],
        }

    def initial_state(self, batch: int) -> Carry:
        zeros = jnp.zeros((batch, self.config.core_size))
        return (zeros, zeros)

    def torso_step(self, params: Params, carry: Carry, lidar, prev_reward):
        return self._torso.apply({"params": params["torso"]}, carry, lidar, prev_reward)

    def unroll(self, params: Params, carry: Carry, lidar, prev_reward, is_first):
        """Beliefs over a (T, B, ...) sequence; the state resets where is_first (T, B)."""
        variables = {"params": params["torso"]}
        encoded = self._torso.apply(variables, lidar, prev_reward, method=Torso.encode)

        def step(carry, inputs):
            encoded_t, first_t = inputs
            keep = (1.0 - first_t.astype(jnp.float32))[:, None]
            carry = jax.tree.map(lambda s: s * keep, carry)
            return self._torso.apply(variables, carry, encoded_t, method=Torso.core)

        final, beliefs = jax.lax.scan(step, carry, (encoded, is_first))
        return beliefs, final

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

    def attention(self, params: Params, belief, embedded_action):
        return AttentionHead(self.config).apply({"params": params["attention"]}, belief,
                                                embedded_action)


def embed_action(raw_action):
    """The paper's action embedding: environment actions are tanh of the Gaussian sample."""
    return jnp.tanh(raw_action)
