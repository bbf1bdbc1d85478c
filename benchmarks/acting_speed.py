"""The actor's cost per decision, one world against B worlds deciding together.

    python benchmarks/acting_speed.py [--preset cpu] [--worlds 1 4 16] [--repeats 5]

Times agent_mpo.actor.ActorGroup.select_actions (the NumPy torso and policy step, one
batched matrix-matrix product per layer) on random observations with freshly initialised
networks, every world deciding at every call (action_repeat 1), with one BLAS thread as
in training, timed in the thread's CPU time. Prints a Markdown table of medians over the
repeats: CPU microseconds per decision and the speed-up per decision over B = 1, all
measured in this one run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def decisions_per_second(group, observations, calls: int) -> float:
    start = time.thread_time()  # this thread's CPU time: a busy machine does not inflate it
    for _ in range(calls):
        group.select_actions(observations)
    return calls * len(observations) / (time.thread_time() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--worlds", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--decisions", type=int, default=2000,
                        help="decisions timed per repeat and B")
    args = parser.parse_args(argv)
    if min(args.worlds) < 1 or args.repeats < 1 or args.decisions < 1:
        parser.error(f"--worlds={args.worlds}, --repeats={args.repeats} and "
                     f"--decisions={args.decisions} must be >= 1")
    from agent_mpo.process_settings import one_blas_thread
    with one_blas_thread():
        import jax
        import numpy as np

        from agent_mpo.actor import Actor, ActorGroup
        from agent_mpo.config import get_config
        from agent_mpo import builder
        config = get_config(args.preset).replace(action_repeat=1)
        networks = builder.make_networks(config)
        params = jax.device_get(networks.init(jax.random.PRNGKey(0)))
        rng = np.random.default_rng(0)
        rates = {b: [] for b in args.worlds}
        for _ in range(args.repeats):
            for b in args.worlds:  # the sizes take turns within a repeat
                group = ActorGroup([Actor(networks, params, seed=k) for k in range(b)])
                observations = [{"lidar": rng.random((14, 14, 9), dtype=np.float32),
                                 "prev_reward": np.float32(0.0)} for _ in range(b)]
                group.select_actions(observations)  # warm-up
                rates[b].append(decisions_per_second(group, observations,
                                                     max(1, args.decisions // b)))
    base = statistics.median(rates[args.worlds[0]])
    print(f"preset {args.preset}, one BLAS thread, medians of {args.repeats} repeats\n")
    print(f"| worlds deciding together (B) | CPU us per decision | decisions per CPU-second "
          f"| vs B={args.worlds[0]} |")
    print("|---|---|---|---|")
    for b in args.worlds:
        rate = statistics.median(rates[b])
        print(f"| {b} | {1e6 / rate:,.0f} | {rate:,.0f} | {rate / base:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
