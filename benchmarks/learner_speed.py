"""Learner and actor throughput, against a bare LSTM of the same size in the same run.

    python benchmarks/learner_speed.py [--presets cpu paper] [--repeats 5]

For each preset:
  learner: samples (time steps) per second of one full MPO update (two unrolls, N-sample
           critic, Retrace, policy, attention and dual losses, three optimisers);
  bare LSTM: forward and backward of an LSTM of the same width over the same (T, B) from
           inputs of the encoder's width: the floor any recurrent learner pays;
  ratio: learner throughput / bare LSTM throughput;
  actor: policy steps per second for one environment (jit-compiled, batch 1).
Medians over repeats, after compilation. XLA runs single-threaded, as in run.py.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false "
                                   "intra_op_parallelism_threads=1")

import argparse
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agent_mpo.actor import make_policy_step
from agent_mpo.config import get_config
from agent_mpo.learner import init_state, make_update
from agent_mpo.networks import Networks


def fake_batch(config, rng):
    t, b = config.unroll_length, config.batch_size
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


def timed(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def learner_seconds(config, repeats):
    networks = Networks(config, action_dim=5)
    state = init_state(networks, jax.random.PRNGKey(0))
    update = jax.jit(make_update(networks))
    batch, carry = fake_batch(config, np.random.default_rng(0))
    jax.block_until_ready(update(state, batch, carry))  # compile
    return timed(lambda: update(state, batch, carry)[1], repeats)


def bare_lstm_seconds(config, repeats):
    t, b = config.unroll_length, config.batch_size
    cell = nn.OptimizedLSTMCell(config.core_size)
    xs = jnp.asarray(np.random.default_rng(0).random((t, b, config.torso_sizes[-1]), np.float32))
    zeros = jnp.zeros((b, config.core_size))
    params = cell.init(jax.random.PRNGKey(0), (zeros, zeros), xs[0])

    def loss(params):
        def step(carry, x):
            return cell.apply(params, carry, x)
        _, ys = jax.lax.scan(step, (zeros, zeros), xs)
        return jnp.mean(ys ** 2)

    grad = jax.jit(jax.grad(loss))
    jax.block_until_ready(grad(params))
    return timed(lambda: grad(params), repeats)


def actor_steps_per_second(config, steps=2000):
    networks = Networks(config, action_dim=5)
    params = networks.init(jax.random.PRNGKey(0))
    step = make_policy_step(networks)
    carry = networks.initial_state(1)
    lidar = jnp.zeros((14, 14, 9))
    reward = jnp.zeros(())
    key = jax.random.PRNGKey(1)
    out = step(params, carry, lidar, reward, key, False)
    jax.block_until_ready(out)
    start = time.perf_counter()
    for _ in range(steps):
        raw, logp, action, carry = step(params, carry, lidar, reward, key, False)
        np.asarray(action)  # the actor hands a numpy action to the environment each step
    return steps / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"{'preset':<8}{'T x B':>10}{'learner samples/s':>19}{'bare LSTM samples/s':>21}"
          f"{'ratio':>7}{'actor steps/s':>15}")
    for preset in args.presets:
        config = get_config(preset)
        repeats = args.repeats if preset != "paper" else max(1, args.repeats // 3)
        samples = config.unroll_length * config.batch_size
        learner = samples / learner_seconds(config, repeats)
        bare = samples / bare_lstm_seconds(config, repeats)
        actor = actor_steps_per_second(config)
        print(f"{preset:<8}{config.unroll_length:>5} x {config.batch_size:<3}{learner:>19,.0f}"
              f"{bare:>21,.0f}{learner / bare:>7.2f}{actor:>15,.0f}", flush=True)


if __name__ == "__main__":
    main()
