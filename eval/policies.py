"""From a PolicySpec to `make_actor(env)`, once per process.

An agent checkpoint is loaded once per process (its actors act in NumPy, see
agent_mpo.actor); reference policies come from goalcycle_suite.bots.baselines.
Agent actors act with the Gaussian's mean (deterministic evaluation), unless a section
asks for sampled actions (`factory(spec, sampled=True)`, eval memory), whose actors then
take the episode's seed.
"""

from __future__ import annotations

from typing import Callable

from eval.common import PolicySpec

_FACTORIES: dict[tuple[str, ...], Callable] = {}


def factory(spec: PolicySpec, sampled: bool = False) -> Callable:
    """`make_actor(env)` for `spec`, built once per process and cached.

    sampled: an agent checkpoint's actors sample their actions as in training; their
    `make_actor(env, seed=...)` takes the seed of the actions' generator. Reference
    policies have no sampled mode."""
    if sampled and spec.kind != "checkpoint":
        raise ValueError(f"sampled actions: policy {spec.source!r} is a reference policy; "
                         "only an agent checkpoint samples its actions")
    # The mean-action key stays (kind, source): tests put stand-in factories there.
    key = (spec.kind, spec.source) + (("sampled",) if sampled else ())
    if key not in _FACTORIES:
        if spec.kind == "reference":
            from goalcycle_suite.bots.baselines import ANALYSIS_BASELINES, BASELINES
            _FACTORIES[key] = {**BASELINES, **ANALYSIS_BASELINES}[spec.source]
        else:
            import agent_mpo
            _FACTORIES[key] = agent_mpo.actor_factory(spec.source, deterministic=not sampled)
    return _FACTORIES[key]


_EXPERTS: dict[str, object] = {}


def expert_controllers(path: str, params) -> list:
    """The co-players of a world whose expert is the agent of checkpoint `path`: that
    agent drives the first co-player (agent_mpo.expert_coplayer, loaded once per
    process), the others are the task's own (goalcycle_suite's default co-players)."""
    if not params.has_coplayers or params.coplayer != "bot":
        raise ValueError(f"expert={path!r}: an agent expert needs coplayer='bot' (its avatar), "
                         f"got coplayer={params.coplayer!r}")
    from goalcycle_suite.coplayers import ActorCoPlayer, default_coplayers
    if path not in _EXPERTS:
        import agent_mpo
        _EXPERTS[path] = agent_mpo.expert_coplayer(path).make_actor
    return [ActorCoPlayer(_EXPERTS[path])] + list(default_coplayers(params)[1:])


def from_arguments(checkpoint: str | None, policy: str | None,
                   belief_neurons=()) -> PolicySpec:
    """The spec for the CLI's `--checkpoint PATH` or `--policy NAME` (exactly one), and
    `--belief-neurons` (units whose activations the agent's recordings carry)."""
    if (checkpoint is None) == (policy is None):
        raise ValueError("give exactly one of --checkpoint PATH or --policy "
                         "random|oracle|follower|remember|path")
    if checkpoint is not None:
        import os
        if not os.path.exists(checkpoint):
            raise ValueError(f"--checkpoint {checkpoint!r}: no such file or folder")
        label = os.path.basename(os.path.normpath(checkpoint))
        return PolicySpec("checkpoint", checkpoint, label, tuple(belief_neurons))
    if belief_neurons:
        raise ValueError(f"--belief-neurons {','.join(map(str, belief_neurons))}: only an "
                         "agent checkpoint (--checkpoint) has belief units")
    from eval.report import REFERENCE_LABELS
    return PolicySpec("reference", policy, REFERENCE_LABELS.get(policy, policy))
