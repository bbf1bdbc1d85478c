"""Load on the study server: simulated participants over loopback WebSockets.

    python benchmarks/study_load.py [--participants 16] [--seconds 30] [--task four_goals]
        [--coplayer bot] [--max-playing N] [--server-nice N] [--json results.json]

Starts the real server (`python -m goalcycle_suite.study serve`, uvicorn, on 127.0.0.1
and a free port) with a generated study of one long trial, then connects
`--participants` clients from this process (asyncio, the `websockets` client). Each
says hello, starts its trial and changes its held keys a few times a second, as a
person would, while reading every state. Once all are playing the server's lateness
record is cleared (POST /api/experimenter/stats/reset), and after `--seconds` it is read
(GET /api/experimenter/stats): the lateness of a step is when the server began it minus
when it was due (its world's schedule at 30 steps per second). The clients also count
the states they received. Then the clients leave, the server is stopped with SIGINT and
every participant's recording is read back. Target: p99 lateness under 10 ms with 16
participants. Everything is bounded: each wait has a timeout and the run ends by itself.

The study's `max_playing` is --max-playing (default: as many as --participants, so
that every one plays); participants beyond it are told they wait, and are counted as
waiting, not measured. The banner gives the server's own niceness as the kernel reports
it (it inherits this process's unless --server-nice sets it), and the load average.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TOKEN = "study-load-benchmark"
KEY_SETS = [[], ["w"], ["w", "left"], ["w", "right"], ["left"], ["w", "space"], ["s"],
            ["a"], ["d"], ["w", "up"]]
TARGET_P99_MS = 10.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http(url: str, method: str = "GET", timeout: float = 10.0) -> dict:
    request = urllib.request.Request(url, method=method)
    with urllib.request.urlopen(request, timeout=timeout) as response:
        return json.loads(response.read())


async def sign_up(base: str, attempts: int = 60) -> dict:
    """A new participant; a refused sign-up (HTTP 429: the server lets 30 in at once, 2 a
    second after that) is tried again after its Retry-After, as the page does."""
    import urllib.error
    for _ in range(attempts):
        try:
            return await asyncio.to_thread(http, base + "/api/participants", "POST")
        except urllib.error.HTTPError as error:
            if error.code != 429:
                raise
            await asyncio.sleep(float(error.headers.get("Retry-After", 1)) + random.random())
    raise RuntimeError(f"sign-up refused {attempts} times")


async def participant(base: str, ws_url: str, playing: asyncio.Event, stop: asyncio.Event,
                      counts: dict, ready: list, seed: int, waiting: set) -> None:
    import websockets
    rng = random.Random(seed)
    creds = await sign_up(base)
    async with websockets.connect(ws_url, max_size=1 << 24) as ws:
        await ws.send(json.dumps({"type": "hello", **creds}))
        while True:
            try:
                kind = json.loads(await asyncio.wait_for(ws.recv(), 60 if creds[
                    "participant"] not in waiting else 1))["type"]
            except asyncio.TimeoutError:
                if stop.is_set():
                    return
                continue
            if kind == "waiting":  # beyond the server's max_playing: not measured
                waiting.add(creds["participant"])
            elif kind == "trial":
                if stop.is_set():  # a place freed by those leaving at the end
                    return
                waiting.discard(creds["participant"])
                break
        await ws.send(json.dumps({"type": "start"}))
        ready.append(creds["participant"])
        counts[creds["participant"]] = 0
        next_keys = time.monotonic()
        while not stop.is_set():
            try:
                message = json.loads(await asyncio.wait_for(ws.recv(), 5))
            except asyncio.TimeoutError:
                counts["timeouts"] = counts.get("timeouts", 0) + 1
                continue
            if message["type"] == "state" and playing.is_set():
                counts[creds["participant"]] += 1
            elif message["type"] == "error":
                counts["errors"] = counts.get("errors", 0) + 1
            if time.monotonic() >= next_keys:  # a new key combination 2-5 times a second
                next_keys = time.monotonic() + rng.uniform(0.2, 0.5)
                await ws.send(json.dumps({"type": "keys", "keys": rng.choice(KEY_SETS)}))


async def drive(base: str, ws_url: str, n: int, seconds: float) -> dict:
    playing, stop = asyncio.Event(), asyncio.Event()
    counts: dict = {}
    ready: list = []
    waiting: set = set()
    tasks = [asyncio.create_task(participant(base, ws_url, playing, stop, counts, ready, k,
                                             waiting))
             for k in range(n)]
    deadline = time.monotonic() + 120 + n / 2.0  # sign-ups beyond 30 come 2 a second
    while len(ready) + len(waiting) < n:
        if time.monotonic() > deadline or any(t.done() for t in tasks):
            for t in tasks:
                if t.done() and t.exception():
                    raise t.exception()
            raise RuntimeError(f"only {len(ready)} of {n} participants started "
                               f"({len(waiting)} waiting)")
        await asyncio.sleep(0.1)
    stuck = set(waiting)
    await asyncio.sleep(2.0)  # every world stepping
    await asyncio.to_thread(http, f"{base}/api/experimenter/stats/reset?token={TOKEN}", "POST")
    playing.set()
    started = time.monotonic()
    await asyncio.sleep(seconds)
    stats = await asyncio.to_thread(http, f"{base}/api/experimenter/stats?token={TOKEN}")
    elapsed = time.monotonic() - started
    playing.clear()
    stop.set()
    await asyncio.wait(tasks, timeout=30)
    states = [counts[p] for p in ready]
    return {"stats": stats, "elapsed": elapsed, "states": states, "waiting": len(stuck),
            "errors": counts.get("errors", 0), "timeouts": counts.get("timeouts", 0)}


def run(participants: int, seconds: float, task: str, coplayer: str, out: str,
        nice: int | None = None, max_playing: int | None = None) -> dict:
    length = int((seconds + 60) * 30)  # the trial outlasts the measurement
    study = Path(out) / "load.toml"
    dropout = '\ndropout = "half"' if coplayer != "none" else ""
    cap = participants if max_playing is None else max_playing
    study.write_text(f'[study]\nname = "load"\nmax_playing = {cap}\n[[trials]]\n'
                     f'name = "long"\ntask = "{task}"\ncoplayer = "{coplayer}"{dropout}\n'
                     f'length = {length}\n')
    port = free_port()
    base, ws_url = f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}/ws"
    process = subprocess.Popen(
        [sys.executable, "-m", "goalcycle_suite.study", "serve", os.fspath(study), "--port",
         str(port), "--out", os.fspath(Path(out) / "out")]
        + ([] if nice is None else ["--nice", str(nice)]), cwd=REPO,
        env=dict(os.environ, GOALCYCLE_STUDY_TOKEN=TOKEN), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                http(base + "/api/study", timeout=2)
                break
            except OSError:
                if time.monotonic() > deadline or process.poll() is not None:
                    raise RuntimeError("the server did not start:\n" + (
                        process.stdout.read() if process.poll() is not None else ""))
                time.sleep(0.3)
        server_nice = _niceness(process.pid)
        cpu_before = _cpu_seconds(process.pid)
        result = asyncio.run(drive(base, ws_url, participants, seconds))
        result["server_cpu_seconds"] = _cpu_seconds(process.pid) - cpu_before
        result["server_nice"] = server_nice
        result["load_average"] = os.getloadavg()  # over the run, before the read-back
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=60)
        result["server_exit"] = process.returncode
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    from goalcycle_suite.recording import read_trajectory
    files = sorted((Path(out) / "out" / "load").glob("p*/*.mcap"))
    steps = [read_trajectory(f).num_steps for f in files]  # closed cleanly: no truncation
    result.update({"recordings": len(files), "recorded_steps": steps,
                   "participants": participants, "seconds": seconds, "task": task,
                   "coplayer": coplayer, "cpus": os.cpu_count(), "max_playing": cap,
                   "caller_nice": os.getpriority(os.PRIO_PROCESS, 0)})
    return result


def _niceness(pid: int) -> int | None:
    """The process's niceness as the kernel has it (/proc/PID/stat's 19th field)."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
    except (OSError, IndexError, ValueError):
        return None


def _cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=16)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--task", default="four_goals")
    parser.add_argument("--coplayer", default="bot", choices=["none", "bot"])
    parser.add_argument("--server-nice", type=int, default=None,
                        help="the server's --nice (its scheduling priority; default: this "
                             "process's, which it inherits)")
    parser.add_argument("--max-playing", type=int, default=None,
                        help="the study's max_playing (default: --participants)")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="study_load_") as out:
        result = run(args.participants, args.seconds, args.task, args.coplayer, out,
                     args.server_nice, args.max_playing)
    lateness = result["stats"]["lateness"]
    rate = [s / result["elapsed"] for s in result["states"]]
    print(f"{args.participants} participants ({len(result['states'])} playing, "
          f"{result['waiting']} waiting: max_playing {result['max_playing']}), {args.task} "
          f"beside co-player {args.coplayer!r}, {result['elapsed']:.1f} s measured, "
          f"{result['cpus']} CPUs, load average {result['load_average'][0]:.1f} (1 min), "
          f"server nice {result['server_nice']} (this process's {result['caller_nice']})")
    print(f"step lateness: p50 {lateness['p50_ms']:.2f} ms, p99 {lateness['p99_ms']:.2f} ms, "
          f"max {lateness['max_ms']:.1f} ms over {lateness['samples']} steps "
          f"({lateness['restarts']} schedule restarts, largest gap between two steps of a "
          f"world {lateness['max_gap_ms']:.0f} ms); garbage collector: "
          f"{lateness['gc_collections']} collections ({lateness['gc_full_collections']} "
          f"full), longest {lateness['gc_max_ms']:.1f} ms")
    print(f"states received per participant: {min(rate):.1f}-{max(rate):.1f} per second "
          f"(30 due); server CPU {result['server_cpu_seconds'] / result['elapsed']:.2f} "
          f"cores; errors {result['errors']}, receive timeouts {result['timeouts']}")
    print(f"recordings: {result['recordings']} files read back, "
          f"{min(result['recorded_steps'])}-{max(result['recorded_steps'])} steps; "
          f"server exit code {result['server_exit']}")
    ok = lateness["p99_ms"] < TARGET_P99_MS
    print(f"target p99 < {TARGET_P99_MS:g} ms: {'met' if ok else 'NOT met'}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
