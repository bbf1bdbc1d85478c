"""What the agent believes, for evaluation recordings: `belief_of(actor, snapshot)`.

After each decision of an `Actor`, `belief_of` turns its belief into the suite's
agent-agnostic `goalcycle_suite.recording.Belief`, which `RecordingEnvironment
.record_belief` writes on the belief topics:

  coplayer_position  the attention head's prediction in the world frame. The head reads
                     (belief, action taken) and predicts the co-player's offset in the
                     focal player's frame (x forward, y left, z up) divided by
                     config.attention_scale, the AVATAR sensor's reading / scale
                     (learner.py); so the world position is the focal position plus the
                     offset x scale turned by the focal yaw. None for agents trained
                     without the attention loss (MED--: the head is untrained).
  mean_action        tanh of the policy's Gaussian mean;
  value              the critic at the mean action, Q(belief, tanh(mean));
  neurons            the chosen belief units' activations, "unit_<i>" (e.g. the social
                     neurons of eval's neural probe, which the caller passes).

The critic and attention heads run in NumPy on the host (float32), as the actor's torso
and policy do; they are evaluated for evaluation recordings only, never in training.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from goalcycle_suite.recording import Belief

from agent_mpo.actor import Actor
from agent_mpo.networks import Networks, Params

_LAYER_NORM_EPSILON = 1e-6  # flax.linen.LayerNorm's default, as in the critic


def head_weights(networks: Networks, params: Params) -> dict[str, np.ndarray]:
    """The critic's and attention head's parameters as float32 host arrays."""
    as_array = lambda x: np.asarray(x, np.float32)
    critic = params["critic"]
    weights = {f"critic/{layer}/{name}": as_array(critic[layer][name])
               for layer in ("belief_projection", "hidden", "value")
               for name in ("kernel", "bias")}
    weights["critic/action_projection/kernel"] = as_array(
        critic["action_projection"]["kernel"])
    weights["critic/norm/scale"] = as_array(critic["norm"]["scale"])
    weights["critic/norm/bias"] = as_array(critic["norm"]["bias"])
    attention = params["attention"]
    layers = len(networks.config.attention_sizes) + 1
    for k in range(layers):
        for name in ("kernel", "bias"):
            weights[f"attention/{k}/{name}"] = as_array(attention[f"Dense_{k}"][name])
    weights["attention/layers"] = np.asarray(layers)
    return weights


def _elu(x):
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))


def critic_value(weights, belief: np.ndarray, action: np.ndarray) -> np.ndarray:
    """networks.critic in NumPy: Q(belief (..., C), action (..., D)) -> (...)."""
    w = weights
    x = belief @ w["critic/belief_projection/kernel"] + w["critic/belief_projection/bias"] \
        + action @ w["critic/action_projection/kernel"]
    mean = x.mean(axis=-1, keepdims=True)
    variance = np.square(x - mean).mean(axis=-1, keepdims=True)
    x = (x - mean) / np.sqrt(variance + _LAYER_NORM_EPSILON) * w["critic/norm/scale"] \
        + w["critic/norm/bias"]
    x = _elu(_elu(x) @ w["critic/hidden/kernel"] + w["critic/hidden/bias"])
    return (x @ w["critic/value/kernel"] + w["critic/value/bias"])[..., 0]


def attention_offset(weights, belief: np.ndarray, action: np.ndarray) -> np.ndarray:
    """networks.attention in NumPy: the predicted egocentric offset / attention_scale."""
    x = np.concatenate([belief, action], axis=-1)
    layers = int(weights["attention/layers"])
    for k in range(layers):
        x = x @ weights[f"attention/{k}/kernel"] + weights[f"attention/{k}/bias"]
        if k < layers - 1:
            x = np.maximum(x, 0.0)
    return x


def egocentric_to_world(offset, position, yaw: float) -> tuple[float, float, float]:
    """A point at `offset` (x forward, y left, z up) from a player at `position` facing
    `yaw`, in the world frame: the inverse of the AVATAR sensor's transform
    (goalcycle_suite.rules.geometry.nearest_egocentric_in)."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy, dz = (float(v) for v in offset)
    return (float(position[0]) + c * dx - s * dy, float(position[1]) + s * dx + c * dy,
            float(position[2]) + dz)


def _weights_of(actor: Actor) -> dict[str, np.ndarray]:
    """The actor's head weights, converted once per parameter set."""
    cached = actor.__dict__.get("_belief_heads")
    if cached is None or cached[0] is not actor.params:
        cached = (actor.params, head_weights(actor.networks, actor.params))
        actor.__dict__["_belief_heads"] = cached
    return cached[1]


def belief_of(actor: Actor, snapshot, neurons: Sequence[int] = ()) -> Belief | None:
    """The belief that chose `actor`'s last action, in the state `snapshot` it acted on
    (the task's snapshot before the step); None when that call repeated an action
    (config.action_repeat > 1) or before the first decision.

    neurons: belief units to record, as "unit_<i>"; each in [0, config.core_size).
    """
    if not actor.decided:
        return None
    config = actor.networks.config
    units = []
    for unit in neurons:
        if isinstance(unit, bool) or not isinstance(unit, (int, np.integer)) \
                or not 0 <= unit < config.core_size:
            raise ValueError(f"neurons: unit {unit!r} is not a belief unit; expected integers "
                             f"in [0, {config.core_size}) (config.core_size)")
        units.append(int(unit))
    weights = _weights_of(actor)
    belief = actor.belief
    mean_action = actor.mean_action
    value = critic_value(weights, belief, mean_action.astype(np.float32))
    position = None
    if config.attention:
        offset = attention_offset(weights, belief, actor.action.astype(np.float32))
        focal = snapshot.players[0]
        position = egocentric_to_world(offset * config.attention_scale, focal.position,
                                       focal.yaw)
    return Belief(coplayer_position=position, mean_action=np.clip(mean_action, -1.0, 1.0),
                  value=float(value),
                  neurons={f"unit_{u}": float(belief[u]) for u in units})
