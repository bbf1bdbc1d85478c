"""Section "neural": social neurons and goal neurons in the agent's belief (paper:
"Analysis" -> Neural activations; appendix "Neural activations").

Data. The agent plays `episodes` episodes (200 by default) in game-space worlds with
the expert bot and "half" dropout at a random time: the expert is visible for steps
0..dropout_step, dropout_step drawn uniformly from [1, L - 1] per episode. At every step
t the section records the belief that chose the action at t (the LSTM's output,
agent_mpo.actor.Actor.belief), the label "expert visible in state t" (the snapshot's
players[1].visible, what the agent's observation at t showed) and whether the focal
player is inside a goal in state t: its centre strictly within a goal sphere's radius
(|p - g|^2 < r^2 in 3D, the test the game scores entries with).

Probe (`fit_probe`, pure numpy). A random 70/30 split of all steps; each unit z is
standardised with its training mean and std. The classifier is

    a = softmax(theta)                      one attention weight per unit (sums to 1)
    logits = (D a * z) @ W + b              attention-weighted belief, linear layer to 2 classes

(D a rather than a only sets the scale: uniform attention passes the belief unchanged).
It is fitted with L-BFGS (`minimise`) on the mean cross-entropy + l2_weights |W|^2 +
l2_logits |theta - mean(theta)|^2, on at most 50 000 training steps drawn at random
(consecutive steps are near-duplicates; the mean, std and test set are the whole
split's). The penalty on W makes attention pay: a unit the classifier leans on costs
less the more attention it has, so attention gathers on the few units that carry the
label (for fixed effective weights v the optimum is a ~ |v|^(2/3), a sparsity-favouring
penalty). The small penalty on theta keeps the attention uniform (1/D) where nothing is
to be gained. Social neurons: attention > 0.05 (the paper's threshold). The test
accuracy is reported as is, with the social neurons replaced by random activations,
with all other units replaced, and with all units replaced; a replaced unit is drawn
from a normal with its training mean and std. Every probe is fitted for several seeds
(the split, the initial W, the subsample and the random activations change with it):
mean and spread over seeds, as the paper's error bars.

Goal neurons (`goal_neuron_search`): each unit's variance over an episode (averaged over
episodes) and its correlation with being inside a goal over all steps; the goal neuron
is the unit with the largest |correlation|.

Reference policies have no belief: the section reports "not applicable (no belief
state)" and measures nothing.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping, Sequence

import numpy as np

from goalcycle_suite import suite

from eval.common import PolicySpec, SectionResult, Settings
from eval.episodes import check_seed
from eval.parallel import run_jobs
from eval.plotting import pyplot, save

NAME = "neural"
TITLE = "Neural probes: social and goal neurons"
SEED_OFFSET = 400_000      # episode i plays in world seed_base + 400_000 + i
TASKS = ("four_goals", "five_goals", "six_goals")  # game space, episode i: TASKS[i % 3]
DEFAULT_EPISODES = 200
QUICK_EPISODES = 4
QUICK_EPISODE_LENGTH = 200
DEFAULT_PROBE_SEEDS = 10
QUICK_PROBE_SEEDS = 3
THRESHOLD = 0.05
TRAIN_FRACTION = 0.7
L2_WEIGHTS = 1e-3          # on the linear layer W
L2_LOGITS = 1e-6           # on the attention logits, around their mean
LOGIT_SCALE = 30.0         # the optimiser's variable for theta is theta / LOGIT_SCALE
MAX_TRAIN_SAMPLES = 50_000  # steps the probe is fitted on (consecutive steps are near-duplicates)
NOT_APPLICABLE = "not applicable (no belief state)"
INTERVENTIONS = ("test", "social_replaced", "others_replaced", "all_replaced")
INTERVENTION_TITLES = {
    "test": "test set",
    "social_replaced": "social neurons replaced",
    "others_replaced": "all other neurons replaced",
    "all_replaced": "all neurons replaced (random baseline)",
}


# ------------------------------------------------------------------ the probe (pure)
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


def _objective(z: np.ndarray, onehot: np.ndarray, l2_weights: float, l2_logits: float):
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


def minimise(f, x0: np.ndarray, max_iterations: int, memory: int = 10, gtol: float = 1e-10,
             ftol: float = 1e-14) -> tuple[np.ndarray, int, bool]:
    """L-BFGS (two-loop recursion, Armijo backtracking) of f(x) -> (value, gradient).

    Plain numpy, deterministic and single-threaded in its own bookkeeping. Returns (x,
    iterations, converged): converged when the largest gradient entry is <= gtol or an
    iteration lowered f by at most ftol (relative), False when it ran out of iterations.
    """
    x = np.array(x0, dtype=np.float64)
    fx, g = f(x)
    steps: list[tuple[np.ndarray, np.ndarray, float]] = []  # (s, y, 1 / y.s)
    for iteration in range(int(max_iterations)):
        if np.max(np.abs(g)) <= gtol:
            return x, iteration, True
        q = g.copy()
        coefficients = []
        for s, y, rho in reversed(steps):
            a = rho * (s @ q)
            q -= a * y
            coefficients.append(a)
        if steps:
            s, y, _ = steps[-1]
            q *= (s @ y) / (y @ y)
        else:
            q /= max(1.0, float(np.linalg.norm(g)))
        for (s, y, rho), a in zip(steps, reversed(coefficients)):
            q += s * (a - rho * (y @ q))
        direction = -q
        slope = float(g @ direction)
        if slope >= 0.0:  # not a descent direction: start the memory afresh
            steps.clear()
            direction = -g / max(1.0, float(np.linalg.norm(g)))
            slope = float(g @ direction)
        step = 1.0
        while True:
            x_new = x + step * direction
            f_new, g_new = f(x_new)
            if np.isfinite(f_new) and f_new <= fx + 1e-4 * step * slope:
                break
            step *= 0.5
            if step < 1e-20:  # no decrease along a descent direction: a minimum to precision
                return x, iteration, True
        s, y = x_new - x, g_new - g
        if s @ y > 1e-12 * (y @ y):
            steps.append((s, y, 1.0 / float(s @ y)))
            del steps[:-memory]
        small = fx - f_new <= ftol * max(1.0, abs(fx), abs(f_new))
        x, fx, g = x_new, f_new, g_new
        if small:
            return x, iteration + 1, True
    return x, int(max_iterations), False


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
              max_iterations: int = 1000,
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
    # The attention moves under forces of the size of the penalties (1e-6..1e-3), hence
    # the tight tolerances.
    objective = _objective(z_fit, np.eye(2)[y[fit]], l2_weights, l2_logits)
    scale = np.concatenate([np.full(d, LOGIT_SCALE), np.ones(2 * d + 2)])

    def scaled(u):  # theta = LOGIT_SCALE * u: the logits' curvature brought near W's
        value, gradient = objective(scale * u)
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


# ------------------------------------------------------------------ recording beliefs
def dropout_step_for(seed: int, length: int) -> int:
    """The episode's last visible step, uniform in [1, length - 1], fixed by its seed."""
    if length < 2:
        raise ValueError(f"episode_length={length!r} must be >= 2 for a dropout inside it")
    return int(np.random.default_rng([int(seed), 7]).integers(1, length))


def record_episode(policy: PolicySpec, task: str, seed: int, length: int,
                   dropout_step: int, record: str | None = None) -> dict[str, Any]:
    """One episode's beliefs and labels (module level and picklable, for run_jobs).

    Row t of every array belongs to state t (t = 0..length-1), the state whose
    observation the actor acted on: beliefs (T, D) float32, visible (T,) bool, inside
    (T,) int8 (the goal containing the focal player's centre, -1 for none).
    """
    from eval.policies import factory
    params = suite.task_params(task, coplayer="bot", dropout="half",
                               dropout_step=int(dropout_step), episode_length=int(length),
                               bot_noise=0.0)
    env = suite.build_environment(params, np.random.RandomState(check_seed(seed)))
    recorder = None
    if record is not None:
        from goalcycle_suite.recording import RecordingEnvironment
        os.makedirs(os.path.dirname(os.path.abspath(record)), exist_ok=True)
        recorder = RecordingEnvironment(
            env, os.path.splitext(record)[0] + ".part{episode}.mcap",
            source=f"eval neural: {policy.label}",
            metadata={"policy": policy.label, "policy_kind": policy.kind,
                      "policy_source": policy.source, "task": task, "seed": str(seed),
                      "dropout_step": str(dropout_step)})
        env = recorder
    try:
        actor = factory(policy)(env)
        if not hasattr(actor, "belief"):
            raise ValueError(f"policy {policy.label!r} ({type(actor).__name__}) has no belief "
                             f"state: the neural probes are {NOT_APPLICABLE}")
        timestep = env.reset()
        actor.observe_first(timestep)
        beliefs, visible, inside = [], [], []
        while not timestep.last():
            snapshot = env.task.snapshot(env.physics)
            offsets = snapshot.goal_positions - snapshot.players[0].position
            containing = np.flatnonzero((offsets ** 2).sum(axis=1) < snapshot.goal_radius ** 2)
            inside.append(int(containing[0]) if len(containing) else -1)
            visible.append(bool(snapshot.players[1].visible))
            action = actor.select_action(timestep.observation)
            beliefs.append(np.array(actor.belief, dtype=np.float32))
            timestep = env.step(action)
            actor.observe(action, timestep)
        snapshot = env.task.snapshot(env.physics)
        result = {"task": task, "seed": seed, "length": int(length),
                  "dropout_step": int(dropout_step),
                  "beliefs": np.stack(beliefs), "visible": np.array(visible, dtype=bool),
                  "inside": np.array(inside, dtype=np.int8),
                  "goal_colors": np.array(snapshot.goal_colors, dtype=np.float32),
                  "score": float(snapshot.players[0].score)}
    finally:
        env.close()
    if recorder is not None and recorder.paths:
        os.replace(recorder.paths[-1], record)
        result["recording"] = record
    return result


def episode_jobs(policy: PolicySpec, settings: Settings, episodes: int, length: int,
                 out_dir: str | None = None) -> list[tuple]:
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes={episodes!r} must be an integer >= 1")
    if isinstance(length, bool) or not isinstance(length, int) or length < 2:
        raise ValueError(f"episode_length={length!r} must be an integer >= 2")
    tag = _tag(policy)
    jobs = []
    for i in range(episodes):
        seed = check_seed(settings.seed_base + SEED_OFFSET + i)
        record = None
        if out_dir is not None and i < settings.recordings_per_section:
            record = os.path.join(out_dir, "recordings", f"neural_{tag}_episode{i}.mcap")
        jobs.append((policy, TASKS[i % len(TASKS)], seed, length,
                     dropout_step_for(seed, length), record))
    return jobs


def dataset(episodes: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """All episodes' steps stacked: features, labels (1: expert visible), inside, episode."""
    return {"features": np.concatenate([e["beliefs"] for e in episodes]),
            "labels": np.concatenate([e["visible"] for e in episodes]).astype(np.int8),
            "inside": np.concatenate([e["inside"] >= 0 for e in episodes]),
            "episode": np.concatenate([np.full(len(e["visible"]), i)
                                       for i, e in enumerate(episodes)])}


# ------------------------------------------------------------------ figures
def _save(fig, path: str) -> str:
    fig.tight_layout()
    save(fig, path)
    return path


def attention_figure(probe: Probe, path: str, label: str) -> str:
    """The learned attention map: one bar per unit, social neurons highlighted, and the
    threshold; right, the weights sorted (log scale) with the mass they cover."""
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 3.8),
                                      gridspec_kw={"width_ratios": [1.6, 1]})
    a = probe.attention
    social = set(probe.social)
    colours = ["#d62020" if u in social else "#1f4fe0" for u in range(len(a))]
    left.bar(np.arange(len(a)), a, width=1.0, color=colours)
    left.axhline(probe.threshold, color="black", linestyle="--", linewidth=1,
                 label=f"threshold {probe.threshold:g}")
    for u in probe.social[:8]:
        left.annotate(str(u), (u, a[u]), textcoords="offset points", xytext=(0, 3),
                      ha="center", fontsize=7)
    left.set_xlim(-1, len(a))
    left.set_xlabel("belief unit")
    left.set_ylabel("attention weight")
    left.set_title(f"{label}: attention map ({len(social)} social neurons)", fontsize=9)
    left.legend(fontsize=8)
    order = np.argsort(-a, kind="stable")
    right.semilogy(np.arange(1, len(a) + 1), a[order], marker=".", color="#1f4fe0",
                   label="attention (sorted)")
    right.axhline(probe.threshold, color="black", linestyle="--", linewidth=1)
    right.axhline(1.0 / len(a), color="grey", linestyle=":", linewidth=1, label="uniform 1/D")
    twin = right.twinx()
    twin.plot(np.arange(1, len(a) + 1), np.cumsum(a[order]), color="#e08a00",
              label="cumulative mass")
    twin.set_ylim(0, 1.05)
    twin.set_ylabel("cumulative probability mass")
    right.set_xlabel("units by attention")
    right.set_title(f"social neurons hold {probe.social_mass:.0%} of the mass", fontsize=9)
    lines = right.get_legend_handles_labels()
    more = twin.get_legend_handles_labels()
    right.legend(lines[0] + more[0], lines[1] + more[1], fontsize=7, loc="center right")
    return _save(fig, path)


def accuracy_figure(summary: Mapping[str, Any], path: str, label: str) -> str:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    colours = ["#e8c12c", "#2ca02c", "#7a2ad6", "#d62020"]  # the paper's yellow/green/purple/red
    for k, name in enumerate(INTERVENTIONS):
        entry = summary["accuracy"][name]
        ax.bar(k, 100 * entry["mean"], yerr=100 * entry["std"], capsize=4, color=colours[k],
               edgecolor="black", linewidth=0.5)
        ax.text(k, 100 * entry["mean"] + 3, f"{100 * entry['mean']:.1f}", ha="center",
                fontsize=8)
    ax.axhline(100 * summary["chance"], color="grey", linestyle=":", label="majority class")
    ax.set_xticks(range(len(INTERVENTIONS)),
                  ["test", "social\nreplaced", "others\nreplaced", "all\nreplaced"])
    ax.set_ylim(0, 110)
    ax.set_ylabel("accuracy (%)")
    ax.set_title(f"{label}: expert-presence probe, {len(summary['seeds'])} seeds", fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path)


def social_neuron_figure(episode: Mapping[str, Any], unit: int, path: str, label: str,
                         social: bool) -> str:
    """One unit's activation over one episode; the expert's presence shaded, the dropout
    step marked."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.2))
    values = episode["beliefs"][:, unit]
    steps = np.arange(len(values))
    ax.axvspan(0, episode["dropout_step"], color="#d62020", alpha=0.08, label="expert visible")
    ax.axvline(episode["dropout_step"], color="#d62020", linestyle="--", linewidth=1,
               label=f"dropout (step {episode['dropout_step']})")
    ax.plot(steps, values, color="#1f4fe0", linewidth=1)
    ax.set_xlim(0, len(values))
    ax.set_xlabel("step")
    ax.set_ylabel("activation")
    kind = "social neuron" if social else "most attended unit (no social neuron)"
    ax.set_title(f"{label}: {kind} {unit}, episode seed {episode['seed']}", fontsize=9)
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def goal_neuron_figure(episode: Mapping[str, Any], unit: int, path: str, label: str) -> str:
    """One unit's activation over one episode; the steps inside a goal shaded in the
    goal's colour, entries marked."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.2))
    values = episode["beliefs"][:, unit]
    inside = np.asarray(episode["inside"])
    steps = np.arange(len(values))
    start = None
    for t in range(len(inside) + 1):
        current = inside[t] if t < len(inside) else -1
        previous = inside[t - 1] if t > 0 else -1
        if current != previous:
            if previous >= 0:
                ax.axvspan(start, t, color=tuple(episode["goal_colors"][previous]), alpha=0.35,
                           linewidth=0)
            if current >= 0:
                start = t
                ax.axvline(t, color="black", linewidth=0.5, alpha=0.6)
    ax.plot(steps, values, color="#1f4fe0", linewidth=1)
    ax.set_xlim(0, len(values))
    ax.set_xlabel("step")
    ax.set_ylabel("activation")
    ax.set_title(f"{label}: goal neuron {unit} (shaded: inside a goal, lines: entries), "
                 f"episode seed {episode['seed']}", fontsize=9)
    return _save(fig, path)


# ------------------------------------------------------------------ the section
def _tag(policy: PolicySpec) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in policy.label)


def not_applicable(policy: PolicySpec) -> SectionResult:
    numbers = {"applicable": False, "reason": NOT_APPLICABLE, "policy": policy.label}
    markdown = (f"**{NOT_APPLICABLE}**: {policy.label} is a reference policy, a scripted "
                "controller with no belief to probe; no episodes were run.")
    return SectionResult(NAME, TITLE, numbers, markdown)


def _format(entry) -> str:
    return f"{100 * entry['mean']:.1f}% +- {100 * entry['std']:.1f}"


def _markdown(numbers: Mapping[str, Any]) -> str:
    p, g = numbers["probe"], numbers["goal_neurons"]
    lines = [
        f"{numbers['episodes']} episodes of {numbers['episode_length']} steps "
        f"(world seeds {numbers['seeds'][0]}..{numbers['seeds'][1]}; game-space worlds), "
        f"the expert dropped out at a random step: {numbers['steps']} steps, "
        f"{p['units']} belief units. Probe: a {TRAIN_FRACTION:.0%}/{1 - TRAIN_FRACTION:.0%} "
        f"split, fitted on {p['train_size']} training steps, tested on {p['test_size']}; "
        f"{len(p['seeds'])} probe seeds. The expert was visible in "
        f"{100 * numbers['visible_share']:.0f}% of the steps.", "",
        "| test set | accuracy (mean +- std over seeds) |", "|---|---|"]
    for name in INTERVENTIONS:
        lines.append(f"| {INTERVENTION_TITLES[name]} | {_format(p['accuracy'][name])} |")
    lines += ["", f"Majority class: {100 * p['chance']:.1f}%. Social neurons (attention > "
              f"{p['threshold']:g}) of seed {p['seeds'][0]}: "
              f"{', '.join(map(str, p['social_neurons'])) or 'none'}; they hold "
              f"{100 * p['social_mass']['per_seed'][0]:.0f}% of the attention "
              f"(mean over seeds {100 * p['social_mass']['mean']:.0f}%). Largest attention "
              f"weight over all seeds: {p['max_attention']:.3f} (uniform: "
              f"{p['uniform_attention']:.4f})."]
    if p["social_neuron_counts"]:
        counts = ", ".join(f"{u} ({c}/{len(p['seeds'])})"
                           for u, c in sorted(p["social_neuron_counts"].items(),
                                              key=lambda item: -item[1]))
        lines.append(f"Units social in any seed (seeds): {counts}.")
    if not p["threshold_above_uniform"]:
        lines.append(f"Note: with {p['units']} units the uniform weight 1/D = "
                     f"{p['uniform_attention']:.3f} is not below the threshold "
                     f"{p['threshold']:g}, so the threshold does not single units out.")
    lines.append("")
    if g["goal_neuron"] is None:
        lines.append("Goal neuron: none (the agent was never inside a goal, or every unit "
                     "was constant).")
    else:
        lines.append(f"Goal neuron (largest |correlation| with being inside a goal, "
                     f"{100 * g['inside_share']:.0f}% of the steps): unit {g['goal_neuron']}, "
                     f"r = {g['goal_neuron_correlation']:+.2f}, variance rank "
                     f"{g['goal_neuron_variance_rank']} of {p['units']}.")
    lines += ["", "| top units by variance | variance | r with inside a goal |", "|---|---|---|"]
    for entry in g["top_by_variance"]:
        r = "n/a" if entry["correlation"] is None else f"{entry['correlation']:+.2f}"
        lines.append(f"| {entry['unit']} | {entry['variance']:.4f} | {r} |")
    return "\n".join(lines)


def run(policy: PolicySpec, settings: Settings, out_dir: str, *,
        episodes: int | None = None, episode_length: int | None = None,
        probe_seeds: int | None = None, threshold: float = THRESHOLD) -> SectionResult:
    """The section: record beliefs, fit the probes, search goal neurons, plot.

    Defaults: 200 episodes of two trials (1800 steps), 10 probe seeds; quick: 4 episodes
    of 200 steps, 3 probe seeds.
    """
    if policy.kind == "reference":
        return not_applicable(policy)
    if episodes is None:
        episodes = QUICK_EPISODES if settings.quick else DEFAULT_EPISODES
    full_length = 2 * int(getattr(settings, "trial_steps", 900))
    if episode_length is None:
        episode_length = min(QUICK_EPISODE_LENGTH, full_length) if settings.quick else full_length
    if probe_seeds is None:
        probe_seeds = QUICK_PROBE_SEEDS if settings.quick else DEFAULT_PROBE_SEEDS
    if isinstance(probe_seeds, bool) or not isinstance(probe_seeds, int) or probe_seeds < 1:
        raise ValueError(f"probe_seeds={probe_seeds!r} must be an integer >= 1")
    jobs = episode_jobs(policy, settings, episodes, episode_length, out_dir)
    recorded = run_jobs(record_episode, jobs, settings.workers, settings.progress,
                        "neural episodes")
    data = dataset(recorded)
    labels = data["labels"]
    if labels.min() == labels.max():
        raise ValueError(f"all {len(labels)} steps have the same label; the probe needs "
                         "steps with and without the expert (episode_length >= 2)")
    fitted = fit_probes(data["features"], labels, range(probe_seeds), threshold=threshold)
    summary = summarise_probes(fitted)
    goals = goal_neuron_search(data["features"], data["inside"], data["episode"])
    numbers: dict[str, Any] = {
        "applicable": True, "episodes": episodes, "episode_length": episode_length,
        "steps": int(len(labels)),
        "tasks": list(TASKS), "seeds": [jobs[0][2], jobs[-1][2]],
        "dropout_steps": [j[4] for j in jobs], "visible_share": float(labels.mean()),
        "agent_score_mean": float(np.mean([e["score"] for e in recorded])),
        "probe": summary,
        "attention": fitted[0].attention.tolist(),
        "goal_neurons": {k: v for k, v in goals.items() if k not in ("variance", "correlation")},
        "definitions": {
            "label": "1 when the expert is visible in the state the belief acted on",
            "inside_goal": "the focal player's centre strictly within a goal sphere's "
                           "radius (3D), the game's entry test",
            "social_neuron": f"attention weight > {threshold:g}",
            "replaced": "drawn from N(training mean, training std) of the unit"},
    }
    tag = _tag(policy)
    figures = {name: os.path.join("figures", f"neural_{tag}_{name}.png")
               for name in ("attention", "accuracy", "social_neuron", "goal_neuron")}
    attention_figure(fitted[0], os.path.join(out_dir, figures["attention"]), policy.label)
    accuracy_figure(summary, os.path.join(out_dir, figures["accuracy"]), policy.label)
    # The episode whose dropout is nearest the middle shows both phases best.
    middle = int(np.argmin([abs(e["dropout_step"] - e["length"] / 2) for e in recorded]))
    unit = fitted[0].social[0] if fitted[0].social else int(np.argmax(fitted[0].attention))
    numbers["plotted"] = {"social_episode_seed": recorded[middle]["seed"], "social_unit": unit}
    social_neuron_figure(recorded[middle], unit, os.path.join(out_dir, figures["social_neuron"]),
                         policy.label, bool(fitted[0].social))
    if goals["goal_neuron"] is not None:
        busiest = int(np.argmax([np.count_nonzero(np.diff(e["inside"].astype(int)) != 0)
                                 for e in recorded]))
        numbers["plotted"]["goal_episode_seed"] = recorded[busiest]["seed"]
        goal_neuron_figure(recorded[busiest], goals["goal_neuron"],
                           os.path.join(out_dir, figures["goal_neuron"]), policy.label)
    else:
        figures.pop("goal_neuron")
    recordings = [os.path.relpath(e["recording"], out_dir) for e in recorded if "recording" in e]
    return SectionResult(NAME, TITLE, numbers, _markdown(numbers), list(figures.values()),
                         recordings)


def compare(results: Mapping[str, SectionResult], out_dir: str) -> tuple[str, list[str]]:
    """One table of the probes of several policies (labels -> their results)."""
    lines = ["| policy | test | social replaced | others replaced | all replaced | "
             "social neurons |",
             "|---|---|---|---|---|---|"]
    for label, result in results.items():
        n = result.numbers
        if not n.get("applicable"):
            lines.append(f"| {label} | {NOT_APPLICABLE} | | | | |")
            continue
        acc = n["probe"]["accuracy"]
        lines.append(f"| {label} | " + " | ".join(_format(acc[k]) for k in INTERVENTIONS)
                     + f" | {len(n['probe']['social_neurons'])} |")
    return "\n".join(lines), []
