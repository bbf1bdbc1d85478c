"""Fixtures every test package shares (tests/suite, tests/agent, tests/eval, tests/study,
tests/benchmarks; docs/layout.md):

  small_env              a factory of short four_goals worlds: small_env(seed, steps, **task)
  make_smoke_checkpoint  random_smoke_checkpoint(logdir, scale, ...): an untrained
                         smoke-preset checkpoint on disk (tests/support/checkpoints.py)
  smoke_checkpoint       one such checkpoint (scale 0.1, seed 0) for the whole session
  jax_compilation_cache  the session's JAX compilation cache folder (on for every test, so
                         each network configuration compiles once; run.py subprocesses take
                         it through JAX_COMPILATION_CACHE_DIR)

Markers (setup.cfg): `ray` (Ray clusters), `browser` (Chromium), `slow` (subprocess
training, calibration and long episodes, the Xvfb window). The quick loop:
`python -m pytest -q -m "not slow and not ray and not browser"`.
"""

import os

# Offscreen rendering without a GPU goes through Mesa (Debian's libosmesa6).
os.environ.setdefault("MUJOCO_GL", "osmesa")

import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def jax_compilation_cache() -> str:
    from tests.support.jax_cache import compilation_cache_dir
    return compilation_cache_dir()


@pytest.fixture(scope="session")
def make_smoke_checkpoint():
    from tests.support.checkpoints import random_smoke_checkpoint
    return random_smoke_checkpoint


@pytest.fixture(scope="session")
def smoke_checkpoint(tmp_path_factory, make_smoke_checkpoint) -> str:
    """A smoke-preset MEDAL checkpoint in the training format, without training: every
    float leaf drawn from N(0, 0.1^2) (the evaluation loads it like any checkpoint)."""
    return make_smoke_checkpoint(tmp_path_factory.mktemp("smoke_agent"), scale=0.1)


@pytest.fixture
def small_env():
    """small_env(seed=0, steps=30, task="four_goals", **task_kwargs): a short world of
    the suite's registry (suite.load), `steps` long."""
    from goalcycle_suite import suite

    def make(seed: int = 0, steps: int = 30, task: str = "four_goals", **task_kwargs):
        return suite.load("goalcycle", task, task_kwargs={
            "random": seed, "episode_length": steps, **task_kwargs})

    return make
