"""The study server (goalcycle_suite.study): the study file, the messages, a participant's
trials over a real WebSocket (Starlette's test client), the recordings, the safety rules
and a Ctrl-C of the real command."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fastapi")
with warnings.catch_warnings():  # Starlette would rather its test client used httpx2
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient  # noqa: E402

from goalcycle_suite import probes  # noqa: E402
from goalcycle_suite.recording import read_trajectory  # noqa: E402
from goalcycle_suite.study import protocol  # noqa: E402
from goalcycle_suite.study.server import create_app  # noqa: E402
from goalcycle_suite.study.studyfile import (  # noqa: E402
    DEFAULT_MAX_PLAYING, StudyError, load_study, parse_study)

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "studies" / "example.toml"
TOKEN = "experimenter-token-for-tests"
SOLO, BOT = "empty_4goal_c0_a", "four_goals"


def small_study(**extra_trials):
    trials = [{"name": "solo", "probe": SOLO, "length": 45},
              {"name": "beside_bot", "task": BOT, "coplayer": "bot", "dropout": "half",
               "length": 30, "seed": 900_000_123},
              {"name": "replay", "probe": "empty_4goal_c1_a", "coplayer": "replay",
               "length": 20}]
    return parse_study({"study": {"name": "unit", "consent": "ok?"}, "trials": trials})


@pytest.fixture
def client(tmp_path):
    app = create_app(small_study(), tmp_path, token=TOKEN, warmup=False)
    with TestClient(app) as c:
        c.out = tmp_path / "unit"
        c.server = app.state.study_server
        yield c


def receive_until(ws, kind, limit=10_000):
    """Messages up to and including the first of type `kind`."""
    seen = []
    for _ in range(limit):
        message = ws.receive_json()
        seen.append(message)
        if message["type"] == kind:
            return seen
    raise AssertionError(f"no {kind!r} message")


def join(client, ws, creds=None):
    creds = creds or client.post("/api/participants").json()
    ws.send_json({"type": "hello", **creds})
    return creds, receive_until(ws, "trial")


def wait_for(predicate, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return False


# ---- the study file ------------------------------------------------------------------


def test_example_study_parses():
    study = load_study(EXAMPLE)
    assert [t.coplayer for t in study.trials] == ["none", "bot", "replay"]
    assert study.trials[0].probe and study.trials[1].dropout == "half"
    assert study.consent.strip() and study.instructions.strip() and not study.has_agent


@pytest.mark.parametrize("change, message", [
    ({"colour": "red"}, "unknown field"),
    ({"name": "a b"}, "name"),
    ({"task": BOT}, "exactly one of task"),
    ({"probe": "nope"}, "unknown probe"),
    ({"coplayer": "ghost"}, "coplayer"),
    ({"dropout": "half"}, "needs a co-player"),
    ({"length": 0}, "length"),
    ({"length": 1.5}, "length"),
    ({"seed": 5}, "seed is for tasks"),
    ({"coplayer": "replay", "recording": "missing.mcap"}, "does not exist"),
    ({"coplayer": "agent"}, "checkpoint"),
    ({"checkpoint": "x"}, "for coplayer"),
])
def test_study_file_errors(change, message):
    trial = {"name": "t", "probe": SOLO, **change}
    with pytest.raises(StudyError, match=message):
        parse_study({"study": {"name": "s"}, "trials": [trial]})


def test_study_file_level_errors(tmp_path):
    with pytest.raises(StudyError, match="unique"):
        parse_study({"study": {"name": "s"}, "trials": [{"name": "t", "probe": SOLO}] * 2})
    with pytest.raises(StudyError, match="unknown field"):
        parse_study({"study": {"name": "s", "extra": 1}, "trials": [{"name": "t", "probe": SOLO}]})
    with pytest.raises(StudyError, match="seed"):
        parse_study({"study": {"name": "s"}, "trials": [
            {"name": "t", "task": BOT, "seed": probes.PROBE_SEED_MIN}]})
    bad = tmp_path / "bad.toml"
    bad.write_text("[study\n")
    with pytest.raises(StudyError, match="TOML"):
        load_study(bad)


def test_task_seeds_are_per_participant_held_out_worlds():
    trial = small_study().trials[1].__class__(name="t", task=BOT)
    a, b = trial.world_seed("s", "p0001", 1), trial.world_seed("s", "p0002", 1)
    assert a != b and a == trial.world_seed("s", "p0001", 1)
    assert 900_000_000 <= a < probes.PROBE_SEED_MIN


# ---- messages ------------------------------------------------------------------------


@pytest.mark.parametrize("text, code", [
    ("{nope", "bad_json"),
    ("[1, 2]", "invalid"),
    ('{"type": "launch"}', "invalid"),
    ('{"type": "keys", "keys": ["w"], "extra": 1}', "invalid"),
    ('{"type": "keys", "keys": ["escape"]}', "invalid"),
    ('{"type": "keys", "keys": "w"}', "invalid"),
    ('{"type": "hello", "participant": "../x", "key": "abcdefgh"}', "invalid"),
    ('{"type": "ping", "t": NaN}', "invalid"),
    ("x" * (protocol.MAX_MESSAGE_BYTES + 1), "too_large"),
    (None, "binary"),
])
def test_message_checks(text, code):
    with pytest.raises(protocol.MessageError) as error:
        protocol.parse(text, b"\x00" if text is None else None)
    assert error.value.code == code


def test_good_messages_and_token_bucket():
    assert protocol.parse('{"type": "keys", "keys": ["w", "left", "space"]}').keys == \
        ["w", "left", "space"]
    assert isinstance(protocol.parse('{"type": "start"}'), protocol.Start)
    clock = [0.0]
    bucket = protocol.TokenBucket(rate=10, burst=5, clock=lambda: clock[0])
    assert sum(bucket.take() for _ in range(20)) == 5
    clock[0] += 1.0
    assert sum(bucket.take() for _ in range(20)) == 5  # refilled to the burst, no more


# ---- a participant's trials -----------------------------------------------------------


def test_a_trial_is_played_and_recorded(client):
    with client.websocket_connect("/ws") as ws:
        creds, seen = join(client, ws)
        assert [m["type"] for m in seen] == ["welcome", "loading", "trial"]
        trial = seen[-1]
        ids = {e["id"] for e in trial["world"]["entities"]}
        assert {"terrain", "barrier", "goal_0", "goal_3"} <= ids
        goal = next(e for e in trial["world"]["entities"] if e["id"] == "goal_0")
        assert goal["spheres"][0]["color"]["a"] < 1  # translucent, as on /world
        start = np.array(trial["state"]["players"][0]["p"])
        ws.send_json({"type": "keys", "keys": ["w"]})  # before the start: dropped
        ws.send_json({"type": "start"})
        first = ws.receive_json()
        assert first["type"] == "state" and first["step"] == 1
        ws.send_json({"type": "keys", "keys": ["w"]})
        seen = [first] + receive_until(ws, "trial_end")
        states = [m for m in seen if m["type"] == "state"]
        assert len(states) == 45 and states[-1]["steps_left"] == 0
        assert np.linalg.norm(np.array(states[-1]["players"][0]["p"]) - start) > 1.0
        end = seen[-1]
        assert end["index"] == 0 and end["steps"] == 45 and end["next"]
    path = client.out / creds["participant"] / "01_solo.mcap"
    assert wait_for(path.exists)
    trajectory = read_trajectory(path)
    assert trajectory.source == "human" and trajectory.complete and trajectory.num_steps == 45
    meta = trajectory.metadata
    assert (meta["participant_id"], meta["study"], meta["trial"], meta["probe"]) == \
        (creds["participant"], "unit", "solo", SOLO)
    # the trial starts from no key held (the W sent before its start is dropped), then
    # W is held from the step after the first state to the end
    forward = trajectory.actions[:, 0]
    assert forward[0] == 0.0 and set(np.unique(forward)) == {0.0, 1.0}
    held = int(np.argmax(forward == 1.0))
    assert 1 <= held <= 10
    np.testing.assert_array_equal(forward[held:], 1.0)
    np.testing.assert_array_equal(trajectory.actions[:, 1:], 0.0)
    # the world the page drew is the recorded world
    np.testing.assert_allclose(
        [s["pose"]["position"].get("x", 0.0) for e in trial["world"]["entities"]
         if e["id"].startswith("goal_") for s in e["spheres"]],
        trajectory.goal_positions[:, 0], atol=1e-3)
    # a participant's probe trial replaces a synthetic demonstration
    env = probes.load_probe(SOLO, replay_path=os.fspath(path), episode_length=10)
    env.reset()
    for _ in range(5):
        env.step(np.zeros(5))
    coplayer = env.task.snapshot(env.physics).players[1]
    np.testing.assert_allclose(coplayer.position, trajectory.positions[5, 0], atol=1e-6)
    record = json.loads((client.out / creds["participant"] / "participant.json").read_text())
    assert record["trials"][0]["status"] == "completed" and "key" not in record


def test_bad_messages_get_error_frames_and_the_session_goes_on(client):
    with client.websocket_connect("/ws") as ws:
        ws.send_json({"type": "start"})
        assert ws.receive_json()["code"] == "no_hello"
        join(client, ws)
        ws.send_json({"type": "start"})
        for bad in ["{oops", '{"type": "keys", "keys": ["w"], "x": 0}',
                    '{"type": "keys", "keys": ["f1"]}', "y" * 10_000]:
            ws.send_text(bad)
        ws.send_bytes(b"\x01\x02")
        ws.send_json({"type": "start"})  # already started
        ws.send_json({"type": "keys", "keys": ["d"]})
        seen = receive_until(ws, "trial_end")
        codes = [m["code"] for m in seen if m["type"] == "error"]
        assert codes == ["bad_json", "invalid", "invalid", "too_large", "binary",
                         "not_waiting"]
        assert sum(m["type"] == "state" for m in seen) == 45


def test_a_flood_is_rate_limited_and_the_session_goes_on(client):
    with client.websocket_connect("/ws") as ws:
        join(client, ws)
        ws.send_json({"type": "start"})
        for _ in range(protocol.BURST + 200):
            ws.send_text('{"type": "keys", "keys": ["w"]}')
        seen = receive_until(ws, "trial_end")
        errors = [m for m in seen if m["type"] == "error"]
        assert errors and {m["code"] for m in errors} == {"rate_limited"} and len(errors) <= 3
        assert sum(m["type"] == "state" for m in seen) == 45


def test_a_dropped_connection_keeps_the_recording_and_reconnecting_goes_on(client):
    with client.websocket_connect("/ws") as ws:
        creds, _ = join(client, ws)
        ws.send_json({"type": "keys", "keys": ["w", "left"]})
        ws.send_json({"type": "start"})
        for _ in range(10):
            assert ws.receive_json()["type"] == "state"
    folder = client.out / creds["participant"]
    record = folder / "participant.json"
    assert wait_for(lambda: json.loads(record.read_text())["trials"])
    row = json.loads(record.read_text())["trials"][0]
    assert row["status"] == "interrupted" and 10 <= row["steps"] < 45
    trajectory = read_trajectory(folder / "01_solo.mcap", allow_truncated=True)
    assert not trajectory.complete and trajectory.num_steps == row["steps"]
    assert sorted(os.listdir(folder)) == ["01_solo.mcap", "participant.json"]  # no leftovers
    with client.websocket_connect("/ws") as ws:
        ws.send_json({"type": "hello", **creds})
        welcome, loading = ws.receive_json(), ws.receive_json()
        assert welcome["next"] == 1 and loading["index"] == 1
        assert loading["trial"]["name"] == "beside_bot"
        trial = receive_until(ws, "trial")[-1]
        assert trial["num_players"] == 2
        ws.send_json({"type": "start"})
        seen = receive_until(ws, "trial_end")
        states = [m for m in seen if m["type"] == "state"]
        # half dropout: the bot is seen for the first half of the trial only
        assert states[0]["players"][1]["visible"] and not states[-1]["players"][1]["visible"]
        assert "p" in states[0]["players"][1] and "p" not in states[-1]["players"][1]
    trajectory = read_trajectory(folder / "02_beside_bot.mcap")
    assert trajectory.num_players == 2 and trajectory.params.dropout == "half"


def test_leaving_before_the_start_offers_the_trial_again(client):
    with client.websocket_connect("/ws") as ws:
        creds, _ = join(client, ws)
    participant = client.server.registry.participants[creds["participant"]]
    assert wait_for(lambda: participant.connection is None)
    assert participant.trials == [] and os.listdir(client.out / creds["participant"]) == \
        ["participant.json"]
    with client.websocket_connect("/ws") as ws:
        _, seen = join(client, ws, creds)
        assert seen[-1]["index"] == 0


def test_a_second_connection_takes_over(client):
    creds = client.post("/api/participants").json()
    with client.websocket_connect("/ws") as first:
        join(client, first, creds)
        first.send_json({"type": "start"})
        first.receive_json()
        with client.websocket_connect("/ws") as second:
            second.send_json({"type": "hello", **creds})
            assert receive_until(first, "error")[-1]["code"] == "replaced"
            welcome = second.receive_json()
            assert welcome["type"] == "welcome" and welcome["next"] == 1


def test_wrong_key_is_refused(client):
    creds = client.post("/api/participants").json()
    with client.websocket_connect("/ws") as ws:
        ws.send_json({"type": "hello", "participant": creds["participant"],
                      "key": "wrong-key-123"})
        assert ws.receive_json()["code"] == "unauthorized"


# ---- files and the experimenter -------------------------------------------------------


def test_static_files_and_no_way_out(client):
    page = client.get("/")
    assert page.status_code == 200 and "app.js" in page.text
    assert client.get("/static/vendor/three.module.min.js").status_code == 200
    for path in ["/static/../server.py", "/static/%2e%2e/server.py", "/static/..%2fserver.py",
                 "/static//etc/passwd", "/static/../../../../etc/passwd", "/unit/"]:
        response = client.get(path)
        assert response.status_code == 404 and "import" not in response.text, path


def test_recordings_only_with_the_experimenter_token(client):
    creds = client.post("/api/participants").json()
    other = client.post("/api/participants").json()
    with client.websocket_connect("/ws") as ws:
        join(client, ws, creds)
        ws.send_json({"type": "start"})
        receive_until(ws, "trial_end")
    url = f"/api/experimenter/recordings/{creds['participant']}/01_solo.mcap"
    assert client.get(url).status_code == 403
    assert client.get(url, params={"token": other["key"]}).status_code == 403
    assert client.get(url, headers={"Authorization": f"Bearer {creds['key']}"}).status_code == 403
    assert client.get("/experimenter").status_code == 403
    assert client.get("/api/experimenter/participants").status_code == 403
    response = client.get(url, params={"token": TOKEN})
    assert response.status_code == 200 and response.content[:8] == b"\x89MCAP0\r\n"
    for bad in ["../participant.json", "..%2Fparticipant.json", "participant.json",
                "01_solo.mcap%00", "01_../../x.mcap"]:
        response = client.get(f"/api/experimenter/recordings/{creds['participant']}/{bad}",
                              params={"token": TOKEN})
        assert response.status_code == 404, bad
    # a participant sees only their own progress, never another's
    me = client.get("/api/me", headers={"X-Participant": creds["participant"],
                                        "X-Participant-Key": creds["key"]}).json()
    assert me["done"] == 1 and me["trials"][0]["trial"] == "solo"
    assert client.get("/api/me", headers={"X-Participant": creds["participant"],
                                          "X-Participant-Key": other["key"]}).status_code == 403
    table = client.get("/api/experimenter/participants", params={"token": TOKEN}).json()
    row = next(p for p in table["participants"] if p["participant"] == creds["participant"])
    assert row["done"] == 1 and row["trials"][0]["download"].endswith("01_solo.mcap")
    assert {"score", "goals_entered", "coplayer_score", "steps"} <= set(row["trials"][0])
    assert client.get("/experimenter", params={"token": TOKEN}).status_code == 200
    stats = client.get("/api/experimenter/stats", params={"token": TOKEN}).json()
    assert stats["lateness"]["steps"] >= 45 and stats["lateness"]["p99_ms"] < 1000


def test_new_participants_are_rate_limited(client):
    codes = [client.post("/api/participants").status_code for _ in range(40)]
    assert codes[:30] == [200] * 30 and 429 in codes[30:]


def test_a_restarted_server_knows_its_participants(tmp_path):
    study = small_study()
    with TestClient(create_app(study, tmp_path, token=TOKEN, warmup=False)) as c:
        creds = c.post("/api/participants").json()
        with c.websocket_connect("/ws") as ws:
            join(c, ws, creds)
            ws.send_json({"type": "start"})
            receive_until(ws, "trial_end")
    with TestClient(create_app(study, tmp_path, token=TOKEN, warmup=False)) as c:
        assert c.post("/api/participants").json()["participant"] == "p0002"
        with c.websocket_connect("/ws") as ws:
            ws.send_json({"type": "hello", **creds})
            assert ws.receive_json()["next"] == 1


# ---- an agent co-player, through a factory --------------------------------------------


AGENT_MODULE = '''
import numpy as np

class Forward:
    """An actor (observe_first, select_action, observe) that walks forward."""
    def observe_first(self, timestep):
        self.seen = timestep.observation["lidar"].shape
    def observe(self, action, timestep):
        pass
    def select_action(self, observation):
        return np.array([1.0, 0.0, 0.0, 0.0, 0.0])

def load(path):
    assert open(path).read() == "checkpoint"
    return Forward()
'''


def test_agent_coplayer_through_a_factory(tmp_path, monkeypatch):
    (tmp_path / "study_test_agent.py").write_text(AGENT_MODULE)
    (tmp_path / "ckpt").write_text("checkpoint")
    monkeypatch.syspath_prepend(os.fspath(tmp_path))
    study_file = tmp_path / "agent.toml"
    study_file.write_text(textwrap.dedent('''
        [study]
        name = "agent"
        [[trials]]
        name = "beside_agent"
        task = "four_goals"
        coplayer = "agent"
        checkpoint = "ckpt"
        agent = "study_test_agent:load"
        length = 30
    '''))
    study = load_study(study_file)
    assert study.trials[0].checkpoint == os.fspath(tmp_path / "ckpt") and study.has_agent
    with TestClient(create_app(study, tmp_path / "out", token=TOKEN, warmup=False)) as c:
        with c.websocket_connect("/ws") as ws:
            creds, seen = join(c, ws)
            ws.send_json({"type": "start"})
            receive_until(ws, "trial_end")
    trajectory = read_trajectory(tmp_path / "out" / "agent" / creds["participant"] /
                                 "01_beside_agent.mcap")
    moved = np.linalg.norm(trajectory.positions[-1, 1] - trajectory.positions[0, 1])
    assert trajectory.num_players == 2 and moved > 1.0


def test_the_study_package_does_not_import_the_agent():
    code = ("import sys; import goalcycle_suite.study.server, goalcycle_suite.study.cli; "
            "from goalcycle_suite.study import load_study; "
            f"load_study({os.fspath(EXAMPLE)!r}); "
            "assert 'agent_mpo' not in sys.modules, 'agent_mpo imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


# ---- the command: loopback by default, Ctrl-C closes every recording -------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_binds_loopback_and_ctrl_c_closes_recordings(tmp_path):
    from websockets.sync.client import connect
    import urllib.request
    study_file = tmp_path / "long.toml"
    study_file.write_text(f'[study]\nname = "long"\n[[trials]]\nname = "solo"\n'
                          f'probe = "{SOLO}"\nlength = 3000\n')
    port = free_port()
    env = dict(os.environ, GOALCYCLE_STUDY_TOKEN=TOKEN)
    process = subprocess.Popen(
        [sys.executable, "-m", "goalcycle_suite.study", "serve", os.fspath(study_file),
         "--port", str(port), "--out", os.fspath(tmp_path / "out"), "--no-warmup"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        base = f"http://127.0.0.1:{port}"
        assert wait_for(lambda: _get(base + "/api/study") is not None, timeout=60)
        # bound to loopback only: the machine's other addresses do not answer
        listening = subprocess.run(["ss", "-ltn"], capture_output=True, text=True).stdout \
            if _has("ss") else ""
        if listening:
            line = next(l for l in listening.splitlines() if f":{port} " in l)
            assert f"127.0.0.1:{port}" in line
        request = urllib.request.Request(base + "/api/participants", method="POST")
        creds = json.loads(urllib.request.urlopen(request, timeout=10).read())
        with connect(f"ws://127.0.0.1:{port}/ws") as ws:
            ws.send(json.dumps({"type": "hello", **creds}))
            while json.loads(ws.recv(timeout=30))["type"] != "trial":
                pass
            ws.send(json.dumps({"type": "keys", "keys": ["w"]}))
            ws.send(json.dumps({"type": "start"}))
            for _ in range(30):
                assert json.loads(ws.recv(timeout=10))["type"] == "state"
            process.send_signal(signal.SIGINT)
            output, _ = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0, output
    assert "experimenter: http://127.0.0.1:" in output and TOKEN in output
    folder = tmp_path / "out" / "long" / creds["participant"]
    trajectory = read_trajectory(folder / "01_solo.mcap")  # finished cleanly: no truncation
    assert trajectory.end_reason == "close" and not trajectory.complete
    assert trajectory.num_steps >= 30 and trajectory.source == "human"
    row = json.loads((folder / "participant.json").read_text())["trials"][0]
    assert row["status"] == "interrupted"


def _has(command: str) -> bool:
    from shutil import which
    return which(command) is not None


def _get(url):
    import urllib.error
    import urllib.request
    try:
        return urllib.request.urlopen(url, timeout=2).read()
    except (urllib.error.URLError, OSError):
        return None


# ---- issue 25: rounds start from no key, crashes lose at most a flush, places, origins --


def play_trial(ws, keys=None):
    """Starts the trial the page shows, holds `keys` from the first state on, and returns
    the messages up to its trial_end."""
    ws.send_json({"type": "start"})
    first = ws.receive_json()
    if keys is not None:
        ws.send_json({"type": "keys", "keys": keys})
    return [first] + receive_until(ws, "trial_end")


def test_keys_held_at_a_rounds_end_do_not_carry_into_the_next(client):
    with client.websocket_connect("/ws") as ws:
        creds, _ = join(client, ws)
        play_trial(ws, ["w", "left"])  # held to the end of round 1, never released
        ws.send_json({"type": "keys", "keys": ["w"]})  # between rounds: dropped
        receive_until(ws, "trial")
        play_trial(ws)  # round 2 with no key sent
    folder = client.out / creds["participant"]
    first = read_trajectory(folder / "01_solo.mcap")
    assert (first.actions[-10:, 0] == 1.0).all()  # W was held to the end of round 1
    second = read_trajectory(folder / "02_beside_bot.mcap")
    assert second.num_steps == 30
    np.testing.assert_array_equal(second.actions, 0.0)  # every step from no input


def test_a_crashed_trials_part_file_is_recovered_at_start(tmp_path):
    """What kill -9 leaves (a trial's hidden .part file, flushed every 30 steps, not in
    participant.json) is recovered by the next server: renamed, listed as interrupted,
    and the participant goes on with the next trial."""
    from goalcycle_suite.study.world import TrialWorld
    study = small_study()
    with TestClient(create_app(study, tmp_path, token=TOKEN, warmup=False)) as c:
        creds = c.post("/api/participants").json()
    folder = tmp_path / "unit" / creds["participant"]
    world = TrialWorld(study.trials[0], folder / "01_solo.mcap",
                       {"participant_id": creds["participant"], "study": "unit",
                        "trial": "solo", "trial_index": "0"})
    for _ in range(40):
        world.step(["w"])
    part = Path(world._partial)
    assert part.name == ".01_solo.mcap.0.part"
    data = part.read_bytes()  # the file as a crash leaves it: the recorder never closes it
    world.close()
    part.write_bytes(data)
    (folder / "01_solo.mcap").unlink()
    app = create_app(study, tmp_path, token=TOKEN, warmup=False)
    assert [(r["participant"], r["file"], r["steps"]) for r in
            app.state.study_server.recovered] == [(creds["participant"], "01_solo.mcap", 30)]
    assert sorted(os.listdir(folder)) == ["01_solo.mcap", "participant.json"]
    trajectory = read_trajectory(folder / "01_solo.mcap", allow_truncated=True)
    assert trajectory.num_steps == 30 and not trajectory.complete
    np.testing.assert_array_equal(trajectory.actions[:, 0], 1.0)
    row = json.loads((folder / "participant.json").read_text())["trials"][0]
    assert (row["index"], row["status"], row["recovered"], row["steps"]) == \
        (0, "interrupted", True, 30)
    with TestClient(app) as c:
        with c.websocket_connect("/ws") as ws:
            ws.send_json({"type": "hello", **creds})
            assert ws.receive_json()["next"] == 1
            assert ws.receive_json()["trial"]["name"] == "beside_bot"


def test_a_trial_played_again_writes_a_new_file(client):
    """A recording already on disk (a crashed trial recovered, a file an older server
    left unlisted) is never reopened: the trial played again gets a name of its own."""
    creds = client.post("/api/participants").json()
    folder = client.out / creds["participant"]
    (folder / "01_solo.mcap").write_bytes(b"an earlier recording")
    (folder / ".01_solo-2.mcap.0.part").write_bytes(b"a crashed one")
    with client.websocket_connect("/ws") as ws:
        join(client, ws, creds)
        play_trial(ws)
    assert (folder / "01_solo.mcap").read_bytes() == b"an earlier recording"
    assert (folder / ".01_solo-2.mcap.0.part").read_bytes() == b"a crashed one"
    assert read_trajectory(folder / "01_solo-3.mcap").num_steps == 45
    row = json.loads((folder / "participant.json").read_text())["trials"][0]
    assert row["file"] == "01_solo-3.mcap" and row["status"] == "completed"
    url = f"/api/experimenter/recordings/{creds['participant']}/01_solo-3.mcap"
    assert client.get(url, params={"token": TOKEN}).status_code == 200


def test_worlds_beyond_the_cap_wait_their_turn(tmp_path):
    study = dataclasses.replace(small_study(), max_playing=1)
    with TestClient(create_app(study, tmp_path, token=TOKEN, warmup=False)) as c:
        with c.websocket_connect("/ws") as first, c.websocket_connect("/ws") as second:
            join(c, first)
            creds = c.post("/api/participants").json()
            second.send_json({"type": "hello", **creds})
            welcome, waiting = second.receive_json(), second.receive_json()
            assert welcome["type"] == "welcome"
            assert waiting == {"type": "waiting", "index": 0, "count": 3, "position": 1,
                               "playing": 1, "capacity": 1}
            stats = c.get("/api/experimenter/stats", params={"token": TOKEN}).json()
            assert stats["places"] == {"capacity": 1, "used": 1, "waiting": 1}
            play_trial(first)  # the first's world closes: its place goes to the second
            assert receive_until(second, "trial")[0]["type"] == "loading"
            waiting = first.receive_json()  # and the first waits behind the second
            assert waiting["type"] == "waiting" and waiting["index"] == 1
            play_trial(second)
            assert receive_until(first, "trial")[-1]["index"] == 1


def test_the_experimenter_sees_gaps_and_restarts(client):
    creds = client.post("/api/participants").json()
    with client.websocket_connect("/ws") as ws:
        join(client, ws, creds)
        ws.send_json({"type": "start"})
        ws.receive_json()
        time.sleep(0.5)  # the test does not read: the server's sends are not held up,
        receive_until(ws, "trial_end")  # so the world steps on time
    stats = client.get("/api/experimenter/stats", params={"token": TOKEN}).json()
    lateness = stats["lateness"]
    assert {"restarts", "max_gap_ms"} <= set(lateness)
    assert 25 < lateness["max_gap_ms"] < 5000
    table = client.get("/api/experimenter/participants", params={"token": TOKEN}).json()
    row = table["participants"][0]["trials"][0]
    assert 25 < row["max_gap_ms"] < 5000 and row["restarts"] >= 0
    page = client.get("/static/experimenter.js").text
    assert "restarts" in page and "max_gap_ms" in page


def test_a_stall_shows_as_a_gap_and_a_restart(client):
    """A world that stops for a while (a blocked loop) is seen as its largest gap and a
    schedule restart, where the lateness of its steps says little."""
    server = client.server

    def slow_factory(trial, path, metadata, seed):
        world = TrialWorld(trial, path, metadata, seed=seed)
        step = world.step

        def stalling(keys):
            if world.steps == 10:
                time.sleep(0.6)  # on the event loop, as a compile would
            return step(keys)
        world.step = stalling
        return world
    from goalcycle_suite.study.world import TrialWorld
    server.world_factory = slow_factory
    with client.websocket_connect("/ws") as ws:
        creds, _ = join(client, ws)
        play_trial(ws)
    row = client.get("/api/experimenter/participants",
                     params={"token": TOKEN}).json()["participants"][0]["trials"][0]
    assert row["max_gap_ms"] >= 550 and row["restarts"] == 1
    lateness = client.get("/api/experimenter/stats", params={"token": TOKEN}).json()["lateness"]
    assert lateness["max_gap_ms"] >= 550 and lateness["restarts"] == 1
    assert lateness["max_ms"] < 550  # the lateness alone would not show the stall


def test_experimenter_page_takes_its_token_from_the_address_only(client):
    bearer = {"Authorization": f"Bearer {TOKEN}"}
    refused = client.get("/experimenter", headers=bearer)
    assert refused.status_code == 403 and "?token=" in refused.json()["detail"]
    assert client.get("/experimenter", params={"token": TOKEN}).status_code == 200
    assert client.get("/api/experimenter/stats", headers=bearer).status_code == 200
    assert "URLSearchParams(location.search).get(\"token\")" in \
        client.get("/static/experimenter.js").text


def test_sign_up_checks_the_origin_and_caps_the_body(client):
    evil = {"Origin": "http://evil.example", "Content-Type": "text/plain"}
    refused = client.post("/api/participants", headers=evil, content=b"x")
    assert refused.status_code == 403 and "Origin" in refused.json()["detail"]
    assert client.post("/api/participants", headers={"Origin": "null"}).status_code == 403
    assert client.post("/api/participants",
                       headers={"Sec-Fetch-Site": "cross-site"}).status_code == 403
    big = client.post("/api/participants", content=b"x" * (5 << 20),
                      headers={"Origin": "http://testserver"})
    assert big.status_code == 413 and "at most 1024 bytes" in big.json()["detail"]

    def chunks():
        for _ in range(8):
            yield b"y" * 512
    assert client.post("/api/participants", content=chunks()).status_code == 413
    assert not client.server.registry.participants  # none of these made a participant
    ok = client.post("/api/participants", headers={"Origin": "http://testserver"})
    assert ok.status_code == 200 and ok.json()["participant"] == "p0001"


def test_a_refused_sign_up_says_when_to_retry(client):
    responses = [client.post("/api/participants") for _ in range(40)]
    refused = next(r for r in responses if r.status_code == 429)
    assert refused.headers["Retry-After"] == "1" and refused.json()["retry_after"] == 1
    time.sleep(1.1)
    assert client.post("/api/participants").status_code == 200


def test_study_file_cap_and_output_folder(tmp_path):
    trial = {"name": "t", "probe": SOLO}
    study = parse_study({"study": {"name": "s"}, "trials": [trial]})
    assert study.max_playing == DEFAULT_MAX_PLAYING == 16 and study.out is None
    for bad in (0, -1, 1.5, True, "8", 100_000):
        with pytest.raises(StudyError, match=r"max_playing .* must be a whole number"):
            parse_study({"study": {"name": "s", "max_playing": bad}, "trials": [trial]})
    (tmp_path / "sub").mkdir()
    path = tmp_path / "sub" / "s.toml"
    path.write_text(f'[study]\nname = "s"\nout = "results"\nmax_playing = 4\n'
                    f'[[trials]]\nname = "t"\nprobe = "{SOLO}"\n')
    study = load_study(path)
    assert study.out == os.fspath(tmp_path / "sub" / "results") and study.max_playing == 4
    with pytest.raises(StudyError, match=r"study file .*missing.toml' does not exist"):
        load_study(tmp_path / "missing.toml")
    with pytest.raises(StudyError, match="is a folder"):
        load_study(tmp_path)


def _command(*args, env=None, timeout=60):
    env = {k: v for k, v in (env or os.environ).items() if k not in ("MUJOCO_GL", "DISPLAY")}
    return subprocess.run([sys.executable, "-m", "goalcycle_suite.study", *args], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=timeout)


def test_the_command_fails_cleanly():
    checked = _command("check", os.fspath(EXAMPLE))  # no display, no MUJOCO_GL
    assert checked.returncode == 0 and checked.stderr == "", checked.stderr
    assert "at most 16 playing at once" in checked.stdout
    missing = _command("check", "no/such/study.toml")
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert "error: study file 'no/such/study.toml' does not exist" in missing.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        served = _command("serve", os.fspath(EXAMPLE), "--port", str(port), "--no-warmup",
                          "--out", os.fspath(REPO / "runs" / "never"),
                          env=dict(os.environ, GOALCYCLE_STUDY_TOKEN=TOKEN))
    assert served.returncode == 2 and "Traceback" not in served.stderr
    assert f"--port {port}: 127.0.0.1:{port} cannot be listened on" in served.stderr
    assert "experimenter" not in served.stdout and TOKEN not in served.stdout + served.stderr


def _serve(study_file, out, port, *extra, env=None):
    return subprocess.Popen(
        [sys.executable, "-m", "goalcycle_suite.study", "serve", os.fspath(study_file),
         "--port", str(port), "--out", os.fspath(out), *extra],
        cwd=REPO, env=dict(os.environ, GOALCYCLE_STUDY_TOKEN=TOKEN, **(env or {})),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(process):
    if process.poll() is None:
        process.kill()
    return process.communicate(timeout=30)[0]


def test_kill_9_loses_at_most_the_last_flush(tmp_path):
    """The real command killed with SIGKILL mid-trial, then started again on the same
    folder: the trial's flushed steps are kept, listed as interrupted, and the
    participant reconnects to the next trial."""
    from websockets.sync.client import connect
    import urllib.request
    study_file = tmp_path / "crash.toml"
    study_file.write_text(f'[study]\nname = "crash"\n[[trials]]\nname = "solo"\n'
                          f'probe = "{SOLO}"\nlength = 3000\n[[trials]]\nname = "again"\n'
                          f'probe = "{SOLO}"\nlength = 30\n')
    port, out = free_port(), tmp_path / "out"
    base = f"http://127.0.0.1:{port}"
    process = _serve(study_file, out, port, "--no-warmup")
    try:
        assert wait_for(lambda: _get(base + "/api/study") is not None, timeout=60)
        request = urllib.request.Request(base + "/api/participants", method="POST")
        creds = json.loads(urllib.request.urlopen(request, timeout=10).read())
        with connect(f"ws://127.0.0.1:{port}/ws") as ws:
            ws.send(json.dumps({"type": "hello", **creds}))
            while json.loads(ws.recv(timeout=30))["type"] != "trial":
                pass
            ws.send(json.dumps({"type": "start"}))
            ws.send(json.dumps({"type": "keys", "keys": ["w"]}))
            for _ in range(75):
                assert json.loads(ws.recv(timeout=10))["type"] == "state"
            process.kill()  # SIGKILL: no handler runs, the recorder never closes its file
            process.wait(timeout=30)
    finally:
        _stop(process)
    folder = out / "crash" / creds["participant"]
    assert sorted(os.listdir(folder)) == [".01_solo.mcap.0.part", "participant.json"]
    assert json.loads((folder / "participant.json").read_text())["trials"] == []
    # started again on the same folder (in this process: the same code as `serve`)
    app = create_app(load_study(study_file), out, token=TOKEN, warmup=False)
    assert sorted(os.listdir(folder)) == ["01_solo.mcap", "participant.json"]
    trajectory = read_trajectory(folder / "01_solo.mcap", allow_truncated=True)
    assert 60 <= trajectory.num_steps <= 75 and trajectory.source == "human"
    np.testing.assert_array_equal(trajectory.actions[-30:, 0], 1.0)  # W, as played
    row = json.loads((folder / "participant.json").read_text())["trials"][0]
    assert (row["index"], row["status"], row["recovered"], row["steps"]) == \
        (0, "interrupted", True, trajectory.num_steps)
    assert [r["file"] for r in app.state.study_server.recovered] == ["01_solo.mcap"]
    with TestClient(app) as c:
        with c.websocket_connect("/ws") as ws:
            ws.send_json({"type": "hello", **creds})
            welcome, loading = ws.receive_json(), ws.receive_json()
            assert welcome["next"] == 1 and loading["trial"]["name"] == "again"


@pytest.mark.slow
def test_a_bot_trial_starting_does_not_stall_another_participant(tmp_path):
    """With numba's cache cleared, one participant plays while another starts a trial
    beside the bot (a kind the first trial is not): the first's largest gap between two
    states stays under 100 ms (the kernels compile in the warm-up, before serving; the
    world is built in a worker thread)."""
    import hashlib
    import threading
    from websockets.sync.client import connect
    import urllib.request
    study_file = tmp_path / "gap.toml"
    study_file.write_text(f'[study]\nname = "gap"\n[[trials]]\nname = "solo"\n'
                          f'probe = "{SOLO}"\nlength = 1800\n[[trials]]\nname = "bot"\n'
                          f'task = "{BOT}"\ncoplayer = "bot"\ndropout = "half"\n'
                          'length = 60\n')
    out = tmp_path / "out"
    # a participant who has played the first trial, as a restarted server finds them
    key = "second-participant-key"
    (out / "gap" / "p0100").mkdir(parents=True)
    (out / "gap" / "p0100" / "participant.json").write_text(json.dumps(
        {"participant": "p0100", "key_sha256": hashlib.sha256(key.encode()).hexdigest(),
         "trials": [{"index": 0, "trial": "solo", "status": "completed"}]}))
    (tmp_path / "numba").mkdir()  # an empty cache: every kernel compiles in this server
    port = free_port()
    process = _serve(study_file, out, port, env={"NUMBA_CACHE_DIR": os.fspath(tmp_path / "numba")})
    try:
        assert wait_for(lambda: _get(f"http://127.0.0.1:{port}/api/study") is not None,
                        timeout=240)
        request = urllib.request.Request(f"http://127.0.0.1:{port}/api/participants",
                                         method="POST")
        first = json.loads(urllib.request.urlopen(request, timeout=10).read())
        arrivals, stop = [], threading.Event()
        with connect(f"ws://127.0.0.1:{port}/ws") as a:
            a.send(json.dumps({"type": "hello", **first}))
            while json.loads(a.recv(timeout=30))["type"] != "trial":
                pass
            a.send(json.dumps({"type": "start"}))

            def read():
                while not stop.is_set():
                    if json.loads(a.recv(timeout=10))["type"] == "state":
                        arrivals.append(time.perf_counter())
            reader = threading.Thread(target=read, daemon=True)
            reader.start()
            time.sleep(1.0)  # the first participant's world steadily stepping
            with connect(f"ws://127.0.0.1:{port}/ws") as b:
                begin = time.perf_counter()
                b.send(json.dumps({"type": "hello", "participant": "p0100", "key": key}))
                seen = []
                while not seen or seen[-1] != "trial":
                    seen.append(json.loads(b.recv(timeout=60))["type"])
                assert seen == ["welcome", "loading", "trial"]
                b.send(json.dumps({"type": "start"}))
                while json.loads(b.recv(timeout=30))["type"] != "trial_end":
                    pass
                time.sleep(0.3)
                end = time.perf_counter()
            stop.set()
            reader.join(timeout=15)
    finally:
        output = _stop(process)
    during = [t for t in arrivals if begin - 0.2 <= t <= end]
    assert len(during) >= 30 * (end - begin) * 0.8, output  # the first went on playing
    gaps = np.diff(during)
    assert gaps.max() < 0.100, f"largest gap {gaps.max() * 1e3:.0f} ms\n{output}"
