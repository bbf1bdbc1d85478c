"""The acting side (Acme's actor shape): observe_first, select_action, observe, update.

The actor carries the recurrent state between steps and resets it at every episode's
first observation. It samples u ~ N(mean, stddev) and sends tanh(u) to the environment;
with `deterministic=True` it sends tanh(mean) (evaluation). `belief` is the torso's
output at the last step (the LSTM's hidden state), which the neural probes record.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from agent_mpo import losses
from agent_mpo.networks import Networks, Params, embed_action
from agent_mpo.replay import SequenceAdder


def make_policy_step(networks: Networks):
    """jit-compiled: (params, carry, lidar, prev_reward, key, deterministic) ->
    (raw action u, its log-probability, env action, new carry)."""

    def step(params, carry, lidar, prev_reward, key, deterministic):
        carry, belief = networks.torso_step(params, carry, lidar[None], prev_reward[None])
        mean, stddev = networks.policy(params, belief)
        noise = jax.random.normal(key, mean.shape)
        raw = jnp.where(deterministic, mean, mean + stddev * noise)
        log_prob = losses.gaussian_log_prob(mean, stddev, raw)
        return raw[0], log_prob[0], embed_action(raw)[0], carry

    return jax.jit(step)


class Actor:
    """Acts in one environment; optionally writes its experience through an adder."""

    def __init__(self, networks: Networks, variables: Callable[[], Params] | Params,
                 adder: SequenceAdder | None = None, seed: int = 0,
                 deterministic: bool = False, policy_step=None):
        self._networks = networks
        self._source = variables if callable(variables) else (lambda: variables)
        self._params = self._source()
        self._adder = adder
        self._key = jax.random.PRNGKey(seed)
        self._deterministic = deterministic
        self._step = policy_step or make_policy_step(networks)
        self._carry = networks.initial_state(1)
        self._is_first = True
        self._pending = None
        self._belief_inputs = None  # (carry before, lidar, prev_reward) of the last step
        self._belief_step = None

    def observe_first(self, timestep) -> None:
        self._carry = self._networks.initial_state(1)
        self._is_first = True
        self._belief_inputs = None

    def select_action(self, observation) -> np.ndarray:
        self._key, key = jax.random.split(self._key)
        state_before = self._carry
        lidar = jnp.asarray(observation["lidar"])
        prev_reward = jnp.asarray(observation["prev_reward"])
        raw, log_prob, action, self._carry = self._step(
            self._params, self._carry, lidar, prev_reward, key, self._deterministic)
        self._belief_inputs = (state_before, lidar, prev_reward)
        if self._adder is not None:
            self._pending = (observation, self._is_first,
                             np.stack([np.asarray(s[0]) for s in state_before]),
                             np.asarray(raw), float(log_prob))
        self._is_first = False
        return np.asarray(action, dtype=np.float64)

    def observe(self, action, next_timestep) -> None:
        if self._adder is None or self._pending is None:
            return
        observation, is_first, state, raw, log_prob = self._pending
        self._pending = None
        # A time-limit end counts as terminal for the returns (documented in replay.py).
        discount = 0.0 if next_timestep.last() else float(next_timestep.discount)
        self._adder.add(observation, is_first, state, raw, log_prob,
                        float(next_timestep.reward), discount)

    def update(self, wait: bool = False) -> None:
        self._params = self._source()

    @property
    def core_state(self):
        return self._carry

    @property
    def belief(self) -> np.ndarray | None:
        """The belief (core_size,) that chose the last action; None before an episode's first.

        For the LSTM it is the hidden state h of the carry, which is the cell's output; the
        MLP core (-EDAL) keeps no state, so its output is recomputed from the last inputs.
        """
        if self._belief_inputs is None:
            return None
        if self._networks.config.memory == "lstm":
            return np.asarray(self._carry[1][0])
        if self._belief_step is None:
            networks = self._networks
            self._belief_step = jax.jit(lambda params, carry, lidar, reward: networks.torso_step(
                params, carry, lidar[None], reward[None])[1][0])
        return np.asarray(self._belief_step(self._params, *self._belief_inputs))
