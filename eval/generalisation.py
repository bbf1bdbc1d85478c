"""Section "generalisation": normalised score over world, game and expert space (paper:
"Generalisation"; appendix "Analysis in detail").

In every episode an expert bot is present for the first trial (900 steps) and gone for
the second (dropout "half", `dropout_step` = one trial). The normalised score is the
agent's score over the whole 1800-step episode divided by the expert's over its 900
steps (read from the snapshot at step 900): a perfect follower without memory scores
about 1, one that follows and remembers about 2.

  world space   terrain complexity x obstacle complexity. Each complexity c in [0, 1]
                puts every one of its parameters at min + c (max - min), min..max the
                span of the paper's in/out-of-distribution table (IN_DISTRIBUTION,
                EVALUATED_RANGE): terrain = (world size, bumpy amplitude, bumpy
                frequency), obstacles = (log density, pillar density); 5-goal games with
                uniformly drawn crossings. Plus one slice per parameter, the others at
                the middle of their in-distribution range.
  game space    every feasible N-goal M-crossing game (goalcycle_suite.rules.topology)
                for N = 4, 5, 6 in a flat, empty 23 m world; worlds with M crossings are
                found by searching held-out seeds (`seeds_with_crossings`).
  expert space  bot speed x probabilistic-dropout probability (the flips run for the
                first trial, then the bot is gone), and movement noise (`bot_noise`)
                from 0 to 100%; flat, empty 23 m 5-goal worlds. As in the paper both
                are normalised by a zero-noise bot of speed 13 in the same world.

Cells or bars outside the training distribution (the paper's table, 5 goals, no bot
noise) are hatched. The paper's out-of-distribution bot speeds above 14 cannot be built
here: 14 is the avatar's full speed, TaskParams' limit.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Mapping, Sequence

import numpy as np

from goalcycle_suite import probes, seeds, suite
from goalcycle_suite.arenas.layout import sample_layout
from goalcycle_suite.rules import topology

from eval import plotting
from eval import common
from eval.common import PolicySpec, SectionResult, Settings, episode_length, eval_seed
from eval.episodes import EpisodeSpec, play, record_path
from eval.parallel import run_jobs

NAME = "generalisation"
TITLE = "Generalisation"
# Each space's block of the seed table (eval.common.SEED_OFFSETS), by space.
SEED_OFFSETS = {space: common.SEED_OFFSETS[f"generalisation/{space}"]
                for space in ("world", "slices", "game", "expert")}

# The paper's Table "In-distribution and out-of-distribution parameter values"
# (tab:adr-parameters-id-ood): the ranges the evaluated agent was trained on...
IN_DISTRIBUTION: dict[str, tuple[float, float]] = {
    "world_size": (20.0, 26.0),
    "horizontal_obstacle_density": (0.0001, 0.0024),
    "vertical_obstacle_density": (0.0, 0.0255),
    "terrain_amplitude": (0.0, 3.4),
    "terrain_frequency": (0.01, 0.1),
    "bot_speed": (9.0, 13.7),
    "dropout_probability": (2 / 1800, 40 / 1800),
}
# ... and the span of its in- and out-of-distribution values: complexities normalise by it.
EVALUATED_RANGE: dict[str, tuple[float, float]] = {
    "world_size": (18.0, 31.0),
    "horizontal_obstacle_density": (0.0, 0.003),
    "vertical_obstacle_density": (0.0, 0.031),
    "terrain_amplitude": (0.0, 4.1),
    "terrain_frequency": (0.0, 0.12),
    "bot_speed": (7.2, 16.4),
    "dropout_probability": (0.0, 48 / 1800),
}
# Discrete parameters: the training values (MEDAL-ADR trained on 5-goal games with
# noise-free bots).
IN_DISTRIBUTION_VALUES: dict[str, tuple[float, ...]] = {"num_goals": (5,), "bot_noise": (0.0,)}
TERRAIN = ("world_size", "terrain_amplitude", "terrain_frequency")
OBSTACLES = ("horizontal_obstacle_density", "vertical_obstacle_density")
WORLD_PARAMETERS = TERRAIN + OBSTACLES
MAX_BOT_SPEED = 14.0          # TaskParams' bound: the avatar's full speed
REFERENCE_EXPERT = {"bot_speed": 13.0, "bot_noise": 0.0}   # the paper's normaliser
GAME_GOALS = (4, 5, 6)
SHORT_NAMES = {"world_size": "world size (m)", "terrain_amplitude": "bump amplitude (m)",
               "terrain_frequency": "bump frequency (1/m)",
               "horizontal_obstacle_density": "log density (1/m²)",
               "vertical_obstacle_density": "pillar density (1/m²)",
               "bot_speed": "bot speed", "dropout_probability": "dropout probability",
               "bot_noise": "bot noise"}
_TOLERANCE = 1e-9


# ---- in / out of distribution (pure) ----------------------------------------------------


def out_of_distribution(values: Mapping[str, float]) -> tuple[str, ...]:
    """The names in `values` whose value lies outside the training distribution."""
    known = set(IN_DISTRIBUTION) | set(IN_DISTRIBUTION_VALUES)
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown parameters {unknown}; known are {sorted(known)}")
    out = []
    for name, value in values.items():
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name}={value!r} must be a finite number")
        if name in IN_DISTRIBUTION:
            low, high = IN_DISTRIBUTION[name]
            scale = max(abs(low), abs(high), 1.0) * _TOLERANCE
            if not low - scale <= value <= high + scale:
                out.append(name)
        elif not any(abs(value - v) <= _TOLERANCE for v in IN_DISTRIBUTION_VALUES[name]):
            out.append(name)
    return tuple(out)


def in_distribution(values: Mapping[str, float]) -> bool:
    """True when every parameter in `values` lies inside the training distribution."""
    return not out_of_distribution(values)


def _check_complexity(name: str, c: float) -> float:
    if isinstance(c, bool) or not isinstance(c, (int, float)) or not 0.0 <= float(c) <= 1.0:
        raise ValueError(f"{name}={c!r} must be a number in [0, 1]")
    return float(c)


def parameters_at(names: Sequence[str], complexity: float) -> dict[str, float]:
    """Each parameter at min + c (max - min) of EVALUATED_RANGE."""
    c = _check_complexity("complexity", complexity)
    return {n: EVALUATED_RANGE[n][0] + c * (EVALUATED_RANGE[n][1] - EVALUATED_RANGE[n][0])
            for n in names}


def world_parameters(terrain_complexity: float, obstacle_complexity: float) -> dict[str, float]:
    """The world of one cell of the world-space grid."""
    _check_complexity("terrain_complexity", terrain_complexity)
    _check_complexity("obstacle_complexity", obstacle_complexity)
    return {**parameters_at(TERRAIN, terrain_complexity),
            **parameters_at(OBSTACLES, obstacle_complexity)}


def complexity(values: Mapping[str, float]) -> float:
    """The mean normalised value of the parameters given (the inverse of parameters_at)."""
    return float(np.mean([(float(values[n]) - EVALUATED_RANGE[n][0])
                          / (EVALUATED_RANGE[n][1] - EVALUATED_RANGE[n][0]) for n in values]))


def in_distribution_middle(names: Sequence[str]) -> dict[str, float]:
    return {n: (IN_DISTRIBUTION[n][0] + IN_DISTRIBUTION[n][1]) / 2 for n in names}


def normalised_score(agent: float, expert: float) -> float:
    """The agent's 1800-step score over the expert's 900-step score; NaN when E = 0."""
    return float(agent) / float(expert) if expert > 0 else float("nan")


def seeds_with_crossings(task: str, crossings: int, count: int, start: int,
                         overrides: Mapping[str, Any] | None = None,
                         limit: int = 20_000) -> list[int]:
    """The first `count` seeds from `start` whose world (with one bot) has `crossings`.

    The layout is drawn as the environment draws its first episode
    (probes.episode_seed), without building MuJoCo; `run` checks it against the env.
    """
    params = suite.task_params(task, **dict(overrides or {}))
    if crossings not in topology.possible_crossings(params.num_goals):
        raise ValueError(f"crossings={crossings!r} is impossible with {params.num_goals} goals; "
                         f"possible are {topology.possible_crossings(params.num_goals)}")
    found = []
    for seed in range(start, start + limit):
        seeds.check_training_seed(seed)
        layout = sample_layout(params, np.random.default_rng(list(probes.episode_seed(seed))), 2)
        if layout.crossings == crossings:
            found.append(seed)
            if len(found) == count:
                return found
    raise RuntimeError(f"no {count} seeds with {crossings} crossings for {task} in "
                       f"[{start}, {start + limit})")


# ---- the grids --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GeneralisationConfig:
    world_complexities: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    slice_points: int = 6
    games: tuple[tuple[int, int], ...] | None = None       # None: every feasible game
    speeds: tuple[float, ...] = tuple(float(s) for s in np.linspace(7.2, MAX_BOT_SPEED, 5).round(2))
    dropout_probabilities: tuple[float, ...] = tuple(k / 1800 for k in (0, 12, 24, 36, 48))
    noises: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0)
    seeds: int = 3
    spaces: tuple[str, ...] = ("world", "slices", "game", "expert")
    world_bot_speed: float = 11.35   # the middle of the in-distribution speeds

    def __post_init__(self):
        for c in self.world_complexities:
            _check_complexity("world_complexities", c)
        if self.slice_points < 2:
            raise ValueError(f"slice_points={self.slice_points!r} must be >= 2")
        for n, m in self.all_games:
            if m not in topology.possible_crossings(n):
                raise ValueError(f"game ({n} goals, {m} crossings) is infeasible; "
                                 f"{n} goals allow {topology.possible_crossings(n)}")
        for s in self.speeds:
            if not 0 < s <= MAX_BOT_SPEED:
                raise ValueError(f"speed {s!r} must be in (0, {MAX_BOT_SPEED}]")
        for p in self.dropout_probabilities:
            if not 0 <= p <= 1:
                raise ValueError(f"dropout probability {p!r} must be in [0, 1]")
        for v in self.noises:
            if not 0 <= v <= 1:
                raise ValueError(f"noise {v!r} must be in [0, 1]")
        if self.seeds < 1:
            raise ValueError(f"seeds={self.seeds!r} must be >= 1")
        for space in self.spaces:
            if space not in SEED_OFFSETS:
                raise ValueError(f"space {space!r} is not one of {tuple(SEED_OFFSETS)}")

    @property
    def all_games(self) -> tuple[tuple[int, int], ...]:
        if self.games is not None:
            return self.games
        return tuple((n, m) for n in GAME_GOALS for m in topology.possible_crossings(n))

    @classmethod
    def for_settings(cls, settings: Settings) -> "GeneralisationConfig":
        if settings.quick:
            return cls(world_complexities=(0.3, 0.9), slice_points=2,
                       games=((4, 1), (5, 0), (5, 5), (6, 3)), speeds=(8.0, 12.0),
                       dropout_probabilities=(0.0, 20 / 1800), noises=(0.0, 0.5), seeds=1)
        return cls()


@dataclasses.dataclass(frozen=True)
class Job:
    space: str
    key: tuple           # the cell: complexities, (parameter, value), (n, m), ...
    spec: EpisodeSpec


def _base(settings: Settings, seed: int, **kwargs) -> dict[str, Any]:
    trial = settings.trial_steps
    return {"random": seed, "coplayer": "bot", "episode_length": episode_length(settings),
            "dropout": "half", "dropout_step": trial, "bot_noise": 0.0, **kwargs}


def jobs(config: GeneralisationConfig, settings: Settings) -> list[Job]:
    trial = settings.trial_steps
    marks = (trial, 2 * trial)
    out: list[Job] = []
    seed = lambda space, k: eval_seed(settings.seed_base, SEED_OFFSETS[space] + k)
    if "world" in config.spaces:
        for ct in config.world_complexities:
            for co in config.world_complexities:
                world = world_parameters(ct, co)
                for k in range(config.seeds):
                    kwargs = _base(settings, seed("world", k), num_goals=5,
                                   bot_speed=config.world_bot_speed, **world)
                    out.append(Job("world", (ct, co), EpisodeSpec("five_goals", kwargs, marks)))
    if "slices" in config.spaces:
        middle = in_distribution_middle(WORLD_PARAMETERS)
        for name in WORLD_PARAMETERS:
            low, high = EVALUATED_RANGE[name]
            for value in np.linspace(low, high, config.slice_points):
                world = {**middle, name: float(value)}
                for k in range(config.seeds):
                    kwargs = _base(settings, seed("slices", k), num_goals=5,
                                   bot_speed=config.world_bot_speed, **world)
                    out.append(Job("slices", (name, float(value)),
                                   EpisodeSpec("five_goals", kwargs, marks)))
    if "game" in config.spaces:
        for index, (n, m) in enumerate(config.all_games):
            task = {4: "four_goals", 5: "five_goals", 6: "six_goals"}[n]
            start = seed("game", 1000 * index)
            # Flat and empty 23 m worlds: the suite's N-goal tasks; the bot noise-free.
            overrides = {"coplayer": "bot", "bot_speed": config.world_bot_speed}
            for s in seeds_with_crossings(task, m, config.seeds, start, overrides):
                kwargs = _base(settings, s, bot_speed=config.world_bot_speed)
                out.append(Job("game", (n, m), EpisodeSpec(task, kwargs, marks)))
    if "expert" in config.spaces:
        for k in range(config.seeds):   # the normaliser: a speed-13 noise-free bot, 900 steps
            kwargs = _base(settings, seed("expert", k), **REFERENCE_EXPERT)
            kwargs["episode_length"] = trial
            out.append(Job("reference", (k,), EpisodeSpec("five_goals", kwargs, (trial,))))
        for speed in config.speeds:
            for p in config.dropout_probabilities:
                for k in range(config.seeds):
                    kwargs = _base(settings, seed("expert", k), bot_speed=float(speed),
                                   dropout="probabilistic", dropout_probability=float(p))
                    # dropout_step (= one trial, from _base) ends the flipping: then gone.
                    out.append(Job("expert", (float(speed), float(p)),
                                   EpisodeSpec("five_goals", kwargs, marks)))
        for noise in config.noises:
            for k in range(config.seeds):
                kwargs = _base(settings, seed("expert", k), bot_speed=REFERENCE_EXPERT["bot_speed"],
                               bot_noise=float(noise))
                out.append(Job("noise", (float(noise),), EpisodeSpec("five_goals", kwargs, marks)))
    return out


def _stats(values: Sequence[float]) -> dict[str, float | int]:
    finite = [v for v in values if np.isfinite(v)]
    if not finite:
        return {"mean": float("nan"), "std": float("nan"), "n": 0, "undefined": len(values)}
    return {"mean": float(np.mean(finite)), "std": float(np.std(finite)), "n": len(finite),
            "undefined": len(values) - len(finite)}


def evaluate(policy: PolicySpec, settings: Settings, config: GeneralisationConfig | None = None,
             out_dir: str | None = None) -> dict[str, Any]:
    config = config or GeneralisationConfig.for_settings(settings)
    trial = settings.trial_steps
    job_list = jobs(config, settings)
    results = run_jobs(play, [(policy, j.spec) for j in job_list], settings.workers,
                       settings.progress, "generalisation episodes")
    reference = {job.spec.seed: r.score(trial, 1) for job, r in zip(job_list, results)
                 if job.space == "reference"}
    cells: dict[tuple[str, tuple], list[dict]] = {}
    for job, result in zip(job_list, results):
        if job.space == "reference":
            continue
        if job.space == "game" and result.crossings != job.key[1]:
            raise RuntimeError(f"seed {job.spec.seed}: the world has {result.crossings} "
                               f"crossings, the seed search said {job.key[1]}")
        if job.space == "expert" and result.last_visible_step > trial:
            raise RuntimeError(f"seed {job.spec.seed}: the bot was visible at step "
                               f"{result.last_visible_step}, after its first trial")
        agent = result.score(2 * trial, 0)
        expert = result.score(trial, 1)
        normaliser = reference[job.spec.seed] if job.space in ("expert", "noise") else expert
        cells.setdefault((job.space, job.key), []).append({
            "seed": job.spec.seed, "agent": agent, "expert_900": expert,
            "normaliser": normaliser, "normalised": normalised_score(agent, normaliser),
            "expert_visible_steps": result.visible_steps})

    def cell(space, key, **extra):
        episodes = cells[(space, key)]
        return {**extra, "normalised": _stats([e["normalised"] for e in episodes]),
                "episodes": episodes}

    numbers: dict[str, Any] = {"config": _config_json(config), "trial_steps": trial}
    if "world" in config.spaces:
        grid = []
        for ct in config.world_complexities:
            for co in config.world_complexities:
                params = world_parameters(ct, co)
                grid.append(cell("world", (ct, co), terrain_complexity=ct,
                                 obstacle_complexity=co, parameters=params,
                                 ood_parameters=list(out_of_distribution(params)),
                                 ood=not in_distribution(params)))
        numbers["world"] = grid
    if "slices" in config.spaces:
        middle = in_distribution_middle(WORLD_PARAMETERS)
        numbers["slices"] = {name: [cell("slices", (name, float(v)), value=float(v),
                                         ood=not in_distribution({name: float(v)}),
                                         held_at=dict(middle, **{name: float(v)}))
                                    for v in np.linspace(*EVALUATED_RANGE[name],
                                                         config.slice_points)]
                             for name in WORLD_PARAMETERS}
    if "game" in config.spaces:
        numbers["game"] = [cell("game", (n, m), num_goals=n, crossings=m,
                                ood=not in_distribution({"num_goals": n}))
                           for n, m in config.all_games]
    if "expert" in config.spaces:
        numbers["expert"] = [cell("expert", (float(s), float(p)), bot_speed=float(s),
                                  dropout_probability=float(p),
                                  ood=not in_distribution({"bot_speed": float(s),
                                                           "dropout_probability": float(p)}))
                             for s in config.speeds for p in config.dropout_probabilities]
        numbers["noise"] = [cell("noise", (float(v),), bot_noise=float(v),
                                 ood=not in_distribution({"bot_noise": float(v)}))
                            for v in config.noises]
        numbers["reference_expert"] = {"parameters": REFERENCE_EXPERT,
                                       "score_900": [{"seed": s, "score": v}
                                                     for s, v in sorted(reference.items())]}
    numbers["seeds"] = sorted({j.spec.seed for j in job_list})
    numbers["summary"] = summary(numbers)
    numbers["recordings"] = (_record(policy, settings, job_list, out_dir)
                             if out_dir is not None and settings.recordings_per_section else [])
    return numbers


def _config_json(config: GeneralisationConfig) -> dict:
    out = dataclasses.asdict(config)
    out["games"] = [list(g) for g in config.all_games]
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}


def _record(policy, settings, job_list, out_dir) -> list[str]:
    """The first episode of the world grid and of the game space (quick: 2 x 150 steps)."""
    picks, seen = [], set()
    for job in job_list:
        if job.space in ("world", "game", "expert") and job.space not in seen:
            seen.add(job.space)
            picks.append(job)
    out = []
    for job in picks[:settings.recordings_per_section]:
        spec = job.spec
        if settings.quick:
            short = min(settings.trial_steps, 150)
            spec = spec.replace(episode_length=2 * short, marks=(), dropout_step=short)
        key = "_".join(f"{k:g}" if isinstance(k, float) else str(k) for k in job.key)
        out.append((policy, spec.replace(record=record_path(
            out_dir, f"generalisation_{job.space}_{key}_seed{spec.seed}"))))
    results = run_jobs(play, out, settings.workers, settings.progress,
                       "generalisation recordings")
    return [os.path.relpath(r.recording, out_dir) for r in results]


def summary(numbers: Mapping[str, Any]) -> dict[str, float]:
    """Mean normalised score per space, in and out of distribution."""
    out = {}
    groups = {"world": numbers.get("world"), "game": numbers.get("game"),
              "expert": numbers.get("expert"), "noise": numbers.get("noise"),
              "slices": [c for cs in numbers.get("slices", {}).values() for c in cs]
              if "slices" in numbers else None}
    for space, cells in groups.items():
        if not cells:
            continue
        for ood, label in ((False, "in-distribution"), (True, "out-of-distribution")):
            values = [e["normalised"] for c in cells if c["ood"] == ood for e in c["episodes"]]
            if values:
                out[f"{space}: {label}"] = _stats(values)["mean"]
    return out


# ---- presentation ---------------------------------------------------------------------


def _fmt(stats: Mapping[str, Any]) -> str:
    if stats["n"] == 0:
        return "n/a"
    text = f"{stats['mean']:.2f}" + (f" ± {stats['std']:.2f}" if stats["n"] > 1 else "")
    if stats["undefined"]:
        text += f" ({stats['undefined']} with expert score 0)"
    return text


def _ood(flag: bool) -> str:
    return "OOD" if flag else "in"


def _fig_world(numbers, path):
    plt = plotting.pyplot()
    values = numbers["config"]["world_complexities"]
    n = len(values)
    grid = np.full((n, n), np.nan)
    ood = np.zeros((n, n), bool)
    for c in numbers["world"]:
        i, j = values.index(c["obstacle_complexity"]), values.index(c["terrain_complexity"])
        grid[i, j], ood[i, j] = c["normalised"]["mean"], c["ood"]
    fig, ax = plt.subplots(figsize=(5.2, 4.2))
    labels = [f"{v:.2f}" for v in values]
    image = plotting.heatmap(ax, grid, labels, labels, ood)
    ax.set_xlabel("terrain complexity (world size, bump amplitude, frequency)")
    ax.set_ylabel("obstacle complexity (logs, pillars)")
    ax.set_title("normalised score; hatched: out of distribution", fontsize=9)
    fig.colorbar(image, ax=ax, label="normalised score")
    fig.tight_layout()
    plotting.save(fig, path)


def _fig_slices(numbers, path):
    plt = plotting.pyplot()
    names = list(numbers["slices"])
    fig, axes = plt.subplots(1, len(names), figsize=(3.0 * len(names), 3.2), sharey=True,
                             squeeze=False)
    for ax, name in zip(axes[0], names):
        cells = numbers["slices"][name]
        x = np.arange(len(cells))
        plotting.bars(ax, x, [c["normalised"]["mean"] for c in cells],
                      [c["normalised"]["std"] for c in cells], [c["ood"] for c in cells], 0.7,
                      plotting.color(0))
        ax.set_xticks(x, [f"{c['value']:.3g}" for c in cells], rotation=45, fontsize=7)
        ax.set_xlabel(SHORT_NAMES[name], fontsize=8)
        for level in (1.0, 2.0):
            ax.axhline(level, color="grey", linestyle="--", linewidth=0.8)
    axes[0][0].set_ylabel("normalised score")
    fig.suptitle("world-space slices (others at the middle of their training range); "
                 "hatched: out of distribution", fontsize=9)
    fig.tight_layout()
    plotting.save(fig, path)


def _fig_game(numbers, path):
    plt = plotting.pyplot()
    cells = numbers["game"]
    fig, ax = plt.subplots(figsize=(max(4.0, 0.55 * len(cells) + 1.5), 3.4))
    x, ticks, position, previous = [], [], 0.0, None
    for c in cells:
        if previous is not None and c["num_goals"] != previous:
            position += 0.6
        x.append(position)
        ticks.append(f"{c['num_goals']}g{c['crossings']}c")
        previous = c["num_goals"]
        position += 1.0
    colours = {n: plotting.color(k) for k, n in enumerate(GAME_GOALS)}
    for xi, c in zip(x, cells):
        plotting.bars(ax, [xi], [c["normalised"]["mean"]], [c["normalised"]["std"]], [c["ood"]],
                      0.8, colours[c["num_goals"]])
    ax.set_xticks(x, ticks, rotation=60, fontsize=8)
    for level in (1.0, 2.0):
        ax.axhline(level, color="grey", linestyle="--", linewidth=0.8)
    ax.set_ylabel("normalised score")
    ax.set_xlabel("N goals, M crossings (flat, empty 23 m world)")
    ax.set_title("game space; hatched: out of distribution", fontsize=9)
    fig.tight_layout()
    plotting.save(fig, path)


def _fig_expert(numbers, path):
    plt = plotting.pyplot()
    speeds = numbers["config"]["speeds"]
    probabilities = numbers["config"]["dropout_probabilities"]
    grid = np.full((len(probabilities), len(speeds)), np.nan)
    ood = np.zeros_like(grid, bool)
    for c in numbers["expert"]:
        i, j = probabilities.index(c["dropout_probability"]), speeds.index(c["bot_speed"])
        grid[i, j], ood[i, j] = c["normalised"]["mean"], c["ood"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.0))
    image = plotting.heatmap(axes[0], grid, [f"{s:g}" for s in speeds],
                             [f"{p * 1800:.0f}/1800" for p in probabilities], ood)
    axes[0].set_xlabel("bot speed")
    axes[0].set_ylabel("dropout probability (first trial)")
    axes[0].set_title("speed x dropout; hatched: out of distribution", fontsize=9)
    fig.colorbar(image, ax=axes[0], label="normalised score")
    cells = numbers["noise"]
    x = np.arange(len(cells))
    plotting.bars(axes[1], x, [c["normalised"]["mean"] for c in cells],
                  [c["normalised"]["std"] for c in cells], [c["ood"] for c in cells], 0.7,
                  plotting.color(1))
    axes[1].set_xticks(x, [f"{100 * c['bot_noise']:.0f}%" for c in cells])
    axes[1].set_xlabel("bot movement noise")
    axes[1].set_ylabel("normalised score")
    for level in (1.0, 2.0):
        axes[1].axhline(level, color="grey", linestyle="--", linewidth=0.8)
    axes[1].set_title("expert noise (speed 13); hatched: out of distribution", fontsize=9)
    fig.tight_layout()
    plotting.save(fig, path)


def markdown_body(numbers: Mapping[str, Any], figures: Mapping[str, str]) -> str:
    trial = numbers["trial_steps"]
    parts = [f"Normalised score = the agent's score over {2 * trial} steps / the expert's "
             f"over its {trial} steps (the expert present for the first {trial}); mean ± std "
             f"over worlds. ≈ 1: follows but does not remember; ≈ 2: follows and remembers. "
             f"OOD: outside the paper's training distribution (its in/out-of-distribution "
             f"table; 5-goal games; noise-free bots)."]
    if "world" in numbers:
        lines = ["| terrain complexity | obstacle complexity | world size | amplitude | "
                 "frequency | log density | pillar density | distribution | normalised score |",
                 "|---:|---:|---:|---:|---:|---:|---:|---|---:|"]
        for c in numbers["world"]:
            p = c["parameters"]
            lines.append(f"| {c['terrain_complexity']:.2f} | {c['obstacle_complexity']:.2f} | "
                         f"{p['world_size']:.1f} | {p['terrain_amplitude']:.2f} | "
                         f"{p['terrain_frequency']:.3f} | {p['horizontal_obstacle_density']:.4f} | "
                         f"{p['vertical_obstacle_density']:.4f} | {_ood(c['ood'])} | "
                         f"{_fmt(c['normalised'])} |")
        parts += ["**World space.** Each complexity moves its parameters together from the "
                  "minimum to the maximum of the paper's evaluated range.", "\n".join(lines),
                  f"![world space]({figures['world']})"]
    if "slices" in numbers:
        lines = ["| parameter | value | distribution | normalised score |", "|---|---:|---|---:|"]
        for name, cells in numbers["slices"].items():
            for c in cells:
                lines.append(f"| {SHORT_NAMES[name]} | {c['value']:.4g} | {_ood(c['ood'])} | "
                             f"{_fmt(c['normalised'])} |")
        parts += ["**World-space slices** (the other parameters at the middle of their "
                  "training range).", "\n".join(lines), f"![slices]({figures['slices']})"]
    if "game" in numbers:
        lines = ["| goals | crossings | distribution | normalised score |", "|---:|---:|---|---:|"]
        for c in numbers["game"]:
            lines.append(f"| {c['num_goals']} | {c['crossings']} | {_ood(c['ood'])} | "
                         f"{_fmt(c['normalised'])} |")
        parts += ["**Game space** (flat, empty 23 m worlds, noise-free bot).", "\n".join(lines),
                  f"![game space]({figures['game']})"]
    if "expert" in numbers:
        lines = ["| bot speed | dropout probability | distribution | normalised score |",
                 "|---:|---:|---|---:|"]
        for c in numbers["expert"]:
            lines.append(f"| {c['bot_speed']:g} | {c['dropout_probability'] * 1800:.0f}/1800 | "
                         f"{_ood(c['ood'])} | {_fmt(c['normalised'])} |")
        lines += ["", "| bot noise | distribution | normalised score |", "|---:|---|---:|"]
        for c in numbers["noise"]:
            lines.append(f"| {100 * c['bot_noise']:.0f}% | {_ood(c['ood'])} | "
                         f"{_fmt(c['normalised'])} |")
        ref = ", ".join(f"{r['score']:g}" for r in numbers["reference_expert"]["score_900"])
        parts += ["**Expert space** (flat, empty 23 m 5-goal worlds; the bot flips visibility "
                  f"with the given probability during the first {trial} steps, then is gone). "
                  "Normalised by a noise-free bot of speed 13 in the same world, whose "
                  f"{trial}-step scores were {ref}. "
                  f"The paper's out-of-distribution speeds above {MAX_BOT_SPEED:g} (the "
                  "avatar's full speed) cannot be built.", "\n".join(lines),
                  f"![expert space]({figures['expert']})"]
    parts.append(f"Seeds: {', '.join(map(str, numbers['seeds']))} (held out from training).")
    return "\n\n".join(parts)


def run(policy: PolicySpec, settings: Settings, out_dir: str) -> SectionResult:
    numbers = evaluate(policy, settings, out_dir=out_dir)
    recordings = numbers.pop("recordings")
    figures = {}
    for key, draw in (("world", _fig_world), ("slices", _fig_slices), ("game", _fig_game),
                      ("expert", _fig_expert)):
        if key in numbers:
            figures[key] = os.path.join("figures", f"generalisation_{key}.png")
            draw(numbers, os.path.join(out_dir, figures[key]))
    return SectionResult(NAME, TITLE, numbers, markdown_body(numbers, figures),
                         list(figures.values()), recordings)


def compare(results: Mapping[str, SectionResult], out_dir: str) -> tuple[str, list[str]]:
    labels = list(results)
    keys = list(dict.fromkeys(k for r in results.values() for k in r.numbers["summary"]))
    lines = ["| space | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
    for key in keys:
        cells = [results[l].numbers["summary"].get(key) for l in labels]
        lines.append(f"| {key} | " + " | ".join(
            "–" if v is None or not np.isfinite(v) else f"{v:.2f}" for v in cells) + " |")
    plt = plotting.pyplot()
    fig, ax = plt.subplots(figsize=(max(5.0, 0.9 * len(keys) + 2), 3.6))
    x = np.arange(len(keys))
    width = 0.8 / len(labels)
    for k, label in enumerate(labels):
        values = [results[label].numbers["summary"].get(key, np.nan) for key in keys]
        ood = ["out-of-distribution" in key for key in keys]
        plotting.bars(ax, x + (k - (len(labels) - 1) / 2) * width,
                      [np.nan if v is None else v for v in values], [0.0] * len(keys), ood,
                      width, plotting.color(k), label)
    ax.set_xticks(x, [k.replace(": in-distribution", "\nin distr.")
                      .replace(": out-of-distribution", "\nOOD") for k in keys], fontsize=8)
    for level in (1.0, 2.0):
        ax.axhline(level, color="grey", linestyle="--", linewidth=0.8)
    ax.set_ylabel("mean normalised score")
    ax.set_title("hatched: out of distribution", fontsize=9)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig_path = os.path.join("figures", "generalisation_compared.png")
    plotting.save(fig, os.path.join(out_dir, fig_path))
    return "Mean normalised score per space:\n\n" + "\n".join(lines) + \
        f"\n\n![generalisation compared]({fig_path})", [fig_path]
