"""SIGINT/SIGTERM handling that is safe however fast the signals come.

Python runs a signal handler in the main thread between two bytecodes, also in the middle of another
handler or while that thread holds a lock. A handler that sets a ``threading.Event`` takes the event's lock,
so a second Ctrl-C arriving inside the first handler deadlocks the process for good (seen: three quick
Ctrl-C left ``launch.py all`` stuck in ``Condition.__enter__`` with zombie children). Here Python's C-level
handler writes the signal's number to a pipe (``signal.set_wakeup_fd``: at once, even while the main thread
is blocked in C code such as a zenoh BLOCK put) and the Python handler does nothing; a watcher thread reads
the pipe and calls ``on_signal(count, signal)``, where taking locks, logging and printing are fine. ``count``
is 1 for the first signal, 2 for the second ...

Every process stops the same way: the first signal asks for a clean stop (checkpoints written, sessions
closed), the second exits at once (what must survive is durable against kill -9 anyway).
"""
from __future__ import annotations

import logging
import os
import signal
import threading
from typing import Callable

log = logging.getLogger("hppg.signals")
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _recorded_by_the_wakeup_fd(_signum, _frame) -> None:
    """The Python-level handler: nothing to do (and nothing that could take a lock)."""


class StopSignals:
    """Install on the main thread; ``on_signal(count, signal)`` runs on the watcher thread, once per signal.

    One pipe and watcher per process: a later instance (a second Node in one process, say) takes them over.
    """
    _shared: tuple[int, int] | None = None   # (read fd, write fd) of this process' pipe
    _current: "StopSignals | None" = None

    def __init__(self, on_signal: Callable[[int, signal.Signals], None]):
        self.on_signal = on_signal
        self.count = 0
        if StopSignals._shared is None:
            read_fd, write_fd = os.pipe()
            os.set_blocking(write_fd, False)
            StopSignals._shared = (read_fd, write_fd)
            threading.Thread(target=StopSignals._watch, args=(read_fd,), daemon=True, name="stop-signals").start()
        StopSignals._current = self
        signal.set_wakeup_fd(StopSignals._shared[1], warn_on_full_buffer=False)
        for signum in STOP_SIGNALS:
            signal.signal(signum, _recorded_by_the_wakeup_fd)

    @staticmethod
    def _watch(read_fd: int) -> None:
        while True:
            try:
                data = os.read(read_fd, 64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum not in STOP_SIGNALS:
                    continue   # the wakeup fd hears every signal with a Python handler; only these stop
                current = StopSignals._current
                current.count += 1
                current.on_signal(current.count, signal.Signals(signum))


def stop_on_signals(stop: threading.Event, who: str) -> StopSignals:
    """First SIGINT/SIGTERM: set ``stop``, so the loops end cleanly. Second: exit now, with 128 + its number."""
    def on_signal(count: int, signum: signal.Signals) -> None:
        if count == 1:
            stop.set()
            return
        log.warning("%s: %s again while stopping: exiting now", who, signum.name)
        logging.shutdown()
        os._exit(128 + signum.value)
    return StopSignals(on_signal)


# set by ``launch.py all`` in each child's environment: a child whose supervisor is gone stops by itself
SUPERVISOR_PID_ENV = "HPPG_SUPERVISOR_PID"


def supervisor_gone() -> bool:
    """True when this process was started by a supervisor that is no longer its parent (it died)."""
    pid = os.environ.get(SUPERVISOR_PID_ENV, "")
    return pid.isdigit() and os.getppid() != int(pid)
