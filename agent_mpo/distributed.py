"""Distributed training on Ray: `python agent_mpo/run.py --distributed ray --num-actors K`.

The embedded mode's pieces as Ray actors (the paper's "Training framework": Inferrers,
a replay buffer, a Learner and the Orchestrator):

  EnvWorker x K    (1 CPU each) steps --envs-per-actor worlds together (the one acting
                   loop, agent_mpo.acting_loop.TrainingWorlds: batched decisions), acting
                   on CPU with parameters fetched from the learner every
                   driver.PARAMETER_REFRESH_STEPS steps (only when a newer set was published);
                   cuts the experience into sequences (SequenceAdder) and ships them to
                   replay in one batch per chunk; after each parameter set's episodes,
                   runs the three training-CT episodes and reports them to the orchestrator.
  ReplayActor      (0 CPUs) a SequenceReplay, with the learner's side of the rate limit
                   (minimum size, samples per insert: replay.RateLimiter); workers are
                   not held back, unlike the embedded actor.
  LearnerActor     (1 CPU; 1 GPU where the cluster has one) a Learner stepping in its own
                   thread; it keeps PREFETCH_BATCHES sample requests in flight so that it
                   does not wait on round trips to replay, and publishes its parameters
                   every param_sync_period updates (one object-store copy per version).
  OrchestratorActor (0 CPUs) wraps agent_mpo.adr.Orchestrator (task sets, ADR, training
                   CT) and keeps the ADR moves until the driver logs them.

The driver (run.py's process) hands steps out to the workers in chunks (each worker has up
to two chunks queued, so it never idles between them) and counts the steps of finished
chunks only, so `--steps` is exact and the counters match what reached replay. A worker
whose process dies (its chunk fails with RayActorError) is replaced by a new one, seeded
differently; its unfinished chunks' steps are handed out again. The driver shows the
progress bar, writes run.py's log rows (agent_mpo.driver: the score window, the row, the
log and checkpoint timing, the progress text), and checkpoints with checkpoint.save in
the embedded mode's format (so either mode resumes the other's runs). Every actor builds
its part of the agent with agent_mpo.builder, as the embedded run does.

Parameters and batches cross between processes as numpy arrays. Every actor states its
CPUs; every process runs XLA without Eigen's matmul threads (XLA_FLAGS; the learner's
update still runs independent operations in parallel), and environment workers, which act
in NumPy with one BLAS thread (process_settings.limit_blas_threads), run JAX on CPU only
(JAX_PLATFORMS=cpu). Started locally, Ray keeps its temporary files and logs under
<logdir>/ray (a short folder under /tmp, linked from there, when the path is too long for
Unix sockets) and every Ray process listens on 127.0.0.1 only: see agent_mpo.ray_cluster.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import signal
import sys
import threading
import time
import traceback
from typing import Any

import jax
import numpy as np

from agent_mpo import checkpoint, driver
from agent_mpo.config import MPOConfig
from agent_mpo.ray_cluster import (
    LEARNER_CPUS, ORCHESTRATOR_CPUS, REPLAY_CPUS, WORKER_CPUS, actor_env, cpus_needed,
    init_ray, local_num_cpus, ray_temp_dir)

CHUNK_STEPS_PER_ENV = 200       # environment steps per run() call, per environment
QUEUED_CHUNKS = 2               # run() calls queued per worker
PREFETCH_BATCHES = 2            # learner sample requests in flight
MAX_CONSECUTIVE_DEATHS = 3      # a worker that dies this often without a finished chunk stops the run
STOP_TIMEOUT_S = 60.0           # how long shutdown waits for the workers' last chunks

def worker_seed(seed: int, index: int, incarnation: int, slot: int) -> int:
    """The acting seed of one environment slot: a restarted worker (next incarnation)
    samples differently from the one it replaces."""
    return int(np.random.SeedSequence([seed, index, incarnation, slot, 0xD157]).generate_state(1)[0])


# ---- the actors' code (plain classes; ray.remote wraps them in _remote_classes) ---------------

class _Stopped(Exception):
    """A stop request reached a worker or the learner."""


class _Outbox:
    """A SequenceAdder's replay: keeps the sequences until the worker ships them."""

    def __init__(self, length: int):
        self.length = length
        self.sequences: list[dict[str, np.ndarray]] = []
        self.states: list[np.ndarray] = []

    def insert(self, sequence, initial_state) -> None:
        self.sequences.append(sequence)
        self.states.append(np.asarray(initial_state, np.float32))

    def drain(self):
        """(fields stacked as (N, T, ...), states (N, 2, core)), or None if empty."""
        if not self.sequences:
            return None
        out = ({name: np.stack([s[name] for s in self.sequences]) for name in self.sequences[0]},
               np.stack(self.states))
        self.sequences, self.states = [], []
        return out


class ReplayActor:
    """The replay actor: a SequenceReplay with the learner's rate limits."""

    def __init__(self, config_json: dict, seed: int):
        from agent_mpo import builder
        config = MPOConfig.from_json(config_json)
        self._config = config
        self._replay = builder.make_replay(config, seed)
        self._limiter = builder.make_rate_limiter(config)

    def insert(self, fields: dict[str, np.ndarray], states: np.ndarray) -> int:
        for i in range(len(states)):
            self._replay.insert({name: array[i] for name, array in fields.items()}, states[i])
        return len(states)

    def sample(self, batch_size: int):
        """A batch, or None while replay holds fewer than min_replay_size sequences or the
        learner is ahead of samples_per_insert."""
        if not self._limiter.can_sample(len(self._replay), self._replay.inserted, batch_size):
            return None
        self._limiter.sampled += batch_size
        return self._replay.sample(batch_size)

    def stats(self) -> dict[str, int]:
        return {"size": len(self._replay), "inserted": self._replay.inserted,
                "sampled": self._limiter.sampled}


class _ReplayFeed:
    """What the Learner samples from: batches from the replay actor, PREFETCH_BATCHES
    requests in flight so that an update rarely waits for a round trip."""

    def __init__(self, replay, batch_size: int, stop: threading.Event, depth: int = PREFETCH_BATCHES):
        self._replay, self._batch_size, self._stop, self._depth = replay, batch_size, stop, depth
        self._pending: collections.deque = collections.deque()
        self._ready = None
        self._lock = threading.Lock()

    def wait(self) -> bool:
        """Blocks until a batch is at hand; False if the learner was stopped first."""
        import ray
        with self._lock:
            while self._ready is None:
                if self._stop.is_set():
                    return False
                while len(self._pending) < self._depth:
                    self._pending.append(self._replay.sample.remote(self._batch_size))
                ready, _ = ray.wait([self._pending[0]], timeout=0.1)
                if not ready:
                    continue
                result = ray.get(self._pending.popleft())
                if result is None:      # not enough data yet, or rate-limited
                    time.sleep(0.02)
                    continue
                self._ready = result
            return True

    def sample(self, batch_size: int):
        if batch_size != self._batch_size:
            raise ValueError(f"batch_size={batch_size} differs from the feed's {self._batch_size}")
        if not self.wait():
            raise _Stopped
        with self._lock:
            batch, self._ready = self._ready, None
        return batch


class LearnerActor:
    """The learner actor: a Learner stepping in a thread; parameters published as numpy."""

    def __init__(self, config_json: dict, seed: int, state, replay):
        from agent_mpo import builder
        config = MPOConfig.from_json(config_json)
        self._config = config
        networks = builder.make_networks(config)
        self._stop = threading.Event()
        self._feed = _ReplayFeed(replay, config.batch_size, self._stop)
        self._learner = builder.make_learner(
            networks, self._feed, None if state is None else jax.device_put(state), seed)
        self._state_lock = threading.Lock()   # an update vs a state fetch
        self._publish_lock = threading.Lock()
        self._version = 0
        self._put_version, self._put_ref = -1, None
        self._error: str | None = None
        self._thread = threading.Thread(target=self._loop, name="learner", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                if not self._feed.wait():
                    break
                with self._state_lock:
                    self._learner.step()
                if self._learner.steps % self._config.param_sync_period == 0:
                    self._learner.publish()
                    with self._publish_lock:
                        self._version += 1
        except _Stopped:
            pass
        except Exception:  # noqa: BLE001  reported to the driver by status()
            self._error = traceback.format_exc()

    def get_variables(self, known_version: int):
        """None if `known_version` is current, else (version, [ref to numpy parameters])."""
        import ray
        with self._publish_lock:
            if known_version == self._version:
                return None
            if self._put_version != self._version:
                self._put_ref = ray.put(self._learner.get_variables())
                self._put_version = self._version
            return self._version, [self._put_ref]

    def status(self) -> dict[str, Any]:
        if self._error is not None:
            raise RuntimeError(f"the learner failed:\n{self._error}")
        return {"steps": self._learner.steps,
                "metrics": {k: float(v) for k, v in self._learner.last_metrics.items()}}

    def get_state(self):
        """The whole training state as numpy (for checkpoint.save)."""
        with self._state_lock:
            return jax.device_get(self._learner.state)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join(timeout=STOP_TIMEOUT_S)
        return self._learner.steps


class OrchestratorActor:
    """The orchestrator actor: agent_mpo.adr.Orchestrator, plus the ADR moves not yet logged."""

    def __init__(self, config_json: dict, seed: int, state: dict | None):
        from agent_mpo.adr import Orchestrator
        self._orchestrator = Orchestrator(MPOConfig.from_json(config_json), seed)
        if state is not None:
            self._orchestrator.load_state_dict(state)
        self._moved: list[dict] = []
        self._env_steps = 0   # the driver's count, for each set's shaping

    def next_assignment(self):
        return self._orchestrator.next_assignment(self._env_steps)

    def set_env_steps(self, env_steps: int) -> None:
        self._env_steps = int(env_steps)

    def report(self, assignment, ct) -> dict:
        moved = self._orchestrator.report(assignment, ct)
        if moved:
            self._moved.append(moved)
        return moved

    def poll(self) -> tuple[dict[str, float], list[dict]]:
        """(scalars for the log, boundary moves since the last poll)."""
        moved, self._moved = self._moved, []
        return self._orchestrator.scalars(), moved

    def state_dict(self) -> dict:
        return self._orchestrator.state_dict()


class _RemoteOrchestrator:
    """The acting loop's Orchestrator, as calls to the orchestrator actor."""

    def __init__(self, handle):
        self._handle = handle

    def next_assignment(self):
        import ray
        return ray.get(self._handle.next_assignment.remote())

    def report(self, assignment, ct) -> dict:
        import ray
        return ray.get(self._handle.report.remote(assignment, ct))


class _WorkerProgress:
    """The acting loop's Progress in a worker: the counts of the run() chunk in progress,
    which go back to the driver (a world outlives its chunks)."""

    def __init__(self, stop: threading.Event):
        self._stop = stop
        self.new_chunk()

    def new_chunk(self) -> dict[str, Any]:
        self.out = {"steps": 0, "episodes": 0, "scores": [], "coplayer_in_lidar": [],
                    "ct_steps": 0}
        return self.out

    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def count_step(self) -> None:
        self.out["steps"] += 1

    def count_episode(self, score: float, coplayer_in_lidar: float) -> None:
        self.out["episodes"] += 1
        self.out["scores"].append(score)
        self.out["coplayer_in_lidar"].append(coplayer_in_lidar)

    def count_ct_step(self) -> None:
        self.out["ct_steps"] += 1


class EnvWorker:
    """An environment worker actor: steps its worlds (agent_mpo.acting_loop) in turn, in
    run() chunks."""

    def __init__(self, config_json: dict, seed: int, index: int, incarnation: int,
                 replay, learner, orchestrator):
        import ray

        from agent_mpo import builder
        from agent_mpo.acting_loop import training_worlds
        from agent_mpo.process_settings import limit_blas_threads
        limit_blas_threads()  # this worker's own process
        self._config = config = MPOConfig.from_json(config_json)
        self._replay, self._learner = replay, learner
        self._networks = builder.make_networks(config)
        self._stop = threading.Event()
        self._seed, self._index, self._incarnation = seed, index, incarnation
        version, (ref,) = ray.get(learner.get_variables.remote(-1))
        self._version, self._params = version, ray.get(ref)
        self._variables_request = None
        self._outbox = _Outbox(config.sequence_length)
        self._progress = _WorkerProgress(self._stop)
        remote_orchestrator = _RemoteOrchestrator(orchestrator)
        self._worlds = training_worlds(
            config, lambda slot: builder.make_actor(
                self._networks, lambda: self._params,
                adder=builder.make_adder(self._outbox, config),
                seed=worker_seed(seed, index, incarnation, slot)),
            remote_orchestrator, self._progress, self._make_ct_actor)
        self._rounds = 0  # this incarnation's steps of all its worlds (for the refresh period)
        self._refresh_rounds = max(1, driver.PARAMETER_REFRESH_STEPS // config.envs_per_actor)

    def _make_ct_actor(self, assignment):
        from agent_mpo import builder
        seed = worker_seed(self._seed, self._index, self._incarnation, 1000 + assignment.index)
        return builder.make_actor(self._networks, self._params, seed=seed)

    def pid(self) -> int:
        return os.getpid()

    def stop(self) -> None:
        """Makes the running chunk return early (a training-CT episode is abandoned)."""
        self._stop.set()

    def _refresh(self) -> None:
        """Swaps in the learner's newest parameters if a check has come back."""
        import ray
        if self._variables_request is None:
            self._variables_request = self._learner.get_variables.remote(self._version)
            return
        ready, _ = ray.wait([self._variables_request], timeout=0)
        if not ready:
            return
        result, self._variables_request = ray.get(self._variables_request), None
        if result is not None:
            version, (ref,) = result
            self._params, self._version = ray.get(ref), version
            self._worlds.update()

    def run(self, steps: int) -> dict[str, Any]:
        """`steps` training steps (fewer if stopped) over the worlds in turn, the training
        CT of every parameter set finished on the way; ships the sequences before
        returning, so that the steps counted match the data in replay."""
        import ray
        out = self._progress.new_chunk()
        try:
            while out["steps"] < steps and not self._stop.is_set():
                self._worlds.step()  # one step of each world
                self._rounds += 1
                if self._rounds % self._refresh_rounds == 0:
                    self._refresh()
        finally:
            shipment = self._outbox.drain()
            if shipment is not None:
                ray.get(self._replay.insert.remote(*shipment))
        return out


def _remote_classes():
    """The Ray actor classes (built after ray is imported, with their resources)."""
    import ray
    worker = ray.remote(num_cpus=WORKER_CPUS, max_restarts=0,
                        concurrency_groups={"control": 1})(_with_control_group(EnvWorker))
    replay = ray.remote(num_cpus=REPLAY_CPUS, max_restarts=0)(ReplayActor)
    learner = ray.remote(num_cpus=LEARNER_CPUS, max_restarts=0)(LearnerActor)
    orchestrator = ray.remote(num_cpus=ORCHESTRATOR_CPUS, max_restarts=0)(OrchestratorActor)
    return worker, replay, learner, orchestrator


def _with_control_group(cls):
    """EnvWorker whose stop() and pid() run beside a running chunk (their own thread)."""
    import ray

    class ControlledEnvWorker(cls):
        @ray.method(concurrency_group="control")
        def stop(self):
            return super().stop()

        @ray.method(concurrency_group="control")
        def pid(self):
            return super().pid()

    ControlledEnvWorker.__name__ = ControlledEnvWorker.__qualname__ = "EnvWorker"
    return ControlledEnvWorker


# ---- the driver ----------------------------------------------------------------------------

@dataclasses.dataclass(eq=False)   # compared by identity
class _WorkerHandle:
    index: int
    incarnation: int
    handle: Any
    pending: dict = dataclasses.field(default_factory=dict)   # run() ref -> steps granted
    deaths: int = 0   # in a row, without a finished chunk


class _Cluster:
    """The driver's view of the actors; starts, restarts and stops them."""

    def __init__(self, config: MPOConfig, args, state, orchestrator_state):
        import ray
        self._ray = ray
        self.config, self.args = config, args
        self.config_json = config.to_json()
        worker_cls, replay_cls, learner_cls, orchestrator_cls = _remote_classes()
        self._worker_cls = worker_cls
        cpu_env = {"runtime_env": {"env_vars": actor_env("cpu")}}
        learner_gpus = 1 if ray.cluster_resources().get("GPU", 0) >= 1 else 0
        self.replay = replay_cls.options(**cpu_env).remote(
            self.config_json, args.seed)
        self.orchestrator = orchestrator_cls.options(**cpu_env).remote(
            self.config_json, args.seed, orchestrator_state)
        self.learner = learner_cls.options(
            num_gpus=learner_gpus,
            runtime_env={"env_vars": actor_env(None if learner_gpus else "cpu")}).remote(
            self.config_json, args.seed, None if state is None else ray.put(state), self.replay)
        self.workers = [self._start_worker(i, 0) for i in range(args.num_actors)]
        self.restarts = 0

    def _start_worker(self, index: int, incarnation: int) -> _WorkerHandle:
        # Named (in the job's namespace) so that a test or an operator can find one.
        handle = self._worker_cls.options(
            name=f"env_worker_{index}.{incarnation}",
            runtime_env={"env_vars": actor_env("cpu")}).remote(
            self.config_json, self.args.seed, index, incarnation,
            self.replay, self.learner, self.orchestrator)
        return _WorkerHandle(index, incarnation, handle)

    def restart(self, worker: _WorkerHandle, error: BaseException) -> _WorkerHandle:
        """A new worker (the next incarnation, seeded differently) for a dead one."""
        deaths = worker.deaths + 1
        if deaths >= MAX_CONSECUTIVE_DEATHS:
            raise RuntimeError(f"environment worker {worker.index} died {deaths} times in a row "
                               f"without finishing a chunk of steps; the last error: {error}")
        self._ray.kill(worker.handle, no_restart=True)
        fresh = self._start_worker(worker.index, worker.incarnation + 1)
        fresh.deaths = deaths
        self.workers = [fresh if w is worker else w for w in self.workers]
        self.restarts += 1
        print(f"\nenvironment worker {worker.index} died ({type(error).__name__}); "
              f"restarted as incarnation {fresh.incarnation}", file=sys.stderr)
        return fresh

    def kill_all(self) -> None:
        for handle in [w.handle for w in self.workers] + [self.learner, self.replay,
                                                          self.orchestrator]:
            try:
                self._ray.kill(handle, no_restart=True)
            except (ValueError, self._ray.exceptions.RayError) as error:  # already gone
                print(f"note: {error}", file=sys.stderr)


def train_distributed(args, config: MPOConfig) -> int:
    """run.py --distributed ray: trains until --steps environment steps; 0 on success."""
    if args.num_actors < 1:
        raise ValueError(f"--num-actors={args.num_actors} must be >= 1")
    from agent_mpo import builder
    # Where the run starts, as the embedded run's: the learner actor builds the state.
    state, counters, orchestrator_state = builder.restore_or_init(
        builder.make_networks(config), args.logdir, args.seed, args.warm_start)
    if counters["env_steps"] >= args.steps:
        print(f"{args.logdir} already holds {counters['env_steps']:,} environment steps "
              f"(--steps={args.steps:,}): nothing to train")
        return 0

    notes = []
    temp_dir = num_cpus = None
    if "ray" in sys.modules and sys.modules["ray"].is_initialized():
        notes.append("note: using the Ray session already initialised in this process "
                     "(--ray-address and --num-cpus do not apply)")
    elif args.ray_address is None:
        num_cpus, note = local_num_cpus(args.num_cpus, args.num_actors)
        notes.append(note)
        temp_dir, note = ray_temp_dir(args.logdir)
        notes.append(note)
    elif args.num_cpus is not None:
        notes.append(f"note: --num-cpus={args.num_cpus} is ignored with --ray-address "
                     "(the cluster's CPUs are what its nodes declared)")
    for note in filter(None, notes):
        print(note)
    # ray.init replaces the SIGTERM handler with sys.exit; run.py's (a checkpoint, as on
    # Ctrl-C) is put back.
    on_sigterm = signal.getsignal(signal.SIGTERM)
    started = init_ray(args.ray_address, num_cpus, temp_dir)
    if threading.current_thread() is threading.main_thread() and on_sigterm is not None:
        signal.signal(signal.SIGTERM, on_sigterm)
    import ray
    available = ray.cluster_resources().get("CPU", 0)
    if available < cpus_needed(args.num_actors):
        print(f"warning: the Ray cluster has {available:g} CPUs and the actors state "
              f"{cpus_needed(args.num_actors)}: some will wait until CPUs are free",
              file=sys.stderr)
    if started and args.ray_address is None:
        print(f"Ray: local, {num_cpus} logical CPUs, listening on 127.0.0.1 only; "
              f"its logs: {temp_dir}")

    from agent_mpo.scalar_log import ScalarLog
    log = ScalarLog(args.logdir)
    bar = driver.progress_bar(args.steps, counters["env_steps"])
    progress = _Progress(counters)
    cluster = None
    errors: list[BaseException] = []
    try:
        cluster = _Cluster(config, args, state, orchestrator_state)
        state = None  # now the learner's
        _drive(cluster, args, progress, log, bar)
    except KeyboardInterrupt:
        print("\ninterrupted: saving a checkpoint")
    except BaseException as e:  # noqa: BLE001  raised below, once the checkpoint is written
        errors.append(e)
    finally:
        bar.close()
        try:
            if cluster is not None:
                path = _shutdown(cluster, args, progress, errors)
                if path is not None:
                    print(f"checkpoint: {path}")
        finally:
            log.close()
            if cluster is not None:
                cluster.kill_all()
            if started:
                ray.shutdown()
    if errors:
        raise errors[0]
    return 0


class _Progress:
    """What the driver counts: finished chunks' steps, episodes, scores."""

    def __init__(self, counters: dict):
        self.counters = counters
        self.window = driver.ScoreWindow()

    def add(self, result: dict) -> None:
        self.counters["env_steps"] += result["steps"]
        self.counters["episodes"] += result["episodes"]
        self.counters["ct_steps"] += result["ct_steps"]
        self.window.add(result["scores"], result["coplayer_in_lidar"])


def _drive(cluster: _Cluster, args, progress: _Progress, log, bar) -> None:
    """The driver's loop: hand out chunks, count finished ones, restart dead workers, log
    and checkpoint, until --steps steps are counted."""
    import ray
    from ray.exceptions import RayActorError, RayTaskError
    counters = progress.counters
    chunk = CHUNK_STEPS_PER_ENV * cluster.config.envs_per_actor
    clock = driver.Clock(counters["env_steps"], args.log_every, args.checkpoint_every)
    learner_steps, metrics, moved = 0, {}, []
    orchestrator, moved_before = ray.get(cluster.orchestrator.poll.remote())
    moved.extend(moved_before)
    polls = None   # the learner's status and the orchestrator's scalars, in flight
    while True:
        outstanding = sum(sum(w.pending.values()) for w in cluster.workers)
        if counters["env_steps"] >= args.steps and not outstanding:
            break
        for worker in cluster.workers:
            while len(worker.pending) < QUEUED_CHUNKS:
                grant = min(chunk, args.steps - counters["env_steps"] - outstanding)
                if grant <= 0:
                    break
                worker.pending[worker.handle.run.remote(grant)] = grant
                outstanding += grant
        owners = {ref: w for w in cluster.workers for ref in w.pending}
        ready = ray.wait(list(owners), num_returns=len(owners), timeout=0.25)[0] if owners else []
        for ref in ready:
            worker = owners[ref]
            if worker not in cluster.workers:   # replaced earlier in this pass
                continue
            worker.pending.pop(ref)
            try:
                result = ray.get(ref)
            except RayActorError as error:
                if isinstance(error, RayTaskError):  # raised by our code (e.g. replay is gone)
                    raise
                cluster.restart(worker, error)       # its process died: a new worker takes over
                continue
            worker.deaths = 0
            progress.add(result)

        if polls is None:
            cluster.orchestrator.set_env_steps.remote(counters["env_steps"])
            polls = [cluster.learner.status.remote(), cluster.orchestrator.poll.remote()]
        elif len(ray.wait(polls, num_returns=2, timeout=0)[0]) == 2:
            status, (orchestrator, new_moves) = ray.get(polls)  # raises if the learner failed
            polls = None
            learner_steps, metrics = status["steps"], status["metrics"]
            moved.extend(new_moves)
        steps = counters["env_steps"]
        score = progress.window.score()
        driver.show_progress(bar, steps, score, orchestrator, learner_steps, metrics,
                             refresh=False)
        now = time.time()
        if clock.log_due(now, force=bool(moved)):
            log.write(driver.log_row(
                steps, learner_steps, counters["episodes"], score,
                progress.window.coplayer_seen(), clock.steps_per_second(steps, now), metrics,
                orchestrator, moved, after_orchestrator={"worker_restarts": cluster.restarts}))
            moved = []
        if clock.checkpoint_due(now):
            _save(cluster, args, counters)
    bar.update(counters["env_steps"] - bar.n)


def _save(cluster: _Cluster, args, counters: dict) -> str:
    import ray
    state, orchestrator = ray.get([cluster.learner.get_state.remote(),
                                   cluster.orchestrator.state_dict.remote()])
    return checkpoint.save(args.logdir, state, cluster.config,
                           {**counters, "orchestrator": orchestrator})


def _shutdown(cluster: _Cluster, args, progress: _Progress, errors: list):
    """Stops the workers (their last chunks counted), then the learner; checkpoints."""
    import ray
    from ray.exceptions import RayActorError, RayTaskError
    for worker in cluster.workers:
        try:
            worker.handle.stop.remote()
        except RayActorError:
            pass
    pending = {ref: w for w in cluster.workers for ref in w.pending}
    deadline = time.time() + STOP_TIMEOUT_S
    while pending and time.time() < deadline:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
        for ref in ready:
            pending.pop(ref)
            try:
                progress.add(ray.get(ref))
            except RayTaskError as error:   # our code failed in that chunk: raised later
                errors.append(error)
            except RayActorError:           # the worker died: its chunk does not count
                pass
    try:
        ray.get(cluster.learner.stop.remote())
        return _save(cluster, args, progress.counters)
    except Exception as error:  # noqa: BLE001  raised by train_distributed afterwards
        errors.append(error)
        print(f"no checkpoint could be written: {error}", file=sys.stderr)
        return None
