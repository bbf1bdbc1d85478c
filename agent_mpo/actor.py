"""The acting side (Acme's actor shape): observe_first, select_action, observe, update.

The actor carries the recurrent state between steps and resets it at every episode's
first observation. It samples u ~ N(mean, stddev) and sends tanh(u) to the environment;
with `deterministic=True` it sends tanh(mean) (evaluation). `belief` is the torso's
output at the last step (the LSTM's hidden state), which the neural probes record.

Acting runs the networks' function in NumPy (`acting_weights`, `acting_step`), for a
batch of worlds at once (`ActorGroup`; one world is a batch of one). At batch 1 an XLA
call costs more than its arithmetic, and it shares XLA's runtime and thread pool with a
learner in the same process: on the 2-core machine the jit-compiled step took 1.0 ms
alone and 2.3 ms beside the learner's thread, this one 0.31 ms and 0.37 ms (with one BLAS
thread: agent_mpo.process_settings). tests/agent/test_agent_core.py checks it against the
learner's unroll and the policy head, for the LSTM and the MLP core.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Callable

import numpy as np

from agent_mpo.networks import Networks, Params
from agent_mpo.replay import SequenceAdder
from agent_mpo.shaping import SHAPING_BONUS

_LOG_2PI = math.log(2.0 * math.pi)
_LAYER_NORM_EPSILON = 1e-6  # flax.linen.LayerNorm's default, as in the encoder


def acting_weights(networks: Networks, params: Params) -> dict[str, np.ndarray]:
    """The torso's and policy head's parameters as float32 host arrays, with the LSTM's
    gate kernels fused in the order (i, f, g, o) of networks.lstm_unroll."""
    as_array = lambda x: np.asarray(x, np.float32)
    encoder = params["torso"]["encoder"]
    policy = params["policy"]
    weights = {f"{layer}/{name}": as_array(encoder[layer][name])
               for layer in ("conv", "linear_0", "linear_1", "linear_2")
               for name in ("kernel", "bias")}
    weights["norm/scale"] = as_array(encoder["norm"]["scale"])
    weights["norm/bias"] = as_array(encoder["norm"]["bias"])
    memory = params["torso"]["memory"]
    if networks.config.memory == "lstm":
        gates = ("i", "f", "g", "o")
        weights["lstm/wx"] = np.concatenate([as_array(memory["lstm"]["i" + g]["kernel"])
                                             for g in gates], axis=-1)
        weights["lstm/wh"] = np.concatenate([as_array(memory["lstm"]["h" + g]["kernel"])
                                             for g in gates], axis=-1)
        weights["lstm/b"] = np.concatenate([as_array(memory["lstm"]["h" + g]["bias"])
                                            for g in gates], axis=-1)
    else:
        weights["mlp/kernel"] = as_array(memory["mlp"]["kernel"])
        weights["mlp/bias"] = as_array(memory["mlp"]["bias"])
    for layer in ("Dense_0", "Dense_1", "mean", "stddev"):
        weights[f"policy/{layer}/kernel"] = as_array(policy[layer]["kernel"])
        weights[f"policy/{layer}/bias"] = as_array(policy[layer]["bias"])
    return weights


def _elu(x):
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0)))


def _sigmoid(x):
    return 0.5 * (np.tanh(0.5 * x) + 1.0)  # = 1 / (1 + exp(-x)), without overflow


def acting_step(weights: dict[str, np.ndarray], min_stddev: float, carry, lidar, prev_reward):
    """Networks.torso_step then Networks.policy for a batch of B observations, in NumPy:
    (carry (c, h) each (B, core), lidar (B, 14, 14, 9), prev_reward (B,)) ->
    (new carry, belief (B, core), mean (B, A), stddev (B, A)). Every layer is one
    matrix-matrix product over the batch (the weights are read once for all B)."""
    w = weights
    batch = lidar.shape[0]
    # The 2x2 "valid" convolution as a dense layer over each cell's 2x2 patch (Encoder).
    patches = np.concatenate([lidar[:, :-1, :-1], lidar[:, 1:, :-1], lidar[:, :-1, 1:],
                              lidar[:, 1:, 1:]], axis=-1)
    x = patches.reshape(-1, patches.shape[-1]) @ w["conv/kernel"] + w["conv/bias"]
    x = np.maximum(x, 0.0).reshape(batch, -1)
    kernel = w["linear_0/kernel"]
    x = (x @ kernel[:-1] + np.asarray(prev_reward, np.float32).reshape(batch, 1) * kernel[-1]
         + w["linear_0/bias"])
    mean = x.mean(axis=-1, keepdims=True)
    variance = np.maximum(np.mean(x * x, axis=-1, keepdims=True) - mean * mean, 0.0)
    x = (x - mean) / np.sqrt(variance + np.float32(_LAYER_NORM_EPSILON))  # flax's fast variance
    x = np.tanh(x * w["norm/scale"] + w["norm/bias"])
    x = _elu(x @ w["linear_1/kernel"] + w["linear_1/bias"])
    encoded = x @ w["linear_2/kernel"] + w["linear_2/bias"]
    if "lstm/wx" in w:
        c, h = carry
        z = encoded @ w["lstm/wx"] + h @ w["lstm/wh"] + w["lstm/b"]
        size = c.shape[-1]
        i, f = _sigmoid(z[:, :size]), _sigmoid(z[:, size:2 * size])
        g, o = np.tanh(z[:, 2 * size:3 * size]), _sigmoid(z[:, 3 * size:])
        c = f * c + i * g
        h = o * np.tanh(c)
        carry, belief = (c, h), h
    else:
        belief = _elu(encoded @ w["mlp/kernel"] + w["mlp/bias"])
    y = _elu(belief @ w["policy/Dense_0/kernel"] + w["policy/Dense_0/bias"])
    y = _elu(y @ w["policy/Dense_1/kernel"] + w["policy/Dense_1/bias"])
    mean = y @ w["policy/mean/kernel"] + w["policy/mean/bias"]
    raw_stddev = y @ w["policy/stddev/kernel"] + w["policy/stddev/bias"]
    stddev = np.logaddexp(raw_stddev, 0.0).astype(np.float32) + np.float32(min_stddev)
    return carry, belief, mean, stddev


def gaussian_log_prob(mean, stddev, x) -> float:
    """losses.gaussian_log_prob for one action, in NumPy."""
    z = (x - mean) / stddev
    return float(np.sum(-0.5 * z * z - np.log(stddev) - 0.5 * _LOG_2PI))


class Actor:
    """Acts in one environment; optionally writes its experience through an adder.

    It decides every config.action_repeat steps and repeats its action in between. What a
    decision sees as the previous reward is the sum of the rewards since the last
    decision (the environment's own at action_repeat 1); what it stores as its reward is
    their sum discounted per environment step, and the learner discounts per decision.
    A training world's "shaping_bonus" observation (agent_mpo.shaping) is added to the
    stored reward only.
    """

    def __init__(self, networks: Networks, variables: Callable[[], Params] | Params,
                 adder: SequenceAdder | None = None, seed: int = 0,
                 deterministic: bool = False):
        self._networks = networks
        config = networks.config
        self._repeat = config.action_repeat
        self._discount = config.discount
        self._bootstrap_time_limit = config.bootstrap_time_limit
        self._source = variables if callable(variables) else (lambda: variables)
        self._params = None
        self.update()
        self._adder = adder
        self._rng = np.random.default_rng(seed)
        self._deterministic = deterministic
        self.observe_first(None)

    def _initial_state(self):
        zeros = np.zeros(self._networks.config.core_size, np.float32)
        return (zeros, zeros)

    def observe_first(self, timestep) -> None:
        self._carry = self._initial_state()
        self._is_first = True
        self._belief = None
        self._mean = None
        self._pending = None
        self._action = None
        self._held = 0                 # environment steps the current action was sent for
        self._window_reward = 0.0      # rewards since the last decision (the network's input)
        self._window_return = 0.0      # the same, discounted per step (the stored reward)

    def _decision_observation(self, observation):
        if self._repeat == 1:
            return observation
        return {**observation, "prev_reward": np.float32(self._window_reward)}

    def select_action(self, observation) -> np.ndarray:
        if self._holding():
            return self._hold()
        observation, lidar, prev_reward = self._decision_inputs(observation)
        state_before = self._carry
        carry, belief, mean, stddev = acting_step(
            self._weights, self._networks.config.min_stddev,
            tuple(s[None] for s in state_before), lidar[None], np.reshape(prev_reward, (1,)))
        return self._decide(observation, state_before, tuple(s[0] for s in carry), belief[0],
                            mean[0], stddev[0])

    def _holding(self) -> bool:
        """Whether this step repeats the current action (no decision)."""
        return self._action is not None and self._held < self._repeat

    def _hold(self) -> np.ndarray:
        self._held += 1
        return self._action

    def _decision_inputs(self, observation):
        """(the observation the decision sees and stores, its LIDAR, its previous reward)."""
        observation = self._decision_observation(observation)
        return (observation, np.asarray(observation["lidar"], np.float32),
                np.float32(observation["prev_reward"]))

    def _decide(self, observation, state_before, carry, belief, mean, stddev) -> np.ndarray:
        """Samples (or takes the mean of) the decision's action and stores what the adder
        needs once its reward is known."""
        self._carry, self._belief, self._mean = carry, belief, mean
        if self._deterministic:
            raw = mean
        else:
            raw = mean + stddev * self._rng.standard_normal(mean.shape, dtype=np.float32)
        if self._adder is not None:
            self._pending = (observation, self._is_first, np.stack(state_before), raw,
                             gaussian_log_prob(mean, stddev, raw))
        self._is_first = False
        self._action = np.tanh(raw).astype(np.float64)
        self._held, self._window_reward, self._window_return = 1, 0.0, 0.0
        return self._action

    def observe(self, action, next_timestep) -> None:
        reward = float(next_timestep.reward or 0.0)
        # A PRIVILEGED shaping bonus (agent_mpo.shaping) enters the stored return only,
        # never the previous-reward input.
        observation = next_timestep.observation
        bonus = (observation.get(SHAPING_BONUS)
                 if self._adder is not None and isinstance(observation, Mapping) else None)
        stored = reward if bonus is None else reward + float(bonus)
        self._window_return += self._discount ** (self._held - 1) * stored
        self._window_reward += reward
        last = next_timestep.last()
        if self._adder is None or self._pending is None or not (last or self._held == self._repeat):
            return
        observation, is_first, state, raw, log_prob = self._pending
        self._pending = None
        bootstrap = last and self._bootstrap_time_limit and float(next_timestep.discount) > 0
        # Without bootstrapping a time-limit end counts as terminal for the returns.
        discount = float(next_timestep.discount) if (bootstrap or not last) else 0.0
        self._adder.add(observation, is_first, state, raw, log_prob,
                        self._window_return, discount)
        if bootstrap:  # the final observation, for its value only
            final = {**next_timestep.observation, "prev_reward": np.float32(self._window_reward)}
            self._adder.add(final, False, np.stack(self._carry),
                            np.zeros_like(raw), 0.0, 0.0, 0.0, acted=False)

    def update(self, wait: bool = False) -> None:
        """Takes the source's newest parameters (converted only when they changed)."""
        params = self._source()
        if params is not self._params:
            self._params = params
            self._weights = acting_weights(self._networks, params)

    def _share_weights(self, other: "Actor") -> None:
        self._params, self._weights = other._params, other._weights

    @property
    def core_state(self):
        """A copy of the recurrent state (c, h), each (1, core_size) as the networks take it."""
        return tuple(s[None].copy() for s in self._carry)

    @property
    def belief(self) -> np.ndarray | None:
        """The belief (core_size,) that chose the last action; None before an episode's first.

        For the LSTM it is the hidden state h, which is the cell's output; for the MLP core
        (-EDAL) the core's output.
        """
        return None if self._belief is None else self._belief.copy()

    @property
    def networks(self) -> Networks:
        return self._networks

    @property
    def params(self) -> Params:
        """The parameters it acts with (the source's newest at the last `update`)."""
        return self._params

    @property
    def decided(self) -> bool:
        """Whether the last `select_action` was a decision (not a repeat of the action)."""
        return self._action is not None and self._held == 1

    @property
    def action(self) -> np.ndarray | None:
        """The action the last decision sent (tanh of its sample, or of the mean)."""
        return None if self._action is None else self._action.copy()

    @property
    def mean_action(self) -> np.ndarray | None:
        """tanh of the policy's mean at the last decision (the deterministic action)."""
        return None if self._mean is None else np.tanh(self._mean).astype(np.float64)


class ActorGroup:
    """B actors of one parameter source, one per world, deciding together: the worlds
    whose step is a decision go through one batched `acting_step` (matrix-matrix
    products), the others repeat their action. Each actor keeps its own recurrent state,
    random stream and adder, so a group acts as its actors would one by one (up to the
    float rounding of a batched product)."""

    def __init__(self, actors: list[Actor]):
        if not actors:
            raise ValueError("ActorGroup needs at least one actor (got none)")
        if any(a._networks is not actors[0]._networks for a in actors):
            raise ValueError("an ActorGroup's actors must share one Networks")
        self.actors = list(actors)
        self.update()

    def __len__(self) -> int:
        return len(self.actors)

    def update(self) -> None:
        """Takes the source's newest parameters, converted once for all B."""
        first, *rest = self.actors
        first.update()
        for actor in rest:
            actor._share_weights(first)

    def select_actions(self, observations) -> list[np.ndarray]:
        """One action per actor, for its world's observation."""
        if len(observations) != len(self.actors):
            raise ValueError(f"observations: {len(observations)} given for "
                             f"{len(self.actors)} actors")
        actions: list[np.ndarray | None] = [None] * len(self.actors)
        deciding, inputs = [], []
        for k, (actor, observation) in enumerate(zip(self.actors, observations)):
            if actor._holding():
                actions[k] = actor._hold()
            else:
                deciding.append(k)
                inputs.append(actor._decision_inputs(observation))
        if deciding:
            first = self.actors[deciding[0]]
            before = [self.actors[k]._carry for k in deciding]
            carry, belief, mean, stddev = acting_step(
                first._weights, first._networks.config.min_stddev,
                tuple(np.stack([b[i] for b in before]) for i in range(2)),
                np.stack([lidar for _, lidar, _ in inputs]),
                np.array([reward for _, _, reward in inputs], np.float32))
            for j, k in enumerate(deciding):
                actions[k] = self.actors[k]._decide(
                    inputs[j][0], before[j], (carry[0][j], carry[1][j]), belief[j],
                    mean[j], stddev[j])
        return actions
