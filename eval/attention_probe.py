"""The attention-map probe of the neural section: which belief units encode the expert's
presence (paper: appendix "Neural activations"). Pure numpy, the fit by scipy.

A random 70/30 split of all steps; each unit z is standardised with its training mean
and std. The classifier is

    a = softmax(theta)                      one attention weight per unit (sums to 1)
    logits = (D a * z) @ W + b              attention-weighted belief, linear layer to 2 classes

(D a rather than a only sets the scale: uniform attention passes the belief unchanged).
It is fitted with L-BFGS (scipy.optimize.minimize, method "L-BFGS-B") on the mean
cross-entropy + l2_weights |W|^2 + l2_logits |theta - mean(theta)|^2, on at most 50 000
training steps drawn at random (consecutive steps are near-duplicates; the mean, std and
test set are the whole split's). The penalty on W makes attention pay: a unit the
classifier leans on costs less the more attention it has, so attention gathers on the
few units that carry the label (for fixed effective weights v the optimum is
a ~ |v|^(2/3), a sparsity-favouring penalty). The small penalty on theta keeps the
attention uniform (1/D) where nothing is to be gained. Social neurons: attention > 0.05
(the paper's threshold). The test accuracy is reported as is, with the social neurons
replaced by random activations, with all other units replaced, and with all units
replaced; a replaced unit is drawn from a normal with its training mean and std. Every
probe is fitted for several seeds (the split, the initial W, the subsample and the
random activations change with it): mean and spread over seeds, as the paper's error
bars.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np
import scipy.optimize

THRESHOLD = 0.05
TRAIN_FRACTION = 0.7
L2_WEIGHTS = 1e-3          # on the linear layer W
L2_LOGITS = 1e-6           # on the attention logits, around their mean
LOGIT_SCALE = 30.0         # the optimiser's variable for theta is theta / LOGIT_SCALE
MAX_TRAIN_SAMPLES = 50_000  # steps the probe is fitted on (consecutive steps are near-duplicates)
MAX_ITERATIONS = 1000
# The attention moves under forces of the size of the penalties (1e-6..1e-3), hence the
# tight tolerances: the largest projected gradient entry, and the relative decrease of
# the objective in one iteration.
GRADIENT_TOLERANCE = 1e-10
DECREASE_TOLERANCE = 1e-14
MEMORY = 10                # L-BFGS correction pairs
INTERVENTIONS = ("test", "social_replaced", "others_replaced", "all_replaced")


@dataclasses.dataclass(frozen=True)
class Probe:
    """A fitted attention-map probe and its test-set evaluation.

    attention (D,): softmax weights; weights (D, 2), bias (2,): the linear layer on the
    standardised, attention-weighted belief; mean, std (D,): the training set's.
    social: units with attention > threshold, by decreasing attention; social_mass: their
    share of the attention. accuracy: INTERVENTIONS -> test accuracy. chance: the test
    set's majority-class share.
    """

    seed: int
    attention: np.ndarray
    weights: np.ndarray
    bias: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    threshold: float
    social: tuple[int, ...]
    social_mass: float
    accuracy: dict[str, float]
    chance: float
    train_size: int
    test_size: int
    iterations: int
    converged: bool

    def logits(self, features: np.ndarray) -> np.ndarray:
        """Class scores of raw (unstandardised) features (N, D)."""
        d = len(self.attention)
        return _standardise(features, self.mean, self.std) @ (
            d * self.attention[:, None] * self.weights) + self.bias


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max())
    return e / e.sum()


def _standardise(features, mean, std) -> np.ndarray:
    scale = np.where(std > 0, std, 1.0)
    return ((np.asarray(features, np.float32) - mean) / scale).astype(np.float32)


def moments(x: np.ndarray, rows: np.ndarray, chunk: int = 16384) -> tuple[np.ndarray, np.ndarray]:
    """Per-column mean and (population) std of x[rows], in float64 chunk by chunk (Chan's
    pairwise update), without a float64 copy of the whole array."""
    count, mean, m2 = 0, np.zeros(x.shape[1]), np.zeros(x.shape[1])
    for start in range(0, len(rows), chunk):
        block = x[rows[start:start + chunk]].astype(np.float64)
        k, block_mean = len(block), block.mean(axis=0)
        block_m2 = ((block - block_mean) ** 2).sum(axis=0)
        delta = block_mean - mean
        mean = mean + delta * k / (count + k)
        m2 = m2 + block_m2 + delta ** 2 * count * k / (count + k)
        count += k
    return mean, np.sqrt(m2 / max(count, 1))


def split(n: int, seed: int,
          train_fraction: float = TRAIN_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """A random (train, test) split of range(n), the same for the same seed."""
    if not 0.0 < train_fraction < 1.0:
        raise ValueError(f"train_fraction={train_fraction!r} must be in (0, 1)")
    order = np.random.default_rng([int(seed), 0]).permutation(n)
    cut = int(round(train_fraction * n))
    if cut < 1 or cut >= n:
        raise ValueError(f"{n} samples cannot be split {train_fraction:.0%}/"
                         f"{1 - train_fraction:.0%} with both parts non-empty")
    return np.sort(order[:cut]), np.sort(order[cut:])


def objective(z: np.ndarray, onehot: np.ndarray, l2_weights: float, l2_logits: float):
    """f(x) -> (loss, gradient) of the probe's parameters x = (theta, W.ravel(), b) on
    standardised features z (N, D) and one-hot labels (N, 2)."""
    n, d = z.shape

    def f(x):
        theta, w, b = x[:d], x[d:3 * d].reshape(d, 2), x[3 * d:]
        a = _softmax(theta) * d  # scaled by D: uniform attention leaves the belief as it is
        logits = z @ (a[:, None] * w).astype(z.dtype) + b
        logits = logits - logits.max(axis=1, keepdims=True)
        log_norm = np.log(np.exp(logits).sum(axis=1))
        p = np.exp(logits - log_norm[:, None])
        centred = theta - theta.mean()
        loss = (np.mean(log_norm - (logits * onehot).sum(axis=1))
                + l2_weights * np.sum(w ** 2) + l2_logits * np.sum(centred ** 2))
        g = (z.T @ ((p - onehot) / n).astype(z.dtype)).astype(np.float64)  # (D, 2)
        grad_w = a[:, None] * g + 2 * l2_weights * w
        grad_b = ((p - onehot) / n).sum(axis=0)
        grad_a = (w * g).sum(axis=1)  # d loss / d (D a)
        grad_theta = a * (grad_a - a @ grad_a / d) + 2 * l2_logits * centred
        return float(loss), np.concatenate([grad_theta, grad_w.ravel(), grad_b])

    return f


def minimise(f, x0: np.ndarray, max_iterations: int) -> tuple[np.ndarray, int, bool]:
    """L-BFGS-B (scipy) of f(x) -> (value, gradient) from x0.

    Returns (x, iterations, converged): converged unless it ran out of iterations (a
    line search that finds no decrease along a descent direction is a minimum to
    precision).
    """
    result = scipy.optimize.minimize(
        f, np.asarray(x0, dtype=np.float64), jac=True, method="L-BFGS-B",
        options={"maxiter": int(max_iterations), "maxcor": MEMORY,
                 "gtol": GRADIENT_TOLERANCE, "ftol": DECREASE_TOLERANCE,
                 # never the binding limit: a line search takes at most 20 evaluations
                 "maxfun": 21 * int(max_iterations) + 1})
    return result.x, int(result.nit), result.status != 1  # 1: iterations or evaluations ran out


def replace_units(z: np.ndarray, units: Sequence[int], rng: np.random.Generator) -> np.ndarray:
    """A copy of standardised features with `units` redrawn from N(0, 1): in raw units, a
    normal with each unit's training mean and std."""
    out = np.array(z, dtype=np.float32, copy=True)
    units = np.asarray(list(units), dtype=int)
    if units.size:
        out[:, units] = rng.standard_normal((len(out), units.size)).astype(np.float32)
    return out


def fit_probe(features: np.ndarray, labels: np.ndarray, seed: int = 0, *,
              threshold: float = THRESHOLD, train_fraction: float = TRAIN_FRACTION,
              l2_weights: float = L2_WEIGHTS, l2_logits: float = L2_LOGITS,
              max_iterations: int = MAX_ITERATIONS,
              max_train_samples: int | None = MAX_TRAIN_SAMPLES) -> Probe:
    """Fits the attention-map probe on a random split of (features, labels) and evaluates
    it with the three interventions. Deterministic for a seed.

    features: (N, D) beliefs; labels: (N,) 0/1 (1: the expert is visible).
    max_train_samples: fit on at most this many of the training steps, drawn at random
      (None: all); the mean, std and test set are always the whole split's.
    """
    x = np.asarray(features)
    y = np.asarray(labels)
    if x.ndim != 2 or x.shape[0] != y.shape[0] or y.ndim != 1:
        raise ValueError(f"features {x.shape} and labels {y.shape} must be (N, D) and (N,)")
    if not np.isfinite(x).all():
        raise ValueError("features contain non-finite values")
    if not np.isin(y, (0, 1)).all():
        raise ValueError(f"labels must be 0 or 1, got values {np.unique(y)[:5].tolist()}")
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold={threshold!r} must be in (0, 1)")
    for name, value in (("l2_weights", l2_weights), ("l2_logits", l2_logits)):
        if not value >= 0.0:
            raise ValueError(f"{name}={value!r} must be >= 0")
    if max_train_samples is not None and (isinstance(max_train_samples, bool) or
                                          not isinstance(max_train_samples, int) or
                                          max_train_samples < 2):
        raise ValueError(f"max_train_samples={max_train_samples!r} must be None or an "
                         "integer >= 2")
    y = y.astype(int)
    train, test = split(len(y), seed, train_fraction)
    mean, std = moments(x, train)
    rng = np.random.default_rng([int(seed), 1])
    fit = train
    if max_train_samples is not None and len(train) > max_train_samples:
        fit = np.sort(rng.choice(train, size=max_train_samples, replace=False))
    z_fit = _standardise(x[fit], mean, std).astype(np.float64)  # float64: a smooth objective
    z_test = _standardise(x[test], mean, std)
    d = x.shape[1]
    x0 = np.concatenate([np.zeros(d), rng.normal(0.0, 0.01, 2 * d), np.zeros(2)])
    loss = objective(z_fit, np.eye(2)[y[fit]], l2_weights, l2_logits)
    scale = np.concatenate([np.full(d, LOGIT_SCALE), np.ones(2 * d + 2)])

    def scaled(u):  # theta = LOGIT_SCALE * u: the logits' curvature brought near W's
        value, gradient = loss(scale * u)
        return value, scale * gradient

    solution, iterations, converged = minimise(scaled, x0, max_iterations)
    solution = scale * solution
    theta, w, b = solution[:d], solution[d:3 * d].reshape(d, 2), solution[3 * d:]
    attention = _softmax(theta)
    social = tuple(int(u) for u in np.argsort(-attention, kind="stable")
                   if attention[u] > threshold)
    others = [u for u in range(d) if u not in set(social)]
    effective = (d * attention[:, None] * w).astype(np.float32)

    def accuracy(z):
        return float(np.mean(np.argmax(z @ effective + b, axis=1) == y[test]))

    draws = np.random.default_rng([int(seed), 2])
    accuracies = {"test": accuracy(z_test),
                  "social_replaced": accuracy(replace_units(z_test, social, draws)),
                  "others_replaced": accuracy(replace_units(z_test, others, draws)),
                  "all_replaced": accuracy(replace_units(z_test, range(d), draws))}
    chance = float(max(np.mean(y[test]), 1 - np.mean(y[test])))
    return Probe(seed=int(seed), attention=attention, weights=w, bias=b, mean=mean, std=std,
                 threshold=float(threshold), social=social,
                 social_mass=float(attention[list(social)].sum()) if social else 0.0,
                 accuracy=accuracies, chance=chance, train_size=len(fit),
                 test_size=len(test), iterations=iterations, converged=converged)


def fit_probes(features, labels, seeds: Sequence[int], **kwargs) -> list[Probe]:
    return [fit_probe(features, labels, seed, **kwargs) for seed in seeds]


def summarise_probes(probes_: Sequence[Probe]) -> dict[str, Any]:
    """Mean and std over seeds of every accuracy; how often each unit was social."""
    d = len(probes_[0].attention)
    counts = np.zeros(d, dtype=int)
    for p in probes_:
        counts[list(p.social)] += 1
    acc = {k: [p.accuracy[k] for p in probes_] for k in INTERVENTIONS}
    return {
        "seeds": [p.seed for p in probes_],
        "units": d,
        "threshold": probes_[0].threshold,
        "uniform_attention": 1.0 / d,
        "threshold_above_uniform": probes_[0].threshold > 1.0 / d,
        "accuracy": {k: {"mean": float(np.mean(v)), "std": float(np.std(v)), "per_seed": v}
                     for k, v in acc.items()},
        "chance": float(np.mean([p.chance for p in probes_])),
        "social_neurons": list(probes_[0].social),
        "social_neurons_per_seed": [list(p.social) for p in probes_],
        "social_neuron_counts": {int(u): int(c) for u, c in enumerate(counts) if c},
        "social_mass": {"mean": float(np.mean([p.social_mass for p in probes_])),
                        "per_seed": [p.social_mass for p in probes_]},
        "max_attention": float(max(p.attention.max() for p in probes_)),
        "train_size": probes_[0].train_size, "test_size": probes_[0].test_size,
        "converged": all(p.converged for p in probes_),
    }

