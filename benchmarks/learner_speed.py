"""Learner and actor throughput, against a bare LSTM and the bare network in the same run.

    python benchmarks/learner_speed.py [--presets cpu paper] [--repeats 5]

For each preset (time steps, "samples", per second; T x B samples per update):
  learner:   one full MPO update as Learner.step runs it (jit-compiled, the training
             state donated and carried from update to update): online unroll forward
             and backward, target unroll, N-sample target critic, Retrace, policy,
             attention and dual losses, three optimisers and the target-network sync;
  bare LSTM: an LSTM alone, of the learner's size (same T, B and core width, inputs of
             the encoder's output width, no encoder, no heads, zero initial state),
             forward over the sequence, backward to its weights (not to the inputs,
             which are data here) and an optimiser step (global-norm clip and Adam, as
             the learner's actor optimiser), in two implementations:
               flax:  nn.OptimizedLSTMCell stepped by lax.scan, autodiff backward;
               fused: the learner's own networks.lstm_unroll (input projection for all
                      steps in one matmul, hand-written backward with the weight
                      gradients as whole-sequence matmuls);
  bare net:  the agent's own torso alone (the paper's encoder and the LSTM core, the
             learner's parameters, its fused unroll), forward over the sequence, backward
             to its weights and the same optimiser step, with a plain regression loss on
             the beliefs: what training this network costs without any of MPO;
  ratio:     learner throughput / bare LSTM or bare net throughput. Against the bare
             LSTM it is everything the learner does beyond an LSTM (the encoder
             included); against the bare net it is the MPO overhead proper (target
             unroll, policy, critic and attention heads, N-sample target critic,
             Retrace, the losses and dual steps);
  actor:     Actor.select_action calls per second for one environment (batch 1).
The four update timings alternate within each repeat, so that a change of load on
the machine hits them alike; medians over repeats, after compilation. Each is timed on
two clocks: the wall clock, and the process's CPU time (all threads). They differ
because XLA runs a computation's independent operations in parallel on its thread pool:
the learner's update, with many independent parts, keeps more cores busy than an LSTM's
sequential recurrence, so the wall-clock ratio flatters the learner, and the CPU-time
ratio (work per sample) is the fairer one. `cores` is the learner's CPU time / wall time.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")  # process_settings.XLA_FLAGS

import argparse
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from agent_mpo.actor import Actor
from agent_mpo.process_settings import limit_blas_threads
from agent_mpo.config import get_config
from agent_mpo.learner import init_state, make_update
from agent_mpo import builder
from agent_mpo.networks import lstm_weights, lstm_unroll


def fake_batch(config, rng, length=None):
    t, b = length or config.unroll_length, config.batch_size
    batch = {
        "lidar": rng.random((t, b, 14, 14, 9), dtype=np.float32),
        "prev_reward": rng.integers(-1, 2, (t, b)).astype(np.float32),
        "avatar": rng.normal(size=(t, b, 3)).astype(np.float32),
        "avatar_visible": (rng.random((t, b)) < 0.5).astype(np.float32),
        "is_first": np.zeros((t, b), bool),
        "action": rng.normal(size=(t, b, 5)).astype(np.float32),
        "behaviour_log_prob": rng.normal(size=(t, b)).astype(np.float32) - 3.0,
        "reward": rng.integers(-1, 2, (t, b)).astype(np.float32),
        "discount": np.ones((t, b), np.float32),
    }
    zeros = jnp.zeros((b, config.core_size))
    return batch, (zeros, zeros)


class Stepper:
    """One jit-compiled step function whose first argument (a state) is donated and
    replaced by its first output at every call, as in Learner.step."""

    def __init__(self, fn, state, *args):
        self._fn = jax.jit(fn, donate_argnums=0)
        self._state, self._args = state, args
        self()  # compile

    def __call__(self):
        self._state, out = self._fn(self._state, *self._args)
        jax.block_until_ready((self._state, out))


def learner_stepper(config):
    networks = builder.make_networks(config)
    state = init_state(networks, jax.random.PRNGKey(0))
    # The burn-in's steps are unrolled as well; samples count the trained steps only.
    batch, carry = fake_batch(config, np.random.default_rng(0), length=config.sequence_length)
    return Stepper(make_update(networks), state, jax.device_put(batch), carry)


def optimiser_stepper(config, loss, params):
    """A Stepper for `loss(params)`: its gradient, then a global-norm clip and Adam as the
    learner's actor optimiser."""
    tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                     optax.adam(config.actor_lr))

    def step(state, _):
        params, opt_state = state
        value, grads = jax.value_and_grad(loss)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), value

    return Stepper(step, (params, tx.init(params)), None)


def bare_lstm_stepper(config, implementation):
    t, b = config.unroll_length, config.batch_size
    cell = nn.OptimizedLSTMCell(config.core_size)
    xs = jnp.asarray(np.random.default_rng(0).random((t, b, config.torso_sizes[-1]),
                                                     np.float32))
    zeros = jnp.zeros((b, config.core_size))
    params = cell.init(jax.random.PRNGKey(0), (zeros, zeros), xs[0])

    def loss(params):
        if implementation == "flax":
            _, ys = jax.lax.scan(lambda carry, x: cell.apply(params, carry, x),
                                 (zeros, zeros), xs)
        else:
            wx, wh, bias = lstm_weights(params["params"])
            ys, _, _ = lstm_unroll(wx, wh, bias, zeros, zeros, xs, jnp.ones((t, b)))
        return jnp.mean(ys ** 2)

    return optimiser_stepper(config, loss, params)


def bare_network_stepper(config):
    networks = builder.make_networks(config)
    params = networks.init(jax.random.PRNGKey(0))["torso"]
    batch, carry = fake_batch(config, np.random.default_rng(0))
    batch = jax.device_put(batch)

    def loss(params):
        beliefs, _ = networks.unroll({"torso": params}, carry, batch["lidar"],
                                     batch["prev_reward"], batch["is_first"])
        return jnp.mean(beliefs ** 2)

    return optimiser_stepper(config, loss, params)


def actor_steps_per_second(config, steps=2000):
    """Actor.select_action as the training actor calls it (NumPy, one BLAS thread)."""
    limit_blas_threads()
    networks = builder.make_networks(config)
    actor = Actor(networks, networks.init(jax.random.PRNGKey(0)), seed=1)
    observation = {"lidar": np.zeros((14, 14, 9), np.float32),
                   "prev_reward": np.zeros((), np.float32)}
    actor.observe_first(None)
    actor.select_action(observation)  # warm-up
    start = time.perf_counter()
    for _ in range(steps):
        actor.select_action(observation)
    return steps / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed updates of each kind (a third of them for paper)")
    args = parser.parse_args()
    print(f"{'preset':<8}{'clock':<6}{'T x B':>10}{'learner':>10}{'LSTM flax':>11}"
          f"{'LSTM fused':>12}{'bare net':>10}{'/flax':>7}{'/fused':>8}{'/net':>6}{'cores':>7}"
          f"{'actor steps/s':>15}   (samples per second or per CPU-second, medians)")
    for preset in args.presets:
        config = get_config(preset)
        repeats = args.repeats if preset != "paper" else max(1, args.repeats // 3)
        samples = config.unroll_length * config.batch_size
        steppers = {"learner": learner_stepper(config),
                    "flax": bare_lstm_stepper(config, "flax"),
                    "fused": bare_lstm_stepper(config, "fused"),
                    "net": bare_network_stepper(config)}
        times = {clock: {name: [] for name in steppers} for clock in ("wall", "cpu")}
        for _ in range(repeats):
            for name, stepper in steppers.items():
                wall, cpu = time.perf_counter(), time.process_time()
                stepper()
                times["cpu"][name].append(time.process_time() - cpu)
                times["wall"][name].append(time.perf_counter() - wall)
        actor = actor_steps_per_second(config)
        cores = statistics.median(times["cpu"]["learner"]) / statistics.median(
            times["wall"]["learner"])
        for clock in ("wall", "cpu"):
            rate = {name: samples / statistics.median(t) for name, t in times[clock].items()}
            print(f"{preset:<8}{clock:<6}{config.unroll_length:>5} x {config.batch_size:<3}"
                  f"{rate['learner']:>10,.0f}{rate['flax']:>11,.0f}{rate['fused']:>12,.0f}"
                  f"{rate['net']:>10,.0f}{rate['learner'] / rate['flax']:>7.2f}"
                  f"{rate['learner'] / rate['fused']:>8.2f}{rate['learner'] / rate['net']:>6.2f}"
                  f"{cores:>7.2f}{actor:>15,.0f}", flush=True)


if __name__ == "__main__":
    main()
