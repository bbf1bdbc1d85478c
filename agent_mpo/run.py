"""Train the MEDAL agent: `python agent_mpo/run.py [--preset cpu] [--steps N] [--logdir DIR]`.

The embedded default runs everything in one process on one machine: an actor thread
steps the environment and writes sequences into replay while a learner thread trains
on them, so acting and learning overlap on the two cores (the actor acts in NumPy with
one BLAS thread, about one core; the learner's XLA computations take the rest). The main
thread shows progress, logs scalars (TensorBoard and JSONL under --logdir), checkpoints every
--checkpoint-every seconds and on Ctrl-C, and a run whose --logdir holds a checkpoint
resumes from it. Replay is not checkpointed: a resumed run refills it.

Training tasks come from the orchestrator (agent_mpo.adr): a parameter set is kept for
config.episodes_per_task episodes, then the three training-CT episodes run with the
current policy and a new set is drawn (ADR, DR or fixed for the ADR ablations; the
preset's task otherwise). Its state (ADR ranges and queues) is checkpointed with the rest.
`--distributed ray` runs the same pieces as Ray actors (agent_mpo.distributed). Both
build the agent with agent_mpo.builder and share their driver's pieces (score window, log
row, log and checkpoint timing, progress text: agent_mpo.driver).

Read top to bottom: the command line (parse_args, main), the run's configuration and
logdir, the embedded run (train_embedded: the main thread's loop), its shared state
(Training) and its two threads (act, learn).
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import os
import queue
import signal
import sys
import threading
import time

if __package__ in (None, ""):  # `python agent_mpo/run.py` from the repository root
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax

from agent_mpo import builder, checkpoint, driver
from agent_mpo.acting_loop import training_worlds
from agent_mpo.process_settings import apply_xla_flags, limit_blas_threads
from agent_mpo.adr import Orchestrator
from agent_mpo.config import (ALL_ABLATIONS, CONFIG_CHANGES, PRESETS, RESUME_CHANGEABLE,
                              MPOConfig, get_config, parse_overrides)
from agent_mpo.scalar_log import ScalarLog


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].split(": ", 1)[1])
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS),
                        help="hyperparameters: 'paper' (the appendix table), 'cpu' (sized for "
                             "a 2-core machine), 'smoke' (seconds, for tests)")
    parser.add_argument("--steps", type=int, default=1_000_000,
                        help="environment steps to train for in total (a resumed run counts "
                             "the steps before it)")
    parser.add_argument("--logdir", default="runs/medal",
                        help="where scalars, the JSONL log and checkpoints go; resumes from "
                             "the newest good checkpoint found there")
    parser.add_argument("--task", default=None,
                        help="goalcycle task name (default: the preset's, four_goals in a "
                             "16 m world with the bot and probabilistic dropout)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the networks and the tasks")
    parser.add_argument("--ablation", default="MEDAL", choices=sorted(ALL_ABLATIONS),
                        help="the paper's ablations: M(emory) E(xpert) D(ropout) AL (attention "
                             "loss), a '-' removes one; MEDAL-ADR trains with automatic domain "
                             "randomisation, MEDAL--DR uniform over ADR's ranges, MEDAL--- at "
                             "their end points (these three on five_goals by default)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="overrides one field of the preset's configuration (repeatable; "
                             "e.g. --set epsilon=0.1 --set task.world_size=12); a resumed "
                             "run keeps the configuration it was saved with but for the "
                             "learner's schedule (config.RESUME_CHANGEABLE, e.g. --set "
                             "unroll_length=120), which it records in config_changes.jsonl")
    parser.add_argument("--checkpoint-every", type=float, default=300.0,
                        help="seconds between checkpoints")
    parser.add_argument("--log-every", type=float, default=10.0, help="seconds between log rows")
    parser.add_argument("--distributed", default="none", choices=["none", "ray"],
                        help="'none': the embedded single-process default; 'ray': environment "
                             "workers, replay, learner and orchestrator as Ray actors")
    parser.add_argument("--num-actors", type=int, default=2,
                        help="with --distributed ray: environment worker actors")
    parser.add_argument("--envs-per-actor", type=int, default=None,
                        help="worlds the actor thread (or each Ray worker) steps together, "
                             "their decisions one batched network step (default: the "
                             "preset's envs_per_actor)")
    parser.add_argument("--ray-address", default=None,
                        help="with --distributed ray: an existing cluster's address (default: "
                             "start Ray on this machine, listening on localhost only)")
    parser.add_argument("--num-cpus", type=int, default=None,
                        help="with --distributed ray on this machine: CPUs Ray may use "
                             "(default: all)")
    parser.add_argument("--expert-checkpoint", default=None, metavar="PATH",
                        help="a trained agent (checkpoint file, logdir or exported agent) "
                             "as the expert: it "
                             "drives the first co-player of every training world on its own "
                             "observations (agent_mpo.expert_coplayer), so this run is a "
                             "second generation taught by the first; the other co-players and "
                             "the training-CT episodes keep the task's bots")
    parser.add_argument("--warm-start", default=None, metavar="PATH",
                        help="a new logdir starts from this checkpoint (file or logdir) "
                             "instead of from scratch: its learner state (networks, "
                             "optimisers, duals) and its step counts, with this run's own "
                             "configuration and task; or from an exported agent "
                             "(agent_mpo.export, its file or folder: its networks, duals "
                             "and step counts, fresh optimiser moments), with this run's own "
                             "configuration and task (the networks' shapes must match) and a "
                             "fresh orchestrator; recorded in warm_start.json. A staged "
                             "curriculum by hand: e.g. four_goals, then five_goals in 20 m")
    parser.add_argument("--export-to", default=None, metavar="FOLDER",
                        help="with every checkpoint, also write its export (agent_mpo.export: "
                             "FOLDER/agent.safetensors, 5.7 MB against the checkpoint's 22.8) "
                             "there: what a run that moves to another machine commits, to go "
                             "on with --warm-start FOLDER (embedded runs only)")
    args = parser.parse_args(argv)
    if args.export_to is not None and args.distributed != "none":
        parser.error("--export-to is taken by the embedded run only (--distributed none)")
    if args.warm_start is not None and not os.path.exists(args.warm_start):
        parser.error(f"--warm-start {args.warm_start!r}: no such file or folder; expected "
                     "an agent checkpoint file, a training logdir or an exported agent")
    if args.expert_checkpoint is not None:
        if not os.path.exists(args.expert_checkpoint):
            parser.error(f"--expert-checkpoint {args.expert_checkpoint!r}: no such file or "
                         "folder; expected an agent checkpoint file, a training logdir or "
                         "an exported agent")
        if args.distributed != "none":
            parser.error("--expert-checkpoint is taken by the embedded run only "
                         "(--distributed none)")
    for name in ("steps", "num_actors", "envs_per_actor"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= 1")
    if args.num_cpus is not None and args.num_cpus < 1:
        parser.error(f"--num-cpus={args.num_cpus} must be >= 1")
    if args.seed < 0:
        parser.error(f"--seed={args.seed} must be >= 0")
    try:  # a bad override fails here, before anything is written, a task parameter too
        args.config = requested_config(args)
        from goalcycle_suite import suite
        suite.task_params(args.config.task, **args.config.task_kwargs())
        if args.config.show_then_leave_share > 0:   # the step must lie in the episode
            suite.task_params(args.config.task, **{
                **args.config.task_kwargs(), "dropout": "half",
                "dropout_step": args.config.show_then_leave_step})
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    return args


def requested_config(args) -> MPOConfig:
    """The configuration the command line asks for: the preset and ablation, --task, the
    --set overrides and --envs-per-actor (before a resumed run's saved one replaces it)."""
    config = get_config(args.preset, args.ablation)
    if args.task:
        config = config.replace(task=args.task)
    config = config.replace(**parse_overrides(args.overrides, config))
    if args.envs_per_actor is not None:
        config = config.replace(envs_per_actor=args.envs_per_actor)
    return config


def main(argv=None) -> int:
    args = parse_args(argv)
    apply_xla_flags()  # before the first JAX computation of this process
    stop_on_sigterm()
    try:
        config = resolve_config(args)
    except ValueError as error:  # a change the saved run cannot take; nothing was written
        print(f"run.py: error: {error}", file=sys.stderr)
        return 2
    if args.distributed == "ray":
        from agent_mpo.distributed import train_distributed
        try:
            return train_distributed(args, config)
        except checkpoint.CheckpointError as error:  # a warm start whose networks do not fit
            print(f"run.py: error: {error}", file=sys.stderr)
            return 2

    limit_blas_threads()
    make_env = None
    if args.expert_checkpoint is not None:
        make_env = expert_training_env(args.expert_checkpoint)
        with open(os.path.join(args.logdir, "expert.json"), "w") as f:
            json.dump({"expert_checkpoint": os.path.abspath(args.expert_checkpoint)}, f)
        print(f"expert: the agent of {args.expert_checkpoint} drives the first co-player")
    try:
        return train_embedded(config, args.logdir, args.steps, seed=args.seed,
                              log_every=args.log_every, checkpoint_every=args.checkpoint_every,
                              make_env=make_env, warm_start=args.warm_start,
                              export_to=args.export_to)
    except checkpoint.CheckpointError as error:  # a warm start whose networks do not fit
        print(f"run.py: error: {error}", file=sys.stderr)
        return 2


def resolve_config(args) -> MPOConfig:
    """The run's configuration: the preset and ablation, or the one saved in --logdir
    (with the --set changes a resumed run may take)."""
    return prepare_logdir(args.config, args.logdir, args.overrides)


def prepare_logdir(config: MPOConfig, logdir: str, overrides: list[str] = ()) -> MPOConfig:
    """Writes `config` to logdir/config.json, or the configuration of the run the logdir
    already holds, resumed as saved but for the `overrides` (--set KEY=VALUE) that
    config.RESUME_CHANGEABLE allows; returns the one to train with. A resume that changes
    something appends {"env_steps", "changes": {key: [old, new]}} to logdir/
    config_changes.jsonl; one that asks to change anything else raises ValueError."""
    metadata = checkpoint.latest_metadata(logdir)
    if metadata is not None:
        saved = metadata["config"]
        changes = {key: value for key, value in parse_overrides(list(overrides), saved).items()
                   if getattr(saved, key) != value}
        refused = sorted(set(changes) - RESUME_CHANGEABLE)
        if refused:
            raise ValueError(
                f"--set {', '.join(refused)}: {logdir} holds a run saved with "
                + ", ".join(f"{key}={getattr(saved, key)!r}" for key in refused)
                + "; a resumed run keeps its configuration but for "
                + ", ".join(sorted(RESUME_CHANGEABLE)) + " (start a new logdir instead)")
        penalty = changes.get("action_penalty_epsilon")
        if penalty is not None and (penalty > 0) != (saved.action_penalty_epsilon > 0):
            raise ValueError(
                f"--set action_penalty_epsilon={penalty!r}: {logdir} holds a run saved with "
                f"action_penalty_epsilon={saved.action_penalty_epsilon!r}; a resumed run may "
                "change the action penalty's bound but not turn the penalty on or off "
                "(start a new logdir instead)")
        # How many worlds act together is chosen per launch, as the number of Ray workers is.
        launch = {"task": config.task, "envs_per_actor": config.envs_per_actor}
        if saved.replace(**launch, **changes) != config:
            print(f"note: {logdir} holds a run with another configuration; resuming it as "
                  "saved" + (" but for the changes below" if changes else ""))
        config = saved.replace(envs_per_actor=config.envs_per_actor, **changes)
        if changes:
            record = {"env_steps": int(metadata["counters"].get("env_steps", 0)),
                      "changes": {key: [_jsonable(getattr(saved, key)), _jsonable(value)]
                                  for key, value in sorted(changes.items())}}
            print("resuming with " + ", ".join(f"{key} {old} -> {new}" for key, (old, new)
                                                in record["changes"].items())
                  + f" from {record['env_steps']:,} environment steps on ({CONFIG_CHANGES})")
            with open(os.path.join(logdir, CONFIG_CHANGES), "a") as f:
                f.write(json.dumps(record) + "\n")
                f.flush()
                os.fsync(f.fileno())
    os.makedirs(logdir, exist_ok=True)
    tmp = os.path.join(logdir, "config.json.tmp")
    with open(tmp, "w") as f:
        json.dump(config.to_json(), f, indent=2)
    os.replace(tmp, os.path.join(logdir, "config.json"))
    return config


def _jsonable(value):
    return list(value) if isinstance(value, tuple) else value


def expert_training_env(path: str):
    """`make_env(config, assignment)` for train_embedded: the suite's training world with
    the agent of checkpoint `path` driving the first co-player (the expert) on its own
    observations; the other co-players are the task's own. Worlds without co-players
    (the -E ablation) are left alone. The checkpoint is loaded once, here."""
    from agent_mpo import CheckpointActors
    from goalcycle_suite import suite
    from goalcycle_suite.coplayers import ActorCoPlayer, default_coplayers
    actors = CheckpointActors(path, deterministic=True)

    def make_env(config: MPOConfig, assignment):
        kwargs = {"random": assignment.world_seed, **assignment.task_kwargs}
        params = suite.task_params(config.task, **assignment.task_kwargs)
        if params.coplayer == "bot":
            kwargs["coplayer_controllers"] = [ActorCoPlayer(actors)] + list(
                default_coplayers(params)[1:])
        return suite.load("goalcycle", config.task, task_kwargs=kwargs)

    return make_env


def train_embedded(config: MPOConfig, logdir: str, steps: int, seed: int = 0,
                   log_every: float = 10.0, checkpoint_every: float = 300.0,
                   make_env=None, warm_start: str | None = None,
                   export_to: str | None = None) -> int:
    """The embedded run: actor and learner threads until `steps` environment steps in
    all (resuming from logdir's newest good checkpoint), logging and checkpointing from
    this thread. `config` is the one prepare_logdir returned for logdir; `make_env`
    optionally replaces the training worlds (agent_mpo.acting_loop.TrainingWorld);
    `warm_start` (checkpoint.restore) starts a new logdir from another run's checkpoint
    or exported agent; `export_to` (a folder) gets the export (agent_mpo.export) of every
    checkpoint written."""
    training = Training(config, logdir, seed, warm_start, export_to)
    log = ScalarLog(logdir)
    threads = [threading.Thread(target=act, args=(training, seed, steps, make_env),
                                name="actor", daemon=True),
               threading.Thread(target=learn, args=(training,), name="learner", daemon=True)]
    for thread in threads:
        thread.start()

    clock = driver.Clock(training.counters["env_steps"], log_every, checkpoint_every)
    wall_before = training.counters.get("wall_seconds", 0.0)  # earlier sessions' training time
    bar = driver.progress_bar(steps, clock.start_steps)
    try:
        # The actor thread ends at the step budget, after the last finished set's CT; the
        # pass that sees it ended writes the last row.
        finished = False
        while not finished:
            time.sleep(0.5)
            finished = training.stop.is_set() or not threads[0].is_alive()
            done = training.counters["env_steps"]
            metrics = {k: float(v) for k, v in training.learner.last_metrics.items()}
            score, seen = training.window.score(), training.window.coplayer_seen()
            orchestrator = training.orchestrator_scalars
            moved = []
            while not training.moved_boundaries.empty():
                moved.append(training.moved_boundaries.get())
            driver.show_progress(bar, done, score, orchestrator, training.learner.steps, metrics)
            now = time.time()
            with training.lock:
                training.counters["wall_seconds"] = wall_before + now - clock.start_time
            if clock.log_due(now, force=bool(moved) or finished):
                log.write(driver.log_row(
                    done, training.learner.steps, training.counters["episodes"], score, seen,
                    clock.steps_per_second(done, now), metrics, orchestrator, moved,
                    before_metrics={"wall_seconds": training.counters["wall_seconds"]}))
            if clock.checkpoint_due(now):
                training.save()
    except KeyboardInterrupt:
        print("\ninterrupted: saving a checkpoint")
    finally:
        training.stop.set()
        _report_if_stuck(45.0)
        for thread in threads:
            thread.join(timeout=60)
        bar.close()
        path = training.save()
        faulthandler.cancel_dump_traceback_later()
        print(f"checkpoint: {path}", flush=True)
        log.close()
    if training.errors:
        raise training.errors[0]
    return 0


class Training:
    """The shared state of one embedded run: replay, learner, counters and stop flag. It is
    also the acting loop's Progress and Orchestrator (thread-safe, under `lock`)."""

    def __init__(self, config: MPOConfig, logdir: str, seed: int,
                 warm_start: str | None = None, export_to: str | None = None):
        self.config = config
        self.logdir = logdir
        self.export_to = export_to
        self.networks = builder.make_networks(config)
        self.replay = builder.make_replay(config, seed)
        self.rate_limiter = builder.make_rate_limiter(config)
        state, self.counters, saved_orchestrator = builder.restore_or_init(
            self.networks, logdir, seed, warm_start)
        self.orchestrator = Orchestrator(config, seed)
        if saved_orchestrator is not None:
            self.orchestrator.load_state_dict(saved_orchestrator)
        self.learner = builder.make_learner(self.networks, self.replay, state, seed)
        self.stop = threading.Event()
        self.lock = threading.Lock()        # counters and scores (the actor, every step)
        self.state_lock = threading.Lock()  # the learner's state (a step vs a checkpoint)
        self.window = driver.ScoreWindow()  # the last episodes' scores, read by the main thread
        # What the main thread shows and logs, handed over without it taking a lock: a
        # KeyboardInterrupt between a lock's acquire and its `with` body can leave the lock
        # held (CPython bpo-29988), and the actor thread would then wait for it forever.
        self.orchestrator_scalars = self.orchestrator.scalars()  # replaced, never mutated
        self.moved_boundaries: queue.SimpleQueue = queue.SimpleQueue()  # ADR updates to log
        self.errors: list[BaseException] = []

    def save(self) -> str:
        with self.state_lock, self.lock:
            counters = {**self.counters, "orchestrator": self.orchestrator.state_dict()}
            # Copied to host under the lock: the next update donates the device buffers.
            state = jax.device_get(self.learner.state)
        path = checkpoint.save(self.logdir, state, self.config, counters)
        if self.export_to is not None:  # the small file a run can be committed as
            from agent_mpo import export
            export.write(os.path.join(self.export_to, export.FILE), state, self.config,
                         counters, source=path)
        return path

    # ---- the acting loop's Progress and Orchestrator (agent_mpo.acting_loop) ----------

    def stop_requested(self) -> bool:
        return self.stop.is_set()

    def count_step(self) -> None:
        with self.lock:
            self.counters["env_steps"] += 1

    def count_episode(self, score: float, coplayer_in_lidar: float) -> None:
        with self.lock:
            self.counters["episodes"] += 1
            self.window.add([score], [coplayer_in_lidar])

    def count_ct_step(self) -> None:
        with self.lock:
            self.counters["ct_steps"] += 1

    def next_assignment(self):
        with self.lock:
            assignment = self.orchestrator.next_assignment(self.counters["env_steps"])
            self.orchestrator_scalars = self.orchestrator.scalars()
        return assignment

    def report(self, assignment, ct) -> dict:
        with self.lock:
            moved = self.orchestrator.report(assignment, ct)
            self.orchestrator_scalars = self.orchestrator.scalars()
        if moved:
            self.moved_boundaries.put(moved)
        return moved


def act(training: Training, seed: int, total_steps: int, make_env=None) -> None:
    """The actor thread: the acting loop in config.envs_per_actor worlds until --steps
    (the last episodes stop at the step budget), taking the learner's parameters every
    100 steps and waiting while the learner is behind config.samples_per_insert."""
    try:
        config = training.config
        # World k's actor is seeded seed + k: one world acts as the single-world run did.
        worlds = training_worlds(
            config, lambda k: builder.make_actor(
                training.networks, training.learner.get_variables,
                adder=builder.make_adder(training.replay, config), seed=seed + k),
            orchestrator=training, progress=training,
            # The training-CT episodes use the current policy as it acts in training.
            make_ct_actor=lambda assignment: builder.make_actor(
                training.networks, training.learner.get_variables(), seed=seed),
            make_env=make_env)
        refresh_rounds = max(1, driver.PARAMETER_REFRESH_STEPS // config.envs_per_actor)
        limiter, replay = training.rate_limiter, training.replay
        rounds = 0
        try:
            while not training.stop.is_set() and training.counters["env_steps"] < total_steps:
                if not limiter.can_insert(len(replay), replay.inserted):
                    time.sleep(0.002)  # the learner is behind samples_per_insert
                    continue
                worlds.step()
                rounds += 1
                if rounds % refresh_rounds == 0:
                    worlds.update()
        finally:
            worlds.close()
    except BaseException as e:  # surfaced by the main thread
        training.errors.append(e)
        training.stop.set()


def learn(training: Training) -> None:
    """The learner thread: wait for data, then update as fast as replay allows."""
    try:
        config = training.config
        limiter, replay = training.rate_limiter, training.replay
        while not training.stop.is_set():
            if not limiter.can_sample(len(replay), replay.inserted, config.batch_size):
                time.sleep(0.01)  # not enough data yet, or ahead of the actor
                continue
            with training.state_lock:
                training.learner.step()
            limiter.sampled += config.batch_size
            if training.learner.steps % config.param_sync_period == 0:
                training.learner.publish()
    except BaseException as e:
        training.errors.append(e)
        training.stop.set()


def stop_on_sigterm() -> None:
    """`kill` (SIGTERM) stops a run as Ctrl-C does, with a final checkpoint."""
    def handler(signum, frame):
        raise KeyboardInterrupt
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)
        # Ctrl-C must reach the run even when it was started from a process that ignores
        # or blocks SIGINT (a background job of a script; both are inherited through exec).
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


def _report_if_stuck(seconds: float) -> None:
    """A shutdown that takes this long is stuck: print every thread's stack to the
    process's stderr then (and go on waiting). Not available without a real stderr."""
    try:
        faulthandler.dump_traceback_later(seconds, exit=False, file=sys.__stderr__)
    except (AttributeError, ValueError, OSError):  # io.UnsupportedOperation: no fileno
        pass


if __name__ == "__main__":
    sys.exit(main())
