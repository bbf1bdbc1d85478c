"""Process-wide settings for training and evaluation processes, applied by entry points only.

A library call never changes them behind its caller's back: `agent_mpo/run.py`'s main(),
the Ray worker processes, `python -m eval` and the benchmarks apply them for their own
process. A caller that imports agent_mpo keeps the settings it has.

- XLA_FLAGS: no Eigen thread pool inside XLA's CPU matmuls (XLA still runs a computation's
  independent operations in parallel: the cpu-preset update alone keeps about 1.8 of 2
  cores busy). It must be set before the process's first JAX computation.
- One BLAS thread for acting (`limit_blas_threads`, for good, or `one_blas_thread()` as a
  context).
"""

from __future__ import annotations

import os
import warnings

XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false"


def apply_xla_flags() -> None:
    """Sets XLA_FLAGS for this process unless the environment already has some."""
    os.environ.setdefault("XLA_FLAGS", XLA_FLAGS)


def one_blas_thread():
    """A context manager (threadpoolctl's) in which BLAS runs one thread."""
    import threadpoolctl
    return threadpoolctl.threadpool_limits(limits=1, user_api="blas")


def limit_blas_threads() -> None:
    """One BLAS thread in this process, for good. Acting multiplies one observation at a
    time, where OpenBLAS's extra threads gain nothing and wait for cores that a learner or
    other workers hold: on the 2-core machine, beside a learner thread, the actor steps
    at 1,300 env steps/s with one BLAS thread and at 550 with OpenBLAS's default."""
    import threadpoolctl
    one_blas_thread()
    if not any(lib["user_api"] == "blas" for lib in threadpoolctl.threadpool_info()):
        warnings.warn("limit_blas_threads: threadpoolctl finds no BLAS library in this "
                      "process; acting may run with several BLAS threads", RuntimeWarning)


