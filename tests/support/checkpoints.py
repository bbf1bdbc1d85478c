"""A smoke-preset MEDAL checkpoint with random weights, for the tests that need an agent
on disk without training one."""

from __future__ import annotations

import numpy as np


def random_smoke_checkpoint(logdir, scale: float, seed: int = 0, config=None,
                            env_steps: int = 0) -> str:
    """Saves an untrained smoke-preset checkpoint (N(0, scale^2) weights) in `logdir`
    (with `config`, a variant of the smoke preset, saved as its configuration)."""
    import jax

    from agent_mpo import checkpoint
    from agent_mpo.config import get_config
    from agent_mpo.learner import init_state
    from agent_mpo.networks import Networks
    config = config or get_config("smoke")
    networks = Networks(config, 5)
    shapes = jax.eval_shape(lambda key: init_state(networks, key), jax.random.PRNGKey(0))
    rng = np.random.default_rng(seed)
    state = jax.tree_util.tree_map(
        lambda leaf: (scale * rng.standard_normal(leaf.shape)).astype(leaf.dtype)
        if np.issubdtype(leaf.dtype, np.floating) else np.zeros(leaf.shape, leaf.dtype), shapes)
    checkpoint.save(str(logdir), state, config, {"env_steps": env_steps, "episodes": 0})
    return str(logdir)
