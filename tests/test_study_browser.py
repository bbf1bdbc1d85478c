"""The study page in a real browser: Debian's headless Chromium driven by Selenium
(chromedriver from Debian's chromium-driver; scripts/system_deps.sh installs both).

The page loads, the canvas shows the world (the goals' colours are on screen, and go when
the goals are hidden), held keys move the avatar on the server, and the trial's MCAP
appears with source "human". Skipped where the browser is missing, except in CI.
"""

from __future__ import annotations

import colorsys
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

REPO = Path(__file__).resolve().parent.parent
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
PROBE = "empty_4goal_c1_b"  # three goals in view at the spawn
LENGTH = 300  # steps: 10 s

pytestmark = pytest.mark.slow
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


@pytest.fixture
def server(tmp_path):
    study = tmp_path / "browser.toml"
    study.write_text(f'[study]\nname = "browser"\nconsent = "Do you agree?"\n'
                     f'instructions = "Play."\n[[trials]]\nname = "solo"\n'
                     f'probe = "{PROBE}"\nlength = {LENGTH}\n')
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
        yield f"http://127.0.0.1:{port}", tmp_path / "out" / "browser"
    finally:
        process.terminate()
        process.communicate(timeout=30)


def goal_pixels(png: bytes, colors) -> list[int]:
    """For each goal colour, the screenshot's pixels of its hue (saturated ones)."""
    import imageio.v3 as iio
    image = iio.imread(io.BytesIO(png))[..., :3].reshape(-1, 3) / 255.0
    hsv = np.array([colorsys.rgb_to_hsv(*p) for p in image[::3]])  # every 3rd pixel
    counts = []
    for rgb in colors:
        hue = colorsys.rgb_to_hsv(*rgb)[0]
        distance = np.abs((hsv[:, 0] - hue + 0.5) % 1.0 - 0.5)
        counts.append(int(np.count_nonzero((distance < 0.03) & (hsv[:, 1] > 0.25)
                                           & (hsv[:, 2] > 0.2))))
    return counts


def set_goals_visible(driver, visible: bool) -> None:
    driver.execute_script(
        "const v = arguments[0]; window.study.scene.traverse(o => { "
        "if (o.name.startsWith('goal_')) o.visible = v; }); window.study.render();", visible)


def test_a_participant_plays_a_trial_in_chromium(server):
    base, out = server
    profile = tempfile.mkdtemp(prefix="study_chromium_")
    driver = chromium(profile)
    try:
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
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)
    path = out / participant / "01_solo.mcap"
    trajectory = read_trajectory(path)
    assert trajectory.source == "human" and trajectory.complete
    assert trajectory.num_steps == LENGTH and trajectory.metadata["participant_id"] == participant
    forward = trajectory.actions[:, 0] == 1.0
    assert 15 <= forward.sum() <= 45  # about a second of W at 30 steps per second
    row = json.loads((out / participant / "participant.json").read_text())["trials"][0]
    assert row["status"] == "completed"
