"""How the agent is assembled, in one place for every launcher (Acme's builder.py).

    networks = builder.make_networks(config)
    state, counters, orchestrator_state = builder.restore_or_init(networks, logdir, seed,
                                                                  warm_start)
    replay, limiter = builder.make_replay(config, seed), builder.make_rate_limiter(config)
    learner = builder.make_learner(networks, replay, state, seed)
    actor = builder.make_actor(networks, learner.get_variables,
                               adder=builder.make_adder(replay, config), seed=seed)

The embedded run (agent_mpo/run.py), the Ray actors (agent_mpo/distributed.py), the
loaders (agent_mpo.load_params) and the export (agent_mpo.export) build through these;
each piece is what it was before there was a builder (`Networks(config, action_dim=5)`,
a state initialised as one compiled computation from PRNGKey(seed), checkpoint.restore),
so the same seeds give the same networks, states, actors and learner updates.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax

from agent_mpo import checkpoint
from agent_mpo.config import MPOConfig
from agent_mpo.replay import RateLimiter, make_adder, make_replay
from goalcycle_suite.dimensions import ACTION_NAMES

if TYPE_CHECKING:
    from agent_mpo.actor import Actor
    from agent_mpo.learner import Learner
    from agent_mpo.networks import Networks

# The networks, the learner and the actor (Flax, optax) are imported where they are built,
# so that a process that builds only replay (distributed.ReplayActor) does not load them.

ACTION_DIM = len(ACTION_NAMES)  # the suite's action: forward, strafe, turn, look, jump

__all__ = ["ACTION_DIM", "make_networks", "state_template", "init_learner_state",
           "restore_or_init", "make_replay", "make_rate_limiter", "make_adder",
           "make_actor", "make_learner"]


# ---- networks ------------------------------------------------------------------------------

def make_networks(config: MPOConfig) -> Networks:
    """The agent's networks for `config` (the policy over the suite's ACTION_DIM actions)."""
    from agent_mpo.networks import Networks
    return Networks(config, action_dim=ACTION_DIM)


def state_template(networks: Networks, seed: int = 0):
    """The training state's structure and shapes, without initialising anything: what
    loading a checkpoint or an export needs."""
    from agent_mpo.learner import init_state
    return jax.eval_shape(lambda key: init_state(networks, key), jax.random.PRNGKey(seed))


def init_learner_state(networks: Networks, seed: int):
    """A fresh training state from PRNGKey(seed), initialised as one compiled computation
    (op by op it took ~6 s on the 2-core machine)."""
    from agent_mpo.learner import init_state
    return jax.jit(init_state, static_argnums=0)(networks, jax.random.PRNGKey(seed))


# ---- restore or init -----------------------------------------------------------------------

def restore_or_init(networks: Networks, logdir: str, seed: int,
                    warm_start: str | None = None):
    """(learner state or None, counters, orchestrator state or None) where a run starts:
    `logdir`'s newest good checkpoint, else the `warm_start` one (a checkpoint, a logdir or
    an exported agent, whose missing parts come from a fresh state), else nothing to load
    (None, zero counters, None): the learner then starts from init_learner_state (see
    checkpoint.restore)."""
    template = state_template(networks, seed)
    fresh = lambda: jax.device_get(init_learner_state(networks, seed))
    state, counters, orchestrator_state, _ = checkpoint.restore(
        logdir, template, warm_start, fresh=fresh)
    return state, counters, orchestrator_state


# ---- replay and adder ----------------------------------------------------------------------

def make_rate_limiter(config: MPOConfig) -> RateLimiter:
    """Reverb's SampleToInsertRatio for `config` (replay.RateLimiter)."""
    return RateLimiter.for_config(config)


# make_replay(config, seed) and make_adder(replay, config) are replay.py's, re-exported.


# ---- actor and learner ---------------------------------------------------------------------

def make_actor(networks: Networks, variables, adder=None, seed: int = 0,
               deterministic: bool = False) -> Actor:
    """An actor on `variables` (parameters, or a callable returning the newest); with an
    adder it writes its experience (training), without it only acts."""
    from agent_mpo.actor import Actor
    return Actor(networks, variables, adder=adder, seed=seed, deterministic=deterministic)


def make_learner(networks: Networks, replay, state=None, seed: int = 0) -> Learner:
    """The learner sampling from `replay` (anything with sample(batch_size)), from `state`
    (restore_or_init's) or, when there is none, a fresh one from PRNGKey(seed)."""
    from agent_mpo.learner import Learner
    if state is None:
        state = init_learner_state(networks, seed)
    return Learner(networks, replay, state=state)
