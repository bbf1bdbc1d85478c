"""How players perceive each other: the LIDAR sees a co-player's silhouette.

A co-player is a 1 m sphere to the physics but, to the LIDAR, a vertical cylinder
(dims.SILHOUETTE_RADIUS, dims.SILHOUETTE_HALF_HEIGHT) centred on its body, which also
shows through goals (goalcycle_suite.avatar, goalcycle_suite.lidar). These tests check
that a follower trailing the expert sees it most of the time, that the silhouette
changes nothing else (physics, collisions, renders), that dropout hides it, and the
readings it gives against hand-worked geometry. Hand-built scenes as in test_lidar.py.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest

from goalcycle_suite import avatar, lidar, suite
from goalcycle_suite import dimensions as dims
from goalcycle_suite.arenas.goalcycle_arena import GROUP_HIDDEN, GROUP_SILHOUETTE
from goalcycle_suite.bots.baselines import follower
from goalcycle_suite.coplayers import CoPlayer
from goalcycle_suite.params import TaskParams
from goalcycle_suite.tasks import goalcycle
from tests.suite import scenes
from tests.suite.scenes import (AVATAR, COLS, FAR_GOALS, GOAL, R, ROWS, STAND_Z, TERRAIN, VIEW, W,
                    ray_silhouette)

RUN = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
# The agent's training setting.
TRAINING = {"world_size": 16.0, "coplayer": "bot", "dropout": "no"}


class Idle(CoPlayer):
    """Stands where it spawned (crouched when `crouch`)."""

    def __init__(self, crouch: bool = False):
        self._action = np.array([0.0, 0.0, 0.0, 0.0, -1.0 if crouch else 0.0])

    def act(self, snapshot, player):
        return self._action


def _params(**overrides) -> TaskParams:
    base = dict(world_size=W, vertical_obstacle_density=0.01, horizontal_obstacle_density=0.002,
                coplayer="bot", num_coplayers=1, num_goals=4, episode_length=100_000)
    base.update(overrides)
    return TaskParams(**base)


def build(params: TaskParams, seed: int = 0, coplayers=None, silhouettes: bool = True):
    """An environment; `silhouettes=False` builds the avatars as bare spheres."""
    with pytest.MonkeyPatch.context() as patch:
        if not silhouettes:
            patch.setattr(goalcycle, "Avatar", functools.partial(avatar.Avatar, silhouette=False))
        env = suite.build_environment(params, np.random.RandomState(seed), coplayers)
    env.reset()
    return env


@functools.lru_cache(maxsize=None)
def pair_env(dropout: str = "no", silhouettes: bool = True, crouch: bool = False):
    """A flat 16 m world (pillar and log pools) with one co-player that stands still."""
    return build(_params(dropout=dropout), coplayers=[Idle(crouch)], silhouettes=silhouettes)


@functools.lru_cache(maxsize=None)
def solo_env():
    return build(_params(coplayer="none"))


def stage_pair(env, ego_offset, yaw0=0.5, origin=(-3.0, 1.0, STAND_Z), goals=FAR_GOALS,
               pillars=()):
    """Focal at `origin` facing `yaw0`; the co-player at `ego_offset` in the focal frame."""
    origin = np.asarray(origin, dtype=float)
    c, s = np.cos(yaw0), np.sin(yaw0)
    fx, ly, uz = ego_offset
    other = origin + np.array([c * fx - s * ly, s * fx + c * ly, uz])
    ts = scenes.stage(env, pillars, (), [origin, other], [yaw0, 2.0], goals)
    return ts, origin, other


def world_directions(yaw: float) -> np.ndarray:
    local = lidar.local_ray_directions()
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1],
                     local[:, 2]], axis=1)




def expected_avatar_rays(origin, yaw, centre, scale=1.0) -> dict[int, float]:
    """Ray index -> distance for the rays that meet the silhouette before the flat ground."""
    expected = {}
    for i, d in enumerate(world_directions(yaw)):
        t = ray_silhouette(origin, d, centre, scale)
        ground = -origin[2] / d[2] if d[2] < 0 else np.inf
        if np.isfinite(t) and t < ground:
            expected[i] = t
    return expected


def assert_avatar_rays(reading, expected: dict[int, float]) -> None:
    flat = reading.reshape(-1, dims.LIDAR_CHANNELS)
    seen = set(np.flatnonzero(flat[:, AVATAR] == 1).tolist())
    assert seen == set(expected), (sorted(seen), sorted(expected))
    for i, t in expected.items():
        assert flat[i, :5].sum() == 1 and np.all(flat[i, 6:] == 0)
        assert flat[i, 5] * np.float64(VIEW) == pytest.approx(t, rel=1e-5), i


# ---- (a) a follower sees the expert it trails ------------------------------------------

def follower_steps(task: str, seed: int, **task_kwargs):
    """(distances, seen) per step of a follower episode behind the expert bot."""
    env = suite.load("goalcycle", task, task_kwargs={"random": seed, **task_kwargs})
    try:
        actor = follower(env)
        timestep = env.reset()
        actor.observe_first(timestep)
        distances, seen = [], []
        while not timestep.last():
            timestep = env.step(actor.select_action(timestep.observation))
            players = env.task.snapshot(env.physics).players
            distances.append(np.linalg.norm(players[1].position - players[0].position))
            seen.append(timestep.observation["lidar"][..., AVATAR].any())
    finally:
        env.close()
    return np.asarray(distances), np.asarray(seen)


def test_a_follower_sees_the_expert_it_trails_at_3_to_6_m():
    distances, seen = zip(*(follower_steps("four_goals", seed, **TRAINING) for seed in range(4)))
    distances, seen = np.concatenate(distances), np.concatenate(seen)
    trailing = (distances >= 3.0) & (distances < 6.0)
    assert trailing.sum() > 1000, "too few steps at 3-6 m to measure"
    share = seen[trailing].mean()
    assert share >= 0.5, f"the expert was in the LIDAR in {share:.2f} of the steps at 3-6 m"
    assert seen[distances < 3.0].mean() > 0.95  # and nearly always closer in


# ---- (b) the silhouette never collides -------------------------------------------------

def _handles(env):
    return [avatar.handles for avatar in env.task.avatars]


def silhouette_ids(env) -> list[int]:
    return [h.silhouette_id for h in _handles(env)]


def test_the_silhouette_is_massless_and_no_geom_collides_with_it():
    env = pair_env()
    model = env.physics.model.ptr
    ids = silhouette_ids(env)
    assert len(ids) == 2 and min(ids) >= 0
    for h, g in zip(_handles(env), ids):
        assert model.geom_bodyid[g] == h.body_id
        assert model.geom_contype[g] == 0
        assert not np.any(model.geom_contype & model.geom_conaffinity[g])
        assert model.geom_group[g] == GROUP_SILHOUETTE
        # The body's mass and inertia are the sphere's alone.
        assert model.body_mass[h.body_id] == pytest.approx(dims.AVATAR_MASS)
        np.testing.assert_allclose(model.body_inertia[h.body_id],
                                   0.4 * dims.AVATAR_MASS * R ** 2 * np.ones(3), rtol=1e-9)


def _scripted_actions(steps: int, seed: int) -> np.ndarray:
    """Random actions with runs of full forward, jumps and crouches."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(steps, 5))
    actions[::3, 0] = 1.0
    return actions


def _trajectory(env, actions, reset=None):
    ts = env.reset() if reset is None else reset()
    model, data = env.physics.model.ptr, env.physics.data.ptr
    silhouettes = set(silhouette_ids(env)) - {-1}
    states, rewards, touched = [], [], 0
    for action in actions:
        ts = env.step(action)
        states.append(np.concatenate([data.qpos, data.qvel]))
        rewards.append(ts.reward)
        contacts = data.contact.geom[:data.ncon]
        assert not silhouettes & set(contacts.ravel().tolist()), "a silhouette touched something"
        touched += int(np.any(np.isin(contacts, [h.geom_id for h in _handles(env)])))
    scores = [p.score for p in env.task.snapshot(env.physics).players]
    return np.array(states), np.array(rewards), scores, touched


@pytest.mark.parametrize("task", ["four_goals", "complex_four_goals"])
def test_physics_and_scores_are_those_of_a_model_without_silhouettes(task):
    params = suite.task_params(task, episode_length=400, coplayer="bot")
    actions = _scripted_actions(400, seed=1)
    with_silhouettes = _trajectory(build(params, seed=2), actions)
    bare = _trajectory(build(params, seed=2, silhouettes=False), actions)
    assert with_silhouettes[3] > 100  # the avatars were on the ground or against things
    np.testing.assert_array_equal(with_silhouettes[0], bare[0])
    np.testing.assert_array_equal(with_silhouettes[1], bare[1])
    assert with_silhouettes[2] == bare[2]


def test_spheres_not_silhouettes_stop_at_each_other_and_at_pillars():
    # Running into a standing co-player and into a pillar: the centres stop one sphere
    # radius from what they hit, well inside the silhouettes' 0.7 m.
    env = pair_env()
    pillar = (0.0, 0.0, 0.0, 0.6)
    ts, origin, other = stage_pair(env, (3.0, 0.0, 0.0), yaw0=0.0, origin=(-3.0, -4.0, STAND_Z),
                                   pillars=[pillar])
    q = env.physics.named.data.qpos
    gaps = []
    for _ in range(40):
        env.step(RUN)
        gaps.append(np.hypot(q["coplayer_0/x"][0] - q["focal/x"][0],
                             q["coplayer_0/y"][0] - q["focal/y"][0]))
    assert 2 * R - 0.05 < min(gaps) < 2 * R + 0.05
    ts = scenes.stage(env, [pillar], (), [(-3.0, 0.0, STAND_Z), (5.0, 5.0, STAND_Z)], [0.0, 0.0],
                      FAR_GOALS)
    for _ in range(40):
        env.step(RUN)
    assert q["focal/x"][0] == pytest.approx(-(pillar[3] + R), abs=0.05)


# ---- (c) dropout hides the silhouette --------------------------------------------------

@pytest.mark.parametrize("ego", [(3.0, 0.0, 0.0), (6.0, 0.0, 0.0), (1.2, 0.4, 0.0)])
def test_a_dropped_out_coplayer_is_invisible_to_the_lidar(ego):
    goals = FAR_GOALS.copy()
    goals[0] = (-3.0 + 6.0 * np.cos(0.5), 1.0 + 6.0 * np.sin(0.5), R)  # around the 6 m spot
    visible, _, _ = stage_pair(pair_env("no"), ego, goals=goals)
    hidden, origin, _ = stage_pair(pair_env("full"), ego, goals=goals)
    alone = scenes.stage(solo_env(), (), (), [origin], [0.5], goals)
    assert visible.observation["lidar"][..., AVATAR].any()  # the scene shows it when visible
    assert not hidden.observation["lidar"][..., AVATAR].any()
    # Ray for ray, the reading is that of the same scene without a co-player.
    np.testing.assert_array_equal(hidden.observation["lidar"], alone.observation["lidar"])
    env = pair_env("full")
    assert env.physics.model.geom_group[silhouette_ids(env)[1]] == GROUP_HIDDEN


def test_the_silhouette_hides_and_shows_with_its_avatar():
    env = build(_params(dropout="half", episode_length=20), coplayers=[Idle()])
    ts, _, _ = stage_pair(env, (5.0, 0.0, 0.0))
    g = silhouette_ids(env)[1]
    for step in range(1, 21):
        visible = env.task.snapshot(env.physics).players[1].visible
        assert ts.observation["lidar"][..., AVATAR].any() == visible
        assert env.physics.model.geom_group[g] == (GROUP_SILHOUETTE if visible else GROUP_HIDDEN)
        assert visible == (step - 1 <= 10)
        ts = env.step(np.zeros(5))


# ---- (d) readings against hand-worked geometry -----------------------------------------

def test_a_coplayer_5_m_straight_ahead_is_seen_where_a_sphere_would_not_be():
    yaw0 = 0.5
    ts, origin, other = stage_pair(pair_env(), (5.0, 0.0, 0.0), yaw0)
    reading = ts.observation["lidar"]
    expected = expected_avatar_rays(origin, yaw0, other)
    assert set(expected) == {7 * COLS}  # the +6.9 degree ray straight ahead
    assert expected[7 * COLS] == pytest.approx((5.0 - dims.SILHOUETTE_RADIUS) / np.cos(lidar.ALTITUDES[7]))
    assert_avatar_rays(reading, expected)
    # The bare 1 m sphere in its place slips between the rays.
    bare, _, _ = stage_pair(pair_env(silhouettes=False), (5.0, 0.0, 0.0), yaw0)
    assert not bare.observation["lidar"][..., AVATAR].any()


@pytest.mark.parametrize("ego", [(1.0, 0.0, 0.0), (1.05, 0.3, 0.0), (-1.1, -0.2, 0.0),
                                 (3.0, 1.0, 0.0), (6.0, 0.0, 0.0)])
def test_avatar_rays_are_those_that_meet_the_silhouette(ego):
    yaw0 = 0.5
    ts, origin, other = stage_pair(pair_env(), ego, yaw0)
    expected = expected_avatar_rays(origin, yaw0, other)
    assert expected
    assert_avatar_rays(ts.observation["lidar"], expected)


def test_touching_coplayer_fills_the_view_ahead_with_avatar():
    ts, origin, other = stage_pair(pair_env(), (1.0, 0.0, 0.0), 0.5)
    ahead = ts.observation["lidar"][:, 0]
    assert np.all(ahead[6:11, AVATAR] == 1)  # -6.9 .. +48 degrees
    assert np.all(ahead[6:11, 5] * VIEW < 0.5)


def test_a_crouched_coplayer_has_a_smaller_silhouette():
    env = pair_env(crouch=True)
    ts, origin, other = stage_pair(env, (1.0, 0.0, 0.0), 0.5)
    ts = env.step(np.zeros(5))  # the co-player crouches
    g = silhouette_ids(env)[1]
    model = env.physics.model
    np.testing.assert_allclose(model.geom_size[g, :2],
                               np.array([dims.SILHOUETTE_RADIUS, dims.SILHOUETTE_HALF_HEIGHT])
                               * dims.CROUCH_RADIUS / R)
    centre = env.physics.data.geom_xpos[g]
    q = env.physics.named.data.qpos
    focal = np.array([q["focal/x"][0], q["focal/y"][0], q["focal/z"][0]])
    expected = expected_avatar_rays(focal, float(q["focal/yaw"][0]), centre,
                                    scale=dims.CROUCH_RADIUS / R)
    assert expected
    assert_avatar_rays(ts.observation["lidar"], expected)


def test_own_silhouette_is_never_hit_by_own_rays():
    reading = scenes.stage(solo_env(), (), (), [(0.0, 0.0, STAND_Z)], [0.3],
                           FAR_GOALS).observation["lidar"]
    assert not reading[..., AVATAR].any()
    assert np.all(reading[ROWS // 2:, :, 5] == 1.0)  # nothing above the horizon
    # Below it, the ground at the distance from the centre, not from a 0.7 m cylinder.
    for row in range(ROWS // 2):
        expected = STAND_Z / -np.sin(lidar.ALTITUDES[row])
        np.testing.assert_allclose(reading[row, :, 5] * VIEW, expected, rtol=1e-5)
        assert np.all(reading[row, :, TERRAIN] == 1)


# ---- co-players show through goals -----------------------------------------------------

def _goal_ahead(origin, yaw, distance, radius_z=R):
    goals = FAR_GOALS.copy()
    goals[0] = (origin[0] + distance * np.cos(yaw), origin[1] + distance * np.sin(yaw), radius_z)
    return goals


def test_a_coplayer_inside_a_goal_shows_through_it():
    yaw0, origin = 0.5, np.array([-3.0, 1.0, STAND_Z])
    goals = _goal_ahead(origin, yaw0, 3.5)
    ts, origin, other = stage_pair(pair_env(), (3.5, 0.0, 0.0), yaw0, goals=goals)
    reading = ts.observation["lidar"]
    expected = expected_avatar_rays(origin, yaw0, other)
    assert len(expected) >= 2
    assert_avatar_rays(reading, expected)
    # The goal keeps its colour on every other ray that meets it.
    assert reading[..., GOAL].sum() >= 4
    colour = env_goal_colour(pair_env())
    np.testing.assert_array_equal(reading[reading[..., GOAL] == 1][:, 6:],
                                  np.tile(colour, ((reading[..., GOAL] == 1).sum(), 1)))


def env_goal_colour(env):
    return env.task.snapshot(env.physics).goal_colors[0].astype(np.float32)


def test_a_player_inside_a_goal_sees_a_coplayer_outside():
    yaw0, origin = 0.5, np.array([-3.0, 1.0, STAND_Z])
    goals = _goal_ahead(origin, yaw0, 0.0)  # centred on the focal player
    ts, origin, other = stage_pair(pair_env(), (4.0, 0.5, 0.0), yaw0, goals=goals)
    reading = ts.observation["lidar"]
    assert_avatar_rays(reading, expected_avatar_rays(origin, yaw0, other))
    assert reading[..., GOAL].sum() > 100  # everything else is the goal's inside


def test_a_pillar_between_still_hides_a_coplayer_behind_a_goal():
    yaw0, origin = 0.0, np.array([-4.0, 1.0, STAND_Z])
    goals = _goal_ahead(origin, yaw0, 2.0)  # the goal around the focal's view ahead
    pillar = (origin[0] + 4.0, origin[1], 0.0, 1.0)
    ts, _, _ = stage_pair(pair_env(), (6.0, 0.0, 0.0), yaw0, goals=goals, pillars=[pillar])
    assert not ts.observation["lidar"][..., AVATAR].any()
    ts, origin, other = stage_pair(pair_env(), (6.0, 0.0, 0.0), yaw0, goals=goals)
    assert ts.observation["lidar"][..., AVATAR].any()  # without the pillar it is seen


# ---- renders show the sphere, never the silhouette -------------------------------------

def test_renders_do_not_draw_the_silhouette():
    frames = {}
    for name, env in (("silhouettes", pair_env()), ("bare", pair_env(silhouettes=False))):
        stage_pair(env, (2.0, 0.0, 0.0), 0.5)
        model, data = env.physics.model.ptr, env.physics.data.ptr
        with mujoco.Renderer(model, 96, 128) as renderer:
            renderer.update_scene(data, camera="focal/third_person")
            frames[name] = renderer.render().copy()
            option = mujoco.MjvOption()
            option.geomgroup[GROUP_SILHOUETTE] = 1
            renderer.update_scene(data, camera="focal/third_person", scene_option=option)
            frames[name + " group on"] = renderer.render().copy()
    np.testing.assert_array_equal(frames["silhouettes"], frames["bare"])
    # Turned on, the group would show (so the comparison above can fail).
    assert np.abs(frames["silhouettes group on"].astype(int) - frames["silhouettes"]).sum() > 0
