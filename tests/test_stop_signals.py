"""Signal handling that survives signals arriving inside signal handlers (real signals, real subprocesses)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import os, signal, sys, threading, time
from common.stop_signals import stop_on_signals
stop = threading.Event()
stop_on_signals(stop, "test")
print("ready", flush=True)
deadline = time.monotonic() + 60
while not stop.wait(0.001) and time.monotonic() < deadline:   # the main thread lives in Event.wait's lock
    pass
print("stopped cleanly" if stop.is_set() else "no signal", flush=True)
time.sleep(float(sys.argv[1]))                                 # "saving state" while a second signal may come
print("exited normally", flush=True)
"""


def _child(save_s: float) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(save_s)], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.stdout.readline().strip() == "ready"
    return proc


def test_first_signal_stops_cleanly():
    proc = _child(save_s=0.2)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0 and out.split() == ["stopped", "cleanly", "exited", "normally"], out


def test_a_burst_of_signals_never_deadlocks_and_the_second_exits_now():
    for _ in range(5):   # a burst lands at any point, also inside the handler of the first
        proc = _child(save_s=30.0)
        started = time.monotonic()
        while proc.poll() is None and time.monotonic() - started < 10:
            proc.send_signal(signal.SIGINT)   # (the kernel merges signals that come faster than they are handled)
            time.sleep(0.002)
        out, _ = proc.communicate(timeout=20)
        assert time.monotonic() - started < 10, "a second signal must not wait for the clean stop"
        assert proc.returncode == 128 + signal.SIGINT and "exited normally" not in out, out


def test_a_child_sees_when_its_supervisor_is_gone():
    """A child whose supervisor died is re-parented: its parent is no longer the pid it was given."""
    code = "from common.stop_signals import supervisor_gone; print(supervisor_gone())"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for given, expected in ((str(os.getpid()), "False"), (str(os.getpid() + 100000), "True"), ("", "False")):
        out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                             env={**env, "HPPG_SUPERVISOR_PID": given}).stdout.strip()
        assert out == expected, (given, out)
