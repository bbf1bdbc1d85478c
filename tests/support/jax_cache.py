"""JAX's persistent compilation cache for one test session, shared by the agent tests
(and the run.py subprocesses they start), so each configuration compiles once."""

import atexit
import shutil
import tempfile

import jax


def compilation_cache_dir() -> str:
    """Turns the cache on (once) in a fresh temporary folder; returns the folder."""
    if not jax.config.jax_compilation_cache_dir:
        path = tempfile.mkdtemp(prefix="agent_mpo_tests_jax_cache_")
        atexit.register(shutil.rmtree, path, ignore_errors=True)
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return jax.config.jax_compilation_cache_dir
