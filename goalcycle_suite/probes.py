"""The held-out probe tasks, after the paper's "Probe tasks", with shipped demonstrations.

    from goalcycle_suite import probes
    env = probes.load_probe("empty_4goal_c1_a")          # the demonstration as co-player
    env = probes.load_probe("complex_5goal_c3", dropout="half")

Each probe is one fixed world and game: a flat, empty 32 m world with a 4- or a 5-goal
game, or a complex 32 m world (the suite's complex_* parameters: logs 0.002/m², pillars
0.02/m², terrain amplitude 2 m, frequency 0.05/m, inside the paper's in-distribution
ranges) whose cycle takes log jumps and detours around pillars. Together they cover the
crossing counts possible for 4 goals (0, 1) and for 5 goals (0, 1, 2, 3, 5) and 13
different colour sets, every palette colour included.

Seeds. A probe's world is the first episode of `suite.load(..., task_kwargs={"random":
seed})`, with `seed` in the reserved probe range [PROBE_SEED_MIN, PROBE_SEED_MAX]
= [10**9, 2**32 - 1] (goalcycle_suite.seeds holds every seed range). **Training, ADR
and every other evaluation must draw their `random` seeds below PROBE_SEED_MIN**
(`check_training_seed` raises for one that is not), so no training episode is ever
played in a probe world. Each probe also lists the four-integer `episode_seed` its world
is drawn from (`sample_layout(params, np.random.default_rng(list(episode_seed)),
players)`).

Demonstrations. Each probe ships one 1800-step MCAP recording in data/probes/<name>.mcap
(`RecordingEnvironment`): the demonstrator is the focal player 0, alone in the world,
following the correct cycle for the whole episode. The shipped files are SYNTHETIC: the
scripted `bots.humanlike.HumanlikeDemonstrator` made them (source "synthetic: scripted
human-like demonstrator"), standing in for the paper's human recordings until real ones
exist. `python -m goalcycle_suite.probes --regenerate` rewrites them;
`python -m goalcycle_suite.viewing.play --probe NAME --record data/probes/NAME.mcap`
replaces one with a person's play (same name and path, source "human").

`load_probe(name, **task_kwargs)` returns an environment of the probe's world in which
the demonstration plays as a kinematic replay co-player (`coplayer="replay"`,
`replay_path=...`); `task_kwargs` override anything else (dropout, episode_length, ...).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from goalcycle_suite import dimensions as dims
from goalcycle_suite import suite
from goalcycle_suite.loop import play_episode
from goalcycle_suite.params import TaskParams
# The probe range and its check are goalcycle_suite.seeds' (re-exported: probes.PROBE_SEED_MIN).
from goalcycle_suite.seeds import (PROBE_SEED_MAX, PROBE_SEED_MIN, check_training_seed,
                                   is_probe_seed)

# The repository's data/probes; GOALCYCLE_PROBES_DIR points elsewhere (an installed copy).
DATA_DIR = Path(os.environ.get("GOALCYCLE_PROBES_DIR")
                or Path(__file__).resolve().parent.parent / "data" / "probes")
DEMONSTRATION_STEPS = 1800


@dataclasses.dataclass(frozen=True)
class Probe:
    """One probe: a suite task, overrides of its TaskParams and a reserved seed.

    crossings and colors (palette names in goal order) are what the seed draws; the
    tests check them against the world.
    """

    name: str
    task: str
    seed: int
    crossings: int
    colors: tuple[str, ...]
    overrides: tuple[tuple[str, Any], ...] = ()
    description: str = ""

    @property
    def params(self) -> TaskParams:
        return suite.task_params(self.task, **dict(self.overrides))

    @property
    def num_goals(self) -> int:
        return self.params.num_goals

    @property
    def complex(self) -> bool:
        p = self.params
        return p.vertical_obstacle_density > 0 or p.horizontal_obstacle_density > 0

    @property
    def demonstration_path(self) -> Path:
        return DATA_DIR / f"{self.name}.mcap"

    def task_kwargs(self, **overrides: Any) -> dict:
        """task_kwargs of `suite.load(domain, self.task, ...)` for this probe's world."""
        return {"random": self.seed, **dict(self.overrides), **overrides}


_EMPTY = (("world_size", 32.0),)


def _probe(name, task, seed, crossings, colors, overrides=(), description=""):
    return Probe(name=name, task=task, seed=seed, crossings=crossings,
                 colors=tuple(colors.split()), overrides=tuple(overrides),
                 description=description)


# Found by `find_probe_seeds` (python -m goalcycle_suite.probes --search): in order of
# seed from PROBE_SEED_MIN, worlds with the wanted crossing count and a colour set not
# used before (preferring new colours); complex worlds also need a leg whose straight line
# crosses a lying log and one blocked by a pillar, and a demonstration that jumps.
_FLAT4 = "an empty, flat 32 m world with a 4-goal game"
_FLAT5 = "an empty, flat 32 m world with a 5-goal game"
_COMPLEX = "logs to jump and pillars to pass on the cycle's legs"
_PROBES: tuple[Probe, ...] = (
    _probe("empty_4goal_c0_a", "four_goals", 1_000_000_000, 0, "orange cyan green red", _EMPTY, _FLAT4),
    _probe("empty_4goal_c0_b", "four_goals", 1_000_000_282, 0, "blue white magenta yellow", _EMPTY, _FLAT4),
    _probe("empty_4goal_c1_a", "four_goals", 1_000_000_284, 1, "white magenta green blue", _EMPTY, _FLAT4),
    _probe("empty_4goal_c1_b", "four_goals", 1_000_000_431, 1, "orange cyan red yellow", _EMPTY, _FLAT4),
    _probe("empty_5goal_c0", "five_goals", 1_000_000_437, 0, "blue cyan magenta orange yellow", _EMPTY, _FLAT5),
    _probe("empty_5goal_c1", "five_goals", 1_000_000_438, 1, "white red blue cyan magenta", _EMPTY, _FLAT5),
    _probe("empty_5goal_c2", "five_goals", 1_000_000_546, 2, "white orange red yellow green", _EMPTY, _FLAT5),
    _probe("empty_5goal_c3", "five_goals", 1_000_000_547, 3, "red white magenta cyan yellow", _EMPTY, _FLAT5),
    _probe("empty_5goal_c5", "five_goals", 1_000_000_551, 5, "green red orange cyan blue", _EMPTY, _FLAT5),
    _probe("complex_4goal_c0", "complex_four_goals", 1_000_000_556, 0, "green magenta blue yellow",
           description="4 goals; " + _COMPLEX),
    _probe("complex_4goal_c1", "complex_four_goals", 1_000_000_580, 1, "red yellow white green",
           description="4 goals; " + _COMPLEX),
    _probe("complex_5goal_c2", "complex_five_goals", 1_000_000_602, 2, "blue orange cyan magenta white",
           description="5 goals; " + _COMPLEX),
    _probe("complex_5goal_c3", "complex_five_goals", 1_000_000_620, 3, "cyan green magenta white blue",
           description="5 goals; " + _COMPLEX),
)

PROBES: dict[str, Probe] = {}


def _register(probes: Iterable[Probe]) -> None:
    for probe in probes:
        if not is_probe_seed(probe.seed):
            raise ValueError(f"probe {probe.name}: seed {probe.seed} is not a probe seed")
        if probe.name in PROBES:
            raise ValueError(f"probe {probe.name} registered twice")
        PROBES[probe.name] = probe


_register(_PROBES)


def get_probe(name: str) -> Probe:
    if name not in PROBES:
        raise ValueError(f"unknown probe {name!r}; the probes are {sorted(PROBES)}")
    return PROBES[name]


def load_demonstration(name: str):
    """The probe's shipped demonstration as a `recording.Trajectory`."""
    from goalcycle_suite.recording import read_trajectory
    return read_trajectory(get_probe(name).demonstration_path)


def load_probe(name: str, **task_kwargs: Any):
    """An environment of the probe's world with its demonstration as replay co-player.

    task_kwargs go to `suite.load` and override the probe's (e.g. dropout="half",
    episode_length, "random"; `replay_path` replays another recording of this world).
    """
    probe = get_probe(name)
    kwargs = probe.task_kwargs(coplayer="replay", replay_path=str(probe.demonstration_path),
                               replay_player=0)
    kwargs.update(task_kwargs)
    return suite.load(suite.DOMAIN, probe.task, task_kwargs=kwargs)


def load_probe_world(name: str, **task_kwargs: Any):
    """An environment of the probe's world with no co-player (for recording a player)."""
    probe = get_probe(name)
    kwargs = probe.task_kwargs(coplayer="none")
    kwargs.update(task_kwargs)
    return suite.load(suite.DOMAIN, probe.task, task_kwargs=kwargs)


# ---- world analysis (what makes a probe "complex") -----------------------------------


def probe_layout(probe: Probe, num_players: int = 1):
    """The probe's world as the environment draws it (without building MuJoCo)."""
    from goalcycle_suite.arenas.layout import sample_layout
    return sample_layout(probe.params, np.random.default_rng(list(episode_seed(probe.seed))),
                         num_players)


def episode_seed(seed: int) -> tuple[int, ...]:
    """The first episode's 4-int world seed of an environment built with `random=seed`
    (what `GoalCycleTask.initialize_episode` draws; tests check it against the env)."""
    return tuple(int(x) for x in np.random.RandomState(seed).randint(0, 2**31 - 1, size=4))


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((points - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * d), axis=1)


def _segments_cross(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    return (orient(p1, p2, q1) != orient(p1, p2, q2)) and (orient(q1, q2, p1) != orient(q1, q2, p2))


def obstacle_legs(layout) -> dict:
    """How many legs of the cycle (straight goal-to-goal lines) cross a lying log, cross a
    raised log, and pass a pillar closer than an avatar radius."""
    order = layout.orders[0]
    goals = np.asarray(layout.goal_positions)[:, :2]
    logs = np.asarray(layout.logs).reshape(-1, 6)
    pillars = np.asarray(layout.pillars).reshape(-1, 4)
    counts = {"log_legs": 0, "raised_log_legs": 0, "pillar_legs": 0}
    for i, g in enumerate(order):
        a, b = goals[g], goals[order[(i + 1) % len(order)]]
        crossed = [bool(raised) for x, y, _, yaw, half, raised in logs
                   if _segments_cross(a, b, np.array([x, y]) - half * np.array([np.cos(yaw), np.sin(yaw)]),
                                      np.array([x, y]) + half * np.array([np.cos(yaw), np.sin(yaw)]))]
        counts["log_legs"] += any(not r for r in crossed)
        counts["raised_log_legs"] += any(crossed)
        if len(pillars) and np.any(_segment_distance(pillars[:, :2], a, b)
                                   < pillars[:, 3] + dims.AVATAR_RADIUS):
            counts["pillar_legs"] += 1
    return counts


# ---- demonstrations -------------------------------------------------------------------


def record_demonstration(probe: Probe, path=None, *, demonstrator=None, seed: int | None = None):
    """Records the human-like demonstrator alone in the probe's world for 1800 steps.

    Writes `path` (default the probe's shipped file) and returns its Trajectory.
    """
    from goalcycle_suite.bots.humanlike import METADATA, SOURCE, HumanlikeDemonstrator
    from goalcycle_suite.coplayers import PrivilegedActor
    from goalcycle_suite.recording import RecordingEnvironment, read_trajectory
    path = Path(probe.demonstration_path if path is None else path)
    demonstrator = HumanlikeDemonstrator() if demonstrator is None else demonstrator
    env = load_probe_world(probe.name, episode_length=DEMONSTRATION_STEPS)
    metadata = dict(METADATA, probe=probe.name, probe_seed=str(probe.seed),
                    demonstrator_seed=str(probe.seed if seed is None else seed))
    with tempfile.TemporaryDirectory(dir=path.parent if path.parent.exists() else None) as tmp:
        with RecordingEnvironment(env, os.path.join(tmp, "demo_{episode}.mcap"), source=SOURCE,
                                  metadata=metadata) as recorder:
            actor = PrivilegedActor(recorder, demonstrator,
                                    seed=(probe.seed if seed is None else seed) % 2**32)
            play_episode(recorder, actor)
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(recorder.paths[-1], path)
    return read_trajectory(path)


def demonstration_ok(trajectory, complex_world: bool) -> tuple[bool, str]:
    """A usable demonstration: the full episode, no wrong goal, and (complex) a jump."""
    if trajectory.num_steps != DEMONSTRATION_STEPS or not trajectory.complete:
        return False, f"{trajectory.num_steps} steps"
    wrong = int((trajectory.player_rewards[:, 0] < 0).sum())
    if wrong:
        return False, f"{wrong} wrong goals"
    if trajectory.scores[-1, 0] < 8:
        return False, f"score {trajectory.scores[-1, 0]:g}"
    if complex_world and jump_count(trajectory) < 1:
        return False, "no jump"
    return True, "ok"


def jump_count(trajectory, player: int = 0) -> int:
    """Take-offs in a recording: steps where the vertical speed rises past 3 m/s."""
    vz = np.diff(trajectory.positions[:, player, 2]) / dims.CONTROL_TIMESTEP
    return int(((vz[1:] > 3.0) & (vz[:-1] <= 3.0)).sum())


def regenerate(names: Sequence[str] | None = None, out_dir=None, verbose: bool = True) -> dict:
    """Re-records the demonstrations of `names` (default all) into `out_dir`.

    The demonstrator's seed starts at the probe's seed and moves on (seed + k * 2**20)
    until a demonstration passes `demonstration_ok`. Returns {name: path}.
    """
    out = Path(DATA_DIR if out_dir is None else out_dir)
    paths = {}
    for name in names or sorted(PROBES):
        probe = get_probe(name)
        path = out / f"{name}.mcap"
        start = time.perf_counter()
        for attempt in range(20):
            seed = probe.seed + attempt * 2**20
            trajectory = record_demonstration(probe, path, seed=seed)
            ok, why = demonstration_ok(trajectory, probe.complex)
            if ok:
                break
            if verbose:
                print(f"{name}: demonstrator seed {seed}: {why}; trying another", flush=True)
        else:
            raise RuntimeError(f"{name}: no usable demonstration in 20 attempts")
        paths[name] = str(path)
        if verbose:
            print(f"{name}: score {trajectory.scores[-1, 0]:g}, {jump_count(trajectory)} jumps, "
                  f"{os.path.getsize(path) / 1e6:.2f} MB, {time.perf_counter() - start:.1f} s "
                  f"-> {path}", flush=True)
    return paths


# ---- seed search (how the registry was made) -------------------------------------------


def find_probe_seeds(task: str, crossings: int, count: int = 1, overrides=(),
                     start: int = PROBE_SEED_MIN, used_colors: set | None = None,
                     color_counts: dict | None = None, need_obstacles: bool = False,
                     limit: int = 5000) -> list[tuple[int, tuple]]:
    """Seeds from `start` on whose world has `crossings` and a colour set not in
    `used_colors`, none of whose colours is used more than the others' mean + 1 so far
    (`color_counts`; both updated); with `need_obstacles`, a leg over a lying log and a
    leg blocked by a pillar. Returns [(seed, colour names)]."""
    used = set() if used_colors is None else used_colors
    counts = {} if color_counts is None else color_counts
    found = []
    for seed in range(start, start + limit):
        probe = _probe("search", task, seed, crossings, "", overrides)
        layout = probe_layout(probe)
        if layout.crossings != crossings:
            continue
        colors = tuple(dims.GOAL_PALETTE_NAMES[i] for i in layout.goal_color_ids)
        if frozenset(colors) in used:
            continue
        cap = int(np.ceil((sum(counts.values()) + len(colors)) / len(dims.GOAL_PALETTE)))
        if any(counts.get(c, 0) >= cap for c in colors):
            continue
        if need_obstacles:
            legs = obstacle_legs(layout)
            if legs["log_legs"] < 1 or legs["pillar_legs"] < 1:
                continue
        used.add(frozenset(colors))
        for c in colors:
            counts[c] = counts.get(c, 0) + 1
        found.append((seed, colors))
        if len(found) == count:
            break
    return found


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="GoalCycle3D probe tasks")
    parser.add_argument("--regenerate", action="store_true",
                        help="re-record the synthetic demonstrations")
    parser.add_argument("--names", nargs="*", help="probes to regenerate (default all)")
    parser.add_argument("--out", default=None, help=f"output folder (default {DATA_DIR})")
    parser.add_argument("--list", action="store_true", help="list the probes")
    args = parser.parse_args(argv)
    if args.regenerate:
        regenerate(args.names, args.out)
        return 0
    for probe in PROBES.values():
        print(f"{probe.name:22s} {probe.task:20s} seed {probe.seed}  {probe.crossings} crossings  "
              f"{' '.join(probe.colors)}  {probe.description}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
