"""The MEDAL agent: recurrent MPO with Retrace and the attention loss, in JAX.

    python agent_mpo/run.py --preset cpu --logdir runs/medal      # train
    actor = agent_mpo.load_actor("runs/medal")                     # evaluate
    actor = agent_mpo.pretrained()                                 # the best shipped agent

Acting modes: `pretrained()` samples its actions (deterministic=False), the mode of every
CT figure in the README (agent_mpo.held_out_ct's "sampled_actions"); `load_actor`,
`actor_factory`, `CheckpointActors` and `expert_coplayer` act with the policy's mean
unless told deterministic=False, as python -m eval's report and the human studies do.
"""

from __future__ import annotations

import os

from agent_mpo.config import ABLATIONS, PRESETS, MPOConfig, get_config


def load_params(path: str):
    """(networks, online parameters) of an agent: an exported agent (agent_mpo.export: its
    file, or a folder holding agent.safetensors), a checkpoint file, or the newest good
    checkpoint in a training logdir."""
    import jax

    from agent_mpo import builder, checkpoint, export

    file, meta = export.resolve(path)
    networks = builder.make_networks(meta["config"])
    # Loading needs only the tree's structure and shapes: no parameters are initialised.
    template = builder.state_template(networks)
    if meta["export"]:
        return networks, export.load_params(file, template.params)
    if os.path.isdir(path):
        # The newest *readable* checkpoint: a corrupt newest file is skipped, as
        # load_latest skips it.
        loaded = checkpoint.load_latest(path, template)
        if loaded is None:
            raise checkpoint.CheckpointError(f"{path}: no readable checkpoint")
        state = loaded[1]
    else:
        state = checkpoint.load(file, template)[0]
    return networks, jax.device_get(state.params)


def load_actor(path: str, deterministic: bool = True, seed: int = 0):
    """An evaluation actor (observe_first, select_action, observe) for an exported agent,
    a checkpoint or a logdir.

    deterministic=True (the default: the mode of python -m eval and the human studies)
    acts with the Gaussian's mean; False samples as in training, from a generator seeded
    with `seed`: the mode of the README's CT figures and of `pretrained()`.
    It acts fastest with one BLAS thread, which is the caller's to set
    (agent_mpo.process_settings.limit_blas_threads, or `with one_blas_thread():`).
    """
    from agent_mpo import builder
    networks, params = load_params(path)
    return builder.make_actor(networks, params, deterministic=deterministic, seed=seed)


def actor_factory(path: str, deterministic: bool = True):
    """A `make_actor(env, seed=0)` for goalcycle_suite.metrics.measure_ct: loads the agent
    (an export, a checkpoint or a logdir's newest) once. deterministic=True (default) acts
    with the mean; agent_mpo.held_out_ct measures both modes, sampled actors with seed 0.
    One BLAS thread is the caller's to set, as for load_actor."""
    from agent_mpo import builder
    networks, params = load_params(path)

    def make_actor(env, seed: int = 0):
        return builder.make_actor(networks, params, deterministic=deterministic, seed=seed)

    return make_actor


class CheckpointActors:
    """`make_actor(view)` for `goalcycle_suite.coplayers.ActorCoPlayer`: the checkpoint's
    agent, loaded once per process (picklable: a worker process reloads it from `path`).
    Deterministic actors act with the policy's mean; others sample, seeded by the
    episode's `view.seed` (so the same world seed gives the same episode)."""

    def __init__(self, path: str, deterministic: bool = True):
        self.path = os.fspath(path)
        self.deterministic = bool(deterministic)
        self._make = actor_factory(self.path, self.deterministic)  # a bad path fails here

    def __getstate__(self):
        return {"path": self.path, "deterministic": self.deterministic}

    def __setstate__(self, state):
        self.path, self.deterministic = state["path"], state["deterministic"]
        self._make = None

    def __call__(self, view):
        if self._make is None:
            self._make = actor_factory(self.path, self.deterministic)
        return self._make(view, seed=int(getattr(view, "seed", 0)))


def belief_of(actor, snapshot, neurons=()):
    """The belief that chose an Actor's last action, as a `goalcycle_suite.recording.Belief`
    for `RecordingEnvironment.record_belief` (agent_mpo.belief): the attention head's
    co-player position in the world frame, the mean action, the critic's value there and
    the activations of the belief units `neurons`. None when the action was repeated."""
    from agent_mpo.belief import belief_of as _belief_of
    return _belief_of(actor, snapshot, neurons)


def expert_coplayer(path: str, deterministic: bool = True):
    """A co-player driven by the agent of an exported agent, a checkpoint file or a
    logdir (with the policy's mean unless deterministic=False), acting on that
    player's own observations (`goalcycle_suite.coplayers.ActorCoPlayer`):

        task_kwargs={"coplayer_controllers": [agent_mpo.expert_coplayer("runs/medal")]}

    puts a trained agent wherever a co-player can go (training with
    `run.py --expert-checkpoint`, CT, eval, the desktop window). One call per co-player
    avatar. The suite never imports the agent: the controller comes from here.
    """
    from goalcycle_suite.coplayers import ActorCoPlayer
    if not os.path.exists(os.fspath(path)):
        raise ValueError(f"expert_coplayer: path={os.fspath(path)!r} does not exist; expected "
                         "an exported agent (agent.safetensors or its folder), an agent "
                         "checkpoint file (checkpoint_*.safetensors) or a training logdir")
    return ActorCoPlayer(CheckpointActors(path, deterministic))


def pretrained(name: str = "best", deterministic: bool = False, seed: int = 0):
    """The actor of a shipped agent (results/index.json; `pretrained_names()`), by
    default the best one, sampling its actions (seeded by `seed`) as its README figures
    were measured; deterministic=True acts with the policy's mean."""
    from agent_mpo.shipped import pretrained as _pretrained
    return _pretrained(name, deterministic=deterministic, seed=seed)


def pretrained_names() -> list[str]:
    """The names `pretrained` takes: "best", then every shipped agent's."""
    from agent_mpo.shipped import pretrained_names as _names
    return _names()


__all__ = ["ABLATIONS", "PRESETS", "MPOConfig", "get_config", "load_actor", "load_params",
           "actor_factory", "expert_coplayer", "CheckpointActors", "belief_of", "pretrained",
           "pretrained_names"]
