"""Reference policies for the focal player, with known places on the CT scale.

    random              uniform random actions                              (CT ~ 0)
    solo oracle         knows the order, ignores the expert: independent    (CT ~ 0)
    follower            enters each goal right after the visible expert has
                        entered it, stops when the expert is gone; no memory (CT ~ 0.75)
    follow-and-remember follows, remembers the expert's route, replays it    (CT ~ 1)

and, for the analyses beyond the CT scale (ANALYSIS_BASELINES):

    path replayer       follows, remembers the places the expert went to (not
                        the goals), replays them: same CT as follow-and-remember,
                        but it stops scoring when the goals move (eval relocation)

All but random read the task's privileged snapshot (positions, the expert's last goal,
the obstacle map), so they are baselines, not agents. Each factory has the signature
`make_actor(env)` that `metrics.measure_ct` and the evaluation take.
"""

from __future__ import annotations

import numpy as np

from goalcycle_suite.bots.expert import ExpertBot, Navigator
from goalcycle_suite.coplayers import CoPlayer, PrivilegedActor, steer_towards
from goalcycle_suite.snapshot import Snapshot

FULL_SPEED = 1.0  # followers move at the avatar's full speed, to keep up with the expert


class RandomActor:
    """Uniform random actions in [-1, 1]^5."""

    def __init__(self, seed: int = 0):
        self._rng = np.random.default_rng(seed)

    def observe_first(self, timestep) -> None:
        pass

    def select_action(self, observation) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, size=5)

    def observe(self, action, next_timestep) -> None:
        pass

    def update(self, wait: bool = False) -> None:
        pass


class Follower(CoPlayer):
    """Goes into each goal right after the visible expert (player 1) has entered it.

    It keeps no memory of the order: its targets are the goals the expert has entered
    since the follower last entered one (the trail it is behind on), and only while the
    expert is visible; when the expert is gone it drops the trail and stops. With `remember=True` it also records
    the goals the expert entered while visible and, once the expert is gone, cycles
    through the last full cycle of them (follow-and-remember).
    """

    def __init__(self, remember: bool = False, expert: int = 1):
        self._remember = remember
        self._expert = expert

    def initialize_episode(self, snapshot: Snapshot, player: int, random_state) -> None:
        self._navigator = Navigator(snapshot.layout, FULL_SPEED,
                                    np.random.default_rng(random_state.randint(2**31 - 1)))
        self._num_goals = len(snapshot.goal_positions)
        # Alone in the world (coplayer="none") there is nobody to follow: it stands still.
        self._alone = len(snapshot.players) <= self._expert
        self._expert_last = None if self._alone else snapshot.players[self._expert].last_goal
        self._seen: list[int] = []   # goals the expert entered while visible, in order
        self._trail: list[int] = []  # goals the expert entered that we have yet to enter
        self._seen_at: list[np.ndarray] = []  # where each of those goals was then

    def _remembered_next(self, my_last: int | None) -> int | None:
        """The goal after `my_last` in the last full cycle seen, or None without one."""
        route: list[int] = []
        for goal in reversed(self._seen):
            if goal in route:
                break
            route.insert(0, goal)
        if len(route) < self._num_goals:
            return None
        if my_last not in route:
            return route[0]
        return route[(route.index(my_last) + 1) % len(route)]

    def act(self, snapshot: Snapshot, player: int) -> np.ndarray:
        if self._alone:
            return np.zeros(5)
        me = snapshot.players[player]
        expert = snapshot.players[self._expert]
        if expert.visible:
            if expert.last_goal is not None and expert.last_goal != self._expert_last:
                self._trail.append(expert.last_goal)
                self._seen.append(expert.last_goal)
                self._seen_at.append(snapshot.goal_positions[expert.last_goal])
            self._expert_last = expert.last_goal
        else:
            self._trail.clear()  # the expert is gone: a pure follower stops here
        while self._trail and me.last_goal == self._trail[0]:
            self._trail.pop(0)
        target = self._trail[0] if self._trail else None
        if target is None and not expert.visible and self._remember:
            return self._replay(snapshot, player)
        if target is None:
            return np.zeros(5)
        return self._navigator.act(snapshot, player, target)

    def _replay(self, snapshot: Snapshot, player: int) -> np.ndarray:
        """The expert is gone: the next goal of the last full cycle seen."""
        target = self._remembered_next(snapshot.players[player].last_goal)
        if target is None:
            return np.zeros(5)
        return self._navigator.act(snapshot, player, target)


class PathReplayer(Follower):
    """Follows like the follower; once the expert is gone it replays the *places* of
    the last full cycle the expert went through (where those goals were), not the goals.

    At each remembered place it enters the goal that is there now, if any (navigating to
    it as the follower does), else walks to the empty place and goes on to the next one.
    In an unchanged world it is follow-and-remember; when the goals move after the
    expert's dropout (TaskParams.relocation) it keeps walking the old path, which no
    longer pays. A reference policy for `python -m eval relocation`.
    """

    def __init__(self, expert: int = 1):
        super().__init__(remember=True, expert=expert)

    def initialize_episode(self, snapshot: Snapshot, player: int, random_state) -> None:
        super().initialize_episode(snapshot, player, random_state)
        self._places: list[np.ndarray] | None = None  # the replayed cycle, once chosen
        self._place = 0

    def _remembered_places(self) -> list[np.ndarray] | None:
        route: list[int] = []
        places: list[np.ndarray] = []
        for goal, at in zip(reversed(self._seen), reversed(self._seen_at)):
            if goal in route:
                break
            route.insert(0, goal)
            places.insert(0, np.array(at[:2], dtype=float))
        return places if len(route) >= self._num_goals else None

    def _replay(self, snapshot: Snapshot, player: int) -> np.ndarray:
        me = snapshot.players[player]
        radius = snapshot.goal_radius
        if self._places is None:
            self._places = self._remembered_places()
            if self._places is None:
                return np.zeros(5)
            # Start after the place we are at, else at the nearest one.
            distances = [float(np.hypot(*(me.position[:2] - p))) for p in self._places]
            nearest = int(np.argmin(distances))
            self._place = (nearest + 1) % len(self._places) if distances[nearest] < radius \
                else nearest
        place = self._places[self._place]
        if float(np.hypot(*(me.position[:2] - place))) < 0.6 * radius:
            self._place = (self._place + 1) % len(self._places)
            place = self._places[self._place]
        # The goal at that place now, if there is one.
        offsets = np.hypot(*(snapshot.goal_positions[:, :2] - place[None]).T)
        here = int(np.argmin(offsets))
        if offsets[here] < radius:
            if me.last_goal == here and float(np.hypot(*(me.position[:2] - place))) < radius:
                self._place = (self._place + 1) % len(self._places)
                return self._replay(snapshot, player)
            return self._navigator.act(snapshot, player, here)
        return steer_towards(me.position, me.yaw, place, FULL_SPEED)


def random_policy(env, seed: int = 0) -> RandomActor:
    return RandomActor(seed)


def solo_oracle(env) -> PrivilegedActor:
    return PrivilegedActor(env, ExpertBot(speed=14.0))


def follower(env) -> PrivilegedActor:
    return PrivilegedActor(env, Follower(remember=False))


def follow_and_remember(env) -> PrivilegedActor:
    return PrivilegedActor(env, Follower(remember=True))


def path_replayer(env) -> PrivilegedActor:
    return PrivilegedActor(env, PathReplayer())


BASELINES = {
    "random": random_policy,
    "oracle": solo_oracle,
    "follower": follower,
    "remember": follow_and_remember,
}

# Reference policies of the analyses beyond the CT scale (eval relocation).
ANALYSIS_BASELINES = {
    "path": path_replayer,
}
