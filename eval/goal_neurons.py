"""The goal-neuron search of the neural section (paper: appendix "Neural activations"):
each belief unit's variance over an episode (averaged over episodes) and its correlation
with being inside a goal over all steps; the goal neuron is the unit with the largest
|correlation|. Pure numpy.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from eval.attention_probe import moments


def goal_neuron_search(features: np.ndarray, inside: np.ndarray, episodes: np.ndarray,
                       top: int = 5) -> dict[str, Any]:
    """Units by variance over an episode and by correlation with being inside a goal.

    features (N, D); inside (N,) bool; episodes (N,) the episode of each step.
    variance[u]: the mean over episodes of unit u's variance within the episode;
    correlation[u]: Pearson's r of unit u with `inside` over all steps (None where a unit
    or `inside` is constant). goal_neuron: argmax |r| (None when no r is defined).
    """
    x = np.asarray(features)
    inside = np.asarray(inside, dtype=bool)
    episodes = np.asarray(episodes)
    if x.ndim != 2 or not (len(x) == len(inside) == len(episodes)):
        raise ValueError(f"features {x.shape}, inside {inside.shape} and episodes "
                         f"{episodes.shape} must be (N, D), (N,) and (N,)")
    # Episode by episode in float64, so that 200 x 1800 x 512 beliefs need no full copy.
    d = x.shape[1]
    variances, low, high, cross = [], np.full(d, np.inf), np.full(d, -np.inf), np.zeros(d)
    for e in np.unique(episodes):
        rows = x[episodes == e].astype(np.float64)
        variances.append(rows.var(axis=0))
        low, high = np.minimum(low, rows.min(axis=0)), np.maximum(high, rows.max(axis=0))
        cross += rows.T @ inside[episodes == e].astype(np.float64)
    variance = np.mean(variances, axis=0)
    n, share = len(x), float(inside.mean())
    mean, std = moments(x, np.arange(n))
    # Pearson's r: sum (x - mean)(inside - share) / (n std(x) std(inside)).
    covariance = cross - n * mean * share
    varies = (high > low) & (inside.min() != inside.max())
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = np.where(varies, covariance / (n * std * np.sqrt(share * (1 - share))),
                               np.nan)
    by_variance = [int(u) for u in np.argsort(-variance, kind="stable")[:top]]
    defined = np.isfinite(correlation)
    goal = None
    if defined.any():
        goal = int(np.argmax(np.where(defined, np.abs(correlation), -1.0)))
    by_correlation = ([] if goal is None else
                      [int(u) for u in np.argsort(-np.where(defined, np.abs(correlation), -1.0),
                                                  kind="stable")[:top] if defined[u]])
    rank = np.empty(len(variance), dtype=int)
    rank[np.argsort(-variance, kind="stable")] = np.arange(1, len(variance) + 1)

    def r(u):
        return None if not np.isfinite(correlation[u]) else float(correlation[u])

    return {
        "inside_share": share,
        "goal_neuron": goal,
        "goal_neuron_correlation": None if goal is None else r(goal),
        "goal_neuron_variance_rank": None if goal is None else int(rank[goal]),
        "top_by_variance": [{"unit": u, "variance": float(variance[u]), "correlation": r(u)}
                            for u in by_variance],
        "top_by_correlation": [{"unit": u, "variance": float(variance[u]), "correlation": r(u),
                                "variance_rank": int(rank[u])} for u in by_correlation],
        "variance": variance, "correlation": correlation,
    }
