"""The study server: FastAPI on uvicorn; one world per participant, stepped in real time.

    app = create_app(load_study("studies/example.toml"), "runs/study", token="...")

Routes:
  GET  /                      the participant's page (static/index.html)
  GET  /static/...            the page's files (only the package's static folder)
  GET  /api/study             the study's public part (title, consent, trials)
  POST /api/participants      a new participant: {"participant": "p0001", "key": "..."}
  GET  /api/me                the participant's own progress (X-Participant-Key header)
  WS   /ws                    the game (goalcycle_suite.study.protocol)
  GET  /experimenter?token=   the experimenter's page (its token only from the address)
  GET  /api/experimenter/participants, /api/experimenter/stats,
      /api/experimenter/recordings/{participant}/{file}     (the token: ?token= or
      "Authorization: Bearer TOKEN")

Sign-up (POST /api/participants) is refused to another site's page (its Origin), any
request body is at most BODY_LIMIT bytes, and a refused sign-up (HTTP 429) says when to
retry (Retry-After).

Output: <out>/<study name>/<participant>/NN_<trial>.mcap, one file per trial, and
participant.json (progress and per-trial results; the key only as its SHA-256). A server
started again on the same output folder knows its participants and lets them go on; a
trial's hidden .part file left by a crash (kill -9, power) is recovered at start (named
like a finished recording, listed as interrupted), so a crash loses at most the steps
since the last flush (world.FLUSH_EVERY), and a trial played again writes a new file.

At most `study.max_playing` worlds are built or played at once; a participant beyond
that is told they wait ({"type": "waiting", "position": ...}) and goes on in turn.

Timing: every connection has its own stepping task on the one event loop; each step is
scheduled at a fixed period (dims.CONTROL_TIMESTEP) from the trial's start, and its
lateness (start of the step minus its scheduled time) is kept for /api/experimenter/stats.
A step more than MAX_BEHIND late is not caught up (the schedule restarts from now), so
a stalled connection never bursts. Building a world (and reading a finished recording
back) runs in a worker thread, so it does not hold up the others' steps; every kind of
trial of the study is built and played for a few seconds before the server serves
(`StudyServer.warm_up`), so that numba compiles its kernels then, not in the first step
of a participant's world on the loop that paces everyone. Each world's largest gap
between two steps is kept (a stall shows even where its lateness is reset by a schedule
restart) and shown on the experimenter page with the schedule restarts.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import datetime
import gc
import hashlib
import json
import logging
import math
import os
import re
import secrets
import sys
import threading
import tempfile
import time
from collections import deque
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
from fastapi import FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.websockets import WebSocketDisconnect, WebSocketState

from goalcycle_suite import dimensions as dims
from goalcycle_suite.study import protocol
from goalcycle_suite.study.studyfile import Study, Trial
from goalcycle_suite.study.world import KEY_NAMES, TrialWorld, dumps, trial_summary

STATIC = Path(__file__).resolve().parent / "static"
log = logging.getLogger("goalcycle_suite.study")

PARTICIPANT = re.compile(r"^p[0-9]{4,8}$")
RECORDING = re.compile(r"^[0-9]{2,4}_[A-Za-z0-9_-]{1,72}\.mcap$")
# The recorder's file while a trial plays (world.TrialWorld): .NN_trial.mcap.0.part
PARTIAL = re.compile(r"^\.(?P<name>[0-9]{2,4}_[A-Za-z0-9_-]{1,72}\.mcap)\.[0-9]+\.part$")
HELLO_TIMEOUT = 30.0     # seconds a connection has to say who it is
SEND_TIMEOUT = 10.0      # seconds a send may wait on a client that does not read
MAX_BEHIND = 3           # periods late before the schedule restarts instead of catching up
LATENESS_WINDOW = 200_000
SIGNUP_RATE, SIGNUP_BURST = 2.0, 30  # new participants per second, and at once
FULL_GC_EVERY = 4        # closed worlds between full garbage collections
FULL_GC_NEVER = 1 << 30  # gc threshold 2: no automatic full collection
BODY_LIMIT = 1024        # bytes of a request body (no route reads one; sign-up takes none)
WAITING_UPDATE = 1.0     # seconds between a waiting participant's position updates
WARMUP_STEPS = 90        # steps of each trial kind's warm-up world (dropout at half: 45)
WARMUP_KEYS = (("w",), ("w", "left"), ("w", "space"), ("s", "right"), ("a", "c"), ("d", "up"))


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _key_hash(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def free_path(folder: Path, name: str, suffix: str = "", own: Path | None = None) -> Path:
    """`folder/name`, or `NN_trial-2.mcap`, `-3`, ...: the first that neither a file nor a
    trial's .part file (other than `own`, the one being recovered) holds, so a trial
    played again never reopens an earlier file."""
    stem, ext = name[:-5], name[-5:]  # ".mcap"
    for k in range(1, 10_000):
        candidate = f"{stem}{ext}" if k == 1 else f"{stem}-{k}{ext}"
        path = folder / (candidate + suffix)
        if not path.exists() and not any(p != own for p in folder.glob(f".{candidate}.*.part")):
            return path
    raise RuntimeError(f"no free recording name for {name} in {folder}")


class Participant:
    """One participant: id, key (hashed), trials done; saved as participant.json."""

    def __init__(self, folder: Path, pid: str, key_hash: str, created: str | None = None,
                 trials: list | None = None):
        self.folder, self.id, self.key_hash = folder, pid, key_hash
        self.created = created or _now()
        self.trials: list[dict] = list(trials or [])
        self.connection: "Connection | None" = None
        self.current: dict | None = None  # the trial being played: name, step
        self.lock = asyncio.Lock()

    @property
    def next_index(self) -> int:
        """The first trial after every one with a row (a recovered trial's row can come
        after a later one's)."""
        return 1 + max((int(t.get("index", -1)) for t in self.trials), default=-1)

    def save(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        record = {"participant": self.id, "key_sha256": self.key_hash,
                  "created": self.created, "trials": self.trials}
        tmp = self.folder / ".participant.json.tmp"
        tmp.write_text(json.dumps(record, indent=1))
        os.replace(tmp, self.folder / "participant.json")

    def finish_trial(self, index: int, trial: Trial, status: str, path: str | None,
                     summary: dict | None, started: str, timing: dict | None = None) -> dict:
        row = {"index": index, "trial": trial.name, "world": trial.world,
               "coplayer": trial.coplayer, "dropout": trial.dropout, "status": status,
               "file": None if path is None else os.path.basename(path),
               "started": started, "ended": _now(), **(summary or {}), **(timing or {})}
        self.trials.append(row)
        self.current = None
        self.save()
        return row


class Registry:
    """The participants of a study output folder (read back from participant.json)."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.participants: dict[str, Participant] = {}
        self._lock = threading.Lock()
        if folder.is_dir():
            for path in sorted(folder.glob("p*/participant.json")):
                try:
                    record = json.loads(path.read_text())
                    pid = record["participant"]
                    if not PARTICIPANT.match(pid) or path.parent.name != pid:
                        continue
                    self.participants[pid] = Participant(
                        path.parent, pid, str(record["key_sha256"]), record.get("created"),
                        [t for t in record.get("trials", []) if isinstance(t, dict)])
                except (OSError, ValueError, KeyError, TypeError):
                    log.warning("skipping unreadable %s", path)

    def recover(self, study: Study) -> list[dict]:
        """Recovers every trial's .part file a crash left (the recorder flushes it every
        FLUSH_EVERY steps): renamed to a free recording name of its own and listed as
        interrupted in its participant's participant.json, so that nothing flushed is
        lost and the participant goes on with the next trial. A .part with no step is the
        file of a trial that was never played, and is removed (the trial is offered
        again); one that cannot be read is kept, renamed to NAME.unreadable."""
        from goalcycle_suite.recording import read_trajectory
        trials = {t.name: t for t in study.trials}
        recovered = []
        for folder in sorted(self.folder.glob("p*")):
            participant = self.participants.get(folder.name)
            if participant is None or not folder.is_dir():
                continue
            for part in sorted(folder.iterdir()):
                match = PARTIAL.match(part.name)
                if match is None or not part.is_file():
                    continue
                try:
                    trajectory = read_trajectory(part, allow_truncated=True)
                except Exception as error:  # noqa: BLE001 - keep it, never delete data
                    target = free_path(folder, match["name"], ".unreadable", part)
                    os.replace(part, target)
                    log.warning("kept unreadable %s as %s: %s", part, target.name, error)
                    continue
                if trajectory.num_steps == 0:
                    part.unlink()
                    continue
                meta = trajectory.metadata
                name = meta.get("trial", "")
                trial = trials.get(name) or Trial(name=name or "unknown",
                                                  task=meta.get("task"))
                try:
                    index = int(meta["trial_index"])
                except (KeyError, ValueError):
                    index = int(match["name"].split("_", 1)[0]) - 1
                target = free_path(folder, match["name"], own=part)
                os.replace(part, target)
                try:
                    summary = trial_summary(os.fspath(target))
                except Exception as error:  # noqa: BLE001 - the file is kept and listed
                    summary = {"steps": int(trajectory.num_steps), "error": str(error)[:200]}
                started = datetime.datetime.fromtimestamp(
                    target.stat().st_mtime, datetime.timezone.utc).isoformat(
                        timespec="seconds")
                row = participant.finish_trial(index, trial, "interrupted", os.fspath(target),
                                               summary, started, {"recovered": True})
                recovered.append({"participant": participant.id, **row})
                log.warning("recovered %s (%d steps) as %s", part.name, row["steps"],
                            target.name)
        return recovered

    def create(self) -> tuple[Participant, str]:
        key = secrets.token_urlsafe(24)
        with self._lock:
            numbers = [int(p[1:]) for p in self.participants] + [
                int(d.name[1:]) for d in self.folder.glob("p*") if PARTICIPANT.match(d.name)]
            pid = f"p{max(numbers, default=0) + 1:04d}"
            participant = Participant(self.folder / pid, pid, _key_hash(key))
            participant.save()
            self.participants[pid] = participant
        return participant, key

    def authenticate(self, pid: str, key: str) -> Participant | None:
        participant = self.participants.get(pid)
        if participant is None or not secrets.compare_digest(participant.key_hash,
                                                             _key_hash(key)):
            return None
        return participant


class Lateness:
    """Step lateness samples (seconds), the latest LATENESS_WINDOW of them."""

    def __init__(self, window: int = LATENESS_WINDOW):
        self.samples: deque[float] = deque(maxlen=window)
        self.steps = 0
        self.restarts = 0
        self.max_gap = 0.0  # the longest time between two steps of one world (seconds)
        self.gc_pauses: deque[tuple[float, int]] = deque(maxlen=10_000)
        self._gc_start: float | None = None

    def gc_callback(self, phase: str, info: dict) -> None:
        """gc.callbacks hook: the collector's pauses go in the stats too."""
        if phase == "start":
            self._gc_start = time.perf_counter()
        elif self._gc_start is not None:
            self.gc_pauses.append((time.perf_counter() - self._gc_start, info["generation"]))
            self._gc_start = None

    def add(self, seconds: float) -> None:
        self.samples.append(seconds)
        self.steps += 1

    def reset(self) -> None:
        self.samples.clear()
        self.gc_pauses.clear()
        self.steps = self.restarts = 0
        self.max_gap = 0.0

    def summary(self) -> dict:
        values = np.asarray(self.samples, dtype=float) * 1e3
        pauses = [p for p, _ in self.gc_pauses]
        out = {"steps": self.steps, "samples": int(values.size), "restarts": self.restarts,
               "max_gap_ms": 1e3 * self.max_gap,
               "gc_collections": len(pauses),
               "gc_full_collections": sum(1 for _, g in self.gc_pauses if g == 2),
               "gc_max_ms": 1e3 * max(pauses, default=0.0)}
        if values.size:
            out.update({"p50_ms": float(np.percentile(values, 50)),
                        "p99_ms": float(np.percentile(values, 99)),
                        "max_ms": float(values.max()), "mean_ms": float(values.mean())})
        return out


def _timing(current: dict | None) -> dict:
    """A trial's stepping record for its row: its largest gap between two steps and its
    schedule restarts."""
    current = current or {}
    return {"max_gap_ms": current.get("max_gap_ms"), "restarts": current.get("restarts")}


def _coplayer_score(world: TrialWorld) -> float | None:
    return world.final_scores[1] if len(world.final_scores) > 1 else None


class Phases:
    """Spreads the worlds' steps over the control period: each playing world takes the
    least used of SLOTS phase slots (in bit-reversed order, so that a few worlds lie far
    apart), and steps at epoch + slot * period / SLOTS + k * period. Worlds that started
    together would otherwise all be due at once, the last one a whole queue late."""

    SLOTS = 32

    def __init__(self, period: float = dims.CONTROL_TIMESTEP, epoch: float = 0.0):
        self.period, self.epoch = period, epoch
        self.used = [0] * self.SLOTS
        bits = self.SLOTS.bit_length() - 1
        self.order = [int(format(k, f"0{bits}b")[::-1], 2) for k in range(self.SLOTS)]

    def take(self) -> int:
        slot = min(self.order, key=lambda k: self.used[k])  # first of the least used
        self.used[slot] += 1
        return slot

    def release(self, slot: int) -> None:
        self.used[slot] -= 1

    def first_due(self, slot: int, now: float) -> float:
        """The slot's first step time at least one period from `now`."""
        offset = self.epoch + slot * self.period / self.SLOTS
        cycles = math.ceil((now + self.period - offset) / self.period)
        return offset + cycles * self.period


class Places:
    """At most `capacity` worlds built or playing at once; the rest wait in turn (FIFO).
    `take()` gives a place at once (True) or not; `queue()` a future that is done when a place
    is handed over; `release()` hands a freed place to the first waiter."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.used = 0
        self.waiting: deque[asyncio.Future] = deque()

    def take(self) -> bool:
        if self.used < self.capacity and not self.waiting:
            self.used += 1
            return True
        return False

    def queue(self) -> asyncio.Future:
        future = asyncio.get_running_loop().create_future()
        self.waiting.append(future)
        return future

    def position(self, future: asyncio.Future) -> int:
        """1 for the next in line."""
        return self.waiting.index(future) + 1 if future in self.waiting else 0

    def release(self) -> None:
        while self.waiting:
            future = self.waiting.popleft()
            if not future.done():
                future.set_result(True)  # the place goes to the first waiter
                return
        self.used -= 1

    def leave(self, future: asyncio.Future) -> None:
        """A waiter that goes: out of the line, or its place (if it was just handed one)
        passed on."""
        if future in self.waiting:
            self.waiting.remove(future)
            future.cancel()
        elif future.done() and not future.cancelled():
            self.release()


class Connection:
    """One participant's WebSocket: reads messages, plays their trials in order."""

    def __init__(self, server: "StudyServer", websocket: WebSocket):
        self.server, self.ws = server, websocket
        self.keys: frozenset[str] = frozenset()
        self._playing = False  # keys count only between a trial's start and its end
        self._place = False    # holds one of the server's places (Places)
        self.participant: Participant | None = None
        self.world: TrialWorld | None = None
        self._bucket = protocol.TokenBucket()
        self._hello = asyncio.Event()
        self._start = asyncio.Event()
        self._waiting_start = False
        self._send_lock = asyncio.Lock()
        self._last_limited = 0.0
        self._main: asyncio.Task | None = None
        self.finished = asyncio.Event()
        self.errors = 0
        self._stopping = False

    # ---- sending ----------------------------------------------------------------------

    async def send(self, message: dict) -> None:
        if self.ws.application_state != WebSocketState.CONNECTED:
            raise WebSocketDisconnect(1006)
        text = dumps(message)
        async with self._send_lock:
            await asyncio.wait_for(self.ws.send_text(text), SEND_TIMEOUT)

    async def _error(self, code: str, detail: str) -> None:
        self.errors += 1
        with contextlib.suppress(Exception):
            await self.send(protocol.error_frame(code, detail))

    # ---- receiving --------------------------------------------------------------------

    async def _receive(self) -> None:
        while True:
            event = await self.ws.receive()
            if event["type"] == "websocket.disconnect":
                return
            if not self._bucket.take():
                now = time.monotonic()
                if now - self._last_limited > 1.0:
                    self._last_limited = now
                    await self._error("rate_limited", f"at most {protocol.RATE:g} messages "
                                      "per second; messages are being dropped")
                continue
            try:
                message = protocol.parse(event.get("text"), event.get("bytes"))
            except protocol.MessageError as error:
                await self._error(error.code, error.detail)
                continue
            await self._handle(message)

    async def _handle(self, message) -> None:
        if isinstance(message, protocol.Hello):
            if self.participant is not None:
                await self._error("invalid", "hello was already said")
                return
            participant = self.server.registry.authenticate(message.participant, message.key)
            if participant is None:
                await self._error("unauthorized", "unknown participant or wrong key")
                raise WebSocketDisconnect(4401)
            self.participant = participant
            self._hello.set()
        elif self.participant is None:
            await self._error("no_hello", "say hello (participant and key) first")
        elif isinstance(message, protocol.Keys):
            # Keys sent outside a trial (before its start, after its end) are dropped:
            # every trial starts from no key held, whatever the page sent before.
            if self._playing:
                self.keys = frozenset(message.keys)
        elif isinstance(message, protocol.Start):
            if not self._waiting_start:
                await self._error("not_waiting", "no trial is waiting to start")
            else:
                self.keys = frozenset()
                self._playing = True
                self._waiting_start = False
                self._start.set()
        elif isinstance(message, protocol.Ping):
            await self.send({"type": "pong", "t": message.t})

    # ---- the session ------------------------------------------------------------------

    async def run(self) -> None:
        """The session, in a task of its own: `stop()` cancels that task, never the
        server's connection handler."""
        self._main = asyncio.create_task(self._session())
        try:
            await asyncio.wait({self._main})
        except asyncio.CancelledError:
            self._stopping = True
            self._main.cancel()
            await asyncio.wait({self._main})
            raise
        if not self._main.cancelled() and self._main.exception() is not None:
            raise self._main.exception()

    async def _session(self) -> None:
        receiver = asyncio.create_task(self._receive())
        try:
            try:
                await self._wait(self._hello.wait(), receiver, HELLO_TIMEOUT)
            except asyncio.TimeoutError:
                await self._error("no_hello", f"no hello within {HELLO_TIMEOUT:g} s")
                return
            participant = self.participant
            async with participant.lock:  # a connection that takes over waits for the old
                old = participant.connection
                if old is not None and old is not self:
                    await old._error("replaced", "this participant connected again elsewhere")
                    await old.stop()
                participant.connection = self
            await self._trials(receiver)
        except (WebSocketDisconnect, ConnectionError, asyncio.TimeoutError, RuntimeError) \
                as error:
            log.info("connection ended: %r", error)
        finally:
            receiver.cancel()
            with contextlib.suppress(BaseException):
                await receiver
            try:
                await self._interrupt()
            finally:
                self._release_place()
                if self.participant is not None and self.participant.connection is self:
                    self.participant.connection = None
                self.finished.set()

    async def _wait(self, awaitable, receiver: asyncio.Task, timeout: float | None = None):
        """Awaits `awaitable` unless the receiver ends first (the connection closed)."""
        task = asyncio.ensure_future(awaitable)
        done, _ = await asyncio.wait({task, receiver}, timeout=timeout,
                                     return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            return task.result()
        task.cancel()
        if receiver in done:
            error = receiver.exception()
            raise error if error is not None else WebSocketDisconnect(1000)
        raise asyncio.TimeoutError

    async def _take_place(self, receiver: asyncio.Task, index: int, count: int) -> None:
        """One of the server's places (at most study.max_playing worlds at once); while
        none is free the page is told its position in the line, which it shows."""
        places = self.server.places
        if places.take():
            self._place = True
            return
        future, shown = places.queue(), None
        try:
            while True:
                message = {"type": "waiting", "index": index, "count": count,
                           "position": places.position(future), "playing": places.used,
                           "capacity": places.capacity}
                if message != shown:
                    await self.send(message)
                    shown = message
                done, _ = await asyncio.wait({future, receiver}, timeout=WAITING_UPDATE,
                                             return_when=asyncio.FIRST_COMPLETED)
                if future in done:
                    self._place = True
                    return
                if receiver in done:
                    error = receiver.exception()
                    raise error if error is not None else WebSocketDisconnect(1000)
        except BaseException:
            if not self._place:
                places.leave(future)
            raise

    def _release_place(self) -> None:
        if self._place:
            self._place = False
            self.server.places.release()

    async def _trials(self, receiver: asyncio.Task) -> None:
        server, participant, study = self.server, self.participant, self.server.study
        count = len(study.trials)
        await self.send({"type": "welcome", "participant": participant.id,
                         "study": study.name, "count": count,
                         "next": participant.next_index})
        while participant.next_index < count:
            index = participant.next_index
            trial = study.trials[index]
            await self._take_place(receiver, index, count)
            await self.send({"type": "loading", "index": index, "count": count,
                             "trial": trial.public()})
            # a name no earlier file (or a crashed trial's .part) holds
            path = free_path(participant.folder, f"{index + 1:02d}_{trial.name}.mcap")
            metadata = {"participant_id": participant.id, "study": study.name,
                        "trial": trial.name, "trial_index": str(index),
                        "coplayer_kind": trial.coplayer}
            seed = trial.world_seed(study.name, participant.id, index)
            world = await self._build(receiver, trial, os.fspath(path), metadata, seed)
            self.world, started = world, _now()
            participant.current = {"index": index, "trial": trial.name, "step": 0,
                                   "started": started, "max_gap_ms": 0.0, "restarts": 0}
            self._start.clear()
            self._waiting_start = True
            await self.send({"type": "trial", "index": index, "count": count,
                             "trial": trial.public(), **world.trial_message()})
            await self._wait(self._start.wait(), receiver)
            try:
                await self._play(world, receiver)
            finally:
                self._playing = False
                self.keys = frozenset()
            recorded = world.close()
            self._release_place()  # the world is closed: the next in line may build theirs
            timing = _timing(participant.current)
            summary = await asyncio.to_thread(trial_summary, recorded)
            summary["coplayer_score"] = _coplayer_score(world)
            row = participant.finish_trial(index, trial, "completed", recorded, summary,
                                           started, timing)
            self.world = None  # only now: a session ended while reading back still lists it
            del world
            self.server.world_closed()
            await self.send({"type": "trial_end", "index": index, "score": row["score"],
                             "goals_entered": row["goals_entered"], "steps": row["steps"],
                             "next": participant.next_index < count})
        await self.send({"type": "done"})
        await self._wait(asyncio.Event().wait(), receiver)  # until the page goes

    async def _build(self, receiver, trial, path, metadata, seed) -> TrialWorld:
        """Builds the trial's world in a worker thread; a world finished after the
        connection went is closed there (its empty file removed)."""
        box, lock = {"world": None, "abandoned": False}, threading.Lock()

        def build():
            world = self.server.make_world(trial, path, metadata, seed)
            with lock:
                if box["abandoned"]:
                    world.close()
                    return None
                box["world"] = world
            return world

        try:
            return await self._wait(asyncio.to_thread(build), receiver)
        except BaseException:
            with lock:
                box["abandoned"] = True
                world = box["world"]
            if world is not None:
                world.close()
            raise

    async def _play(self, world: TrialWorld, receiver: asyncio.Task) -> None:
        loop = asyncio.get_running_loop()
        stats, period = self.server.lateness, dims.CONTROL_TIMESTEP
        current = self.participant.current
        slot = self.server.phases.take()
        try:
            await self._steps(world, receiver, loop, stats, period, current,
                              self.server.phases.first_due(slot, loop.time()))
        finally:
            self.server.phases.release(slot)

    async def _steps(self, world, receiver, loop, stats, period, current, due) -> None:
        last = None
        while not world.done:
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            if receiver.done():
                error = receiver.exception()
                raise error if error is not None else WebSocketDisconnect(1000)
            now = loop.time()
            stats.add(max(now - due, 0.0))
            if last is not None:  # the time since this world's last step: a stall shows
                gap = now - last   # here even when a schedule restart hides its lateness
                if gap > stats.max_gap:
                    stats.max_gap = gap
                if gap * 1e3 > current["max_gap_ms"]:
                    current["max_gap_ms"] = round(gap * 1e3, 1)
            last = now
            state = world.step(self.keys)
            current["step"] = world.steps
            await self.send(state)
            due += period
            if loop.time() - due > MAX_BEHIND * period:  # stalled: do not burst to catch up
                stats.restarts += 1
                current["restarts"] += 1
                due = loop.time() + period

    async def _interrupt(self) -> None:
        """A trial cut short (connection dropped, server stopping): its recording is
        finished and kept; the participant goes on with the next trial."""
        world, self.world = self.world, None
        self._playing, self.keys = False, frozenset()
        if world is None:
            return
        complete = world.done
        recorded = world.close()  # finishes the file (again a no-op if it is finished)
        participant = self.participant
        current = participant.current or {}
        if recorded is None:  # not started: the trial is offered again
            participant.current = None
            del world
            self.server.world_closed()
            return
        try:
            try:  # read back in a worker thread: the others' worlds go on stepping
                summary = await asyncio.shield(asyncio.to_thread(trial_summary, recorded))
            except asyncio.CancelledError:  # stopped again while reading: read it here
                summary = trial_summary(recorded)
        except Exception as error:  # noqa: BLE001 - keep the participant's record going
            summary = {"steps": world.steps, "error": str(error)[:200]}
        summary["coplayer_score"] = _coplayer_score(world)
        index = current.get("index", participant.next_index)
        participant.finish_trial(index, world.trial, "completed" if complete else "interrupted",
                                 recorded, summary, current.get("started", _now()),
                                 _timing(current))
        del world
        self.server.world_closed()

    async def stop(self) -> None:
        """Ends this connection's session (its trial is recorded as interrupted)."""
        if self._main is not None and not self.finished.is_set():
            self._stopping = True
            self._main.cancel()
            with contextlib.suppress(BaseException):
                await self.finished.wait()
        with contextlib.suppress(Exception):
            await self.ws.close(1012)


class StudyServer:
    def __init__(self, study: Study, out, token: str | None = None, warmup: bool = True):
        self.study = study
        self.out = Path(out).resolve() / study.name
        self.out.mkdir(parents=True, exist_ok=True)
        self.token = token or secrets.token_urlsafe(18)
        self.registry = Registry(self.out)
        # what a crash left (kill -9, power): every trial's .part file, before anyone plays
        self.recovered = self.registry.recover(study)
        self.lateness = Lateness()
        self.phases = Phases()
        self.places = Places(study.max_playing)
        self.closed_worlds = 0
        self.signups = protocol.TokenBucket(rate=SIGNUP_RATE, burst=SIGNUP_BURST)
        self.connections: set[Connection] = set()
        self.warmup = warmup
        self.world_factory = TrialWorld

    def make_world(self, trial, path, metadata, seed) -> TrialWorld:
        return self.world_factory(trial, path, metadata, seed=seed)

    def world_closed(self) -> None:
        """A closed world's objects hold reference cycles: a full collection every
        FULL_GC_EVERY closed worlds, or at once when no world is being played, frees
        them (it pauses stepping for ~25 ms with 16 live worlds)."""
        self.closed_worlds += 1
        playing = sum(1 for c in self.connections if c.world is not None and not
                      c.world.closed)
        if self.closed_worlds >= FULL_GC_EVERY or playing == 0:
            self.closed_worlds = 0
            gc.collect()

    def warm_up(self) -> None:
        """Builds and plays a short world of every kind of trial in the study (each
        distinct world, co-player and dropout: `Trial.kind`) before anyone connects:
        numba compiles (or loads from its cache) each kernel the first time it runs, for
        seconds with a cold cache, and a first step on the event loop would stop every
        participant's world for that long. Each world plays WARMUP_STEPS steps with keys
        held (dropout at half time, the episode's end and its recording read back), so
        the study's recordings and agents are checked too."""
        kinds: dict[tuple, Trial] = {}
        for trial in self.study.trials:
            kinds.setdefault(trial.kind, trial)
        with tempfile.TemporaryDirectory() as folder:
            for k, trial in enumerate(kinds.values()):
                short = dataclasses.replace(trial, length=min(trial.length, WARMUP_STEPS))
                path = os.path.join(folder, f"warmup_{k}.mcap")
                world = TrialWorld(short, path, {},
                                   seed=short.world_seed(self.study.name, "warmup", k))
                try:
                    while not world.done:
                        world.step(WARMUP_KEYS[(world.steps // 15) % len(WARMUP_KEYS)])
                finally:
                    recorded = world.close()
                trial_summary(recorded)
                del world
        gc.collect()

    def authorized(self, request: Request, header: bool = True) -> bool:
        """The experimenter's token as ?token=, or (`header`: the API routes, for
        scripts) as "Authorization: Bearer TOKEN"."""
        token = request.query_params.get("token")
        bearer = request.headers.get("authorization", "")
        if token is None and header and bearer.lower().startswith("bearer "):
            token = bearer[7:].strip()
        return token is not None and secrets.compare_digest(token.encode(),
                                                            self.token.encode())

    def require_token(self, request: Request, header: bool = True) -> None:
        if not self.authorized(request, header):
            detail = "the experimenter token is required" + (
                "" if header else ": open /experimenter?token=TOKEN (the page reads its "
                "token from the address; the Authorization header is for the API)")
            raise HTTPException(status_code=403, detail=detail)

    def stats(self) -> dict:
        return {"connections": len(self.connections),
                "playing": sum(1 for c in self.connections if c.world is not None),
                "places": {"capacity": self.places.capacity, "used": self.places.used,
                           "waiting": len(self.places.waiting)},
                "lateness": self.lateness.summary()}

    def participants_table(self) -> list[dict]:
        count = len(self.study.trials)
        out = []
        for pid, p in sorted(self.registry.participants.items()):
            trials = [dict(t, download=(f"/api/experimenter/recordings/{pid}/{t['file']}"
                                        if t.get("file") else None)) for t in p.trials]
            out.append({"participant": pid, "created": p.created,
                        "connected": p.connection is not None, "done": p.next_index,
                        "count": count, "current": p.current, "trials": trials})
        return out

    async def close_all(self) -> None:
        for connection in list(self.connections):
            await connection.stop()


def same_origin(request: Request) -> bool:
    """A browser's request from the study's own page: its Origin (sent with every POST)
    names this server's host (the Host header, or a proxy's X-Forwarded-Host). A request
    with no Origin is not a browser's cross-site form or fetch (a script's, the
    benchmark's) unless Sec-Fetch-Site says it is."""
    origin = request.headers.get("origin")
    if origin is None:
        return request.headers.get("sec-fetch-site", "same-origin") in (
            "same-origin", "none")
    netloc = urlsplit(origin).netloc.lower() if origin != "null" else ""
    hosts = {request.headers.get("host", "").lower()}
    forwarded = request.headers.get("x-forwarded-host")
    if forwarded:
        hosts.add(forwarded.split(",")[0].strip().lower())
    return bool(netloc) and netloc in hosts


class BodyLimit:
    """ASGI middleware: an HTTP request's body is at most `limit` bytes (HTTP 413
    otherwise, whether it says its length or streams it), read before the route runs."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, int(limit)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.limit):
            return await self._refuse(send)
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went
            body += message.get("body", b"")
            if len(body) > self.limit:
                return await self._refuse(send)
            more = message.get("more_body", False)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send) -> None:
        text = dumps({"detail": f"a request body is at most {self.limit} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(text)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": text})


def create_app(study: Study, out, token: str | None = None, warmup: bool = True) -> FastAPI:
    server = StudyServer(study, out, token=token, warmup=warmup)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        # The recorders' writing threads hand the interpreter back within 1 ms, not 5,
        # so that a step that falls due is not held up waiting for it.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, 0.001))
        if server.warmup:
            await asyncio.to_thread(server.warm_up)
        # What is loaded now (the libraries, ~180k objects) lives as long as the server:
        # out of the collector's sight, a full collection while worlds step takes ~25 ms
        # (16 worlds) instead of ~160.
        # And the collector's full collections (which scan every live world: ~6k objects
        # each) run only when worlds have been closed (server.collect_garbage), not
        # whenever survivors of young collections pile up.
        gc.collect()
        gc.freeze()
        thresholds = gc.get_threshold()
        gc.set_threshold(thresholds[0], thresholds[1], FULL_GC_NEVER)
        gc.callbacks.append(server.lateness.gc_callback)
        try:
            yield
        finally:
            await server.close_all()
            # The process's settings as they were: the server's lifespan is their scope.
            sys.setswitchinterval(switch)
            gc.set_threshold(*thresholds)
            gc.unfreeze()
            with contextlib.suppress(ValueError):
                gc.callbacks.remove(server.lateness.gc_callback)

    app = FastAPI(title=f"GoalCycle3D study: {study.name}", lifespan=lifespan,
                  docs_url=None, redoc_url=None, openapi_url=None)
    app.state.study_server = server
    app.add_middleware(BodyLimit, limit=BODY_LIMIT)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    @app.get("/api/study")
    async def study_info():
        return {**study.public(), "keys": list(KEY_NAMES),
                "control_timestep": dims.CONTROL_TIMESTEP}

    @app.post("/api/participants")
    async def new_participant(request: Request):
        if not same_origin(request):
            raise HTTPException(status_code=403, detail="sign-up is only from the study's "
                                "own page (the request's Origin is another site's)")
        if not server.signups.take():
            wait = max(1, math.ceil(1.0 / SIGNUP_RATE))
            return JSONResponse({"detail": "too many new participants at once; try again "
                                 f"in {wait} s", "retry_after": wait}, status_code=429,
                                headers={"Retry-After": str(wait)})
        participant, key = server.registry.create()
        return {"participant": participant.id, "key": key}

    @app.get("/api/me")
    async def me(request: Request):
        pid = request.headers.get("x-participant", "")
        key = request.headers.get("x-participant-key", "")
        participant = server.registry.authenticate(pid, key) if PARTICIPANT.match(pid) else None
        if participant is None:
            raise HTTPException(status_code=403, detail="unknown participant or wrong key")
        return {"participant": participant.id, "done": participant.next_index,
                "count": len(study.trials),
                "trials": [{k: t.get(k) for k in ("index", "trial", "status", "score",
                                                  "goals_entered")}
                           for t in participant.trials]}

    @app.websocket("/ws")
    async def play(websocket: WebSocket):
        await websocket.accept()
        connection = Connection(server, websocket)
        server.connections.add(connection)
        try:
            await connection.run()
        finally:
            server.connections.discard(connection)
            if websocket.application_state == WebSocketState.CONNECTED:
                with contextlib.suppress(Exception):
                    await websocket.close()

    @app.get("/experimenter", include_in_schema=False)
    async def experimenter(request: Request):
        server.require_token(request, header=False)  # one way: the page's address
        return FileResponse(STATIC / "experimenter.html",
                            headers={"Cache-Control": "no-store"})

    @app.get("/api/experimenter/participants")
    async def participants(request: Request):
        server.require_token(request)
        return {"study": study.name, "trials": [t.name for t in study.trials],
                "participants": server.participants_table()}

    @app.get("/api/experimenter/stats")
    async def stats(request: Request):
        server.require_token(request)
        return server.stats()

    @app.post("/api/experimenter/stats/reset")
    async def stats_reset(request: Request):
        server.require_token(request)
        server.lateness.reset()
        return {"reset": True}

    @app.get("/api/experimenter/recordings/{pid}/{name}")
    async def recording(pid: str, name: str, request: Request):
        server.require_token(request)
        if not PARTICIPANT.match(pid) or not RECORDING.match(name):
            raise HTTPException(status_code=404, detail="no such recording")
        path = (server.out / pid / name).resolve()
        if os.path.commonpath([path, server.out]) != os.fspath(server.out) or \
                not path.is_file():
            raise HTTPException(status_code=404, detail="no such recording")
        return FileResponse(path, media_type="application/octet-stream", filename=name)

    @app.exception_handler(HTTPException)
    async def http_error(request, error: HTTPException):
        return JSONResponse({"detail": error.detail}, status_code=error.status_code)

    return app
