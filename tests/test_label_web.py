"""The labeller's local web server over real HTTP (stdlib client), without a preference service behind it,
and the label command's bad-input paths."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from common.config import Config
from common.transport import free_port
from preference_service.web_server import LabelApp, make_server

REPO = Path(__file__).resolve().parents[1]
TOKEN = "t0ken-of-ann"


@pytest.fixture
def page():
    cfg = Config()
    cfg.transport.connect = ["tcp/127.0.0.1:9"]
    app = LabelApp(cfg, "ann", token=TOKEN)
    server = make_server(app, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield app, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def get(url, headers=None):
    req = urllib.request.Request(url, headers={"X-HPPG-Token": TOKEN, **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def post(url, body: bytes, headers=None):
    req = urllib.request.Request(url, data=body, method="POST", headers={"Content-Type": "application/json",
                                                                         "X-HPPG-Token": TOKEN, **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_page_and_static_files(page):
    _, base = page
    status, headers, body = get(base + "/")
    assert status == 200 and b"Which clip is better?" in body and headers["Content-Type"].startswith("text/html")
    status, _, body = get(base + "/app.js")
    assert status == 200 and b'"1": "left"' in body and b'"4": "incomparable"' in body
    assert get(base + "/../../etc/passwd")[0] == 404
    assert get(base + "/nothing")[0] == 404


def test_unreachable_service_is_reported_not_crashed(page):
    app, base = page
    app.connect_error = "cannot reach the preference service's router at tcp/127.0.0.1:9: refused"
    status, data = post(base + "/api/pair", b"{}")
    assert status == 200 and data["status"] == "unreachable" and "tcp/127.0.0.1:9" in data["message"]
    code, reply = post(base + "/api/label", json.dumps({"label_id": "a1", "pair_id": "p1", "lease_id": "l1",
                                                         "choice": "left"}).encode())
    assert code == 503 and reply["status"] == "unreachable"


@pytest.mark.parametrize("body, expected", [
    (b"{not json", "bad JSON"),
    (b"[1, 2]", "bad JSON"),
    (json.dumps({"label_id": "a1", "pair_id": "p1", "lease_id": "l1", "choice": "maybe"}).encode(), "bad label"),
    (json.dumps({"label_id": "a b", "pair_id": "p1", "lease_id": "l1", "choice": "left"}).encode(), "bad label"),
    (json.dumps({"pair_id": "p1", "lease_id": "l1", "choice": "left"}).encode(), "bad label"),
    (b"x" * (70 * 1024), "too big"),
])
def test_bad_label_posts_get_clear_errors(page, body, expected):
    _, base = page
    code, reply = post(base + "/api/label", body)
    assert code == 400 and reply["status"] == "error" and expected in reply["message"]


def test_clips_are_served_with_byte_ranges(page):
    app, base = page
    left, right = bytes(range(256)) * 4, b"R" * 100
    app._clips["pair1"] = (left, right, "text/html")           # the wire's type is never what is served
    status, headers, body = get(base + "/clip/pair1/left")
    assert status == 200 and body == left and headers["Content-Type"] == "video/webm"
    assert headers["Accept-Ranges"] == "bytes"
    status, headers, body = get(base + "/clip/pair1/left", {"Range": "bytes=10-19"})
    assert status == 206 and body == left[10:20] and headers["Content-Range"] == f"bytes 10-19/{len(left)}"
    status, headers, body = get(base + "/clip/pair1/right", {"Range": "bytes=90-"})
    assert status == 206 and body == b"R" * 10
    status, _, body = get(base + "/clip/pair1/right", {"Range": "bytes=-5"})
    assert status == 206 and body == b"R" * 5
    assert get(base + "/clip/pair1/right", {"Range": "bytes=500-"})[0] == 416
    assert get(base + "/clip/other/left")[0] == 404


def test_label_command_bad_input():
    run = lambda *a: subprocess.run([sys.executable, "-m", "preference_service.label_client", *a], cwd=REPO,
                                    capture_output=True, text=True, timeout=60)
    bad = run("--synthetic", "psychic")
    assert bad.returncode == 2 and "psychic" in bad.stderr
    bad = run("--synthetic", "--set", "label.delay_s=-1")
    assert bad.returncode == 2 and "delay_s" in bad.stderr
    bad = run("--synthetic", "oracle", "--gamma", "1.5", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert bad.returncode == 2 and "gamma" in bad.stderr
    nobody = run("--synthetic", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert nobody.returncode == 1 and "cannot reach" in nobody.stderr
    helped = run("--help")
    assert helped.returncode == 0 and "--synthetic" in helped.stdout and "--delay" in helped.stdout


def test_only_the_labellers_own_page_may_act(page):
    """No Host/Origin check, no token, a GET that took a lease: any web page the labeller visited could label
    in their name (issue 16). Now each is refused, and every reply carries the security headers."""
    app, base = page
    app._clips["pair1"] = (b"L" * 10, b"R" * 10, "text/html")
    label = json.dumps({"label_id": "a1", "pair_id": "p1", "lease_id": "l1", "choice": "left"}).encode()
    assert post(base + "/api/pair", b"{}", {"X-HPPG-Token": "guess"})[0] == 403
    assert post(base + "/api/label", label, {"X-HPPG-Token": ""})[0] == 403
    assert post(base + "/api/pair", b"{}", {"Host": "evil.example:80"})[0] == 403        # DNS rebinding
    assert post(base + "/api/label", label, {"Origin": "http://evil.example"})[0] == 403   # a cross-site form
    assert get(base + "/api/pair")[0] == 405                                             # leases only by POST
    assert get(base + "/clip/pair1/left", {"X-HPPG-Token": ""})[0] == 403
    status, headers, body = get(base + f"/clip/pair1/left?token={TOKEN}", {"X-HPPG-Token": ""})
    assert status == 200 and body == b"L" * 10 and headers["Content-Type"] == "video/webm"
    status, headers, _ = get(base + "/", {"X-HPPG-Token": ""})                          # the page itself: no secret
    assert status == 200
    for h in (headers, get(base + "/clip/pair1/left")[1]):
        assert h["X-Content-Type-Options"] == "nosniff" and "frame-ancestors 'none'" in h["Content-Security-Policy"]
