"""The environment loop: one episode of an Acme-style actor in a dm_env environment."""

from __future__ import annotations


def play_episode(env, actor):
    """Resets `env`, lets `actor` act until the episode ends; returns the last TimeStep."""
    timestep = env.reset()
    actor.observe_first(timestep)
    while not timestep.last():
        action = actor.select_action(timestep.observation)
        timestep = env.step(action)
        actor.observe(action, timestep)
    return timestep
