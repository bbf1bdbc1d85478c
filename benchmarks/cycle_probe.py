"""Does the agent's memory hold the cycle? A linear probe of its LSTM state for the next goal.

    python benchmarks/cycle_probe.py LOGDIR_OR_CHECKPOINT [--worlds 16] [--first-seed 900000000]
        [--out FILE.json]

In held-out worlds of the run's own setting with the expert bot present for the first half
of the episode only (dropout "half", as in CT's A_half), the agent plays one episode per
world (sampling actions, as in training). At each of its decisions the probe records the
agent's recurrent state (the LSTM's c and h) and its LIDAR observation, and labels the
step with the egocentric bearing (cos, sin) from the focal player to the next goal of the
cycle after the last goal it entered, in the direction the expert demonstrates (steps
before the focal player's first goal, or before the expert has shown its direction, are
left out). A ridge regression is fitted on the first three quarters of the worlds and
tested on the rest, once on the recurrent state, once on the LIDAR observation alone
(which shows where the goals are but not which one comes next) and once on no features
(the training steps' mean bearing, what the agent's habits alone give), and the test's mean
angular error is reported separately for the steps with the expert present and for the
steps after it has left; 90 degrees is chance. A state that beats the LIDAR after the
expert has left remembers where the cycle goes; one that does not, does not hold it
(whatever the agent then does with it).

Beside it, the same split probes the state for the cue "avoid the last 3 goals I entered":
for each of the focal player's last 3 goal entries (most recent first: the task's
`recent_goal_colours`, labelled once that entry is made), a linear classifier (ridge on
one-hot colours, the most likely colour taken) of that entry's colour from the recurrent
state, from the LIDAR alone and from no features (the most frequent colour), its test
accuracy with the expert present and gone ("recent_goals" in the output). The most recent
entry is often still in view; a state that beats the LIDAR on the older two keeps them.
For an agent trained with the recent-goals head (config.recent_goals_weight > 0), the
head's own prediction of each entry's colour from the belief is scored on the same test
steps beside them ("head"): what the agent's training taught it, where the linear probe
says what a readout could learn.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from goalcycle_suite.dimensions import GOAL_PALETTE  # noqa: E402
from goalcycle_suite.rules.game import successor  # noqa: E402
from goalcycle_suite.seeds import HELD_OUT_SEED_MIN  # noqa: E402
from goalcycle_suite.wrappers import RECENT_GOALS  # noqa: E402  (entries probed)

RIDGE = 1.0          # on standardised features
TRAIN_SHARE = 0.75   # of the worlds
PHASES = (("expert_present", True), ("expert_gone", False))


def next_goal_bearings(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(labels (T, 2) of cos and sin of the egocentric bearing to the next goal, valid (T,)
    bool) for one episode's decision rows, each {"position", "yaw", "last_goal",
    "expert_last_goal", "goal_positions", "orders"}. The direction is the one in which the
    expert entered two goals in a row first; a step is valid once that is known and the
    focal player has entered a goal."""
    direction, previous = None, None
    labels = np.zeros((len(rows), 2))
    valid = np.zeros(len(rows), dtype=bool)
    for t, row in enumerate(rows):
        expert_goal = row["expert_last_goal"]
        if direction is None and expert_goal is not None and expert_goal != previous:
            if previous is not None:
                forward, backward = row["orders"]
                if successor(forward, previous) == expert_goal:
                    direction = 0
                elif successor(backward, previous) == expert_goal:
                    direction = 1
            previous = expert_goal
        if direction is None or row["last_goal"] is None:
            continue
        goal = successor(row["orders"][direction], row["last_goal"])
        offset = np.asarray(row["goal_positions"][goal][:2]) - np.asarray(row["position"][:2])
        bearing = np.arctan2(offset[1], offset[0]) - row["yaw"]
        labels[t] = np.cos(bearing), np.sin(bearing)
        valid[t] = True
    return labels, valid


def fit_ridge(features: np.ndarray, labels: np.ndarray, ridge: float = RIDGE):
    """(mean, std, weights) of a ridge regression on standardised features (with a bias)."""
    mean, std = features.mean(axis=0), features.std(axis=0) + 1e-6
    z = np.hstack([(features - mean) / std, np.ones((len(features), 1))])
    penalty = ridge * np.eye(z.shape[1])
    penalty[-1, -1] = 0.0  # the bias is not shrunk
    weights = np.linalg.solve(z.T @ z + penalty, z.T @ labels)
    return mean, std, weights


def predict(model, features: np.ndarray) -> np.ndarray:
    mean, std, weights = model
    return np.hstack([(features - mean) / std, np.ones((len(features), 1))]) @ weights


def angular_error_degrees(predicted: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Per row, the angle between the predicted and the true (cos, sin), in [0, 180]."""
    difference = (np.arctan2(predicted[:, 1], predicted[:, 0])
                  - np.arctan2(labels[:, 1], labels[:, 0]))
    return np.degrees(np.abs(np.angle(np.exp(1j * difference))))


def play(path: str, worlds: int, first_seed: int) -> list[dict]:
    """One "half" episode per held-out world: per world, the decision rows' features
    ("state", "lidar"), labels, validity and whether the expert was present."""
    from agent_mpo import load_actor
    from agent_mpo.held_out_ct import evaluation_setting
    from goalcycle_suite import suite

    checkpoint_file, task, task_kwargs = evaluation_setting(path)
    actor = load_actor(checkpoint_file, deterministic=False)
    has_head = actor.networks.config.recent_goals_weight > 0
    episodes = []
    for seed in range(first_seed, first_seed + worlds):
        env = suite.load("goalcycle", task, task_kwargs={**task_kwargs, "dropout": "half",
                                                          "random": seed})
        switch = env.task.params.half_switch_step
        timestep = env.reset()
        actor.observe_first(timestep)
        rows, states, lidars, present, recent, beliefs = [], [], [], [], [], []
        step = 0
        while not timestep.last():
            action = actor.select_action(timestep.observation)
            if actor.decided:
                snapshot = env.task.snapshot(env.physics)
                focal, expert = snapshot.players[0], snapshot.players[1]
                rows.append({"position": focal.position, "yaw": focal.yaw,
                             "last_goal": focal.last_goal,
                             "expert_last_goal": expert.last_goal,
                             "goal_positions": snapshot.goal_positions,
                             "orders": snapshot.orders})
                states.append(np.concatenate([s.ravel() for s in actor.core_state]))
                lidars.append(np.asarray(timestep.observation["lidar"], np.float32).ravel())
                present.append(step < switch)
                recent.append(env.task.recent_goal_colours(0, RECENT_GOALS))
                beliefs.append(actor.belief)
            timestep = env.step(action)
            actor.observe(action, timestep)
            step += 1
        labels, valid = next_goal_bearings(rows)
        episode = {"seed": seed, "state": np.stack(states), "lidar": np.stack(lidars),
                   "labels": labels, "valid": valid, "present": np.array(present),
                   "recent": np.stack(recent),
                   "score": float(env.task.snapshot(env.physics).players[0].score)}
        if has_head:  # the head's most likely colour per entry, (decisions, RECENT_GOALS)
            logits = actor.networks.recent_goals(actor.params, np.stack(beliefs))
            episode["head"] = np.asarray(logits).argmax(axis=-1)
        episodes.append(episode)
        env.close()
    return episodes


def probe(episodes: list[dict]) -> dict:
    """The test errors of the state and LIDAR probes, with the expert present and gone, and
    the recent-goals probe's accuracies (recent_goals_probe)."""
    split = max(1, int(round(TRAIN_SHARE * len(episodes))))
    if split >= len(episodes):
        raise ValueError(f"{len(episodes)} worlds: the probe needs at least 2 (train and test)")
    train, test = episodes[:split], episodes[split:]
    out = {"train_worlds": [e["seed"] for e in train], "test_worlds": [e["seed"] for e in test]}
    for name in ("state", "lidar", "constant"):
        features = lambda e: _features(e, name)
        x = np.concatenate([features(e)[e["valid"]] for e in train])
        y = np.concatenate([e["labels"][e["valid"]] for e in train])
        if not len(y):
            raise ValueError("no labelled step in the training worlds (the focal player "
                             "never entered a goal after the expert showed its direction); "
                             "use longer episodes or more worlds")
        model = fit_ridge(x, y)
        result = {}
        for phase, keep in PHASES:
            rows = [(features(e)[e["valid"] & (e["present"] == keep)],
                     e["labels"][e["valid"] & (e["present"] == keep)]) for e in test]
            xt = np.concatenate([r[0] for r in rows])
            yt = np.concatenate([r[1] for r in rows])
            errors = angular_error_degrees(predict(model, xt), yt)
            result[phase] = {"mean_error_degrees": float(errors.mean()) if len(errors) else None,
                             "steps": int(len(errors))}
        out[name] = result
    out["recent_goals"] = recent_goals_probe(train, test)
    if all("head" in e for e in episodes):
        out["recent_goals"]["head"] = head_accuracy(test)
    return out


def _features(episode: dict, name: str) -> np.ndarray:
    return episode["state"][:, :0] if name == "constant" else episode[name]


def recent_goals_probe(train: list[dict], test: list[dict]) -> dict:
    """{features: {phase: {"accuracy": [per slot], "steps": [per slot]}}}: per slot of the
    focal player's last RECENT_GOALS entries, the test accuracy of a linear classifier of
    that entry's colour (None where the test worlds have no such step)."""
    classes = np.eye(len(GOAL_PALETTE))
    out = {}
    for name in ("state", "lidar", "constant"):
        out[name] = {phase: {"accuracy": [], "steps": []} for phase, _ in PHASES}
        for slot in range(RECENT_GOALS):
            made = lambda e: e["recent"][:, slot] >= 0
            y = np.concatenate([e["recent"][made(e), slot] for e in train])
            model = (fit_ridge(np.concatenate([_features(e, name)[made(e)] for e in train]),
                               classes[y]) if len(y) else None)
            for phase, keep in PHASES:
                mask = [made(e) & (e["present"] == keep) for e in test]
                yt = np.concatenate([e["recent"][m, slot] for e, m in zip(test, mask)])
                accuracy = None
                if model is not None and len(yt):
                    xt = np.concatenate([_features(e, name)[m] for e, m in zip(test, mask)])
                    accuracy = float(np.mean(predict(model, xt).argmax(axis=1) == yt))
                out[name][phase]["accuracy"].append(accuracy)
                out[name][phase]["steps"].append(int(len(yt)))
    return out


def head_accuracy(test: list[dict]) -> dict:
    """{phase: {"accuracy": [per slot], "steps": [per slot]}}: how often the recent-goals
    head's prediction (each episode's "head") names the colour of the focal player's entry
    in that slot, over the test steps where the entry was made (None where there is none),
    as recent_goals_probe scores its classifiers."""
    out = {phase: {"accuracy": [], "steps": []} for phase, _ in PHASES}
    for slot in range(RECENT_GOALS):
        for phase, keep in PHASES:
            masks = [(e["recent"][:, slot] >= 0) & (e["present"] == keep) for e in test]
            right = np.concatenate([e["head"][m, slot] == e["recent"][m, slot]
                                    for e, m in zip(test, masks)])
            out[phase]["accuracy"].append(float(right.mean()) if len(right) else None)
            out[phase]["steps"].append(int(len(right)))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", help="a run's logdir, a checkpoint file or an exported agent "
                                     "(its file or folder)")
    parser.add_argument("--worlds", type=int, default=16, help="held-out worlds (default 16)")
    parser.add_argument("--first-seed", type=int, default=HELD_OUT_SEED_MIN)
    parser.add_argument("--out", help="JSON file to write (default: print only)")
    args = parser.parse_args(argv)
    if args.worlds < 2:
        parser.error(f"--worlds={args.worlds} must be >= 2 (the probe trains and tests on "
                     "different worlds)")
    from agent_mpo.process_settings import limit_blas_threads
    limit_blas_threads()
    episodes = play(args.path, args.worlds, args.first_seed)
    result = probe(episodes)
    result["scores"] = [e["score"] for e in episodes]
    result["command"] = "python benchmarks/cycle_probe.py " + " ".join(
        argv if argv is not None else sys.argv[1:])
    for name in ("state", "lidar", "constant"):
        print(f"{name:8s}: next-goal bearing error " + ", ".join(
            f"{phase.replace('_', ' ')} {r['mean_error_degrees']:.1f} deg ({r['steps']} steps)"
            for phase, r in result[name].items() if r["mean_error_degrees"] is not None))
    for name, phases in result["recent_goals"].items():
        print(f"{name:8s}: colours of the last {RECENT_GOALS} entries (most recent first) "
              "right " + ", ".join(
                  f"{phase.replace('_', ' ')} " + " / ".join(
                      "-" if a is None else f"{a:.0%}" for a in r["accuracy"])
                  for phase, r in phases.items()))
    if args.out:
        with open(args.out + ".tmp", "w") as f:
            json.dump(result, f, indent=1)
        os.replace(args.out + ".tmp", args.out)
        print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
