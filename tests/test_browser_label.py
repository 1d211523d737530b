"""A real headless Chromium (Debian's ``chromium`` + ``chromium-driver``, driven by selenium) against the
labelling page of a real ``launch.py label`` process, connected over a real Zenoh router to a real
preference service: the page says when the service cannot be reached, both clips play, and pressing "1"
stores exactly one label ("left") in the database.

Needs ``apt-get install -y chromium chromium-driver`` and ``pip install selenium``. Without them the test is
skipped, unless ``HPPG_REQUIRE_BROWSER=1`` (CI sets it) turns their absence into a failure.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import sqlite3
import time
from pathlib import Path

import pytest

from tests.test_label_zenoh import LabelBus

CHROMIUM = os.environ.get("HPPG_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("HPPG_CHROMEDRIVER", "/usr/bin/chromedriver")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--autoplay-policy=no-user-gesture-required", "--window-size=1400,1000"]
pytestmark = pytest.mark.timeout(180)


def _browser_or_skip():
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not (Path(p).exists() or shutil.which(p))]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("python package selenium")
    if missing:
        text = f"headless browser test needs {', '.join(missing)} (apt-get install -y chromium chromium-driver)"
        if os.environ.get("HPPG_REQUIRE_BROWSER") == "1":
            pytest.fail(text)
        pytest.skip(text)


@pytest.fixture
def bus(tmp_path):
    b = LabelBus(tmp_path)
    yield b
    b.close()


@pytest.fixture
def driver(tmp_path):
    _browser_or_skip()
    os.environ.setdefault("SE_OFFLINE", "true")          # selenium-manager must never download anything
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS + [f"--user-data-dir={tmp_path / 'chromium-profile'}"]:
        options.add_argument(flag)
    drv = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    drv.set_page_load_timeout(30)
    yield drv
    drv.quit()


def _wait(predicate, timeout: float, what: str, interval: float = 0.2):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout}s waiting for {what} (last: {last!r})")


def _page_url(proc) -> str:
    line = proc.stdout.readline()
    match = re.search(r"http://127\.0\.0\.1:(\d+)/#token=[A-Za-z0-9_\-]+", line)
    assert match, f"label client did not print its page address: {line!r}"
    return match.group(0)


def test_chromium_plays_both_clips_and_key_1_stores_one_label(bus, driver):
    client = bus.start("preference_service.label_client", ["--labeller", "browser-ann", "--port", "0"],
                       log_name="label")
    url = _page_url(client)
    driver.get(url)
    # no preference service yet: the page says so clearly
    banner = _wait(lambda: driver.find_element("id", "banner").text, 30, "the unreachable banner")
    assert "Cannot reach the preference service" in banner

    bus.start_service("--set", "preference.clip_fps=10")
    node = bus.node("actor-feed")
    bus.wait_ready(node)
    bus.publish_segments(node, 2, length=20, view=128)
    _wait(lambda: driver.execute_script("return window.hppgState.pair !== null"), 30, "a pair on the page")

    states = _wait(lambda: _both_playing(driver), 30, "both videos playing")
    assert all(s[2] == 128 and s[3] == 128 and s[5] is None for s in states)   # decoded at viewing size
    before = [s[1] for s in states]
    time.sleep(0.6)
    after = driver.execute_script("return ['left','right'].map(id => document.getElementById(id).currentTime)")
    assert all(a != b for a, b in zip(after, before)), "the clips stopped playing"
    assert "Crafter" in driver.find_element("id", "task").text               # task instructions shown

    driver.find_element("tag name", "body").send_keys("1")
    _wait(lambda: bus.count("labels") >= 1, 30, "the label in the database")
    time.sleep(1.5)                                                          # no second label turns up
    con = sqlite3.connect(str(bus.db_path))
    rows = con.execute("SELECT choice, labeller FROM labels").fetchall()
    con.close()
    assert rows == [("left", "browser-ann")]
    ack = driver.execute_script("return window.hppgState.lastAck")
    assert ack["status"] == "stored"
    _wait(lambda: driver.find_element("id", "labelled").text == "1", 30, "progress to show 1 labelled")


def test_chromium_plays_a_comparison_pair_marked_as_evaluation(bus, driver):
    """``launch.py compare`` (two random agents, one matching clip each) serves its pair to the same labelling
    client; Chromium plays both clips under the evaluation banner, key 2 stores the label, compare reports it."""
    compare = bus.start("preference_service.compare_service",
                        ["--a", "random", "--b", "random", "--episodes", "1", "--clip-len", "20",
                         "--clips-per-episode", "1", "--name", "web", "--max-wait-s", "150",
                         "--set", "env.max_episode_steps=20", "--set", "env.view_size=128"], log_name="compare")
    client = bus.start("preference_service.label_client",
                       ["--labeller", "browser-eve", "--port", "0", "--run-name", f"{bus.run_name}-compare"],
                       log_name="label")
    driver.get(_page_url(client))
    _wait(lambda: driver.execute_script("return window.hppgState.pair !== null"), 90, "the comparison pair on the page")
    assert "Evaluation round" in driver.find_element("id", "banner").text

    states = _wait(lambda: _both_playing(driver), 30, "both comparison clips playing")
    assert all(s[2] == 128 and s[5] is None for s in states)
    driver.find_element("tag name", "body").send_keys("2")
    assert compare.wait(timeout=60) == 0                       # its only pair labelled: compare reports and exits
    report = json.loads((bus.run_dir / "compare" / "web" / "compare.json").read_text())
    assert report["games"] == 1 and report["open_pairs"] == 0
    db = bus.run_dir / "compare" / "web" / "preference" / "preferences.sqlite"
    con = sqlite3.connect(str(db))
    rows = con.execute("SELECT choice, labeller FROM labels").fetchall()
    prefs = con.execute("SELECT COUNT(*) FROM prefs").fetchone()[0]
    con.close()
    assert rows == [("right", "browser-eve")] and prefs == 0  # stored, and never a preference for a reward model


def _both_playing(driver):
    """[readyState, currentTime, videoWidth, videoHeight, paused, error code] of both clips once both play, else None."""
    states = driver.execute_script(
        "return ['left','right'].map(id => { const v = document.getElementById(id);"
        " return [v.readyState, v.currentTime, v.videoWidth, v.videoHeight, v.paused, v.error && v.error.code]; })")
    return states if all(s[0] >= 2 and s[1] > 0.3 and not s[4] for s in states) else None
