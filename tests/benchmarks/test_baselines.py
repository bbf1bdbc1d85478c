"""benchmarks/baselines.py without sbx: what the baselines observe, the actor that plays
them in goalcycle_suite's loop, the worlds they train in, the flags, the table and JSON.

Training and measuring an sbx model needs the `baselines` extra (torch, not in CI); its
end-to-end check is the command docs/training.md gives:
    python benchmarks/baselines.py --steps 20000 --stages a --algos ppo --eval-worlds 4
"""

import importlib.util
import json
import math
import pathlib
import sys

import dm_env
import gymnasium
import numpy as np
import pytest

from goalcycle_suite.loop import play_episode
from goalcycle_suite.seeds import HELD_OUT_SEED_MIN, TRAINING_SEED_LIMIT

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bl():
    spec = importlib.util.spec_from_file_location("baselines_under_test",
                                                  REPO / "benchmarks" / "baselines.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _observation(rng, prev_reward=0.0):
    return {"lidar": rng.random((14, 14, 9)).astype(np.float32),
            "avatar": rng.normal(size=3).astype(np.float32),
            "avatar_visible": np.float32(rng.integers(2)),
            "prev_reward": np.float32(prev_reward)}


class _World:
    """A fake GoalCycle3D world: random LIDAR, privileged readings, rewards in {-1, 0, 1}."""

    def __init__(self, length=11):
        self.length = length

    def reset(self, seed):
        self.rng, self.t = np.random.default_rng(seed), 0
        return _observation(self.rng)

    def step(self, action):
        self.t += 1
        reward = float(self.rng.integers(-1, 2)) + 0.01 * float(np.sum(action))
        return _observation(self.rng, reward), reward, self.t >= self.length


class FakeGymEnv(gymnasium.Env):
    def __init__(self, world):
        self.world, self.seeds = world, []
        box = gymnasium.spaces.Box
        self.observation_space = gymnasium.spaces.Dict({
            "lidar": box(0.0, 1.0, (14, 14, 9), np.float32),
            "avatar": box(-np.inf, np.inf, (3,), np.float32),
            "avatar_visible": box(0.0, 1.0, (), np.float32),
            "prev_reward": box(-np.inf, np.inf, (), np.float32)})
        self.action_space = box(-1.0, 1.0, (5,), np.float64)
        self._next = 0

    def reset(self, *, seed=None, options=None):
        self.seeds.append(seed)
        if seed is None:
            seed, self._next = 1000 + self._next, self._next + 1
        return self.world.reset(seed), {}

    def step(self, action):
        observation, reward, last = self.world.step(action)
        return observation, reward, False, last, {}


class FakeDmEnv:
    def __init__(self, world, seed):
        self.world, self.seed = world, seed

    def reset(self):
        return dm_env.restart(self.world.reset(self.seed))

    def step(self, action):
        observation, reward, last = self.world.step(action)
        return (dm_env.truncation if last else dm_env.transition)(reward, observation)


class RecordingModel:
    """predict(observation, deterministic): an action that depends on all of the input."""

    def __init__(self):
        self.seen = []

    def __call__(self, observation, deterministic):
        self.seen.append((np.array(observation), deterministic))
        x = np.asarray(observation, np.float64)
        return 1.5 * np.tanh(np.array([x.sum(), x[::2].sum(), x[-1], x[:100].mean(), -x.mean()]))


def test_the_observation_is_the_lidar_and_previous_reward_only(bl):
    rng = np.random.default_rng(0)
    observation = _observation(rng, prev_reward=-1.0)
    vector = bl.agent_observation(observation)
    assert vector.shape == (14 * 14 * 9 + 1,) and vector.dtype == np.float32
    np.testing.assert_array_equal(vector[:-1], observation["lidar"].ravel())
    assert vector[-1] == -1.0
    # The privileged readings change nothing; an explicit previous reward replaces the key.
    other = dict(observation, avatar=np.float32([9, 9, 9]), avatar_visible=np.float32(1.0),
                 goal_sensor=np.ones(4, np.float32))
    np.testing.assert_array_equal(bl.agent_observation(other), vector)
    assert bl.agent_observation(observation, prev_reward=3.0)[-1] == 3.0
    with pytest.raises(KeyError, match=r"lacks \['prev_reward'\]"):
        bl.agent_observation({"lidar": observation["lidar"], "avatar": observation["avatar"]})
    with pytest.raises(ValueError, match=r"shape \(14, 14\)"):
        bl.agent_observation({"lidar": np.zeros((14, 14)), "prev_reward": 0.0})


def test_the_wrapped_env_drops_the_privileged_readings_and_sums_repeated_rewards(bl):
    raw = FakeGymEnv(_World(length=10))
    env = bl.wrap_for_agent(raw, action_repeat=4, frame_stack=3)
    assert env.observation_space.shape == (3 * bl.OBSERVATION_SIZE,)
    assert "avatar" not in str(env.observation_space)
    first, _ = env.reset(seed=5)
    frames = first.reshape(3, bl.OBSERVATION_SIZE)
    np.testing.assert_array_equal(frames[0], frames[2])  # padded with the first observation
    world = _World(length=10)
    world.reset(5)
    rewards = [world.step(np.zeros(5))[1] for _ in range(10)]
    observation, reward, terminated, truncated, info = env.step(np.zeros(5))
    assert reward == pytest.approx(sum(rewards[:4])) and info["env_steps"] == 4
    assert observation[-1] == pytest.approx(sum(rewards[:4]))  # the newest frame's prev_reward
    env.step(np.zeros(5))
    observation, reward, terminated, truncated, info = env.step(np.zeros(5))
    assert truncated and not terminated and info["env_steps"] == 2  # the episode's end
    assert reward == pytest.approx(sum(rewards[8:]))


@pytest.mark.parametrize("repeat, stack", [(4, 4), (1, 2), (3, 1)])
def test_the_actor_gives_the_model_what_training_gave_it(bl, repeat, stack):
    seed = 7
    trained = RecordingModel()
    env = bl.wrap_for_agent(FakeGymEnv(_World()), action_repeat=repeat, frame_stack=stack)
    observation, _ = env.reset(seed=seed)
    done, actions = False, []
    while not done:
        action = np.clip(trained(observation, False), -1, 1)
        actions.append(action)
        observation, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated

    acting = RecordingModel()
    actor = bl.FrameStackActor(acting, frame_stack=stack, action_repeat=repeat)
    sent = []

    class Recorder:
        def observe_first(self, timestep):
            actor.observe_first(timestep)

        def select_action(self, observation):
            sent.append(actor.select_action(observation))
            return sent[-1]

        def observe(self, action, timestep):
            actor.observe(action, timestep)

    play_episode(FakeDmEnv(_World(), seed), Recorder())
    assert len(acting.seen) == len(trained.seen) == math.ceil(11 / repeat)
    for (a, _), (b, _) in zip(acting.seen, trained.seen):
        np.testing.assert_array_equal(a, b)
    # Each decision's action, clipped to [-1, 1], held for `repeat` steps.
    assert len(sent) == 11
    for step, action in enumerate(sent):
        np.testing.assert_array_equal(action, actions[step // repeat])
    assert np.abs(np.stack(sent)).max() <= 1.0
    # A second episode starts a fresh stack (nothing of the first leaks in).
    acting.seen.clear()
    play_episode(FakeDmEnv(_World(), seed), Recorder())
    np.testing.assert_array_equal(acting.seen[0][0], trained.seen[0][0])


def test_the_actor_factory_passes_deterministic_and_refuses_bad_sizes(bl):
    model = RecordingModel()
    actor = bl.actor_factory(model, 2, 4, deterministic=True)(env=None)
    actor.observe_first(None)
    actor.select_action(_observation(np.random.default_rng(1)))
    assert model.seen[0][1] is True and actor.decisions == 1
    with pytest.raises(ValueError, match="frame_stack=0"):
        bl.FrameStackActor(model, frame_stack=0, action_repeat=4)


def test_training_worlds_change_every_30_episodes_within_the_training_seeds(bl):
    _, _, TrainingWorlds = bl._wrappers()
    raw = FakeGymEnv(_World(length=1))
    env = TrainingWorlds(raw, seed=3, index=2, episodes_per_world=3)
    for _ in range(7):
        env.reset()
    first, second, third = (bl.world_seed(3, 2, d) for d in range(3))
    assert raw.seeds == [first, None, None, second, None, None, third]
    assert len({first, second, third}) == 3
    assert all(0 <= s < TRAINING_SEED_LIMIT < HELD_OUT_SEED_MIN for s in (first, second, third))
    assert bl.world_seed(3, 1, 0) != first and bl.world_seed(4, 2, 0) != first
    # Resumed after two worlds begun, it goes on with the third.
    raw = FakeGymEnv(_World(length=1))
    TrainingWorlds(raw, seed=3, index=2, episodes_per_world=3, draws=2).reset()
    assert raw.seeds == [third]


def _parse_error(bl, capsys, argv):
    with pytest.raises(SystemExit) as stop:
        bl.parse_args(argv)
    assert stop.value.code == 2
    return capsys.readouterr().err


def test_bad_flags_are_refused_naming_flag_value_and_allowed(bl, capsys, tmp_path):
    err = _parse_error(bl, capsys, ["--stages", "a,z", "--steps", "100"])
    assert "--stages='a,z'" in err and "unknown ['z']" in err and "allowed: a, b" in err
    err = _parse_error(bl, capsys, ["--algos", "dqn", "--steps", "100"])
    assert "--algos='dqn'" in err and "allowed: ppo, sac" in err
    assert "--eval-worlds=0: must be >= 1" in _parse_error(bl, capsys, ["--eval-worlds", "0"])
    assert "--frame-stack=0" in _parse_error(bl, capsys, ["--frame-stack", "0"])
    assert "--steps=3: must be >= --action-repeat (4)" in _parse_error(bl, capsys,
                                                                       ["--steps", "3"])
    assert "--seed=800000000" in _parse_error(bl, capsys, ["--seed", str(TRAINING_SEED_LIMIT)])
    err = _parse_error(bl, capsys, ["--medal-dir", str(tmp_path), "--stages", "b"])
    assert "has no ladder result for stage(s) ['b']" in err and "pass --steps" in err
    args, _ = bl.parse_args(["--stages", "b,a,b", "--algos", "sac", "--steps", "8",
                             "--medal-dir", str(tmp_path)])
    assert args.stages == ["b", "a"] and args.algos == ["sac"] and args.steps == 8


def test_the_steps_default_to_medals_ladder_stages(bl):
    medal = bl.medal_figures(str(REPO / "results" / "ladder"))
    args, _ = bl.parse_args(["--medal-dir", str(REPO / "results" / "ladder")])
    assert args.steps is None and args.stages == ["a", "b"] and args.algos == ["ppo", "sac"]
    assert bl.default_steps(medal, "a") == 1_500_000 and bl.default_steps(medal, "b") == 3_000_000
    assert medal["b"]["delta_mem_worlds"] == 48      # results/ladder/b/memory/memory.json
    assert medal["b"]["delta_mem"]["mean"] == pytest.approx(-0.7083, abs=1e-3)
    with pytest.raises(ValueError, match="pass --steps"):
        bl.default_steps({}, "a")


def test_without_sbx_the_command_says_how_to_install_it(bl, monkeypatch):
    monkeypatch.setitem(sys.modules, "sbx", None)  # import sbx raises ImportError
    with pytest.raises(SystemExit, match=r"pip install -e '\.\[baselines\]'"):
        bl.require_sbx()


def test_a_resumed_run_must_keep_its_settings(bl):
    settings = {"frame_stack": 4, "hyperparameters": {"n_envs": 16}}
    bl.check_settings(settings, json.loads(json.dumps(settings)), "runs/x")
    with pytest.raises(ValueError, match=r"runs/x was trained with other settings \(frame_stack: "
                                         r"checkpoint 4, now 2; hyperparameters: checkpoint "
                                         r"\{'n_envs': 16\}, now \{'n_envs': 8\}\)"):
        bl.check_settings(settings, {"frame_stack": 2, "hyperparameters": {"n_envs": 8}},
                          "runs/x")


def _result(stage, algo, figures, steps=20_000, seconds=100.0):
    return {"stage": stage, "algo": algo, "frame_stack": 4, "env_steps": steps,
            "wall_hours": seconds / 3600, "steps_per_second": steps / seconds,
            "figures": figures}


def _medal_dir(tmp_path):
    ladder = {"results": [{"stage": "a", "name": "solo navigation", "env_steps": 1_500_000,
                           "wall_hours": 0.5, "agent_score": 15.4375, "bot_score": 38.375}]}
    ladder_b = {"results": [{"stage": "b", "name": "following", "env_steps": 3_000_000,
                             "wall_hours": 0.6, "a_full": 33.25, "expert": 38.0,
                             "a_full_over_e": 0.875}]}
    (tmp_path / "b").mkdir()
    (tmp_path / "ladder.json").write_text(json.dumps(ladder))
    (tmp_path / "ladder_b.json").write_text(json.dumps(ladder_b))
    (tmp_path / "b" / "ct.json").write_text(json.dumps({
        "seeds": [900000000, 900000015],
        "sampled_actions": {"ct": 0.5575, "ct_std": 0.152},
        "mean_action": {"ct": 0.6308, "ct_std": 0.086}}))
    return tmp_path


def test_the_table_puts_medal_beside_each_baseline(bl, tmp_path):
    medal = bl.medal_figures(str(_medal_dir(tmp_path)))
    assert medal["a"]["agent_score"] == 15.4375 and medal["b"]["ct_worlds"] == 16
    a = _result("a", "ppo", {"eval_worlds": 4, "bot_score": 40.0,
                             "sampled": {"score": 2.25}, "mean_action": {"score": 1.0}})
    b = _result("b", "sac", {"eval_worlds": 4,
                             "sampled": {"a_full_over_e": 0.1, "ct": 0.05, "ct_std": 0.02,
                                         "retention": None},
                             "mean_action": {"a_full_over_e": 0.2, "ct": 0.07, "ct_std": 0.01}},
                steps=3_000_000, seconds=7200.0)
    table = bl.markdown_table([a, b], medal).splitlines()
    assert table[0].startswith("| stage | agent |") and len(table) == 2 + 4
    assert table[2] == ("| (a) solo navigation | MEDAL (ladder) | score 15.4 vs the bot's 38.4, "
                        "16 worlds | 1.50 M | 0.50 h | 833 | – |")
    assert "sbx PPO (k=4) | score 2.2 (1.0) vs the bot's 40.0, 4 worlds | 0.02 M" in table[3]
    assert "MEDAL (ladder) | A_full / E 0.88; CT 0.56 ± 0.15 (0.63 ± 0.09), 16 worlds" in table[4]
    assert ("sbx SAC (k=4) | A_full / E 0.10 (0.20); CT 0.05 ± 0.02 (0.07 ± 0.01), "
            "retention n/a, 4 worlds | 3.00 M | 2.00 h | 417 | not measured |") in table[5]
    assert table[4].endswith("| not measured |")    # no memory.json for MEDAL's (b)
    # With Delta_mem measured: the baseline's from its figures, MEDAL's from eval memory.
    b["figures"]["sampled"]["delta_mem"] = {"mean": -0.25, "se": 0.5, "n": 4}
    b["figures"]["mean_action"]["delta_mem"] = {"mean": 0.5, "se": 0.75, "n": 4}
    (tmp_path / "b" / "memory").mkdir()
    (tmp_path / "b" / "memory" / "memory.json").write_text(json.dumps({
        "seeds": list(range(48)), "measurements": {
            "agent, sampled actions": {"mode": "sampled", "policy": {"kind": "checkpoint"},
                                       "summary": {"delta_mem": {"mean": -0.2, "se": 0.5},
                                                   "n": 48}},
            "agent, mean action": {"mode": "mean", "policy": {"kind": "checkpoint"},
                                   "summary": {"delta_mem": {"mean": -0.6, "se": 0.5},
                                               "n": 48}},
            "follower": {"mode": "reference", "policy": {"kind": "reference"},
                         "summary": {"delta_mem": {"mean": 0.2, "se": 0.1}, "n": 48}}}}))
    table = bl.markdown_table([a, b], bl.medal_figures(str(tmp_path))).splitlines()
    assert table[4].endswith("| -0.2 ± 0.5 (-0.6 ± 0.5), 48 worlds |")
    assert table[5].endswith("| -0.2 ± 0.5 (+0.5 ± 0.8), 4 worlds |")
    assert table[3].endswith("| – |")                 # stage (a) has no expert to remember
    # A stage nobody ran has no rows, MEDAL's included.
    assert len(bl.markdown_table([a], medal).splitlines()) == 4


def test_delta_mem_of_an_actor_factory_is_eval_memorys_in_the_same_worlds(bl):
    from eval import memory
    from eval.policies import factory
    from eval.report import reference_spec
    spec = reference_spec("remember")
    got = bl.delta_mem(factory(spec), worlds=2)
    config = memory.MemoryConfig(worlds=2)
    seeds = memory.world_seeds(config, HELD_OUT_SEED_MIN)
    after = {c: [memory.play_world(spec, "reference", config, s, c)["after"] for s in seeds]
             for c in ("shown", "never_shown")}
    expected = memory.paired_difference(after["shown"], after["never_shown"])
    assert got["seeds"] == [seeds[0], seeds[-1]] and got["n"] == 2
    assert got["mean"] == pytest.approx(expected["mean"]) and got["se"] == pytest.approx(expected["se"])
    assert got["mean"] > 10          # follow-and-remember keeps the cycle


def test_the_json_is_strict_and_replaced_whole(bl, tmp_path):
    out = tmp_path / "deep" / "baselines.json"
    bl.write_json(str(out), {"results": [{"retention": float("nan"), "x": (1.0, float("inf"))}]})
    text = out.read_text()
    assert json.loads(text) == {"results": [{"retention": None, "x": [1.0, None]}]}
    assert "NaN" not in text and not list(out.parent.glob("*.tmp"))
    bl.write_json(str(out), {"results": []})
    assert json.loads(out.read_text()) == {"results": []}


def test_the_stages_train_in_the_ladders_settings(bl):
    assert bl.stage_task_kwargs("a") == {"world_size": 16.0, "num_goals": 2, "dropout": "no",
                                         "coplayer": "none"}
    assert bl.stage_task_kwargs("b") == {"world_size": 16.0, "dropout": "no", "coplayer": "bot"}
    settings = bl.run_settings("sac", "b", frame_stack=4, action_repeat=4, seed=0)
    assert settings["observation"] == ["lidar", "prev_reward"]
    assert settings["gamma"] == pytest.approx(0.99387 ** 4)
    assert settings["hyperparameters"] == bl.ALGO_SETTINGS["sac"]
    assert settings["hyperparameters"] is not bl.ALGO_SETTINGS["sac"]
