"""The training signals for memory (issue 24): the privileged goal readings, the
potential-based shaping towards the goal that pays next, the next-goal head, solo
practice, and that none of them reaches a network input or the game's reward."""

import dm_env
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from dm_env import specs

from agent_mpo import checkpoint, losses
from agent_mpo.actor import Actor
from agent_mpo.adr import Assignment, Orchestrator
from agent_mpo.acting_loop import with_training_signals
from agent_mpo.config import RESUME_CHANGEABLE, get_config
from agent_mpo.learner import Learner, init_state
from agent_mpo.networks import Networks
from agent_mpo.replay import make_adder, make_replay
from agent_mpo.shaping import ShapedTowardsNextGoal, potential, shaping_bonus
from goalcycle_suite import suite
from goalcycle_suite.bots.baselines import solo_oracle
from goalcycle_suite.rules import game
from goalcycle_suite.wrappers import GOAL_SENSOR_KEYS, GoalSensor

SMOKE = get_config("smoke")


# ---- the rule: which goals pay next ------------------------------------------------------

def test_paying_goals_follow_the_reward_rule():
    orders = game.rewarding_orders((0, 2, 1, 3))
    fresh = game.PlayerGameState()
    assert game.paying_goals(fresh, orders) == (0, 1, 2, 3)
    assert game.next_goal(fresh, orders) is None
    _, one = game.enter_goal(fresh, 2, orders)          # both neighbours of 2 pay
    assert game.paying_goals(one, orders) == (0, 1) and game.next_goal(one, orders) is None
    _, two = game.enter_goal(one, 1, orders)            # 2 -> 1 fixes sigma's direction
    assert game.paying_goals(two, orders) == (3,) and game.next_goal(two, orders) == 3
    # Whatever the state, entering a goal it names pays +1, and no other goal does.
    for state in (fresh, one, two):
        for goal in range(4):
            if state.last_goal == goal:
                continue
            reward, _ = game.enter_goal(state, goal, orders)
            assert (reward == 1.0) == (goal in game.paying_goals(state, orders))


def test_two_goals_have_one_next_goal_from_the_first_entry():
    orders = game.rewarding_orders((0, 1))
    _, state = game.enter_goal(game.PlayerGameState(), 0, orders)
    assert game.next_goal(state, orders) == 1


# ---- the privileged readings -------------------------------------------------------------

def _sensed_episode(steps=700, seed=3):
    env = GoalSensor(suite.load("goalcycle", "four_goals", task_kwargs={
        "random": seed, "world_size": 16.0, "coplayer": "none"}))
    actor = solo_oracle(env)
    timestep = env.reset()
    actor.observe_first(timestep)
    yield env, timestep
    for _ in range(steps):
        action = actor.select_action(timestep.observation)
        timestep = env.step(action)
        actor.observe(action, timestep)
        yield env, timestep


def test_goal_sensor_reads_the_goal_that_pays_next_in_the_players_frame():
    assert set(GOAL_SENSOR_KEYS) <= set(GoalSensor(suite.load("goalcycle", "four_goals"))
                                        .observation_spec())
    known_steps = 0
    for env, timestep in _sensed_episode():
        obs = timestep.observation
        task, physics = env.task, env.physics
        snapshot = task.snapshot(physics)
        me = snapshot.players[0]
        state = task._game_states[0]
        goal = game.next_goal(state, task.layout.orders)
        assert bool(obs["next_goal_known"]) == (goal is not None)
        assert obs["next_goal_colour"] == (-1 if goal is None
                                           else task.layout.goal_color_ids[goal])
        paying = game.paying_goals(state, task.layout.orders)
        distances = [np.linalg.norm(task.layout.goal_positions[g][:2] - me.position[:2])
                     for g in paying]
        assert obs["paying_goal_distance"] == pytest.approx(min(distances), rel=1e-5)
        if goal is None:
            assert not np.any(obs["next_goal"])
            continue
        known_steps += 1
        # Back from the player's frame (x forward, y left) to the world's.
        c, s = np.cos(me.yaw), np.sin(me.yaw)
        x, y, z = obs["next_goal"]
        world = me.position + np.array([c * x - s * y, s * x + c * y, z])
        np.testing.assert_allclose(world, task.layout.goal_positions[goal], atol=1e-4)
    assert known_steps > 100   # the oracle fixes its direction within the episode


def test_goal_sensor_names_the_player_it_is_asked_for():
    env = suite.load("goalcycle", "four_goals")
    env.reset()
    with pytest.raises(ValueError, match=r"player=5 is outside the task's players \[0, 1\]"):
        env.task.goal_sensor(env.physics, 5)


# ---- the shaping -------------------------------------------------------------------------

def test_shaping_telescopes_to_the_discounted_potentials():
    rng = np.random.default_rng(0)
    distances = rng.uniform(0, 10, size=50)
    visible = (rng.random(50) < 0.3).astype(np.float32)
    phis = [potential(d, v) for d, v in zip(distances, visible)]
    gamma, scale = 0.97, 0.2
    bonuses = [shaping_bonus(scale, gamma, a, b) for a, b in zip(phis[:-1], phis[1:])]
    discounted = sum(gamma ** t * f for t, f in enumerate(bonuses))
    assert discounted == pytest.approx(scale * (gamma ** 49 * phis[-1] - phis[0]))
    assert potential(4.0, 1.0) == 0.0 and potential(4.0, 0.0) == -4.0


def test_shaping_rewards_closing_in_only_once_no_coplayer_is_visible():
    env = ShapedTowardsNextGoal(GoalSensor(suite.load("goalcycle", "four_goals", task_kwargs={
        "random": 2, "world_size": 16.0, "dropout": "half", "dropout_step": 60})), 0.5, 0.99)
    timestep = env.reset()
    assert timestep.observation["shaping_bonus"] == 0.0
    last = timestep.observation
    for t in range(120):
        timestep = env.step(np.array([1.0, 0, 0, 0, 0]))
        obs = timestep.observation
        expected = shaping_bonus(
            0.5, 0.99, potential(last["paying_goal_distance"], last["avatar_visible"]),
            potential(obs["paying_goal_distance"], obs["avatar_visible"]))
        assert obs["shaping_bonus"] == pytest.approx(expected, abs=1e-6)
        if t < 59:   # the expert is visible: no shaping
            assert obs["shaping_bonus"] == 0.0
        last = obs
    with pytest.raises(ValueError, match="scale=0.0 must be > 0"):
        ShapedTowardsNextGoal(env, 0.0, 0.99)


class _Scripted(dm_env.Environment):
    """Rewards 1, 0, 0, 2 and shaping bonuses 0.5, -0.25, 0.125, 1."""

    def __init__(self):
        self.t = 0

    def _observation(self, bonus):
        return {"lidar": np.full((14, 14, 9), 0.1 * self.t, np.float32),
                "prev_reward": np.float32(0.0), "avatar": np.zeros(3, np.float32),
                "avatar_visible": np.float32(0.0), "shaping_bonus": np.float32(bonus)}

    def reset(self):
        self.t = 0
        return dm_env.restart(self._observation(0.0))

    def step(self, action):
        self.t += 1
        reward, bonus = [(1.0, 0.5), (0.0, -0.25), (0.0, 0.125), (2.0, 1.0)][self.t - 1]
        obs = self._observation(bonus)
        return dm_env.truncation(reward, obs) if self.t == 4 else dm_env.transition(reward, obs)

    def observation_spec(self):
        return {}

    def action_spec(self):
        return specs.BoundedArray((5,), np.float64, -1.0, 1.0)


def test_the_bonus_enters_the_stored_return_and_never_the_previous_reward_input():
    config = SMOKE.replace(action_repeat=2, bootstrap_time_limit=True)
    networks = Networks(config, 5)
    params = networks.init(jax.random.PRNGKey(0))
    stored = []

    class Recorder:
        def add(self, observation, is_first, state, action, log_prob, reward, discount,
                acted=True):
            stored.append((float(observation["prev_reward"]), reward, acted))

    actor = Actor(networks, params, adder=Recorder(), seed=0)
    env = _Scripted()
    timestep = env.reset()
    actor.observe_first(timestep)
    while not timestep.last():
        action = actor.select_action(timestep.observation)
        timestep = env.step(action)
        actor.observe(action, timestep)
    g = config.discount
    # Two decisions of two steps: the inputs are the game's rewards (0, then 1 + 0), the
    # stored returns those plus the bonus, discounted per step; then the final observation.
    assert [s[0] for s in stored] == [0.0, 1.0, 2.0]
    assert stored[0][1] == pytest.approx(1.5 + g * -0.25)
    assert stored[1][1] == pytest.approx(0.125 + g * 3.0)
    assert stored[2][2] is False


def test_acting_does_not_depend_on_the_privileged_readings():
    """The same world with and without the goal sensor and the shaping: the same actions."""
    config = SMOKE.replace(next_goal_weight=1.0, shaping_scale=0.3)
    networks = Networks(config, 5)
    params = networks.init(jax.random.PRNGKey(1))
    assignment = Assignment(0, 11, config.task_kwargs(), None, 1, shaping_scale=0.3)
    runs = []
    for wrapped in (False, True):
        env = suite.load("goalcycle", config.task, task_kwargs={"random": 11,
                                                                **config.task_kwargs()})
        if wrapped:
            env = with_training_signals(env, config, assignment)
            assert "shaping_bonus" in env.observation_spec()
        actor = Actor(networks, params, seed=4)
        timestep = env.reset()
        actor.observe_first(timestep)
        actions = []
        for _ in range(60):
            action = actor.select_action(timestep.observation)
            timestep = env.step(action)
            actor.observe(action, timestep)
            actions.append(action)
        runs.append(np.array(actions))
    np.testing.assert_array_equal(runs[0], runs[1])
    # Without the signals the training world is the suite's own.
    plain = suite.load("goalcycle", SMOKE.task)
    assert with_training_signals(plain, SMOKE, assignment) is plain


# ---- configuration, orchestrator ---------------------------------------------------------

def test_the_fade_takes_the_shaping_linearly_to_zero():
    config = SMOKE.replace(shaping_scale=0.2, shaping_fade_start=1000, shaping_fade_end=3000)
    assert [config.shaping_scale_at(s) for s in (0, 1000, 2000, 3000, 9000)] == pytest.approx(
        [0.2, 0.2, 0.1, 0.0, 0.0])
    assert SMOKE.replace(shaping_scale=0.2).shaping_scale_at(10 ** 9) == 0.2
    assert get_config("paper").shaping_scale == 0 and get_config("paper").next_goal_weight == 0
    assert get_config("paper").solo_practice_share == 0
    assert get_config("paper").recent_goals_weight == 0
    assert {"shaping_scale", "shaping_fade_start", "shaping_fade_end"} <= RESUME_CHANGEABLE
    assert "next_goal_weight" not in RESUME_CHANGEABLE   # it shapes the checkpoint
    assert "recent_goals_weight" not in RESUME_CHANGEABLE


@pytest.mark.parametrize("changes, message", [
    ({"shaping_scale": -1.0}, "shaping_scale=-1.0 must be >= 0"),
    ({"next_goal_weight": float("nan")}, "next_goal_weight=nan must be >= 0"),
    ({"recent_goals_weight": -0.5}, "recent_goals_weight=-0.5 must be >= 0"),
    ({"next_goal_scale": 0.0}, "next_goal_scale=0.0 must be > 0"),
    ({"next_goal_target": "angle"}, r"next_goal_target='angle' is not one of \['position', 'colour'\]"),
    ({"shaping_fade_start": 10, "shaping_fade_end": 5}, "shaping_fade_end=5"),
    ({"solo_practice_share": 1.5}, r"solo_practice_share=1.5 must lie in \[0, 1\]"),
    ({"solo_practice_goals": 9}, "solo_practice_goals=9"),
    ({"show_then_leave_share": -0.1}, r"show_then_leave_share=-0.1 must lie in \[0, 1\]"),
    ({"show_then_leave_step": 0}, "show_then_leave_step=0 must be >= 1"),
    ({"show_then_leave_share": 0.5, "ablation": "ME-AL"}, "ablation 'ME-AL' turns off"),
])
def test_bad_signal_settings_are_refused_by_name(changes, message):
    with pytest.raises(ValueError, match=message):
        SMOKE.replace(**changes)


def test_solo_practice_takes_its_share_of_sets_and_leaves_the_others_as_they_were():
    plain = Orchestrator(SMOKE, seed=3)
    solo = Orchestrator(SMOKE.replace(solo_practice_share=0.25, solo_practice_goals=3,
                                      shaping_scale=0.1), seed=3)
    sets = [(plain.next_assignment(), solo.next_assignment(env_steps=5)) for _ in range(400)]
    alone = [b for _, b in sets if b.task_kwargs["coplayer"] == "none"]
    assert 0.18 < len(alone) / len(sets) < 0.32
    assert all(b.task_kwargs["num_goals"] == 3 for b in alone)
    assert all(a.world_seed == b.world_seed for a, b in sets)
    assert all(a.task_kwargs == b.task_kwargs for a, b in sets
               if b.task_kwargs["coplayer"] != "none")
    assert {b.shaping_scale for _, b in sets} == {0.1} and {a.shaping_scale for a, _ in sets} == {0}
    suite.task_params(SMOKE.task, **alone[0].task_kwargs)   # a valid task


def test_show_then_leave_takes_its_share_of_the_sets_with_an_expert_and_keeps_the_rest():
    plain = Orchestrator(SMOKE, seed=3)
    mixed = Orchestrator(SMOKE.replace(show_then_leave_share=0.5, show_then_leave_step=60,
                                       solo_practice_share=0.25), seed=3)
    sets = [(plain.next_assignment(), mixed.next_assignment()) for _ in range(400)]
    assert all(a.world_seed == b.world_seed for a, b in sets)
    with_expert = [(a, b) for a, b in sets if b.task_kwargs["coplayer"] != "none"]
    leaving = [b for _, b in with_expert if b.task_kwargs.get("dropout_step") == 60]
    assert 0.4 < len(leaving) / len(with_expert) < 0.6
    assert all(b.task_kwargs["dropout"] == "half" for b in leaving)
    assert all(a.task_kwargs == b.task_kwargs for a, b in with_expert if b not in leaving)
    assert all("dropout_step" not in b.task_kwargs for _, b in sets
               if b.task_kwargs["coplayer"] == "none")
    params = suite.task_params(SMOKE.task, **leaving[0].task_kwargs)   # a valid task
    assert params.dropout == "half" and params.dropout_step == 60


# ---- the next-goal head ------------------------------------------------------------------

def _learner(config, seed=0):
    networks = Networks(config, 5)
    replay = make_replay(config)
    return Learner(networks, replay, seed=seed), replay


def _fill(replay, config, known, colour=-1, recent=(-1, -1, -1)):
    rng = np.random.default_rng(0)
    adder = make_adder(replay, config)
    for i in range(config.sequence_length * 4):
        observation = {"lidar": rng.random((14, 14, 9)).astype(np.float32),
                       "prev_reward": np.float32(0.0), "avatar": np.zeros(3, np.float32),
                       "avatar_visible": np.float32(0.0),
                       "next_goal": np.array([3.0, -2.0, 0.0], np.float32),
                       "next_goal_known": np.float32(known),
                       "next_goal_colour": np.int32(colour),
                       "recent_goal_colours": np.array(recent, np.int32)}
        adder.add(observation, i == 0, np.zeros((2, config.core_size), np.float32),
                  rng.standard_normal(5).astype(np.float32), -3.0, 0.0, 1.0)


def test_the_next_goal_head_learns_its_target_and_is_masked_until_the_goal_is_known():
    config = SMOKE.replace(next_goal_weight=1.0, next_goal_scale=4.0)
    learner, replay = _learner(config)
    assert "next_goal" in learner.state.params
    assert "next_goal" not in Networks(SMOKE, 5).init(jax.random.PRNGKey(0))
    _fill(replay, config, known=0.0)
    assert learner.step()["next_goal_loss"] == 0.0          # masked: nothing to learn
    _fill(replay, config, known=1.0)
    losses = [float(learner.step()["next_goal_loss"]) for _ in range(150)]
    assert losses[0] > 0 and np.mean(losses[-10:]) < 0.5 * losses[0]


def test_the_colour_target_learns_the_next_goals_colour_and_ignores_unknown_labels():
    config = SMOKE.replace(next_goal_weight=1.0, next_goal_target="colour")
    learner, replay = _learner(config)
    belief = jnp.zeros((1, config.core_size))
    assert learner.networks.next_goal(learner.state.params, belief).shape == (1, 8)
    _fill(replay, config, known=0.0, colour=-1)               # unknown labels are masked
    metrics = learner.step()
    assert float(metrics["next_goal_loss"]) == 0.0
    assert all(np.isfinite(float(v)) for v in metrics.values() if np.ndim(v) == 0)
    learner, replay = _learner(config)
    _fill(replay, config, known=1.0, colour=5)
    steps = [learner.step() for _ in range(150)]
    losses = [float(m["next_goal_loss"]) for m in steps]
    assert losses[0] == pytest.approx(np.log(8), abs=0.3)     # a fresh head: uniform
    assert np.mean(losses[-10:]) < 0.9 * losses[0]
    assert float(steps[0]["next_goal_accuracy"]) < 0.5
    assert float(steps[-1]["next_goal_accuracy"]) == 1.0


def test_the_sensor_names_the_players_own_last_entries_most_recent_first():
    entered = []   # the colours of the goals the oracle entered, in order
    last = None
    for env, timestep in _sensed_episode(steps=900):
        task = env.task
        goal = task._game_states[0].last_goal
        if goal is not None and goal != last:  # a new goal entered (a re-entry is not)
            entered.append(int(task.layout.goal_color_ids[goal]))
        last = goal
        expected = (entered[::-1] + [-1, -1, -1])[:3]
        np.testing.assert_array_equal(timestep.observation["recent_goal_colours"], expected)
        assert timestep.observation["recent_goal_colours"].dtype == np.int32
    assert len(entered) > 6   # the oracle cycles: every slot is exercised
    with pytest.raises(ValueError, match="count=0 must be >= 1"):
        env.task.recent_goal_colours(count=0)


def test_a_re_entry_of_the_goal_just_left_is_not_a_new_entry():
    env = suite.load("goalcycle", "four_goals", task_kwargs={"random": 5, "coplayer": "bot"})
    env.reset()
    task = env.task
    colour = lambda goal: int(task.layout.goal_color_ids[goal])
    none = np.full(task.num_players, -1)

    def enter(goal):  # the focal player steps into `goal`, then out of it
        task._score_goal_entries(np.where(np.arange(task.num_players) == 0, goal, -1), 1)
        task._score_goal_entries(none, 0)

    for goal in (0, 0, 1, 1, 1, 0):
        enter(goal)
    np.testing.assert_array_equal(task.recent_goal_colours(count=4),
                                  [colour(0), colour(1), colour(0), -1])
    env.close()


def test_the_recent_goals_head_learns_each_slot_and_masks_entries_not_made():
    config = SMOKE.replace(recent_goals_weight=1.0)
    assert config.privileged_goal_signals   # the training world carries the goal sensor
    learner, replay = _learner(config)
    belief = jnp.zeros((1, config.core_size))
    assert learner.networks.recent_goals(learner.state.params, belief).shape == (1, 3, 8)
    assert "next_goal" not in learner.state.params
    _fill(replay, config, known=0.0, recent=(-1, -1, -1))   # no entry yet: nothing to learn
    metrics = learner.step()
    assert float(metrics["recent_goals_loss"]) == 0.0
    # Its gradient norm alone is a diagnostic too (every diagnostics_period steps).
    diagnosed = [learner.step() for _ in range(config.diagnostics_period)][-1]
    assert float(diagnosed["grad_norm/recent_goals"]) == 0.0   # masked: no gradient
    learner, replay = _learner(config)
    _fill(replay, config, known=0.0, recent=(2, 6, -1))     # two entries made
    steps = [learner.step() for _ in range(300)]
    losses = [float(m["recent_goals_loss"]) for m in steps]
    # A fresh head is uniform over 8 colours on each of the 2 slots made (summed).
    assert losses[0] == pytest.approx(2 * np.log(8), abs=0.5)
    assert np.mean(losses[-10:]) < losses[0] - 0.6   # measured: 4.14 to 2.84
    # Right on at least one slot of the two within 50 steps (measured), from chance.
    accuracy = [float(m["recent_goals_accuracy"]) for m in steps]
    assert accuracy[-1] >= 0.5 and np.mean(accuracy[-10:]) > np.mean(accuracy[:10])


def test_the_masked_cross_entropy_is_the_mean_over_all_steps_of_the_known_ones():
    rng = np.random.default_rng(1)
    logits = rng.standard_normal((4, 3, 8)).astype(np.float32)
    labels = rng.integers(0, 8, size=(4, 3)).astype(np.int32)
    mask = rng.random((4, 3)) < 0.5
    labels[~mask] = -1
    log_p = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    expected = sum(-log_p[t, b, labels[t, b]] for t, b in zip(*np.nonzero(mask))) / 12
    assert float(losses.masked_cross_entropy(logits, labels, mask)) == pytest.approx(
        expected, rel=1e-5)
    right = (np.argmax(logits, -1) == labels)[mask].mean()
    assert float(losses.masked_accuracy(logits, labels, mask)) == pytest.approx(right)
    assert float(losses.masked_cross_entropy(logits, labels, np.zeros((4, 3), bool))) == 0.0


@pytest.mark.parametrize("head, weight", [("next_goal", "next_goal_weight"),
                                          ("recent_goals", "recent_goals_weight")])
def test_a_warm_start_adds_the_head_to_a_checkpoint_without_one(make_smoke_checkpoint, tmp_path,
                                                                 head, weight):
    source = make_smoke_checkpoint(tmp_path / "source", 0.1)
    config = SMOKE.replace(**{weight: 1.0})
    networks = Networks(config, 5)
    key = jax.random.PRNGKey(0)
    template = jax.eval_shape(lambda k: init_state(networks, k), key)
    fresh = jax.device_get(jax.jit(init_state, static_argnums=0)(networks, key))
    with pytest.raises(checkpoint.CheckpointError, match=f"missing array .*{head}"):
        checkpoint.restore(str(tmp_path / "refused"), template, warm_start=source)
    state, _, _, _ = checkpoint.restore(str(tmp_path / "new"), template, warm_start=source,
                                        fresh=lambda: fresh)
    _, source_state, _, _ = checkpoint.load_latest(
        source, jax.eval_shape(lambda k: init_state(Networks(SMOKE, 5), k), key))
    np.testing.assert_array_equal(state.params["torso"]["encoder"]["conv"]["kernel"],
                                  source_state.params["torso"]["encoder"]["conv"]["kernel"])
    jax.tree.map(np.testing.assert_array_equal, state.params[head], fresh.params[head])
    # Only an added head may come from the fresh state: other missing arrays still fail.
    bigger = SMOKE.replace(core_size=SMOKE.core_size * 2, **{weight: 1.0})
    big_networks = Networks(bigger, 5)
    with pytest.raises(checkpoint.CheckpointError, match="expected"):
        checkpoint.restore(str(tmp_path / "bigger"),
                           jax.eval_shape(lambda k: init_state(big_networks, k), key),
                           warm_start=source,
                           fresh=lambda: jax.device_get(init_state(big_networks, key)))
