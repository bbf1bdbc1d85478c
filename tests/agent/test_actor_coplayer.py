"""Agents as experts: `coplayers.ActorCoPlayer` drives a co-player with any Acme-style
actor on that player's own observations, `agent_mpo.expert_coplayer(path)` builds one
from a checkpoint (issue 15 item 3)."""

import pickle

import numpy as np
import pytest

from goalcycle_suite import suite
from goalcycle_suite.coplayers import ActorCoPlayer
from goalcycle_suite.pettingzoo import parallel_env


class ScriptedActor:
    """Turns and walks by a fixed script of the step count; records what it observed."""

    def __init__(self, view=None):
        self.view = view
        self.observations = []
        self.calls = []
        self._t = 0

    def observe_first(self, timestep):
        assert timestep.first()
        self.calls.append("first")
        self.observations.append(timestep.observation)

    def observe(self, action, next_timestep):
        self.calls.append("observe")
        self.observations.append(next_timestep.observation)

    def select_action(self, observation):
        self._t += 1
        return np.array([1.0, 0.3 * np.sin(self._t / 7), 0.4 * np.cos(self._t / 11), 0.0, 0.0])


def _positions(env):
    return np.array([p.position for p in env.task.snapshot(env.physics).players])


def test_actor_sees_its_own_observations_in_the_environments_format():
    actors = []
    coplayer = ActorCoPlayer(lambda view: actors.append(ScriptedActor(view)) or actors[-1])
    env = suite.load("goalcycle", "four_goals", task_kwargs={
        "random": 5, "episode_length": 25, "coplayer_controllers": [coplayer]})
    timestep = env.reset()
    start = _positions(env)[1]
    while not timestep.last():
        timestep = env.step(np.zeros(5))
    actor = actors[-1]
    assert actor.view.player == 1 and actor.view.task is env.task
    assert actor.calls[0] == "first" and actor.calls.count("first") == 1
    assert len(actor.observations) == 25  # one per decision, states 0..24
    spec = env.observation_spec()
    for key in ("lidar", "avatar", "avatar_visible", "prev_reward"):
        assert np.shape(actor.observations[-1][key]) == spec[key].shape
        assert np.asarray(actor.observations[-1][key]).dtype == spec[key].dtype
    assert np.linalg.norm(_positions(env)[1][:2] - start[:2]) > 1  # it walked
    assert np.linalg.norm(actor.observations[-1]["avatar"]) > 0  # it sees the focal player
    env.reset()  # a new episode: a new actor
    assert len(actors) == 2
    env.close()


def test_player_observation_is_the_pettingzoo_agents_observation_and_player_0s_the_envs():
    env = parallel_env("four_goals", seed=3, episode_length=10, privileged=True)
    observations, _ = env.reset()
    for _ in range(5):
        observations, *_ = env.step({a: np.array([1.0, 0.0, 0.2, 0.0, 0.0])
                                     for a in env.agents})
    task, physics = env.task, env.physics
    for agent in env.agents:
        ours = task.player_observation(physics, env.player(agent))
        for key, value in observations[agent].items():
            np.testing.assert_array_equal(ours[key], value, err_msg=f"{agent} {key}")
    env.close()


def test_an_actor_coplayer_plays_the_episode_a_pettingzoo_agent_with_that_actor_plays():
    """The co-player's actor acts on exactly what PettingZoo gives that player."""
    length = 40
    focal = np.array([0.5, 0.0, -0.3, 0.0, 0.0])
    env = suite.load("goalcycle", "five_goals", task_kwargs={
        "random": 11, "episode_length": length,
        "coplayer_controllers": [ActorCoPlayer(ScriptedActor)]})
    timestep = env.reset()
    while not timestep.last():
        timestep = env.step(focal)
    ours = _positions(env)
    env.close()

    # The actor co-player gets the player's whole observation: privileged, as here.
    penv = parallel_env("five_goals", seed=11, episode_length=length, privileged=True)
    observations, _ = penv.reset()
    actor = ScriptedActor()
    actor_observe_first = True
    while penv.agents:
        if actor_observe_first:
            actor_observe_first = False
        action = actor.select_action(observations["player_1"])
        observations, *_ = penv.step({"player_0": focal, "player_1": action})
    theirs = np.array([p.position for p in penv.snapshot().players])
    penv.close()
    np.testing.assert_array_equal(ours, theirs)


def test_make_actor_must_be_callable():
    with pytest.raises(ValueError, match="make_actor"):
        ActorCoPlayer(None)



def _expert_episode(path, seed, deterministic):
    import agent_mpo
    env = suite.load("goalcycle", "four_goals", task_kwargs={
        "random": seed, "episode_length": 30,
        "coplayer_controllers": [agent_mpo.expert_coplayer(path, deterministic=deterministic)]})
    timestep = env.reset()
    while not timestep.last():
        timestep = env.step(np.zeros(5))
    positions = _positions(env)
    env.close()
    return positions


def test_expert_coplayer_drives_a_coplayer_with_a_checkpoint_same_seed_same_episode(
        smoke_checkpoint):
    a = _expert_episode(smoke_checkpoint, 4, deterministic=False)
    b = _expert_episode(smoke_checkpoint, 4, deterministic=False)
    np.testing.assert_array_equal(a, b)
    c = _expert_episode(smoke_checkpoint, 4, deterministic=True)
    assert np.linalg.norm(c[1] - a[1]) > 1e-6  # sampling differs from the mean


def test_expert_coplayer_checks_its_path_and_pickles(smoke_checkpoint):
    import agent_mpo
    with pytest.raises(ValueError, match="path='/no/such/run'"):
        agent_mpo.expert_coplayer("/no/such/run")
    controller = agent_mpo.expert_coplayer(smoke_checkpoint)
    copy = pickle.loads(pickle.dumps(controller))
    assert copy.make_actor.path == smoke_checkpoint and copy.make_actor._make is None


def test_run_py_expert_checkpoint_puts_the_agent_in_the_training_worlds(smoke_checkpoint,
                                                                        tmp_path, capsys):
    from agent_mpo import run
    from agent_mpo.adr import Assignment
    from agent_mpo.config import get_config
    make_env = run.expert_training_env(smoke_checkpoint)
    config = get_config("smoke")
    assignment = Assignment(0, 7, {**config.task_kwargs(), "num_coplayers": 2,
                                   "episode_length": 5}, None, 1)
    env = make_env(config, assignment)
    kinds = [type(c).__name__ for c in env.task.coplayers]
    assert kinds == ["ActorCoPlayer", "ExpertBot"]
    timestep = env.reset()
    while not timestep.last():
        timestep = env.step(np.zeros(5))
    env.close()
    alone = make_env(config, Assignment(0, 7, {"coplayer": "none"}, None, 1))
    assert alone.task.coplayers == ()
    with pytest.raises(SystemExit):
        run.parse_args(["--expert-checkpoint", str(tmp_path / "none")])
    assert "--expert-checkpoint" in capsys.readouterr().err


def test_eval_ct_with_an_agent_as_the_expert(smoke_checkpoint):
    from eval import ct
    from eval.common import PolicySpec, Settings
    settings = Settings(trial_steps=20, progress=False, expert_checkpoint=smoke_checkpoint,
                        recordings_per_section=0)
    config = ct.CTConfig(conditions=("bot, held-out worlds", ct.AGENT_EXPERT),
                         sets=("empty 4-goal",), heldout_per_set=1,
                         expert_checkpoint=smoke_checkpoint)
    numbers = ct.evaluate(PolicySpec("reference", "follower", "follower"), settings, config)
    bot, agent = numbers["worlds"]
    assert bot["seed"] == agent["seed"] and agent["condition"] == ct.AGENT_EXPERT
    assert ct.AGENT_EXPERT in numbers["table"]
    assert ct.CTConfig.for_settings(settings).conditions == ct.ALL_CONDITIONS
    with pytest.raises(ValueError, match="expert_checkpoint"):
        ct.CTConfig(conditions=(ct.AGENT_EXPERT,))
