"""Errors are said on the terminal where the user looks, in one line that names what to fix (no traceback):
an unreachable router, and a --run-name nobody is on (with the runs that are on the router)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

from common.transport import free_port

ROOT = Path(__file__).resolve().parent.parent
UNREACHABLE = "tcp/127.0.0.1:1"


def _launch(*argv: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "launch.py"), *argv], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), **kw)


class Lines:
    """Collects a process's stderr on a thread, so a test can wait for a line while it runs."""

    def __init__(self, stream):
        self.text = ""
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.text += line

    def wait_for(self, needle: str, timeout: float) -> bool:
        deadline = time.time() + timeout
        while time.time() < deadline and needle not in self.text:
            time.sleep(0.1)
        return needle in self.text


def test_a_service_given_an_unreachable_router_says_so_in_one_line(tmp_path):
    service = "learner"   # any service: launch.py turns the ConnectionError into the line
    proc = _launch(service, "--connect", UNREACHABLE, "--run-dir", str(tmp_path))
    out, err = proc.communicate(timeout=280)
    assert proc.returncode == 1, out + err
    assert f"launch.py {service}: cannot reach the Zenoh router at {UNREACHABLE}" in err, err
    assert "Traceback" not in err and ".cargo" not in err, err


def test_label_page_with_an_unreachable_router_says_so_on_the_terminal(tmp_path):
    proc = _launch("label", "--connect", UNREACHABLE, "--port", "0", "--run-dir", str(tmp_path))
    err = Lines(proc.stderr)
    try:
        assert err.wait_for(f"cannot reach the Zenoh router at {UNREACHABLE}", 60), err.text
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    assert proc.returncode == 0 and "Traceback" not in err.text, err.text


def test_status_with_a_wrong_run_name_names_it_and_the_runs_on_the_router(bus):
    bus.node("actor", "actor-0")                      # run "test" is on the router
    done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "status", "--connect", bus.endpoint,
                           "--run-name", "wrong", "--wait", "0.5"], capture_output=True, text=True, timeout=60,
                          cwd=ROOT)
    assert done.returncode == 1, done.stdout + done.stderr
    assert f"nobody is on run 'wrong' at {bus.endpoint} (runs on this router: test; pick one with --run-name)" \
        in done.stderr, done.stderr
    done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "status", "--connect", bus.endpoint,
                           "--run-name", "test", "--wait", "0.5"], capture_output=True, text=True, timeout=60,
                          cwd=ROOT)
    assert done.returncode == 0 and "run 'test'" in done.stdout and "alive/actor/actor-0" in done.stdout, done.stdout


def test_label_page_with_a_wrong_run_name_says_so_on_the_terminal_and_the_page(bus, tmp_path):
    bus.node("preference", "preference-0")            # something of run "test" is on the router
    port = free_port()
    proc = _launch("label", "--connect", bus.endpoint, "--run-name", "wrong", "--port", str(port),
                   "--run-dir", str(tmp_path))
    err, out = Lines(proc.stderr), Lines(proc.stdout)
    try:
        assert err.wait_for(f"connected to {bus.endpoint}", 60), err.text
        assert out.wait_for("#token=", 30), out.text
        token = out.text.split("#token=", 1)[1].split()[0]             # the page's address carries it
        request = urllib.request.Request(f"http://127.0.0.1:{port}/api/pair", data=b"{}", method="POST",
                                         headers={"X-HPPG-Token": token})
        with urllib.request.urlopen(request, timeout=30) as reply:
            page = json.loads(reply.read())
        expected = f"no preference service answers on run 'wrong' at {bus.endpoint} (runs on this router: test"
        assert page["status"] == "unreachable" and expected in page["message"], page
        assert err.wait_for(expected, 10), err.text
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)


def test_synthetic_labeller_with_a_wrong_run_name_says_so_once(bus, tmp_path):
    bus.node("preference", "preference-0")
    proc = _launch("label", "--synthetic", "--connect", bus.endpoint, "--run-name", "wrong",
                   "--run-dir", str(tmp_path), "--set", "label.poll_s=0.2")
    err = Lines(proc.stderr)
    try:
        assert err.wait_for("no preference service answers on run 'wrong'", 60), err.text
        time.sleep(1.5)                                 # several more tries meanwhile: still one line
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    assert err.text.count("no preference service answers") == 1, err.text
    assert "runs on this router: test" in err.text, err.text
