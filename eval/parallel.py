"""Episodes in parallel over the available cores, with results independent of the parallelism.

Every job is a picklable callable plus arguments that fix its episode completely (its
world seed is among the arguments), so running the jobs in 1 or N processes gives the
same results in the same order. The pool is the suite's (goalcycle_suite.metrics, which
measure_ct runs its seeds in too; the suite cannot import eval), named here for eval.
"""

from goalcycle_suite.metrics import default_workers, run_jobs

__all__ = ["default_workers", "run_jobs"]
