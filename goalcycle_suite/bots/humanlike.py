"""A scripted human-like demonstrator: the stand-in for the paper's human recordings.

Everything it produces is SYNTHETIC (a script, not a person): recordings made with it
carry `SOURCE` ("synthetic: scripted human-like demonstrator") and `METADATA`.

It is not the training bot. `ExpertBot` starts at once, follows its planner's field
with a proportional steer and strafes freely; this demonstrator behaves more like a
person at a keyboard and mouse:

- it first gets its bearings: it turns on the spot for 1.5-3.5 s, sweeping its view
  left and right and up and down, before it sets off;
- it steers by turning (mouse-like), mostly moving forward, and its turn command is
  low-pass filtered (a time constant of a few steps), so its paths are smooth curves;
- every leg between goals gets its own path: a random lateral offset (a quadratic
  Bezier curve bowed to one side by up to `lateral_offset` metres) and a random aim
  point inside the goal, so repeated cycles trace different lines;
- it reacts to entering a goal after a short human reaction time (0.1-0.3 s);
- it is goal-directed and near-optimal: it knows the rewarding order (an oracle, like
  the paper's human players who had learnt the game), keeps curves away from the
  other goals and obstacles, and where a curve is not clear it follows the distance
  fields of `bots.planner.GoalPlanner` (around pillars, over logs), with its own steer;
- it jumps lying logs when it runs at them, with a lead that varies from log to log,
  crouches near raised logs, and backs off when it makes no progress for 1.5 s.

    from goalcycle_suite.coplayers import PrivilegedActor
    actor = PrivilegedActor(env, HumanlikeDemonstrator(), seed=0)  # drives the focal avatar
"""

from __future__ import annotations

import math

import numpy as np

from goalcycle_suite import dimensions as dims
from goalcycle_suite.bots.planner import GoalPlanner, clear_line
from goalcycle_suite.coplayers import CoPlayer
from goalcycle_suite.snapshot import Snapshot

SOURCE = "synthetic: scripted human-like demonstrator"
METADATA = {
    "synthetic": "true",
    "demonstrator": "goalcycle_suite.bots.humanlike.HumanlikeDemonstrator",
    "note": "scripted stand-in for a human demonstration; not a recording of a person",
}

_STUCK_WINDOW = 45
_STUCK_PROGRESS = 0.75
_UNSTICK_STEPS = 14
_CURVE_SAMPLES = 48
_LOOKAHEAD = 3.0         # metres along the leg's curve
_JUMP_LEAD_SECONDS = (0.17, 0.28)  # how long before touching a lying log it takes off
_CROUCH_AXIS_DISTANCE = dims.RAISED_LOG_RADIUS + dims.AVATAR_RADIUS + 2.2


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class HumanlikeDemonstrator(CoPlayer):
    """Plays the rewarding cycle like a (practised) person; see the module docstring.

    Args:
      speed: fraction of the avatar's full speed on straight stretches (people hold the
        forward key: near 1).
      turn_smoothing: low-pass coefficient of the turn command per step (0 < a <= 1; the
        command moves this fraction of the way to its target each step).
      lateral_offset: the largest bow of a leg's curve, metres (also at most a quarter of
        the leg's length).
      orient_seconds: (low, high) of the initial look-around's duration.
      direction: 0 follows sigma, 1 sigma^-1, None draws one per episode.
    """

    def __init__(self, speed: float = 0.95, turn_smoothing: float = 0.3,
                 lateral_offset: float = 3.0, orient_seconds: tuple[float, float] = (1.5, 3.5),
                 direction: int | None = None):
        if not 0.0 < speed <= 1.0:
            raise ValueError(f"speed={speed!r} must be in (0, 1]")
        if not 0.0 < turn_smoothing <= 1.0:
            raise ValueError(f"turn_smoothing={turn_smoothing!r} must be in (0, 1]")
        if direction not in (None, 0, 1):
            raise ValueError(f"direction={direction!r} must be 0, 1 or None")
        self.speed = float(speed)
        self.turn_smoothing = float(turn_smoothing)
        self.lateral_offset = float(lateral_offset)
        self.orient_seconds = tuple(float(s) for s in orient_seconds)
        self._fixed_direction = direction
        self.direction: int | None = None

    # ---- episode ----------------------------------------------------------------------

    def initialize_episode(self, snapshot: Snapshot, player: int, random_state) -> None:
        self._rng = np.random.default_rng(random_state.randint(2**31 - 1))
        rng = self._rng
        self.direction = (self._fixed_direction if self._fixed_direction is not None
                          else int(rng.integers(2)))
        self.route = tuple(snapshot.orders[self.direction])
        layout = snapshot.layout
        self._planner = GoalPlanner(layout)
        self._logs = np.asarray(layout.logs, dtype=float).reshape(-1, 6)
        self._open_world = len(layout.pillars) == 0 and len(self._logs) == 0
        self._goals = np.asarray(snapshot.goal_positions, dtype=float)
        self._radius = float(snapshot.goal_radius)
        me = snapshot.players[player]
        # Getting oriented: a sweep of the view on the spot, then off towards a goal.
        self._orient_steps = int(rng.uniform(*self.orient_seconds) / dims.CONTROL_TIMESTEP)
        self._orient_turn = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.45, 0.75))
        self._orient_reverse = int(self._orient_steps * rng.uniform(0.45, 0.7))
        self._look_phase = float(rng.uniform(0, 2 * math.pi))
        self._turn = 0.0
        self._look = 0.0
        self._pitch = 0.0
        self._target_index: int | None = None
        self._last_seen_goal = me.last_goal
        self._switch_at: int | None = None
        self._leg = None
        self._unstick_until = -1
        self._unstick_action = np.zeros(5)
        self._planner_only = False
        self._jump_until = -1
        self._jump_ready = 0
        self.jumps = 0

    def _first_target(self, me) -> int:
        distances = [self._planner.distance_to_go(g, me.position) for g in self.route]
        index = int(np.argmin(distances))
        if self.route[index] == me.last_goal:
            index = (index + 1) % len(self.route)
        return index

    def current_target(self) -> int | None:
        return None if self._target_index is None else self.route[self._target_index]

    def _update_target(self, snapshot: Snapshot, me) -> int:
        if self._target_index is None:
            self._target_index = self._first_target(me)
            self._start_leg(me, snapshot.step)
        elif me.last_goal != self._last_seen_goal:
            # Entered a goal: react after a human reaction time.
            self._switch_at = snapshot.step + int(self._rng.integers(3, 10))
        self._last_seen_goal = me.last_goal
        if self._switch_at is not None and snapshot.step >= self._switch_at:
            self._switch_at = None
            last = me.last_goal
            if last == self.current_target():
                self._target_index = (self._target_index + 1) % len(self.route)
            elif last in self.route:  # a wrong goal restarts the cycle from it
                self._target_index = (self.route.index(last) + 1) % len(self.route)
            self._start_leg(me, snapshot.step)
        return self.current_target()

    def _start_leg(self, me, step: int) -> None:
        """A new path to the target: a bowed curve to a random point inside the goal."""
        rng = self._rng
        target = self.current_target()
        start = np.asarray(me.position[:2], dtype=float)
        centre = self._goals[target, :2]
        # Aim inside the goal, on the near side (people cut into a goal, not to its centre).
        towards_start = math.atan2(start[1] - centre[1], start[0] - centre[0])
        angle = towards_start + rng.uniform(-1.0, 1.0)
        end = centre + self._radius * rng.uniform(0.2, 0.6) * np.array([math.cos(angle),
                                                                         math.sin(angle)])
        chord = end - start
        length = float(np.hypot(*chord))
        normal = np.array([-chord[1], chord[0]]) / max(length, 1e-6)
        bow = rng.uniform(-1.0, 1.0) * min(self.lateral_offset, 0.25 * length)
        control = (start + end) / 2 + 2.0 * bow * normal  # the curve's bow is half of this
        s = np.linspace(0.0, 1.0, _CURVE_SAMPLES)[:, None]
        curve = (1 - s) ** 2 * start + 2 * (1 - s) * s * control + s ** 2 * end
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(curve, axis=0).T))])
        self._leg = {"curve": curve, "arc": arc, "progress": 0, "target": target}
        self._planner_only = False
        self._progress_distance = np.inf
        self._progress_step = step
        self._jump_lead = float(rng.uniform(*_JUMP_LEAD_SECONDS))

    # ---- acting -----------------------------------------------------------------------

    def _carrot(self, me) -> np.ndarray:
        """The point to head for now: along the leg's curve where clear, else the field's."""
        target = self.current_target()
        exempt = me.last_goal
        xy = np.asarray(me.position[:2], dtype=float)
        leg = self._leg
        if not self._planner_only:
            curve, arc = leg["curve"], leg["arc"]
            window = slice(leg["progress"], min(leg["progress"] + 12, len(curve)))
            offsets = np.hypot(*(curve[window] - xy).T)
            nearest = leg["progress"] + int(np.argmin(offsets))
            leg["progress"] = nearest
            if offsets.min() > 4.0:  # pushed far off the curve: the field from here on
                self._planner_only = True
            else:
                ahead = int(np.searchsorted(arc, arc[nearest] + _LOOKAHEAD))
                carrot = curve[min(ahead, len(curve) - 1)]
                if self._line_clear(target, exempt, xy, carrot):
                    return carrot
        waypoint = self._planner.waypoint(target, xy, exempt)
        if waypoint is None or self._planner.distance_to_go(target, xy, exempt) < 1.0:
            return self._goals[target, :2]
        return waypoint

    def _line_clear(self, target: int, exempt, a, b) -> bool:
        """True when the straight line a-b crosses no wall, log or other goal's zone."""
        clear = self._planner._field(target, exempt)[1]  # built once per (target, exempt)
        r0, c0 = self._planner.cell_of(a)
        r1, c1 = self._planner.cell_of(b)
        return bool(clear[r0, c0]) and bool(clear_line(clear, r0, c0, r1, c1))

    def _posture(self, me, velocity_xy: np.ndarray, step: int) -> float:
        """+1 to jump a lying log it runs at, -1 near a raised log, else 0."""
        if step < self._jump_until:
            return 1.0
        x, y = float(me.position[0]), float(me.position[1])
        for lx, ly, _, yaw, half, raised in self._logs:
            c, s = math.cos(yaw), math.sin(yaw)
            rx, ry = x - lx, y - ly
            along = rx * c + ry * s
            across = -rx * s + ry * c
            if abs(along) > half + dims.AVATAR_RADIUS:
                continue
            if raised:
                if abs(across) < _CROUCH_AXIS_DISTANCE:
                    return -1.0
                continue
            # The speed towards the log's axis.
            closing = -(velocity_xy[0] * -s + velocity_xy[1] * c) * (1.0 if across > 0 else -1.0)
            # Take off in time to clear it: contact distance plus a reaction-timed lead.
            lead = dims.LOG_RADIUS + dims.AVATAR_RADIUS + closing * self._jump_lead
            if abs(across) < lead and closing > 1.0 and step >= self._jump_ready:
                self._jump_until = step + 3  # a key press lasts a few steps
                self._jump_ready = step + 25
                self.jumps += 1
                return 1.0
        return 0.0

    def act(self, snapshot: Snapshot, player: int) -> np.ndarray:
        me = snapshot.players[player]
        step = snapshot.step
        action = np.zeros(5)
        if step < self._orient_steps:
            return self._orient(step)
        target = self._update_target(snapshot, me)
        if step < self._unstick_until:
            return self._unstuck(self._unstick_action)
        distance = self._planner.distance_to_go(target, me.position, me.last_goal)
        if distance < self._progress_distance - _STUCK_PROGRESS:
            self._progress_distance, self._progress_step = distance, step
        elif step - self._progress_step > _STUCK_WINDOW:
            rng = self._rng
            self._unstick_action = np.array([-0.6, rng.choice([-1.0, 1.0]), rng.uniform(-0.5, 0.5),
                                             0.0, 1.0])
            self._unstick_until = step + _UNSTICK_STEPS
            self._progress_distance, self._progress_step = np.inf, step + _UNSTICK_STEPS
            self._planner_only = True
            return self._unstuck(self._unstick_action)
        carrot = self._carrot(me)
        dx, dy = float(carrot[0] - me.position[0]), float(carrot[1] - me.position[1])
        error = _wrap(math.atan2(dy, dx) - me.yaw)
        # Mouse-like turning, low-pass filtered.
        wanted = min(max(2.2 * error, -1.0), 1.0)
        self._turn += self.turn_smoothing * (wanted - self._turn)
        action[2] = self._turn
        # Forward while roughly facing the way; slow down for sharp turns; a little strafe.
        facing = math.cos(error)
        action[0] = self.speed * min(1.0, max(0.0, 1.4 * facing - 0.2))
        action[1] = 0.35 * self.speed * math.sin(error) * (1.0 if facing > 0 else 0.0)
        # The view drifts back to level with small idle glances.
        self._look = 0.9 * self._look + 0.1 * (-1.5 * self._pitch + 0.3 * self._rng.normal())
        action[3] = self._apply_look(self._look)
        heading = np.array([math.cos(me.yaw), math.sin(me.yaw)])
        velocity = self.speed * dims.MAX_SPEED * (action[0] * heading + action[1] *
                                                  np.array([-heading[1], heading[0]]))
        if len(self._logs):
            action[4] = self._posture(me, velocity, step)
        return action

    def _unstuck(self, action: np.ndarray) -> np.ndarray:
        """Backing off (with a hop), the turn still smoothed."""
        action = action.copy()
        self._turn += self.turn_smoothing * (action[2] - self._turn)
        action[2] = self._turn
        return action

    def _orient(self, step: int) -> np.ndarray:
        """The first seconds: turn on the spot one way, then back, looking up and down."""
        action = np.zeros(5)
        turn = self._orient_turn if step < self._orient_reverse else -0.8 * self._orient_turn
        self._turn += self.turn_smoothing * (turn - self._turn)
        action[2] = self._turn
        wanted_pitch = 0.35 * math.sin(self._look_phase + 2 * math.pi * step / 50.0)
        action[3] = self._apply_look(np.clip(3.0 * (wanted_pitch - self._pitch), -1, 1))
        return action

    def _apply_look(self, look: float) -> float:
        look = float(np.clip(look, -1.0, 1.0))
        self._pitch = float(np.clip(self._pitch + dims.MAX_LOOK_RATE * dims.CONTROL_TIMESTEP * look,
                                    -dims.MAX_PITCH, dims.MAX_PITCH))
        return look
