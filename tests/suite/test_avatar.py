"""Avatar movement: obstacles, posture, inertia, controls, world bounds, action checks.

Scenes are hand-built: a sampled `WorldLayout` with its pillars, logs, goals and spawn
points replaced, played through `GoalCycleTask.use_layout`. Goals are parked 1 km up so
they never matter here (except where a test places one). Most logs lie along the world
x axis (yaw 0) with the avatar running along +y across them.
"""

from __future__ import annotations


import numpy as np
import pytest

from goalcycle_suite import dimensions as dims
from goalcycle_suite import suite
from goalcycle_suite.coplayers import CoPlayer
from goalcycle_suite.params import TaskParams
from tests.suite import scenes

W = 16.0
R = dims.AVATAR_RADIUS
STAND_Z = R + 0.02                       # spawn height of a standing avatar on flat ground
NORTH = np.pi / 2                        # yaw that faces +y
FAR_GOALS = np.array([[-5.0, -5.0, 1000.0], [5.0, -5.0, 1000.0],
                      [5.0, 5.0, 1000.0], [-5.0, 5.0, 1000.0]])
RUN = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
LOG_Y = 2.0                              # logs lie along x at y = LOG_Y
NEAR_SIDE = LOG_Y - dims.LOG_RADIUS - R  # centre of an avatar resting against a lying log
FAR_SIDE = LOG_Y + dims.LOG_RADIUS + R


def _params(**overrides) -> TaskParams:
    base = dict(world_size=W, vertical_obstacle_density=0.01, horizontal_obstacle_density=0.002,
                coplayer="none", num_goals=4, episode_length=100_000)
    base.update(overrides)
    return TaskParams(**base)


def _build(params: TaskParams, seed: int = 0, coplayers=None):
    env = suite.build_environment(params, np.random.RandomState(seed), coplayers)
    env.reset()
    return env


@pytest.fixture(scope="module")
def env():
    """A flat 16 m world with pillar and log pools and no co-player."""
    return _build(_params())


def stage(env, pillars=(), logs=(), spawns=((0.0, -6.0, STAND_Z),), yaws=(NORTH,),
          goals=FAR_GOALS):
    """Plays the next episodes in a hand-built scene; returns the first TimeStep."""
    return scenes.stage(env, pillars, logs, spawns, yaws, goals)


def position(env, who: str = "focal") -> np.ndarray:
    q = env.physics.named.data.qpos
    return np.array([q[f"{who}/x"][0], q[f"{who}/y"][0], q[f"{who}/z"][0]])


def yaw(env, who: str = "focal") -> float:
    return float(env.physics.named.data.qpos[f"{who}/yaw"][0])


def planar_speed(env, who: str = "focal") -> float:
    v = env.physics.named.data.qvel
    return float(np.hypot(v[f"{who}/x"][0], v[f"{who}/y"][0]))


def lying_log(x=0.0, y=LOG_Y, half_length=7.9):
    return (x, y, dims.LOG_RADIUS, 0.0, half_length, 0.0)


RAISED_RADIUS = dims.log_radius(True)
RAISED_AXIS_Z = RAISED_RADIUS + dims.RAISED_LOG_CLEARANCE  # on flat ground


def raised_log(x=0.0, y=LOG_Y, half_length=7.9):
    return (x, y, RAISED_AXIS_Z, 0.0, half_length, 1.0)


def run_north(env, steps: int, posture: float = 0.0, jump_at_y: float | None = None):
    """Full forward along +y; jumps once when the centre passes `jump_at_y`.

    Returns the (steps, 3) positions after each step.
    """
    path = []
    jumped = False
    for _ in range(steps):
        action = RUN.copy()
        action[4] = posture
        if jump_at_y is not None and not jumped and position(env)[1] > jump_at_y:
            action[4] = 1.0
            jumped = True
        env.step(action)
        path.append(position(env))
    return np.asarray(path)


# ---- logs ------------------------------------------------------------------------------

def test_running_into_a_lying_log_without_jumping_is_blocked(env):
    stage(env, logs=[lying_log()])
    path = run_north(env, 90)
    assert path[:, 1].max() < NEAR_SIDE + 0.05, "walked through or over a lying log"
    assert path[-1, 1] > NEAR_SIDE - 0.05, "stopped short of the log: the run never reached it"
    assert path[:, 2].max() < R + 0.05, "climbed the log without jumping"


@pytest.mark.parametrize("jump_distance", [2.5, 3.0, 3.5])
def test_a_jump_clears_a_lying_log(env, jump_distance):
    stage(env, logs=[lying_log()])
    path = run_north(env, 90, jump_at_y=LOG_Y - jump_distance)
    assert path[:, 2].max() > dims.LOG_RADIUS * 2 + R, "the jump never rose above the log"
    assert path[-1, 1] > FAR_SIDE + 1.0, "did not end beyond the log"
    assert abs(path[-1, 2] - R) < 0.05, "did not land on the ground beyond the log"


def test_crouch_passes_under_a_raised_log(env):
    stage(env, logs=[raised_log()])
    clear = LOG_Y + np.sqrt((R + RAISED_RADIUS) ** 2 - (RAISED_AXIS_Z - R) ** 2) + 0.1
    path = []
    for _ in range(90):
        env.step(np.array([1.0, 0, 0, 0, -1.0]))
        path.append(position(env))
        if path[-1][1] > clear:
            break
    path = np.asarray(path)
    assert path[-1, 1] > clear, "a crouched avatar did not pass under the raised log"
    assert np.all(path[2:, 2] < dims.CROUCH_RADIUS + 0.05), "crouch did not lower the centre"
    assert env.task.snapshot(env.physics).players[0].crouched
    # Releasing the crouch in the open stands the avatar up again.
    for _ in range(10):
        env.step(np.zeros(5))
    assert not env.task.snapshot(env.physics).players[0].crouched
    assert abs(position(env)[2] - R) < 0.05


def test_standing_does_not_get_under_a_raised_log(env):
    stage(env, logs=[raised_log()])
    path = run_north(env, 90)
    # Stopped where the standing sphere touches the log's underside.
    touching = LOG_Y - np.sqrt((R + RAISED_RADIUS) ** 2 - (RAISED_AXIS_Z - R) ** 2)
    assert path[:, 1].max() < touching + 0.05, "a standing avatar got under the raised log"
    assert path[-1, 1] > touching - 0.05, "the run never reached the log"


def test_cannot_stand_up_under_a_raised_log(env):
    stage(env, logs=[raised_log()], spawns=[(0.0, LOG_Y - 3.0, STAND_Z)])
    # Creep crouched until the centre is under the log's axis, then let go of everything.
    for _ in range(200):
        if position(env)[1] > LOG_Y - 0.1:
            break
        env.step(np.array([0.15, 0, 0, 0, -1.0]))
    for _ in range(30):
        env.step(np.zeros(5))
    assert abs(position(env)[1] - LOG_Y) < 0.3, "the creep did not end under the log"
    assert env.task.snapshot(env.physics).players[0].crouched, "stood up into the log"
    assert position(env)[2] < dims.CROUCH_RADIUS + 0.05
    # Out from under it, the same zero action stands it up.
    for _ in range(30):
        env.step(np.array([1.0, 0, 0, 0, -1.0]))
    for _ in range(5):
        env.step(np.zeros(5))
    assert not env.task.snapshot(env.physics).players[0].crouched


def test_standing_up_beside_a_raised_log_never_kicks(env):
    """Letting go of crouch partly under a log: stay crouched, or stand where it is."""
    outcomes = []
    for gap in np.arange(0.3, 1.21, 0.1):  # horizontal offset of the centre from the axis
        stage(env, logs=[raised_log()], spawns=[(0.0, LOG_Y - 3.0, STAND_Z)])
        for _ in range(300):
            if position(env)[1] > LOG_Y - gap:
                break
            env.step(np.array([0.1, 0, 0, 0, -1.0]))
        for _ in range(15):  # come to rest, still crouched
            env.step(np.array([0, 0, 0, 0, -1.0]))
        rest = position(env)
        path = []
        for _ in range(30):
            env.step(np.zeros(5))
            path.append(position(env))
        path = np.asarray(path)
        crouched = env.task.snapshot(env.physics).players[0].crouched
        to_axis = np.hypot(path[:, 1] - LOG_Y, path[:, 2] - RAISED_AXIS_Z)
        assert np.abs(path[:, :2] - rest[:2]).max() < 0.05, f"kicked away at offset {gap:.1f} m"
        radius = dims.CROUCH_RADIUS if crouched else R
        assert to_axis.min() > radius + RAISED_RADIUS - 0.02, f"overlaps the log at {gap:.1f} m"
        outcomes.append(crouched)
    assert outcomes[0] and not outcomes[-1], outcomes  # under it: crouched; clear of it: stands


def test_standing_up_against_the_barrier_waits_for_room(env):
    """A crouched avatar pressed against the barrier stays crouched instead of standing
    up into it (and being kicked out); a step away, it stands."""
    stage(env, spawns=[(0.0, W / 2 - 2.0, STAND_Z)])
    for _ in range(30):
        env.step(np.array([1.0, 0, 0, 0, -1.0]))
    assert position(env)[1] > W / 2 - dims.CROUCH_RADIUS - 0.02, "never reached the barrier"
    rest = position(env)
    for _ in range(20):
        env.step(np.zeros(5))
    assert env.task.snapshot(env.physics).players[0].crouched
    assert np.linalg.norm(position(env) - rest) < 0.02, "kicked by the barrier"
    for _ in range(20):
        env.step(np.array([-0.3, 0, 0, 0, 0]))
    assert not env.task.snapshot(env.physics).players[0].crouched
    assert position(env)[1] < W / 2 - R


def test_a_goal_does_not_keep_an_avatar_crouched(env):
    """Goals collide with nothing, so even near a goal's rim a crouched avatar stands up."""
    goal_radius = env.task.params.goal_radius
    for offset in (0.0, goal_radius - 0.05, goal_radius + 0.3):
        goals = FAR_GOALS.copy()
        goals[0] = (offset, 0.0, R)
        stage(env, goals=goals, spawns=[(0.0, 0.0, STAND_Z)])
        for _ in range(5):
            env.step(np.array([0, 0, 0, 0, -1.0]))
        assert env.task.snapshot(env.physics).players[0].crouched
        for _ in range(5):
            env.step(np.zeros(5))
        assert not env.task.snapshot(env.physics).players[0].crouched, offset
        assert abs(position(env)[2] - R) < 0.05


def test_a_jump_does_not_clear_a_raised_log(env):
    """Whenever the jump starts, the raised log stops the avatar on the near side.

    (With a raised log as thin as a lying one, a jump's apex, 2.04 m for the centre,
    clipped its top and the frictionless sphere was deflected up and over.)
    """
    beyond = []
    for jump_distance in np.arange(0.5, 4.01, 0.5):
        stage(env, logs=[raised_log()])
        path = run_north(env, 90, jump_at_y=LOG_Y - jump_distance)
        beyond.append(path[:, 1].max())
    assert max(beyond) < LOG_Y, f"jumped over a raised log (furthest y per jump: {beyond})"
    assert min(beyond) > LOG_Y - RAISED_RADIUS - R - 0.6, "some run never reached the log"


@pytest.mark.parametrize("kind", ["pillar", "log"])
def test_obstacles_block_wherever_they_are_placed(env, kind):
    """Regression: pooled obstacles are moved into place at run time (model.geom_pos); a
    compile-time bounding-volume hierarchy of the world body (MuJoCo's midphase, built
    while the pools were parked 1 km down) once made contacts depend on where they went.
    """
    for x, y in [(-6.0, -4.5), (6.0, 6.5), (-6.5, 5.0), (6.5, -4.0), (0.0, 0.0), (3.0, -1.0)]:
        if kind == "pillar":
            scene = dict(pillars=[(x, y, 0.0, 0.6)])
            stop = y - 0.6 - R
        else:
            scene = dict(logs=[(x, y, dims.LOG_RADIUS, 0.0, 1.5, 0.0)])
            stop = y - dims.LOG_RADIUS - R
        stage(env, spawns=[(x, y - 2.5, STAND_Z)], **scene)
        path = run_north(env, 45)
        assert path[:, 1].max() < stop + 0.05, f"ran through a {kind} at {(x, y)}"
        assert path[-1, 1] > stop - 0.05, f"stopped short of a {kind} at {(x, y)}"


def test_log_yaw_turns_the_log_in_the_collision_model(env):
    # A 4 m log across the +x path at x = 3 (yaw pi/2: along y). Lying along x instead,
    # it would span x in [0.5, 5.5] at y = 0 and stop the avatar at x = 0.
    stage(env, logs=[(3.0, 0.0, dims.LOG_RADIUS, np.pi / 2, 2.0, 0.0)],
          spawns=[(-6.0, 0.0, STAND_Z)], yaws=[0.0])
    for _ in range(90):
        env.step(RUN)
    assert position(env)[0] == pytest.approx(3.0 - dims.LOG_RADIUS - R, abs=0.05)


# ---- pillars ---------------------------------------------------------------------------

@pytest.mark.parametrize("jump", [False, True], ids=["run", "run_and_jump"])
@pytest.mark.parametrize("offset", [0.0, 0.4, 0.9, 1.3])
def test_a_pillar_blocks(env, offset, jump):
    radius = 1.0
    pillar = np.array([0.0, 2.0])
    stage(env, pillars=[(*pillar, 0.0, radius)], spawns=[(offset, -6.0, STAND_Z)])
    path = run_north(env, 90, posture=1.0 if jump else 0.0)
    if jump:
        assert path[:, 2].max() > R + 1.0, "the run-and-jump case never jumped"
    gap = np.linalg.norm(path[:, :2] - pillar, axis=1)
    assert gap.min() > radius, "the avatar's centre entered the pillar"
    assert gap.min() > radius + R - 0.06, f"the sphere sank {radius + R - gap.min():.3f} m in"
    if offset == 0.0:  # head-on: stopped in front of it, never beside or past it
        assert abs(path[-1, 1] - (pillar[1] - radius - R)) < 0.06
        assert np.abs(path[:, 0]).max() < 0.05
    else:  # slid round it and went on
        assert path[-1, 1] > pillar[1] + radius


# ---- inertia and controls --------------------------------------------------------------

def test_inertia_decays_after_the_input_stops(env):
    stage(env, spawns=[(0.0, -7.0, STAND_Z)])
    for _ in range(30):
        env.step(RUN)
    top_speed = planar_speed(env)
    assert top_speed > 0.9 * dims.MAX_SPEED
    released_at = position(env)
    speeds = []
    for _ in range(90):
        env.step(np.zeros(5))
        speeds.append(planar_speed(env))
    speeds = np.asarray(speeds)
    coasting = speeds[:45]
    assert np.all(coasting > 0.0) and speeds[0] > 0.5 * top_speed, "stopped dead on release"
    assert np.all(np.diff(coasting) < 0.0), "speed did not decrease monotonically"
    # Once the drive is under its force cap, the decay is exp(-t / tau) per step.
    exponential = (coasting < 0.9 * dims.MAX_DRIVE_ACCEL * dims.SPEED_TIME_CONSTANT) & \
                  (coasting > 0.01)
    ratios = coasting[1:][exponential[1:] & exponential[:-1]] / \
        coasting[:-1][exponential[1:] & exponential[:-1]]
    assert len(ratios) > 10
    np.testing.assert_allclose(
        ratios, np.exp(-dims.CONTROL_TIMESTEP / dims.SPEED_TIME_CONSTANT), rtol=0.01)
    coast = position(env) - released_at
    assert coast[1] > 1.0, f"coasted only {coast[1]:.2f} m after release"
    assert abs(coast[0]) < 1e-6
    # Stopped within 2 s (60 steps): under 1 cm/s and no further drift.
    assert speeds[59] < 0.01
    at_2s = position(env)
    for _ in range(30):
        env.step(np.zeros(5))
    assert np.linalg.norm(position(env) - at_2s) < 0.01


def _displacement(env, action, steps=15, start_yaw=0.7):
    stage(env, spawns=[(0.0, 0.0, STAND_Z)], yaws=[start_yaw])
    for _ in range(5):  # settle onto the ground first
        env.step(np.zeros(5))
    start, yaw0 = position(env), yaw(env)
    for _ in range(steps):
        env.step(np.asarray(action, dtype=float))
    return position(env) - start, yaw(env) - yaw0


def test_turn_left_is_counter_clockwise(env):
    move, turned = _displacement(env, [0, 0, 1.0, 0, 0])
    np.testing.assert_allclose(turned, 15 * dims.CONTROL_TIMESTEP * dims.MAX_TURN_RATE, rtol=1e-6)
    assert np.linalg.norm(move[:2]) < 1e-6, "turning on the spot moved the avatar"
    _, turned = _displacement(env, [0, 0, -0.5, 0, 0])
    np.testing.assert_allclose(turned, -0.5 * 15 * dims.CONTROL_TIMESTEP * dims.MAX_TURN_RATE,
                               rtol=1e-6)
    # The snapshot reports the same world-frame yaw, wrapped to (-pi, pi].
    assert env.task.snapshot(env.physics).players[0].yaw == pytest.approx(
        (yaw(env) + np.pi) % (2 * np.pi) - np.pi)


@pytest.mark.parametrize("action,local_direction", [
    ([1.0, 0, 0, 0, 0], (1.0, 0.0)),    # forward: along the heading
    ([-1.0, 0, 0, 0, 0], (-1.0, 0.0)),  # back
    ([0, 1.0, 0, 0, 0], (0.0, 1.0)),    # strafe left: towards the avatar's +y
    ([0, -1.0, 0, 0, 0], (0.0, -1.0)),  # strafe right
], ids=["forward", "back", "strafe_left", "strafe_right"])
def test_moves_follow_the_avatar_frame(env, action, local_direction):
    start_yaw = 0.7
    move, turned = _displacement(env, action, start_yaw=start_yaw)
    c, s = np.cos(start_yaw), np.sin(start_yaw)
    lx, ly = local_direction
    expected = np.array([c * lx - s * ly, s * lx + c * ly])
    assert np.linalg.norm(move[:2]) > 1.0, "barely moved"
    np.testing.assert_allclose(move[:2] / np.linalg.norm(move[:2]), expected, atol=1e-6)
    assert turned == 0.0, "moving turned the avatar"


def test_diagonal_input_is_no_faster_than_straight(env):
    straight, _ = _displacement(env, [1.0, 0, 0, 0, 0], steps=40)
    diagonal, _ = _displacement(env, [1.0, 1.0, 0, 0, 0], steps=40)
    assert np.linalg.norm(diagonal[:2]) == pytest.approx(np.linalg.norm(straight[:2]), rel=1e-6)


# ---- world bounds ----------------------------------------------------------------------

class _RandomMover(CoPlayer):
    """Random actions held for 5-40 steps, jumps and crouches included."""

    def __init__(self, seed: int):
        self._rng = np.random.default_rng(seed)
        self._action = np.zeros(5)
        self._left = 0

    def act(self, snapshot, player):
        if self._left == 0:
            self._action = self._rng.uniform(-1.0, 1.0, size=5)
            self._action[0] = self._rng.choice([1.0, self._action[0]])  # often full tilt
            self._action[4] = self._rng.choice([1.0, -1.0, 0.0, 0.0])
            self._left = int(self._rng.integers(5, 40))
        self._left -= 1
        action = self._action.copy()
        if action[4] > 0 and self._rng.random() < 0.5:  # re-press jump now and then
            action[4] = 0.0
        return action


@pytest.mark.parametrize("world", ["flat", "bumpy_with_coplayer"])
def test_nobody_leaves_the_world_or_falls_through_it(world):
    if world == "flat":
        params = _params(vertical_obstacle_density=0.0, horizontal_obstacle_density=0.0)
        coplayers = None
    else:
        params = _params(vertical_obstacle_density=0.0, horizontal_obstacle_density=0.0,
                         terrain_amplitude=3.0, terrain_frequency=0.1, coplayer="bot",
                         num_coplayers=1)
        coplayers = [_RandomMover(seed=2)]
    env = _build(params, seed=1, coplayers=coplayers)
    terrain = env.task.layout.terrain
    names = ["focal"] + [f"coplayer_{i}" for i in range(len(coplayers or []))]
    model = env.physics.model
    adr = np.array([[model.jnt_qposadr[model.name2id(f"{n}/{axis}", "joint")] for axis in "xyz"]
                    for n in names])
    focal = _RandomMover(seed=3)
    snapshot = env.task.snapshot(env.physics)
    steps = 3000
    track = np.empty((steps, len(names), 3))
    for t in range(steps):
        env.step(focal.act(snapshot, 0))
        track[t] = env.physics.data.qpos[adr]
    x, y, z = track[..., 0], track[..., 1], track[..., 2]
    assert np.abs(x).max() <= W / 2 and np.abs(y).max() <= W / 2, "a player left the world"
    # The barrier keeps even a crouched sphere's centre a radius inside the edge.
    # (0.1 m: contacts are soft, and a landing sphere sinks a few centimetres.)
    assert max(np.abs(x).max(), np.abs(y).max()) < W / 2 - dims.CROUCH_RADIUS + 0.1
    clearance = z - terrain.height_at(x, y)
    assert clearance.min() > dims.CROUCH_RADIUS - 0.1, \
        f"a centre came {clearance.min():.3f} m from the ground: fell through the terrain?"
    # The walk did reach the edges and jump.
    assert max(np.abs(x).max(), np.abs(y).max()) > W / 2 - R - 0.1
    assert clearance.max() > R + 1.0


# ---- action checks ---------------------------------------------------------------------

def _trajectory(params, actions, seed=4):
    env = _build(params, seed=seed)
    out = []
    for a in actions:
        ts = env.step(a)
        out.append((env.physics.data.qpos.copy(), ts.observation["lidar"]))
    return out


def test_out_of_range_actions_are_clipped():
    params = _params(coplayer="bot", num_coplayers=1)
    rng = np.random.default_rng(5)
    wild = rng.uniform(-3.0, 3.0, size=(60, 5))
    wild[::7] = [5.0, -4.0, 2.5, -9.0, 7.0]  # every entry out of range at once
    clipped = np.clip(wild, -1.0, 1.0)
    assert np.any(wild != clipped)
    for (q1, lidar1), (q2, lidar2) in zip(_trajectory(params, wild), _trajectory(params, clipped)):
        np.testing.assert_array_equal(q1, q2)
        np.testing.assert_array_equal(lidar1, lidar2)


@pytest.mark.parametrize("index,bad", [(2, np.nan), (0, np.inf), (4, -np.inf)])
def test_non_finite_action_raises_and_leaves_the_env_usable(index, bad):
    params = _params(coplayer="bot", num_coplayers=1)
    rng = np.random.default_rng(6)
    actions = rng.uniform(-1.0, 1.0, size=(20, 5))
    reference = _trajectory(params, actions)

    env = _build(params, seed=4)
    for t, a in enumerate(actions):
        if t == 10:
            before = env.physics.data.qpos.copy()
            invalid = a.copy()
            invalid[index] = bad
            with pytest.raises(ValueError, match=rf"action\[{index}\]") as error:
                env.step(invalid)
            for other in set(range(5)) - {index}:
                assert f"action[{other}]" not in str(error.value)
            np.testing.assert_array_equal(env.physics.data.qpos, before)
        ts = env.step(a)
        np.testing.assert_array_equal(env.physics.data.qpos, reference[t][0])
        np.testing.assert_array_equal(ts.observation["lidar"], reference[t][1])
