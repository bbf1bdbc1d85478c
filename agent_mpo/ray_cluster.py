"""Starting Ray for a training run: on this machine bound to 127.0.0.1, or a cluster.

init_ray() starts Ray locally (every Ray process listening on 127.0.0.1 only, its files
under the run's logdir when the socket paths fit) or connects to a cluster;
local_num_cpus() and cpus_needed() size a local Ray for the actors' stated CPUs;
actor_env() is the environment of an actor's process. agent_mpo.distributed runs the
training on it.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
import warnings

import jax

from agent_mpo import process_settings

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

WORKER_CPUS = 1
LEARNER_CPUS = 1
REPLAY_CPUS = 0
ORCHESTRATOR_CPUS = 0

# Ray's sockets live at <temp>/session_<YYYY-MM-DD_HH-MM-SS_ffffff>_<pid>/sockets/plasma_store
# and a Unix socket path holds at most 107 bytes.
UNIX_SOCKET_LIMIT = 107
SOCKET_PATH_SUFFIX = len("/session_2026-01-01_00-00-00_000000_4194304/sockets/plasma_store")


# ---- Ray start-up --------------------------------------------------------------------------

def ray_temp_dir(logdir: str) -> tuple[str, str | None]:
    """(Ray's temp folder for a run in `logdir`, a note when it could not go under it).

    <logdir>/ray when its socket paths fit; otherwise a fresh folder under /tmp, linked
    from <logdir>/ray where that name is free."""
    wanted = os.path.join(os.path.abspath(logdir), "ray")
    if os.path.islink(wanted):
        os.remove(wanted)  # a link from an earlier run's fallback
    if len(os.fsencode(wanted)) + SOCKET_PATH_SUFFIX <= UNIX_SOCKET_LIMIT:
        os.makedirs(wanted, exist_ok=True)
        return wanted, None
    short = tempfile.mkdtemp(prefix="goalcycle_ray_", dir="/tmp")
    linked = ""
    if not os.path.exists(wanted):
        os.makedirs(os.path.dirname(wanted), exist_ok=True)
        os.symlink(short, wanted)
        linked = f" (linked from {wanted})"
    note = (f"note: {wanted} is too long for Ray's Unix sockets ({len(os.fsencode(wanted))} "
            f"characters; at most {UNIX_SOCKET_LIMIT - SOCKET_PATH_SUFFIX} fit): Ray's temporary "
            f"files and logs go to {short}{linked}")
    return short, note


def _import_ray_loopback_only():
    """Imports ray so that a local start binds 127.0.0.1 only.

    Ray 2.60's gRPC servers (GCS, raylet, object manager, every worker) bind the node's
    IP address, and ray.init(_node_ip_address="127.0.0.1") is resolved to the machine's
    external address; only Ray's single-node mode (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0,
    the default on macOS and Windows) takes 127.0.0.1 as the node's address, and then
    the GCS, raylet, workers, dashboard agent, runtime-env agent and metrics servers all
    listen on 127.0.0.1. The variable is read when ray is imported and inherited by the
    processes ray.init starts."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import ray
    from ray._private import ray_constants
    # Already imported before the variable was set (e.g. by a test): the same switch.
    ray_constants.ENABLE_RAY_CLUSTER = False
    return ray


def _restore_ray_cluster_mode(previous: str | None) -> None:
    """After a local start (its processes have their environment): a later ray.init in
    this process, e.g. to a cluster, behaves as usual again."""
    from ray._private import ray_constants
    if previous is None:
        os.environ.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
    else:
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = previous
    ray_constants.ENABLE_RAY_CLUSTER = ray_constants.env_bool(
        ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR, not ray_constants.IS_WINDOWS_OR_OSX)


def init_ray(address: str | None = None, num_cpus: int | None = None,
             temp_dir: str | None = None) -> bool:
    """Starts Ray on this machine (address None) or connects to a cluster; returns whether
    this call started or connected it (False: Ray was already initialised in this process,
    which is then used as it is and left running).

    A local start: `num_cpus` logical CPUs, no dashboard, log files in `temp_dir` (not
    streamed to the console), every socket on 127.0.0.1, token authentication (Ray 2.60's
    default for local clusters; its token is kept in ~/.ray/auth_token)."""
    if "ray" in sys.modules and sys.modules["ray"].is_initialized():
        return False
    if address is None:
        if temp_dir is not None and not os.path.isabs(temp_dir):
            raise ValueError(f"temp_dir={temp_dir!r} must be an absolute path (Ray's rule)")
        previous = os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")
        ray = _import_ray_loopback_only()
        try:
            with warnings.catch_warnings():
                # Ray starts its processes with fork+exec; JAX's threads are not touched.
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called",
                                        category=RuntimeWarning)
                ray.init(num_cpus=num_cpus, include_dashboard=False, dashboard_host="127.0.0.1",
                         _node_ip_address="127.0.0.1", _temp_dir=temp_dir, log_to_driver=False,
                         logging_level=logging.WARNING,
                         # Our actors have their own environments: idle task workers
                         # started ahead of time would only compete for the cores.
                         _system_config={"enable_worker_prestart": False,
                                         "prestart_worker_first_driver": False})
        finally:
            _restore_ray_cluster_mode(previous)
    else:
        import ray
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING,
                 # The cluster's nodes get this checkout's packages (their Python
                 # dependencies must be installed there).
                 runtime_env={"py_modules": [os.path.join(REPO_ROOT, "agent_mpo"),
                                             os.path.join(REPO_ROOT, "goalcycle_suite")]})
    return True


def cpus_needed(num_actors: int) -> int:
    return num_actors * WORKER_CPUS + LEARNER_CPUS + REPLAY_CPUS + ORCHESTRATOR_CPUS


def local_num_cpus(requested: int | None, num_actors: int) -> tuple[int, str | None]:
    """The logical CPUs a local Ray gets, and a note when that oversubscribes the machine.

    --num-cpus below what the actors state is an error (they would never be scheduled);
    without --num-cpus Ray gets the machine's CPUs or, if fewer, what the actors need."""
    needed = cpus_needed(num_actors)
    if requested is not None:
        if requested < needed:
            raise ValueError(
                f"--num-cpus={requested} is fewer than the {needed} CPUs the actors state "
                f"({num_actors} environment workers x {WORKER_CPUS} + learner {LEARNER_CPUS}); "
                f"allowed: --num-cpus >= {needed}, or fewer --num-actors")
        return requested, None
    machine = os.cpu_count() or 1
    if machine >= needed:
        return machine, None
    return needed, (f"note: {num_actors} environment workers and the learner state {needed} "
                    f"CPUs and this machine has {machine}: Ray is given {needed} logical "
                    "CPUs, and the processes share the cores")


def actor_env(jax_platforms: str | None) -> dict[str, str]:
    """Environment variables for an actor's process."""
    env = {"XLA_FLAGS": os.environ.get("XLA_FLAGS", process_settings.XLA_FLAGS),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa"),
           "PYTHONPATH": os.pathsep.join(
               p for p in (REPO_ROOT, os.environ.get("PYTHONPATH", "")) if p)}
    if jax_platforms is not None:
        env["JAX_PLATFORMS"] = jax_platforms
    cache = jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if cache:  # compiled executables shared with the driver's cache
        env["JAX_COMPILATION_CACHE_DIR"] = cache
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(
            jax.config.jax_persistent_cache_min_compile_time_secs)
    return env
