"""The Actor + Learner loop of the learning tests: one learner step per environment step
once replay holds min_replay_size sequences, no threads."""

import jax
import numpy as np

from agent_mpo.actor import Actor
from agent_mpo.learner import Learner, init_state
from agent_mpo.networks import Networks
from agent_mpo.replay import make_adder, make_replay


def train(config, env, seed: int, env_steps: int):
    """(episode returns, the learner's saturation/forward after each update, learner)."""
    networks = Networks(config, 5)
    replay = make_replay(config, seed)
    state = jax.jit(init_state, static_argnums=0)(networks, jax.random.PRNGKey(seed))
    learner = Learner(networks, replay, state=state)
    actor = Actor(networks, learner.get_variables, adder=make_adder(replay, config), seed=seed)
    returns, saturation, steps = [], [], 0
    while steps < env_steps:
        timestep = env.reset()
        actor.observe_first(timestep)
        total = 0.0
        while not timestep.last():
            action = actor.select_action(timestep.observation)
            timestep = env.step(action)
            actor.observe(action, timestep)
            total += timestep.reward
            steps += 1
            if len(replay) >= config.min_replay_size:
                learner.step()
                learner.publish()
                actor.update()
                saturation.append(float(learner.last_metrics["saturation/forward"]))
        returns.append(total)
    return np.asarray(returns), np.asarray(saturation), learner
