"""Episodes in parallel over the available cores, with results independent of the parallelism.

Every job is a picklable callable plus arguments that fix its episode completely (its
world seed is among the arguments), so running the jobs in 1 or N processes gives the
same results in the same order.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from typing import Any, Callable, Sequence

import tqdm


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


def run_jobs(function: Callable[..., Any], jobs: Sequence[tuple], workers: int = 1,
             progress: bool = True, description: str = "episodes") -> list[Any]:
    """[function(*job) for job in jobs], in order, in `workers` processes (spawned)."""
    if workers < 1:
        raise ValueError(f"workers={workers!r} must be >= 1")
    jobs = list(jobs)
    bar = tqdm.tqdm(total=len(jobs), desc=description, disable=not progress, leave=False,
                    dynamic_ncols=True)
    try:
        if workers == 1 or len(jobs) <= 1:
            results = []
            for job in jobs:
                results.append(function(*job))
                bar.update(1)
            return results
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(min(workers, len(jobs)),
                                                    mp_context=context) as pool:
            futures = [pool.submit(function, *job) for job in jobs]
            for _ in concurrent.futures.as_completed(futures):
                bar.update(1)
            return [f.result() for f in futures]
    finally:
        bar.close()
