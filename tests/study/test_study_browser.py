"""The study page in a real browser: Debian's headless Chromium driven by Selenium
(chromedriver from Debian's chromium-driver; scripts/system_deps.sh installs both).

The page loads, the canvas shows the world (the goals' colours are on screen, and go when
the goals are hidden), held keys move the avatar on the server, and the trial's MCAP
appears with source "human". Skipped where the browser is missing, except in CI.
"""

from __future__ import annotations

import colorsys
import contextlib
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fastapi")
webdriver = pytest.importorskip("selenium.webdriver")

from goalcycle_suite.recording import read_trajectory  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
PROBE = "empty_4goal_c1_b"  # three goals in view at the spawn
LENGTH = 300  # steps: 10 s

pytestmark = pytest.mark.browser  # Debian's Chromium and ChromeDriver
if not (CHROMIUM and CHROMEDRIVER):  # a missing browser fails the suite, never skips it
    raise RuntimeError("the study page's browser test needs Debian's chromium and "
                       "chromium-driver (scripts/system_deps.sh installs them)")

# Flags for a root, GPU-less, network-less machine: no sandbox, WebGL through
# SwiftShader, and none of Chromium's background connections.
CHROMIUM_FLAGS = ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                  "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--no-first-run", "--disable-quic",
                  "--window-size=900,900"]


def chromium(profile: str):
    from selenium.webdriver.chrome.service import Service
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS + [f"--user-data-dir={profile}"]:
        options.add_argument(flag)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout=30.0, every=0.1):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError("timed out")


def start_server(tmp_path, study_text: str, name: str):
    """The real command on a free port; returns the process, the base address and the
    study's output folder once it answers."""
    study = tmp_path / f"{name}.toml"
    study.write_text(study_text)
    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "goalcycle_suite.study", "serve", os.fspath(study),
         "--port", str(port), "--out", os.fspath(tmp_path / "out")],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=dict(os.environ, GOALCYCLE_STUDY_TOKEN="browser-test-token"))
    import urllib.request

    def up():
        try:
            return urllib.request.urlopen(f"http://127.0.0.1:{port}/api/study", timeout=2).read()
        except OSError:
            return None
    try:
        wait_until(up, timeout=90, every=0.3)
    except BaseException:
        process.kill()
        raise
    return process, f"http://127.0.0.1:{port}", tmp_path / "out" / name


@pytest.fixture
def server(tmp_path):
    process, base, out = start_server(
        tmp_path, f'[study]\nname = "browser"\nconsent = "Do you agree?"\n'
        f'instructions = "Play."\n[[trials]]\nname = "solo"\n'
        f'probe = "{PROBE}"\nlength = {LENGTH}\n', "browser")
    try:
        yield base, out
    finally:
        process.terminate()
        process.communicate(timeout=30)


@pytest.fixture
def browser():
    profile = tempfile.mkdtemp(prefix="study_chromium_")
    driver = chromium(profile)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """colorsys.rgb_to_hsv over an (n, 3) array, vectorised (the per-pixel loop took
    seconds of the trial's time on a busy machine)."""
    r, g, b = rgb.T
    maxc, minc = rgb.max(axis=1), rgb.min(axis=1)
    span = maxc - minc
    safe = np.where(span > 0, span, 1.0)
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    h = np.where(r == maxc, bc - gc, np.where(g == maxc, 2.0 + rc - bc, 4.0 + gc - rc))
    h = np.where(span > 0, (h / 6.0) % 1.0, 0.0)
    s = np.where(maxc > 0, span / np.where(maxc > 0, maxc, 1.0), 0.0)
    return np.stack([h, s, maxc], axis=1)


def goal_pixels(png: bytes, colors) -> list[int]:
    """For each goal colour, the screenshot's pixels of its hue (saturated ones)."""
    import imageio.v3 as iio
    image = iio.imread(io.BytesIO(png))[..., :3].reshape(-1, 3) / 255.0
    hsv = rgb_to_hsv(image[::3])  # every 3rd pixel
    counts = []
    for rgb in colors:
        hue = colorsys.rgb_to_hsv(*rgb)[0]
        distance = np.abs((hsv[:, 0] - hue + 0.5) % 1.0 - 0.5)
        counts.append(int(np.count_nonzero((distance < 0.03) & (hsv[:, 1] > 0.25)
                                           & (hsv[:, 2] > 0.2))))
    return counts


def test_the_vectorised_hsv_is_colorsys():
    rgb = np.random.default_rng(0).random((500, 3))
    rgb[:50] = rgb[:50, :1]  # greys
    rgb[50:60] = 0.0
    expected = np.array([colorsys.rgb_to_hsv(*p) for p in rgb])
    np.testing.assert_allclose(rgb_to_hsv(rgb), expected, atol=1e-12)


def set_goals_visible(driver, visible: bool) -> None:
    driver.execute_script(
        "const v = arguments[0]; window.study.scene.traverse(o => { "
        "if (o.name.startsWith('goal_')) o.visible = v; }); window.study.render();", visible)


def test_a_participant_plays_a_trial_in_chromium(server, browser):
    base, out = server
    driver = browser
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    driver.get(base + "/")
    agree = wait_until(lambda: driver.find_element(By.ID, "agree").is_displayed()
                       and driver.find_element(By.ID, "agree"))
    assert "Do you agree?" in driver.find_element(By.ID, "consent-text").text
    agree.click()
    wait_until(lambda: driver.execute_script("return window.study.phase") == "ready")
    wait_until(lambda: driver.execute_script("return window.study.frames") > 5)
    canvas = driver.find_element(By.ID, "canvas")
    assert canvas.size == {"width": 640, "height": 480}
    trial = driver.execute_script("return window.study.trial")
    colors = [[e["spheres"][0]["color"].get(c, 0.0) for c in "rgb"]
              for e in trial["world"]["entities"] if e["id"].startswith("goal_")]
    assert len(colors) == 4
    driver.find_element(By.ID, "start").click()
    wait_until(lambda: driver.execute_script("return window.study.phase") == "playing")
    # the world on the canvas: the colours of the goals in view (three of them at
    # this probe's spawn) are on screen, and go when the goals are hidden
    shown = goal_pixels(canvas.screenshot_as_png, colors)
    set_goals_visible(driver, False)
    hidden = goal_pixels(canvas.screenshot_as_png, colors)
    set_goals_visible(driver, True)
    assert (np.subtract(shown, hidden) > 200).sum() >= 2, (shown, hidden)
    # held keys move the avatar on the server
    before = driver.execute_script("return window.study.state")
    ActionChains(driver).key_down("w").perform()
    time.sleep(1.0)
    ActionChains(driver).key_up("w").perform()
    after = driver.execute_script("return window.study.state")
    moved = np.linalg.norm(np.subtract(after["players"][0]["p"], before["players"][0]["p"]))
    assert after["step"] > before["step"] and moved > 1.0
    wait_until(lambda: driver.execute_script("return window.study.done"), timeout=30)
    assert "Thank you" in driver.find_element(By.ID, "overlay-title").text
    participant = driver.execute_script("return window.study.participant.participant")
    assert driver.execute_script("return window.study.errors") == []
    path = out / participant / "01_solo.mcap"
    trajectory = read_trajectory(path)
    assert trajectory.source == "human" and trajectory.complete
    assert trajectory.num_steps == LENGTH and trajectory.metadata["participant_id"] == participant
    forward = trajectory.actions[:, 0] == 1.0
    assert 15 <= forward.sum() <= 45  # about a second of W at 30 steps per second
    row = json.loads((out / participant / "participant.json").read_text())["trials"][0]
    assert row["status"] == "completed"


def phase(driver) -> str:
    return driver.execute_script("return window.study.phase")


def test_held_keys_do_not_carry_into_the_next_round(tmp_path, browser):
    """W held to the end of round 1 and released between rounds: round 2, started with
    no key held, records no input (the page used to forget the keys without telling the
    server, which kept them)."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    process, base, out = start_server(
        tmp_path, f'[study]\nname = "rounds"\n[[trials]]\nname = "one"\n'
        f'probe = "{PROBE}"\nlength = 60\n[[trials]]\nname = "two"\n'
        f'probe = "{PROBE}"\nlength = 60\n', "rounds")
    try:
        driver = browser
        driver.get(base + "/")
        wait_until(lambda: driver.find_element(By.ID, "agree").is_displayed())
        driver.find_element(By.ID, "agree").click()
        wait_until(lambda: phase(driver) == "ready")
        driver.find_element(By.ID, "start").click()
        wait_until(lambda: phase(driver) == "playing")
        ActionChains(driver).key_down("w").perform()  # held to the end of round 1
        wait_until(lambda: phase(driver) in ("between", "loading", "ready"), timeout=30)
        ActionChains(driver).key_up("w").perform()  # released between the rounds
        wait_until(lambda: phase(driver) == "ready")
        assert driver.execute_script("return window.study.trial.index") == 1
        driver.find_element(By.ID, "start").click()  # round 2 with no key held
        wait_until(lambda: driver.execute_script("return window.study.done"), timeout=30)
        participant = driver.execute_script("return window.study.participant.participant")
        assert driver.execute_script("return window.study.errors") == []
        # the experimenter's page shows the schedule restarts and each trial's largest gap
        driver.get(base + "/experimenter?token=browser-test-token")
        wait_until(lambda: driver.execute_script("return window.experimenter?.refreshed"))
        stats = driver.find_element(By.ID, "stats").text
        assert "schedule restarts" in stats and "largest gap between two steps" in stats
        gaps = [row.find_elements(By.TAG_NAME, "td")[11].text
                for row in driver.find_elements(By.CSS_SELECTOR, "#trials tbody tr")]
        assert len(gaps) == 2 and all(g.endswith(" ms") and float(g[:-3]) > 30 for g in gaps)
    finally:
        process.terminate()
        process.communicate(timeout=30)
    first = read_trajectory(out / participant / "01_one.mcap")
    assert (first.actions[-10:, 0] == 1.0).all()  # W was held to the end of round 1
    second = read_trajectory(out / participant / "02_two.mcap")
    assert second.num_steps == 60
    assert int((second.actions[:, 0] != 0).sum()) == 0, second.actions[:, 0]
    np.testing.assert_array_equal(second.actions, 0.0)
    moved = np.linalg.norm(second.positions[-1, 0, :2] - second.positions[0, 0, :2])
    assert moved < 0.1


def test_a_refused_sign_up_waits_and_retries_by_itself(tmp_path, browser):
    """Sign-ups beyond the server's limit (HTTP 429): the page says to wait, tries again
    by itself, and never stores the error as the participant, also across a reload. Then
    every place is taken (max_playing = 1): the page shows the line, and the round loads
    by itself once the place frees up."""
    import threading
    import urllib.error
    import urllib.request
    from selenium.webdriver.common.by import By
    from websockets.sync.client import connect
    process, base, out = start_server(
        tmp_path, f'[study]\nname = "crowd"\nconsent = "Agree?"\nmax_playing = 1\n'
        f'[[trials]]\nname = "solo"\nprobe = "{PROBE}"\nlength = 30\n', "crowd")
    crowd, refused = threading.Event(), []
    held_place = contextlib.ExitStack()

    def sign_up_many():  # other people signing up, faster than the server lets them
        while not crowd.is_set():
            try:
                urllib.request.urlopen(urllib.request.Request(
                    base + "/api/participants", method="POST"), timeout=5)
            except urllib.error.HTTPError as error:
                refused.append(error.code)
            time.sleep(0.01)
    try:
        driver = browser
        # a record that an old page stored from a refused sign-up: discarded on load
        driver.get(base + "/")
        driver.execute_script("localStorage.setItem('goalcycle_study:crowd', "
                              "JSON.stringify({detail: 'too many new participants at once'}))")
        driver.get(base + "/")
        wait_until(lambda: driver.find_element(By.ID, "agree").is_displayed())
        assert driver.execute_script("return localStorage.getItem('goalcycle_study:crowd')") \
            is None
        # someone else holds the one place (their world built, not started)
        holder = json.loads(urllib.request.urlopen(urllib.request.Request(
            base + "/api/participants", method="POST"), timeout=10).read())
        place = held_place.enter_context(connect(base.replace("http", "ws") + "/ws"))
        place.send(json.dumps({"type": "hello", **holder}))
        while json.loads(place.recv(timeout=30))["type"] != "trial":
            pass
        others = threading.Thread(target=sign_up_many, daemon=True)
        others.start()
        wait_until(lambda: 429 in refused)

        def refused_or_in():
            text = driver.find_element(By.ID, "consent-status").text
            if "again" in text:
                return text
            return phase(driver) not in ("consent", "signing_up") and "in"
        for _ in range(5):  # the page may catch a token the others missed: try again
            driver.find_element(By.ID, "agree").click()
            status = wait_until(refused_or_in, timeout=20)
            if status != "in":
                break
            driver.execute_script("localStorage.clear()")
            driver.refresh()
            wait_until(lambda: driver.find_element(By.ID, "agree").is_displayed())
        assert "please wait" in status and "tries again by itself" in status
        assert driver.execute_script("return localStorage.getItem('goalcycle_study:crowd')") \
            is None
        crowd.set()
        others.join(timeout=10)
        wait_until(lambda: phase(driver) == "waiting", timeout=60)
        text = driver.find_element(By.ID, "overlay-text").text
        assert "Every place is taken" in text and "You are next" in text, text
        assert driver.find_element(By.ID, "overlay").is_displayed()
        held_place.close()  # the place frees up: the page's round loads by itself
        wait_until(lambda: phase(driver) == "ready", timeout=60)
        saved = json.loads(driver.execute_script(
            "return localStorage.getItem('goalcycle_study:crowd')"))
        assert set(saved) == {"participant", "key"}
        assert saved == driver.execute_script("return window.study.participant")
        assert driver.execute_script("return window.study.signupRetries") >= 1
        driver.refresh()  # a reload goes on as that participant
        wait_until(lambda: phase(driver) == "ready", timeout=60)
        assert driver.execute_script("return window.study.participant") == saved
    finally:
        crowd.set()
        held_place.close()
        process.terminate()
        process.communicate(timeout=30)
    assert (out / saved["participant"] / "participant.json").exists()
