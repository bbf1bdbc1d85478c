"""Distributed training on Ray (agent_mpo.distributed): `run.py --distributed ray`.

A MEDAL-ADR run with 2 environment workers starts in a subprocess with its own local Ray
(temporary files under the logdir, every socket on 127.0.0.1) and is stopped by SIGTERM,
which checkpoints it (ADR state included). That run is then resumed in this process on a
Ray session shared by the module (started by distributed.init_ray as run.py would), with
one environment worker killed mid-run, and finally resumed once more by the embedded mode.
The actors share this session's JAX compilation cache (JAX_COMPILATION_CACHE_DIR): the
first run's learner and workers compile while the others start, later runs load.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import pytest

ray = pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")  # which processes listen where

pytestmark = pytest.mark.ray  # Ray clusters and subprocess runs: CI runs them, `-m "not ray"` skips

import jax

from agent_mpo import checkpoint, distributed, ray_cluster, run
from agent_mpo.adr import Orchestrator
from agent_mpo.config import get_config
from agent_mpo.learner import init_state
from agent_mpo.networks import Networks

REPO = pathlib.Path(__file__).resolve().parents[2]
ADR = get_config("smoke", "MEDAL-ADR")
ROW_KEYS = {"env_steps", "learner_steps", "episodes", "score", "steps_per_second",
            "task_sets", "worker_restarts"}


def read_rows(logdir):
    path = os.path.join(logdir, "log.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def latest(logdir, config=ADR):
    template = jax.eval_shape(lambda k: init_state(Networks(config, 5), k),
                              jax.random.PRNGKey(0))
    found = checkpoint.load_latest(str(logdir), template)
    assert found is not None, f"no checkpoint in {logdir}"
    return found  # path, state, config, counters


def short_dir(prefix):
    """A folder with a short path (Ray's socket paths must stay under 107 bytes)."""
    path = tempfile.mkdtemp(prefix=prefix, dir="/tmp")
    return pathlib.Path(path)


# ---- without Ray running ------------------------------------------------------------------

def test_cpu_budget_and_temp_folder_rules(tmp_path):
    with pytest.raises(ValueError, match=r"--num-cpus=2 .*3 CPUs.*--num-cpus >= 3"):
        distributed.local_num_cpus(2, num_actors=2)
    assert distributed.local_num_cpus(5, num_actors=2) == (5, None)
    cpus, note = distributed.local_num_cpus(None, num_actors=64)
    assert cpus == 65 and "share the cores" in note

    short = short_dir("gc_t_")
    try:
        path, note = distributed.ray_temp_dir(str(short))
        assert path == str(short / "ray") and note is None and os.path.isdir(path)
    finally:
        shutil.rmtree(short)
    deep = tmp_path / ("d" * 80)
    path, note = distributed.ray_temp_dir(str(deep))
    try:
        assert path.startswith("/tmp/goalcycle_ray_") and os.path.isdir(path)
        assert "too long" in note and path in note
        assert os.path.realpath(deep / "ray") == os.path.realpath(path)  # linked from the logdir
        assert len(path) + ray_cluster.SOCKET_PATH_SUFFIX <= ray_cluster.UNIX_SOCKET_LIMIT
    finally:
        shutil.rmtree(path)
    with pytest.raises(SystemExit):
        run.parse_args(["--distributed", "ray", "--num-actors", "0"])


def test_restarted_workers_act_with_other_seeds():
    seeds = {distributed.worker_seed(0, index, incarnation, slot)
             for index in range(3) for incarnation in range(3) for slot in range(2)}
    assert len(seeds) == 18
    assert distributed.worker_seed(0, 1, 0, 0) == distributed.worker_seed(0, 1, 0, 0)
    assert distributed.worker_seed(0, 1, 0, 0) != distributed.worker_seed(1, 1, 0, 0)


# ---- run.py in a subprocess: its own Ray, local-only sockets, SIGTERM ------------------------

def _listening(processes):
    addresses = []
    for p in processes:
        try:
            addresses += [c.laddr for c in p.net_connections("inet")
                          if c.status == psutil.CONN_LISTEN]
        except psutil.NoSuchProcess:
            pass
    return addresses


@pytest.fixture(scope="module")
def sigterm_run(jax_compilation_cache):
    """A MEDAL-ADR run with 2 workers, stopped by SIGTERM once it has trained and
    reported training CT; what it showed while running, and its logdir."""
    logdir = short_dir("gc_rs_")
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": jax_compilation_cache,
           "MUJOCO_GL": "osmesa",
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}
    proc = subprocess.Popen(
        [sys.executable, "agent_mpo/run.py", "--distributed", "ray", "--num-actors", "2",
         "--num-cpus", "3", "--preset", "smoke", "--ablation", "MEDAL-ADR",
         "--steps", "10000000", "--logdir", str(logdir), "--log-every", "0.5", "--seed", "2"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = {}
    try:
        deadline = time.time() + 180
        rows = []
        while time.time() < deadline and proc.poll() is None:
            rows = read_rows(logdir)
            if rows and rows[-1]["task_sets"] >= 2 and rows[-1]["learner_steps"] > 0:
                break
            time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        assert rows and rows[-1]["task_sets"] >= 2, f"not trained in time: {rows[-1:]}"
        seen["last_row"] = rows[-1]
        seen["processes"] = psutil.Process(proc.pid).children(recursive=True)
        seen["names"] = {p.name() for p in seen["processes"]}
        seen["listening"] = _listening(seen["processes"])
        seen["sessions"] = list((logdir / "ray").glob("session_*"))
        proc.send_signal(signal.SIGTERM)
        seen["output"] = proc.communicate(timeout=120)[0]
        seen["returncode"] = proc.returncode
        seen["alive"] = psutil.wait_procs(seen["processes"], timeout=20)[1]
        yield logdir, seen
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        shutil.rmtree(logdir, ignore_errors=True)


def test_a_ray_run_listens_on_localhost_only_and_keeps_its_files_in_the_logdir(sigterm_run):
    _, seen = sigterm_run
    assert {"gcs_server", "raylet"} <= seen["names"], seen["names"]
    assert seen["listening"], "no Ray process listens"
    assert all(a.ip in ("127.0.0.1", "::ffff:127.0.0.1", "::1") for a in seen["listening"]), \
        seen["listening"]
    assert seen["sessions"] and (seen["sessions"][0] / "logs").is_dir()
    assert not seen["alive"], f"Ray processes outlived the run: {seen['alive']}"


def test_sigterm_checkpoints_a_two_worker_adr_run(sigterm_run):
    logdir, seen = sigterm_run
    assert seen["returncode"] == 0, seen["output"][-3000:]
    assert "interrupted: saving a checkpoint" in seen["output"]
    rows = read_rows(logdir)
    for row in rows:
        assert ROW_KEYS <= set(row), set(row)
        assert row["worker_restarts"] == 0
    steps = [row["env_steps"] for row in rows]
    assert steps == sorted(steps) and steps[-1] > 0
    assert any(key.startswith("adr/") for key in rows[-1])
    _, state, config, counters = latest(logdir)
    assert config.ablation == "MEDAL-ADR" and int(state.steps) > 0
    assert counters["env_steps"] >= seen["last_row"]["env_steps"]
    assert counters["episodes"] >= seen["last_row"]["episodes"] >= 2
    assert counters["ct_steps"] > 0               # training-CT episodes ran
    orchestrator = counters["orchestrator"]
    assert orchestrator["mode"] == "adr" and orchestrator["reported"] >= 2
    assert orchestrator["issued"] >= orchestrator["reported"]
    restored = Orchestrator(config, 2)            # the ADR state restores
    restored.load_state_dict(orchestrator)
    assert restored.reported == orchestrator["reported"]


# ---- in this process, on one Ray session ----------------------------------------------------

@pytest.fixture(scope="module")
def ray_session():
    temp = short_dir("gc_rt_")
    assert distributed.init_ray(None, num_cpus=4, temp_dir=str(temp))
    yield
    ray.shutdown()
    shutil.rmtree(temp, ignore_errors=True)


def _kill_when(logdir, min_steps, record):
    """Kills environment worker 0 (SIGKILL: a crash) once min_steps are logged, then waits
    for its replacement."""
    deadline = time.time() + 150
    while time.time() < deadline:
        rows = read_rows(logdir)
        if rows and rows[-1]["env_steps"] >= min_steps:
            break
        time.sleep(0.2)
    else:
        return
    handle = ray.get_actor("env_worker_0.0")
    pid = ray.get(handle.pid.remote())
    record["steps"] = read_rows(logdir)[-1]["env_steps"]
    os.kill(pid, signal.SIGKILL)
    record["pid"] = pid
    while time.time() < deadline:
        try:
            record["replacement_pid"] = ray.get(ray.get_actor("env_worker_0.1").pid.remote())
            return
        except (ValueError, ray.exceptions.RayActorError):
            time.sleep(0.2)


@pytest.fixture(scope="module")
def resumed(sigterm_run, ray_session):
    """The SIGTERM'd run resumed for 1,200 more steps by Ray, one worker killed on the way."""
    logdir, _ = sigterm_run
    before = latest(logdir)
    rows_before = len(read_rows(logdir))
    total = before[3]["env_steps"] + 1200
    record = {}
    killer = threading.Thread(target=_kill_when,
                              args=(logdir, before[3]["env_steps"] + 300, record), daemon=True)
    killer.start()
    assert run.main(["--distributed", "ray", "--num-actors", "2", "--preset", "smoke",
                     "--ablation", "MEDAL-ADR", "--steps", str(total), "--logdir", str(logdir),
                     "--log-every", "0.5", "--seed", "2"]) == 0
    killer.join(timeout=10)
    return logdir, before, read_rows(logdir)[rows_before:], latest(logdir), record, total


def test_resuming_a_ray_run_restores_counters_learner_and_adr_state(resumed):
    _, (_, state_before, _, before), rows, (_, state, _, after), _, total = resumed
    assert rows and rows[0]["env_steps"] >= before["env_steps"]   # counting went on
    assert after["env_steps"] == total                            # --steps is exact
    assert after["episodes"] > before["episodes"]
    assert int(state.steps) > int(state_before.steps)             # the learner's state came back
    o_before, o_after = before["orchestrator"], after["orchestrator"]
    assert o_after["reported"] > o_before["reported"] and o_after["issued"] > o_before["issued"]
    assert o_after["seed"] == o_before["seed"]


def test_a_killed_worker_is_replaced_and_training_goes_on(resumed):
    _, _, rows, (_, _, _, counters), record, total = resumed
    assert "pid" in record, "the worker was not killed (too few steps logged in time)"
    assert record.get("replacement_pid") not in (None, record["pid"])
    after = [row for row in rows if row["worker_restarts"] >= 1]
    assert after, "no log row after the restart"
    assert max(row["env_steps"] for row in after) > record["steps"]
    assert all(row["worker_restarts"] <= 1 for row in rows)
    assert counters["env_steps"] == total   # the dead worker's unfinished steps were redone


def test_the_embedded_mode_resumes_a_ray_run(resumed):
    logdir, _, _, (_, state, _, counters), _, total = resumed
    assert run.main(["--preset", "smoke", "--ablation", "MEDAL-ADR", "--seed", "2",
                     "--steps", str(total + 100), "--logdir", str(logdir),
                     "--log-every", "0.5"]) == 0
    _, state_embedded, _, counters_embedded = latest(logdir)
    assert counters_embedded["env_steps"] == total + 100
    assert int(state_embedded.steps) >= int(state.steps)
    assert counters_embedded["orchestrator"]["issued"] > counters["orchestrator"]["issued"]
