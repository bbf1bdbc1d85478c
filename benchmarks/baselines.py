"""The baselines a user would pick instead: Stable-Baselines' JAX PPO and SAC (sbx) on
ladder stages (a) and (b), through the Gymnasium interface, measured as the ladder is.

    pip install -e '.[baselines]'     # sbx-rl, stable-baselines3 (and torch, which SB3 needs)
    python benchmarks/baselines.py [--stages a,b] [--algos ppo,sac] [--steps N]
                                   [--logdir runs/baselines] [--out results/baselines/baselines.json]

For each stage and algorithm: trains from scratch in `gymnasium.make("GoalCycle3D/four_goals-v0",
...)` with the stage's task parameters (benchmarks/learning_ladder.py's STAGES: (a) 2 goals,
16 m, no co-player; (b) four_goals, 16 m, the bot always there), for as many environment
steps as MEDAL's ladder stage took (results/ladder/ladder.json and ladder_b.json; --steps
overrides), then measures on held-out worlds (seeds from 900000000, never trained on)
what the ladder measures: (a) the score per episode against the expert bot's alone in the
same worlds; (b) A_full / E and CT (goalcycle_suite.metrics.measure_ct), both sampling
actions (the ladder's figures) and with the policy's mean.

What the baselines see is what MEDAL's networks see: the LIDAR (14 x 14 x 9) and the
previous reward, nothing else (never the privileged AVATAR readings, `agent_observation`),
flattened to 1,765 numbers. They decide every --action-repeat environment steps (4, as the
`cpu` preset; the previous reward is the sum since the last decision, as MEDAL's actor
gives it) with per-decision discount 0.99387 ** 4, and, not being recurrent, see the last
--frame-stack decisions' observations (Gymnasium's FrameStackObservation, k = 4, padded
with the episode's first observation). As MEDAL's training, each of the worlds acting
together plays 30 episodes in one training world (seeds drawn from [0, 8e8)) before
drawing the next. Environment steps are counted as MEDAL counts them (every step of the
world, so one decision is --action-repeat steps).

Each run lives in LOGDIR/<stage>_<algo>/: `checkpoint.msgpack` (the networks' parameters
and optimiser states: Flax's msgpack serialisation, no pickle; sbx's own `save`/`load`
zips pickle the whole policy object and are not used), `checkpoint.json` (counters and
settings), for SAC `replay.npz` (the replay buffer, loaded with allow_pickle=False), and
`log.jsonl` (environment steps, wall seconds, the last 20 training episodes' mean score).
A run that was interrupted (Ctrl-C or SIGTERM save a checkpoint), or is asked for more
steps, resumes from them; a run whose settings differ from the checkpoint's is refused.
--eval-only measures the saved runs without training.

Writes --out (JSON: every run's figures, environment steps, wall hours, steps/s, settings,
its learning curve from log.jsonl and the package versions, with MEDAL's ladder figures
from --medal-dir beside) and prints the markdown table of docs/training.md;
benchmarks/baseline_curves.py draws the curves of such files beside MEDAL's.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import platform
import signal
import sys
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from goalcycle_suite.seeds import HELD_OUT_SEED_MIN, TRAINING_SEED_LIMIT  # noqa: E402

STAGES = ("a", "b")
ALGOS = ("ppo", "sac")
STAGE_NAMES = {"a": "solo navigation", "b": "following"}
TASK = "four_goals"
# What MEDAL's networks read; every other observation (the AVATAR sensor, its visibility
# flag, the goal sensor) is privileged and dropped here.
AGENT_KEYS = ("lidar", "prev_reward")
LIDAR_SHAPE = (14, 14, 9)
OBSERVATION_SIZE = int(np.prod(LIDAR_SHAPE)) + 1
ACTION_SIZE = 5
MEDAL_DISCOUNT = 0.99387           # the cpu preset's per-step discount
EPISODES_PER_WORLD = 30            # the cpu preset's episodes_per_task
DEFAULTS = {"frame_stack": 4, "action_repeat": 4, "eval_worlds": 16}
# The algorithms' settings (sbx's defaults except where said): [256, 256] networks for a
# 7,060-number input (sbx's [64, 64] is for small state vectors); PPO acts in 16 worlds
# at once as MEDAL does, SAC in 4 with one gradient step per 4 decisions (one per decision
# would take days on two cores), and a replay of 50,000 decisions (1.4 GB per copy of the
# observations: a 1 M replay of stacked LIDAR frames would need 56 GB).
ALGO_SETTINGS = {
    "ppo": {"n_envs": 16, "n_steps": 256, "batch_size": 256, "n_epochs": 10,
            "learning_rate": 3e-4, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0,
            "net_arch": [256, 256]},
    "sac": {"n_envs": 4, "buffer_size": 50_000, "learning_starts": 2_000, "batch_size": 256,
            "learning_rate": 3e-4, "tau": 0.005, "train_freq": 1, "gradient_steps": 1,
            "net_arch": [256, 256]},
}


# ---- what the baselines observe -----------------------------------------------------


def agent_observation(observation: Mapping[str, Any], prev_reward: float | None = None) -> np.ndarray:
    """The LIDAR and the previous reward (`prev_reward`, else the observation's), flattened
    to float32 (1765,): what MEDAL's networks read. Any other key is ignored; a missing one
    raises KeyError naming it."""
    missing = [k for k in AGENT_KEYS if k not in observation]
    if missing:
        raise KeyError(f"observation lacks {missing}: the baselines read {list(AGENT_KEYS)} "
                       f"(it has {sorted(observation)})")
    lidar = np.asarray(observation["lidar"], np.float32)
    if lidar.shape != LIDAR_SHAPE:
        raise ValueError(f"observation['lidar'] has shape {lidar.shape}, expected {LIDAR_SHAPE}")
    reward = observation["prev_reward"] if prev_reward is None else prev_reward
    return np.concatenate([lidar.ravel(), np.asarray(reward, np.float32).reshape(1)])


def observation_space():
    import gymnasium
    low = np.zeros(OBSERVATION_SIZE, np.float32)
    high = np.ones(OBSERVATION_SIZE, np.float32)
    low[-1], high[-1] = -np.inf, np.inf   # the previous reward is unbounded
    return gymnasium.spaces.Box(low, high, dtype=np.float32)


def _wrappers():
    """The Gymnasium wrappers (defined on first use, so that this module imports without
    gymnasium)."""
    import gymnasium

    class AgentObservation(gymnasium.ObservationWrapper):
        """A Dict-observation GoalCycle3D env seen as MEDAL's networks see it: the LIDAR
        and the previous reward only (`agent_observation`), flattened."""

        def __init__(self, env):
            super().__init__(env)
            self.observation_space = observation_space()

        def observation(self, observation):
            return agent_observation(observation)

    class ActionRepeat(gymnasium.Wrapper):
        """Each action held for `repeat` environment steps (fewer if the episode ends);
        the reward is their sum, and so is the observation's previous reward (MEDAL's
        actor's input). info["env_steps"]: the environment steps taken."""

        def __init__(self, env, repeat: int):
            super().__init__(env)
            if repeat < 1:
                raise ValueError(f"repeat={repeat!r} must be >= 1")
            self.repeat = repeat

        def step(self, action):
            total, steps = 0.0, 0
            for _ in range(self.repeat):
                observation, reward, terminated, truncated, info = self.env.step(action)
                total += float(reward)
                steps += 1
                if terminated or truncated:
                    break
            observation = dict(observation, prev_reward=np.float32(total))
            return observation, total, terminated, truncated, dict(info, env_steps=steps)

    class TrainingWorlds(gymnasium.Wrapper):
        """Plays `episodes_per_world` episodes in one training world, then the next: world
        number n of this env has the seed world_seed(seed, index, n), in [0, 8e8)."""

        def __init__(self, env, seed: int, index: int, episodes_per_world: int = EPISODES_PER_WORLD,
                     draws: int = 0):
            super().__init__(env)
            self.base_seed, self.index = int(seed), int(index)
            self.episodes_per_world = int(episodes_per_world)
            self.episodes = draws * self.episodes_per_world
            self.world_seed = None

        def reset(self, *, seed=None, options=None):
            if self.episodes % self.episodes_per_world == 0:
                draw = self.episodes // self.episodes_per_world
                self.world_seed = world_seed(self.base_seed, self.index, draw)
                seed = self.world_seed
            else:
                seed = None    # the world's next episode
            self.episodes += 1
            return self.env.reset(seed=seed, options=options)

    return AgentObservation, ActionRepeat, TrainingWorlds


def world_seed(seed: int, index: int, draw: int) -> int:
    """The training world of env `index`'s draw number `draw` (a fixed function, so that a
    resumed run goes on with the worlds it would have had)."""
    return int(np.random.default_rng([int(seed), int(index), int(draw), 0xBA5E]).integers(
        TRAINING_SEED_LIMIT))


def wrap_for_agent(env, action_repeat: int, frame_stack: int):
    """`env` (a Dict-observation GoalCycle3D gymnasium env) as the baselines see it:
    ActionRepeat, AgentObservation, FrameStackObservation(frame_stack, padded with the
    first observation), flattened to (frame_stack * 1765,), oldest frame first."""
    from gymnasium.wrappers import FlattenObservation, FrameStackObservation
    AgentObservation, ActionRepeat, _ = _wrappers()
    env = AgentObservation(ActionRepeat(env, action_repeat))
    return FlattenObservation(FrameStackObservation(env, frame_stack))


# ---- acting in goalcycle_suite's own loop (measure_ct, run_episode) ------------------


class FrameStackActor:
    """A trained baseline as an Acme-style actor (observe_first, select_action, observe)
    for goalcycle_suite.metrics: it keeps its own frame stack and action repeat, so that
    every decision sees what the training wrappers (`wrap_for_agent`) gave it.

    `predict(observation, deterministic) -> action` is the model's (SB3's
    `model.predict(...)[0]`); actions are clipped to [-1, 1] and held `action_repeat`
    steps, the previous reward a decision sees being the sum since the last one."""

    def __init__(self, predict: Callable[[np.ndarray, bool], np.ndarray], frame_stack: int,
                 action_repeat: int, deterministic: bool = False):
        if frame_stack < 1 or action_repeat < 1:
            raise ValueError(f"frame_stack={frame_stack!r} and action_repeat={action_repeat!r} "
                             "must be >= 1")
        self._predict = predict
        self._frame_stack, self._repeat = frame_stack, action_repeat
        self._deterministic = deterministic
        self.decisions = 0
        self.observe_first(None)

    def observe_first(self, timestep) -> None:
        self._frames = collections.deque(maxlen=self._frame_stack)
        self._action = None
        self._held = 0
        self._window_reward = 0.0

    def select_action(self, observation) -> np.ndarray:
        if self._action is not None and self._held < self._repeat:
            self._held += 1
            return self._action
        frame = agent_observation(observation, prev_reward=self._window_reward)
        if not self._frames:  # the episode's first decision pads with its observation
            self._frames.extend([frame] * (self._frame_stack - 1))
        self._frames.append(frame)
        action = np.asarray(self._predict(np.concatenate(self._frames), self._deterministic),
                            np.float64).reshape(ACTION_SIZE)
        self._action = np.clip(action, -1.0, 1.0)
        self._held, self._window_reward = 1, 0.0
        self.decisions += 1
        return self._action

    def observe(self, action, timestep) -> None:
        self._window_reward += float(timestep.reward)


def actor_factory(predict, frame_stack: int, action_repeat: int, deterministic: bool):
    """make_actor(env) for goalcycle_suite.metrics (one fresh actor per episode)."""
    return lambda env: FrameStackActor(predict, frame_stack, action_repeat, deterministic)


# ---- sbx models: build, save, load (no pickle) ---------------------------------------


def require_sbx():
    try:
        import sbx  # noqa: F401
        import stable_baselines3  # noqa: F401
    except ImportError as error:
        raise SystemExit(f"benchmarks/baselines.py needs sbx-rl and stable-baselines3 ({error}); "
                         "install them with: pip install -e '.[baselines]'") from error


def stage_task_kwargs(stage: str) -> dict:
    """The stage's training task parameters, exactly the ladder's (its cpu config)."""
    from benchmarks.learning_ladder import stage_config
    return stage_config(stage).task_kwargs()


def make_vec_env(stage: str, n_envs: int, seed: int, action_repeat: int, frame_stack: int,
                 draws: Sequence[int] | None = None):
    import gymnasium
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    import goalcycle_suite.gym  # noqa: F401  (registers GoalCycle3D/<task>-v0)
    kwargs = stage_task_kwargs(stage)
    _, _, TrainingWorlds = _wrappers()
    draws = list(draws) if draws is not None else [0] * n_envs

    def make(index):
        def build():
            env = gymnasium.make(f"GoalCycle3D/{TASK}-v0", **kwargs)
            env = TrainingWorlds(env, seed, index, draws=draws[index])
            return Monitor(wrap_for_agent(env, action_repeat, frame_stack))
        return build

    return DummyVecEnv([make(i) for i in range(n_envs)])


def build_model(algo: str, env, settings: Mapping[str, Any], seed: int):
    import sbx
    s = dict(settings["hyperparameters"])
    gamma = MEDAL_DISCOUNT ** settings["action_repeat"]
    policy_kwargs = {"net_arch": s.pop("net_arch")}
    s.pop("n_envs")
    if algo == "ppo":
        return sbx.PPO("MlpPolicy", env, gamma=gamma, policy_kwargs=policy_kwargs, seed=seed,
                       verbose=0, **s)
    return sbx.SAC("MlpPolicy", env, gamma=gamma, policy_kwargs=policy_kwargs, seed=seed,
                   verbose=0, **s)


def _train_states(model, algo: str) -> dict:
    if algo == "ppo":
        return {"actor": model.policy.actor_state, "vf": model.policy.vf_state}
    return {"actor": model.policy.actor_state, "qf": model.policy.qf_state,
            "ent_coef": model.ent_coef_state}


def _write_atomic(path: str, data: bytes) -> None:
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


REPLAY_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def save_checkpoint(run_dir: str, model, algo: str, counters: Mapping[str, Any],
                    settings: Mapping[str, Any]) -> None:
    """The networks' states (Flax msgpack), the counters and settings (JSON) and, for SAC,
    the replay buffer (npz of plain arrays); each file replaced whole."""
    import jax
    from flax import serialization
    states = {name: serialization.to_state_dict(state)
              for name, state in _train_states(model, algo).items()}
    states["keys"] = {"model": np.asarray(jax.device_get(model.key)),
                      "policy": np.asarray(jax.device_get(model.policy.key))}
    _write_atomic(os.path.join(run_dir, "checkpoint.msgpack"),
                  serialization.msgpack_serialize(jax.device_get(states)))
    if algo == "sac":
        buffer = model.replay_buffer
        filled = buffer.buffer_size if buffer.full else buffer.pos
        tmp = os.path.join(run_dir, "replay.tmp.npz")
        np.savez(tmp, pos=np.int64(buffer.pos), full=np.bool_(buffer.full),
                 **{f: getattr(buffer, f)[:filled] for f in REPLAY_FIELDS
                    if getattr(buffer, f, None) is not None})
        os.replace(tmp, os.path.join(run_dir, "replay.npz"))
    _write_atomic(os.path.join(run_dir, "checkpoint.json"),
                  json.dumps({"counters": dict(counters), "settings": dict(settings)},
                             indent=1).encode())


def read_checkpoint_meta(run_dir: str) -> dict | None:
    path = os.path.join(run_dir, "checkpoint.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def check_settings(saved: Mapping[str, Any], settings: Mapping[str, Any], run_dir: str) -> None:
    """ValueError naming every setting that differs from the checkpoint's."""
    saved, settings = json.loads(json.dumps(saved)), json.loads(json.dumps(settings))
    differ = [f"{k}: checkpoint {saved.get(k)!r}, now {settings.get(k)!r}"
              for k in sorted(set(saved) | set(settings)) if saved.get(k) != settings.get(k)]
    if differ:
        raise ValueError(f"{run_dir} was trained with other settings ({'; '.join(differ)}); "
                         "use another --logdir or the same flags")


def load_checkpoint(run_dir: str, model, algo: str, replay: bool = True) -> None:
    """Restores save_checkpoint's states into `model` (built with the same settings) and,
    with `replay`, SAC's replay buffer."""
    import jax.numpy as jnp
    from flax import serialization
    with open(os.path.join(run_dir, "checkpoint.msgpack"), "rb") as f:
        restored = serialization.msgpack_restore(f.read())
    targets = _train_states(model, algo)
    states = {name: serialization.from_state_dict(target, restored[name])
              for name, target in targets.items()}
    model.policy.actor_state = states["actor"]
    if algo == "ppo":
        model.policy.vf_state = states["vf"]
    else:
        model.policy.qf_state = states["qf"]
        model.ent_coef_state = states["ent_coef"]
    model.key = jnp.asarray(restored["keys"]["model"])
    model.policy.key = jnp.asarray(restored["keys"]["policy"])
    replay_path = os.path.join(run_dir, "replay.npz")
    if replay and algo == "sac" and os.path.exists(replay_path):
        buffer = model.replay_buffer
        with np.load(replay_path, allow_pickle=False) as data:
            for field in REPLAY_FIELDS:
                if field in data.files:
                    array = data[field]
                    getattr(buffer, field)[:len(array)] = array
            buffer.pos, buffer.full = int(data["pos"]), bool(data["full"])


# ---- training ---------------------------------------------------------------------


class _Stop:
    requested = False


def _stop_on_signals():
    def handler(signum, frame):
        _Stop.requested = True
    signal.signal(signal.SIGTERM, handler)


def run_settings(algo: str, stage: str, frame_stack: int, action_repeat: int, seed: int) -> dict:
    """What a run is trained with (a resumed run must have the same)."""
    return {"stage": stage, "algorithm": algo, "task": TASK,
            "task_kwargs": stage_task_kwargs(stage), "frame_stack": frame_stack,
            "action_repeat": action_repeat, "seed": seed,
            "episodes_per_world": EPISODES_PER_WORLD, "gamma": MEDAL_DISCOUNT ** action_repeat,
            "hyperparameters": dict(ALGO_SETTINGS[algo]), "observation": list(AGENT_KEYS)}


def train(stage: str, algo: str, run_dir: str, steps: int, settings: Mapping[str, Any],
          seed: int, checkpoint_every: float = 600.0, log_every: float = 30.0) -> dict:
    """Trains (or resumes) one run to `steps` environment steps (PPO: to the end of the
    rollout that reaches them, at most 16 x 256 decisions more); its counters."""
    from stable_baselines3.common.callbacks import BaseCallback

    os.makedirs(run_dir, exist_ok=True)
    meta = read_checkpoint_meta(run_dir)
    counters = {"env_steps": 0, "decisions": 0, "episodes": 0, "wall_seconds": 0.0,
                "world_draws": [0] * settings["hyperparameters"]["n_envs"]}
    if meta is not None:
        check_settings(meta["settings"], settings, run_dir)
        counters.update(meta["counters"])
    repeat = settings["action_repeat"]
    if counters["env_steps"] >= steps:
        return counters
    # A resumed env starts its next world (the episode in progress is not kept).
    env = make_vec_env(stage, settings["hyperparameters"]["n_envs"], seed, repeat,
                       settings["frame_stack"], draws=counters["world_draws"])
    model = build_model(algo, env, settings, seed)
    if meta is not None:
        load_checkpoint(run_dir, model, algo)
        model.num_timesteps = counters["decisions"]
    start_wall, start_steps = time.time(), counters["env_steps"]
    log_path = os.path.join(run_dir, "log.jsonl")
    scores: collections.deque = collections.deque(maxlen=20)

    def refresh():
        counters["wall_seconds"] = base_wall + time.time() - start_wall
        counters["decisions"] = int(model.num_timesteps)
        # Worlds each env has begun: a resumed run goes on with the next one.
        counters["world_draws"] = [-(-w.episodes // EPISODES_PER_WORLD)
                                   for w in (_find(e, "TrainingWorlds") for e in env.envs)]

    base_wall = counters["wall_seconds"]

    class Progress(BaseCallback):
        last_log = last_save = time.time()

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", ()):
                counters["env_steps"] += int(info.get("env_steps", repeat))
                if "episode" in info:
                    counters["episodes"] += 1
                    scores.append(float(info["episode"]["r"]))
            now = time.time()
            if now - Progress.last_log >= log_every:
                Progress.last_log = now
                refresh()
                row = {"env_steps": counters["env_steps"], "decisions": counters["decisions"],
                       "episodes": counters["episodes"],
                       "wall_seconds": round(counters["wall_seconds"], 1),
                       "score_last_20": float(np.mean(scores)) if scores else None,
                       "steps_per_second": round((counters["env_steps"] - start_steps)
                                                 / max(now - start_wall, 1e-9), 1)}
                with open(log_path, "a") as f:
                    f.write(json.dumps(row) + "\n")
                print(f"  {stage}/{algo}: {row['env_steps']:,} steps, score (last 20 episodes) "
                      f"{row['score_last_20']}, {row['steps_per_second']} steps/s", flush=True)
            if now - Progress.last_save >= checkpoint_every:
                Progress.last_save = now
                refresh()
                save_checkpoint(run_dir, model, algo, counters, settings)
            # learn() itself stops at `steps` (PPO after the rollout that reaches it, which
            # it trains on); a stop request ends it at once.
            return not _Stop.requested

    remaining = math.ceil((steps - counters["env_steps"]) / repeat)
    try:
        model.learn(total_timesteps=remaining, callback=Progress(),
                    reset_num_timesteps=meta is None, progress_bar=False)
    except KeyboardInterrupt:
        _Stop.requested = True
    refresh()
    counters["train_seconds_this_session"] = time.time() - start_wall
    counters["steps_this_session"] = counters["env_steps"] - start_steps
    save_checkpoint(run_dir, model, algo, counters, settings)
    env.close()
    if _Stop.requested:
        raise KeyboardInterrupt(f"stopped at {counters['env_steps']} steps; {run_dir} resumes")
    return counters


def training_curve(run_dir: str, up_to: int | None = None) -> list[dict]:
    """The run's log.jsonl as its learning curve: environment steps, training wall seconds
    and the mean score of the last 20 training episodes, one row per log line ([] without
    a log). With `up_to` (the checkpoint's steps), only rows at or before it: a run killed
    between checkpoints logged steps that its resumed run trains again."""
    path = os.path.join(run_dir, "log.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    return [{k: r.get(k) for k in ("env_steps", "wall_seconds", "score_last_20")} for r in rows
            if up_to is None or r["env_steps"] <= up_to]


def _find(env, name: str):
    while env is not None:
        if type(env).__name__ == name:
            return env
        env = getattr(env, "env", None)
    raise LookupError(name)


# ---- measuring on held-out worlds --------------------------------------------------


def load_for_eval(stage: str, algo: str, run_dir: str):
    """(model, settings, counters) of a saved run, its parameters loaded."""
    meta = read_checkpoint_meta(run_dir)
    if meta is None:
        raise FileNotFoundError(f"{run_dir}: no checkpoint.json (train it first, without "
                                "--eval-only)")
    settings = meta["settings"]
    env = make_vec_env(stage, 1, settings["seed"], settings["action_repeat"],
                       settings["frame_stack"])
    # One world, and no replay buffer worth the name: acting needs the parameters only.
    small = {"n_envs": 1, **({"buffer_size": 16} if algo == "sac" else {})}
    model = build_model(algo, env, dict(settings, hyperparameters=dict(
        settings["hyperparameters"], **small)), settings["seed"])
    load_checkpoint(run_dir, model, algo, replay=False)
    env.close()
    return model, settings, meta["counters"]


def evaluate(stage: str, model, settings: Mapping[str, Any], eval_worlds: int,
             seed: int = 0) -> dict:
    """The ladder's figures for `model` on `eval_worlds` held-out worlds, sampling actions
    ("sampled", the ladder's) and with the policy's mean ("mean_action")."""
    import jax

    from goalcycle_suite import metrics
    seeds = list(range(HELD_OUT_SEED_MIN, HELD_OUT_SEED_MIN + eval_worlds))

    def predict(observation, deterministic):
        return model.predict(observation, deterministic=deterministic)[0]

    out: dict[str, Any] = {"eval_worlds": eval_worlds, "seeds": [seeds[0], seeds[-1]]}
    kwargs = stage_task_kwargs(stage)
    if stage == "a":
        from goalcycle_suite.bots.baselines import PrivilegedActor
        from goalcycle_suite.bots.expert import ExpertBot
        bot = [metrics.run_episode(lambda env: PrivilegedActor(env, ExpertBot()), TASK, s,
                                   kwargs)[0] for s in seeds]
        out["bot_score"] = float(np.mean(bot))
    else:
        kwargs = {**kwargs, "coplayer": "bot"}
        kwargs.pop("dropout", None)  # measure_ct's three episodes set it
    for mode, deterministic in (("sampled", False), ("mean_action", True)):
        model.policy.key = jax.random.PRNGKey(seed)  # the same noise whatever came before
        make_actor = actor_factory(predict, settings["frame_stack"], settings["action_repeat"],
                                   deterministic)
        if stage == "a":
            scores = [metrics.run_episode(make_actor, TASK, s, kwargs)[0] for s in seeds]
            out[mode] = {"score": float(np.mean(scores)), "score_std": float(np.std(scores)),
                         "per_seed": [float(x) for x in scores]}
        else:
            r = metrics.measure_ct(make_actor, TASK, seeds=seeds, task_kwargs=kwargs)
            out[mode] = {"a_full": r.full, "expert": r.expert, "a_full_over_e": r.full / r.expert,
                         "ct": r.ct, "ct_std": r.ct_std, "solo": r.solo, "half": r.half,
                         "retention": r.retention if np.isfinite(r.retention) else None,
                         "delta_mem": delta_mem(make_actor, eval_worlds)}
    return out


def delta_mem(make_actor, worlds: int) -> dict:
    """eval.memory's Delta_mem for an Acme-style actor factory, in the first `worlds` of
    its worlds (seeds from 9e8 + 700000, as `python -m eval memory` plays them): the score
    over steps 451-1800 with the expert shown for the first 450 steps, minus the same
    world's over the same steps with it never there, ± the paired standard error."""
    from eval import memory
    from goalcycle_suite import metrics
    config = memory.MemoryConfig(worlds=worlds)
    seeds = memory.world_seeds(config, HELD_OUT_SEED_MIN)
    # Never shown, scored from the same step: the "full" dropout with the same switch.
    never = {**config.kwargs("never_shown"), "dropout_step": config.switch_step}
    shown = [metrics.run_episode(make_actor, config.task, s, config.kwargs("shown")).focal_after
             for s in seeds]
    alone = [metrics.run_episode(make_actor, config.task, s, never).focal_after for s in seeds]
    return {**memory.paired_difference(shown, alone), "seeds": [seeds[0], seeds[-1]],
            "shown_after": float(np.mean(shown)), "never_shown_after": float(np.mean(alone))}


# ---- MEDAL's figures, the table, the JSON ------------------------------------------


def medal_figures(medal_dir: str) -> dict:
    """MEDAL's ladder figures per stage from --medal-dir (results/ladder): ladder.json for
    (a), ladder_b.json and b/ct.json for (b); a stage whose files are missing is left out."""
    out: dict[str, dict] = {}
    for name in ("ladder.json", "ladder_b.json"):
        path = os.path.join(medal_dir, name)
        if not os.path.exists(path):
            continue
        with open(path) as f:
            for r in json.load(f)["results"]:
                if r["stage"] in STAGES:
                    out[r["stage"]] = {"env_steps": r["env_steps"], "wall_hours": r["wall_hours"],
                                       "source": path, **{k: r[k] for k in (
                                           "agent_score", "bot_score", "a_full", "expert",
                                           "a_full_over_e") if k in r}}
    from agent_mpo.shipped import memory_summary
    memory = memory_summary(os.path.join(medal_dir, "b")) if "b" in out else None
    if memory is not None:   # python -m eval memory on ladder (b)
        cells = {mode: {"mean": memory[mode]["delta_mem"], "se": memory[mode]["se"]}
                 for mode in ("sampled_actions", "mean_action")}
        out["b"].update(delta_mem=cells["sampled_actions"],
                        delta_mem_mean_action=cells["mean_action"],
                        delta_mem_worlds=memory["sampled_actions"]["worlds"],
                        delta_mem_source=os.path.join(medal_dir, "b", memory["file"]))
    ct_path = os.path.join(medal_dir, "b", "ct.json")
    if "b" in out and os.path.exists(ct_path):
        with open(ct_path) as f:
            ct = json.load(f)
        out["b"].update(ct=ct["sampled_actions"]["ct"], ct_std=ct["sampled_actions"]["ct_std"],
                        ct_mean_action=ct["mean_action"]["ct"],
                        ct_mean_action_std=ct["mean_action"]["ct_std"],
                        ct_worlds=ct["seeds"][1] - ct["seeds"][0] + 1, ct_source=ct_path)
    return out


def default_steps(medal: Mapping[str, Mapping[str, Any]], stage: str) -> int:
    if stage not in medal:
        raise ValueError(f"no MEDAL ladder result for stage {stage!r} to take the steps from; "
                         "pass --steps")
    return int(medal[stage]["env_steps"])


def _f(value, digits=2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def figure_text(stage: str, figures: Mapping[str, Any]) -> str:
    """One table cell: the stage's figure sampling actions (mean action in brackets)."""
    s, m = figures["sampled"], figures["mean_action"]
    worlds = figures["eval_worlds"]
    if stage == "a":
        return (f"score {s['score']:.1f} ({m['score']:.1f}) vs the bot's "
                f"{figures['bot_score']:.1f}, {worlds} worlds")
    return (f"A_full / E {s['a_full_over_e']:.2f} ({m['a_full_over_e']:.2f}); CT "
            f"{s['ct']:.2f} ± {s['ct_std']:.2f} ({m['ct']:.2f} ± {m['ct_std']:.2f}), "
            f"retention {_f(s['retention'])}, {worlds} worlds")


def medal_text(stage: str, r: Mapping[str, Any]) -> str:
    if stage == "a":
        return f"score {r['agent_score']:.1f} vs the bot's {r['bot_score']:.1f}, 16 worlds"
    text = f"A_full / E {r['a_full_over_e']:.2f}"
    if "ct" in r:
        text += (f"; CT {r['ct']:.2f} ± {r['ct_std']:.2f} ({r['ct_mean_action']:.2f} ± "
                 f"{r['ct_mean_action_std']:.2f}), {r['ct_worlds']} worlds")
    return text


def _delta_mem_text(sampled, mean_action, worlds) -> str:
    """Delta_mem ± SE sampling actions (mean action in brackets), or "not measured"."""
    if sampled is None:
        return "not measured"
    cell = lambda d: f"{d['mean']:+.1f} ± {_f(d['se'], 1)}"
    text = cell(sampled) + (f" ({cell(mean_action)})" if mean_action is not None else "")
    return f"{text}, {worlds} worlds"


def agent_name(result: Mapping[str, Any]) -> str:
    """How the table and the curves name a baseline run: "sbx PPO (k=4)"."""
    return f"sbx {result['algo'].upper()} (k={result['frame_stack']})"


def markdown_table(results: Sequence[Mapping[str, Any]], medal: Mapping[str, Mapping[str, Any]]) -> str:
    """The table of docs/training.md: MEDAL's ladder row, then each baseline, per stage."""
    lines = ["| stage | agent | figure: sampling (mean action) | environment steps | "
             "wall time | steps/s | Delta_mem |", "|---|---|---|---|---|---|---|"]
    for stage in STAGES:
        rows = [r for r in results if r["stage"] == stage]
        if not rows:
            continue
        label = f"({stage}) {STAGE_NAMES[stage]}"
        if stage in medal:
            m = medal[stage]
            rate = m["env_steps"] / (m["wall_hours"] * 3600.0)
            memory = (_delta_mem_text(m.get("delta_mem"), m.get("delta_mem_mean_action"),
                                      m.get("delta_mem_worlds")) if stage == "b" else "–")
            lines.append(f"| {label} | MEDAL (ladder) | {medal_text(stage, m)} | "
                         f"{m['env_steps'] / 1e6:.2f} M | {m['wall_hours']:.2f} h | {rate:,.0f} | "
                         f"{memory} |")
        for r in rows:
            f = r["figures"]
            memory = (_delta_mem_text(f["sampled"].get("delta_mem"),
                                      f["mean_action"].get("delta_mem"), f["eval_worlds"])
                      if stage == "b" else "–")
            lines.append(f"| {label} | {agent_name(r)} | "
                         f"{figure_text(stage, f)} | {r['env_steps'] / 1e6:.2f} M | "
                         f"{r['wall_hours']:.2f} h | {r['steps_per_second']:,.0f} | {memory} |")
    return "\n".join(lines)


def versions() -> dict:
    import importlib.metadata
    out = {"python": platform.python_version()}
    for name in ("sbx-rl", "stable-baselines3", "jax", "flax", "gymnasium", "torch"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def write_json(path: str, report: Mapping[str, Any]) -> None:
    """`report` as JSON (NaN written as null), the file replaced whole."""
    def clean(value):
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        return value
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    _write_atomic(path, (json.dumps(clean(report), indent=1, allow_nan=False) + "\n").encode())


# ---- the command line -------------------------------------------------------------


def _choices(parser, flag: str, value: str, allowed: Sequence[str]) -> list[str]:
    items = [s.strip() for s in value.split(",") if s.strip()]
    unknown = [s for s in items if s not in allowed]
    if unknown or not items:
        parser.error(f"{flag}={value!r}: unknown {unknown}; allowed: {', '.join(allowed)} "
                     "(comma-separated)")
    return list(dict.fromkeys(items))


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stages", default="a,b", help="comma-separated: a, b")
    parser.add_argument("--algos", default="ppo,sac", help="comma-separated: ppo, sac")
    parser.add_argument("--steps", type=int, default=None,
                        help="environment steps per run, in all (default: MEDAL's ladder "
                             "stage's, from --medal-dir)")
    parser.add_argument("--logdir", default="runs/baselines",
                        help="one folder per run below it (STAGE_ALGO)")
    parser.add_argument("--out", default="results/baselines/baselines.json")
    parser.add_argument("--medal-dir", default="results/ladder",
                        help="MEDAL's ladder results (ladder.json, ladder_b.json, b/ct.json)")
    parser.add_argument("--eval-worlds", type=int, default=DEFAULTS["eval_worlds"],
                        help="held-out worlds per run (the ladder: 16)")
    parser.add_argument("--frame-stack", type=int, default=DEFAULTS["frame_stack"],
                        help="decisions' observations each decision sees (k)")
    parser.add_argument("--action-repeat", type=int, default=DEFAULTS["action_repeat"],
                        help="environment steps per decision (MEDAL's cpu preset: 4)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint-every", type=float, default=600.0,
                        help="seconds between checkpoints")
    parser.add_argument("--eval-only", action="store_true",
                        help="measure the saved runs without training (each with the "
                             "settings it was trained with)")
    args = parser.parse_args(argv)
    args.stages = _choices(parser, "--stages", args.stages, STAGES)
    args.algos = _choices(parser, "--algos", args.algos, ALGOS)
    for flag, value, low in (("--eval-worlds", args.eval_worlds, 1),
                             ("--frame-stack", args.frame_stack, 1),
                             ("--action-repeat", args.action_repeat, 1)):
        if value < low:
            parser.error(f"{flag}={value}: must be >= {low}")
    if args.steps is not None and args.steps < args.action_repeat:
        parser.error(f"--steps={args.steps}: must be >= --action-repeat ({args.action_repeat}), "
                     "at least one decision")
    if args.checkpoint_every <= 0:
        parser.error(f"--checkpoint-every={args.checkpoint_every}: must be > 0 seconds")
    if not 0 <= args.seed < TRAINING_SEED_LIMIT:
        parser.error(f"--seed={args.seed}: must be in [0, {TRAINING_SEED_LIMIT})")
    medal = medal_figures(args.medal_dir)
    if args.steps is None and not args.eval_only:
        missing = [s for s in args.stages if s not in medal]
        if missing:
            parser.error(f"--steps not given and --medal-dir={args.medal_dir!r} has no ladder "
                         f"result for stage(s) {missing} to take it from; pass --steps")
    return args, medal


def main(argv=None) -> int:
    args, medal = parse_args(argv)
    require_sbx()
    from agent_mpo.process_settings import limit_blas_threads
    limit_blas_threads()
    _stop_on_signals()
    results = []
    for stage in args.stages:
        steps = args.steps if args.steps is not None else default_steps(medal, stage)
        for algo in args.algos:
            run_dir = os.path.join(args.logdir, f"{stage}_{algo}")
            settings = run_settings(algo, stage, args.frame_stack, args.action_repeat, args.seed)
            if not args.eval_only:
                print(f"{stage}/{algo}: training to {steps:,} environment steps in {run_dir}",
                      flush=True)
                try:
                    train(stage, algo, run_dir, steps, settings, args.seed,
                          checkpoint_every=args.checkpoint_every)
                except ValueError as error:  # settings differ from the checkpoint's
                    print(f"error: {error}", file=sys.stderr)
                    return 2
                except KeyboardInterrupt as stop:
                    print(f"{stage}/{algo}: {stop}", file=sys.stderr)
                    return 130
            model, saved, counters = load_for_eval(stage, algo, run_dir)
            eval_start = time.time()
            figures = evaluate(stage, model, saved, args.eval_worlds, args.seed)
            hours = counters["wall_seconds"] / 3600.0
            result = {"stage": stage, "name": STAGE_NAMES[stage], "algo": algo,
                      "frame_stack": saved["frame_stack"], "action_repeat": saved["action_repeat"],
                      "env_steps": counters["env_steps"], "decisions": counters["decisions"],
                      "episodes": counters["episodes"], "wall_hours": hours,
                      "steps_per_second": counters["env_steps"] / max(counters["wall_seconds"], 1e-9),
                      "eval_seconds": time.time() - eval_start, "figures": figures,
                      "settings": saved, "run_dir": run_dir,
                      "curve": training_curve(run_dir, up_to=counters["env_steps"])}
            results.append(result)
            print(f"{stage}/{algo}: {figure_text(stage, figures)}; {result['env_steps']:,} steps, "
                  f"{hours:.2f} h, {result['steps_per_second']:,.0f} steps/s", flush=True)
    report = {"command": "python benchmarks/baselines.py " + " ".join(
                  argv if argv is not None else sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "load_average": list(os.getloadavg()),
                          "platform": platform.platform()},
              "versions": versions(),
              "results": results, "medal": medal}
    write_json(args.out, report)
    print(markdown_table(results, medal))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
