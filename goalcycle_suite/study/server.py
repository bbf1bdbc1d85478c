"""The study server: FastAPI on uvicorn; one world per participant, stepped in real time.

    app = create_app(load_study("studies/example.toml"), "runs/study", token="...")

Routes:
  GET  /                      the participant's page (static/index.html)
  GET  /static/...            the page's files (only the package's static folder)
  GET  /api/study             the study's public part (title, consent, trials)
  POST /api/participants      a new participant: {"participant": "p0001", "key": "..."}
  GET  /api/me                the participant's own progress (X-Participant-Key header)
  WS   /ws                    the game (goalcycle_suite.study.protocol)
  GET  /experimenter?token=   the experimenter's page
  GET  /api/experimenter/participants, /api/experimenter/stats,
      /api/experimenter/recordings/{participant}/{file}     (the token: ?token= or
      "Authorization: Bearer TOKEN")

Output: <out>/<study name>/<participant>/NN_<trial>.mcap, one file per trial, and
participant.json (progress and per-trial results; the key only as its SHA-256). A server
started again on the same output folder knows its participants and lets them go on.

Timing: every connection has its own stepping task on the one event loop; each step is
scheduled at a fixed period (dims.CONTROL_TIMESTEP) from the trial's start, and its
lateness (start of the step minus its scheduled time) is kept for /api/experimenter/stats.
A step more than MAX_BEHIND late is not caught up (the schedule restarts from now), so
a stalled connection never bursts. Building a world (and reading a finished recording
back) runs in a worker thread, so it does not hold up the others' steps.
"""

from __future__ import annotations

import asyncio
import contextlib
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
import time
from collections import deque
from pathlib import Path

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
RECORDING = re.compile(r"^[0-9]{2,4}_[A-Za-z0-9_-]{1,64}\.mcap$")
HELLO_TIMEOUT = 30.0     # seconds a connection has to say who it is
SEND_TIMEOUT = 10.0      # seconds a send may wait on a client that does not read
MAX_BEHIND = 3           # periods late before the schedule restarts instead of catching up
LATENESS_WINDOW = 200_000
SIGNUP_RATE, SIGNUP_BURST = 2.0, 30  # new participants per second, and at once
FULL_GC_EVERY = 4        # closed worlds between full garbage collections
FULL_GC_NEVER = 1 << 30  # gc threshold 2: no automatic full collection


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _key_hash(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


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
        return len(self.trials)

    def save(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        record = {"participant": self.id, "key_sha256": self.key_hash,
                  "created": self.created, "trials": self.trials}
        tmp = self.folder / ".participant.json.tmp"
        tmp.write_text(json.dumps(record, indent=1))
        os.replace(tmp, self.folder / "participant.json")

    def finish_trial(self, index: int, trial: Trial, status: str, path: str | None,
                     summary: dict | None, started: str) -> dict:
        row = {"index": index, "trial": trial.name, "world": trial.world,
               "coplayer": trial.coplayer, "dropout": trial.dropout, "status": status,
               "file": None if path is None else os.path.basename(path),
               "started": started, "ended": _now(), **(summary or {})}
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

    def summary(self) -> dict:
        values = np.asarray(self.samples, dtype=float) * 1e3
        pauses = [p for p, _ in self.gc_pauses]
        out = {"steps": self.steps, "samples": int(values.size), "restarts": self.restarts,
               "gc_collections": len(pauses),
               "gc_full_collections": sum(1 for _, g in self.gc_pauses if g == 2),
               "gc_max_ms": 1e3 * max(pauses, default=0.0)}
        if values.size:
            out.update({"p50_ms": float(np.percentile(values, 50)),
                        "p99_ms": float(np.percentile(values, 99)),
                        "max_ms": float(values.max()), "mean_ms": float(values.mean())})
        return out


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


class Connection:
    """One participant's WebSocket: reads messages, plays their trials in order."""

    def __init__(self, server: "StudyServer", websocket: WebSocket):
        self.server, self.ws = server, websocket
        self.keys: frozenset[str] = frozenset()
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
            self.keys = frozenset(message.keys)
        elif isinstance(message, protocol.Start):
            if not self._waiting_start:
                await self._error("not_waiting", "no trial is waiting to start")
            else:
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
            self._interrupt()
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

    async def _trials(self, receiver: asyncio.Task) -> None:
        server, participant, study = self.server, self.participant, self.server.study
        count = len(study.trials)
        await self.send({"type": "welcome", "participant": participant.id,
                         "study": study.name, "count": count,
                         "next": participant.next_index})
        while participant.next_index < count:
            index = participant.next_index
            trial = study.trials[index]
            await self.send({"type": "loading", "index": index, "count": count,
                             "trial": trial.public()})
            path = participant.folder / f"{index + 1:02d}_{trial.name}.mcap"
            metadata = {"participant_id": participant.id, "study": study.name,
                        "trial": trial.name, "trial_index": str(index),
                        "coplayer_kind": trial.coplayer}
            seed = trial.world_seed(study.name, participant.id, index)
            world = await self._build(receiver, trial, os.fspath(path), metadata, seed)
            self.world, started = world, _now()
            participant.current = {"index": index, "trial": trial.name, "step": 0,
                                   "started": started}
            self._start.clear()
            self._waiting_start = True
            await self.send({"type": "trial", "index": index, "count": count,
                             "trial": trial.public(), **world.trial_message()})
            await self._wait(self._start.wait(), receiver)
            self._waiting_start = False
            await self._play(world, receiver)
            recorded = world.close()
            summary = await asyncio.to_thread(trial_summary, recorded)
            summary["coplayer_score"] = _coplayer_score(world)
            row = participant.finish_trial(index, trial, "completed", recorded, summary,
                                           started)
            self.world = None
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
        while not world.done:
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            if receiver.done():
                error = receiver.exception()
                raise error if error is not None else WebSocketDisconnect(1000)
            late = loop.time() - due
            stats.add(max(late, 0.0))
            state = world.step(self.keys)
            current["step"] = world.steps
            await self.send(state)
            due += period
            if loop.time() - due > MAX_BEHIND * period:  # stalled: do not burst to catch up
                stats.restarts += 1
                due = loop.time() + period

    def _interrupt(self) -> None:
        """A trial cut short (connection dropped, server stopping): its recording is
        finished and kept; the participant goes on with the next trial."""
        world, self.world = self.world, None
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
            summary = trial_summary(recorded)
        except Exception as error:  # noqa: BLE001 - keep the participant's record going
            summary = {"steps": world.steps, "error": str(error)[:200]}
        summary["coplayer_score"] = _coplayer_score(world)
        index = current.get("index", participant.next_index)
        participant.finish_trial(index, world.trial, "completed" if complete else "interrupted",
                                 recorded, summary, current.get("started", _now()))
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
        self.lateness = Lateness()
        self.phases = Phases()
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
        """Builds and steps the first trial's world once (numba's compiled kernels load,
        the study's recordings are checked) before anyone connects."""
        trial = next((t for t in self.study.trials if t.coplayer != "agent"), None)
        if trial is None:
            return
        import tempfile
        with tempfile.TemporaryDirectory() as folder:
            world = TrialWorld(trial, os.path.join(folder, "warmup.mcap"), {},
                               seed=trial.world_seed(self.study.name, "warmup", 0))
            for _ in range(3):
                world.step(())
            world.close()
            trial_summary(os.path.join(folder, "warmup.mcap"))

    def authorized(self, request: Request) -> bool:
        token = request.query_params.get("token")
        header = request.headers.get("authorization", "")
        if token is None and header.lower().startswith("bearer "):
            token = header[7:].strip()
        return token is not None and secrets.compare_digest(token.encode(),
                                                            self.token.encode())

    def require_token(self, request: Request) -> None:
        if not self.authorized(request):
            raise HTTPException(status_code=403, detail="the experimenter token is required")

    def participants_table(self) -> list[dict]:
        count = len(self.study.trials)
        out = []
        for pid, p in sorted(self.registry.participants.items()):
            trials = [dict(t, download=(f"/api/experimenter/recordings/{pid}/{t['file']}"
                                        if t.get("file") else None)) for t in p.trials]
            out.append({"participant": pid, "created": p.created,
                        "connected": p.connection is not None, "done": len(p.trials),
                        "count": count, "current": p.current, "trials": trials})
        return out

    async def close_all(self) -> None:
        for connection in list(self.connections):
            await connection.stop()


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
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    @app.get("/api/study")
    async def study_info():
        return {**study.public(), "keys": list(KEY_NAMES),
                "control_timestep": dims.CONTROL_TIMESTEP}

    @app.post("/api/participants")
    async def new_participant():
        if not server.signups.take():
            raise HTTPException(status_code=429, detail="too many new participants at once")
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
        server.require_token(request)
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
        return {"connections": len(server.connections),
                "playing": sum(1 for c in server.connections if c.world is not None),
                "lateness": server.lateness.summary()}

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
