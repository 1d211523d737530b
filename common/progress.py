"""Progress of a whole run (``launch.py all``) from the services' stats: a tqdm bar on a terminal, else a log
line when the learner first reports, after each new batch trained (at most every ``min_gap_s``) and every
``every_s`` seconds (log files and CI stay readable).

Besides env steps trained, versions, labels and return, it says how long: the training rate and the time left
at that rate, and what each side waited for over the last ``window_s`` seconds — actors for new policy weights
(the learner is the slower side; by design on one machine, ``actor.chunks_ahead = 0``), the learner for chunks
(the actors are) or, in seed mode, for labels.
"""
from __future__ import annotations

import logging
import sys
import time
from collections import deque

from tqdm import tqdm

log = logging.getLogger("hppg.all")


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


class RunProgress:
    def __init__(self, board, total_steps: int, every_s: float = 60.0, stream=None, window_s: float = 60.0,
                 min_gap_s: float = 10.0, clock=time.monotonic):
        self.board, self.total, self.every_s = board, int(total_steps), every_s
        self.window_s, self.min_gap_s, self.clock = window_s, min_gap_s, clock
        stream = stream or sys.stderr
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.bar = tqdm(total=self.total or None, unit="step", desc="trained", file=stream, dynamic_ncols=True,
                        disable=not self.tty, smoothing=0.05)
        self.started = clock()
        self._next_log = 0.0
        self._last_logged_steps = -1
        self._last_log = -float("inf")
        self._waits: deque = deque()    # (time, actors' waited s, actors alive, learner's waited s)

    # ---- what is shown
    def waiting(self, now: float) -> dict:
        """Percent of the last ``window_s`` seconds each side spent waiting for the other."""
        b = self.board
        sample = (now, b.value("actor", "waited_for_weights_s"), max(1, len(b.nodes("actor"))),
                  b.value("learner", "waited_for_chunks_s") + b.value("learner", "label_wait_seconds"))
        self._waits.append(sample)
        while len(self._waits) > 2 and now - self._waits[1][0] >= self.window_s:
            self._waits.popleft()
        first = self._waits[0]
        span = now - first[0]
        if span < 1.0:
            return {}
        actors = (sample[1] - first[1]) / (span * sample[2])
        learner = (sample[3] - first[3]) / span
        return {"actors_wait_weights": f"{min(1.0, max(0.0, actors)):.0%}",
                "learner_wait_data": f"{min(1.0, max(0.0, learner)):.0%}"}

    def fields(self) -> dict:
        b = self.board
        returns = [s.counters["mean_return_last20"] for s in b.nodes("actor") if "mean_return_last20" in s.counters]
        out = {"policy_v": int(b.value("learner", "policy_version")),
               "reward_v": int(b.max_value("learner", "reward_version")),
               "labels": int(b.value("preference", "labels_stored")),
               "return": round(sum(returns) / len(returns), 2) if returns else None}
        passed_over = int(b.value("learner", "env_steps_passed_over"))
        if passed_over:
            out["warmup_steps"] = passed_over   # of the env steps, those passed over untrained (reward warm-up)
        return out

    def pace(self, trained: int, now: float) -> str:
        """``12.3 steps/s, 4 min 10 s left`` (the rate over the run so far, startup included)."""
        elapsed = now - self.started
        if trained <= 0 or elapsed <= 0:
            return "rate not known yet"
        rate = trained / elapsed
        text = f"{rate:.1f} steps/s over {_duration(elapsed)}"
        if self.total:
            text += f", ~{_duration(max(0, self.total - trained) / rate)} left"
        return text

    # ---- output
    def update(self) -> None:
        now = self.clock()
        trained = int(self.board.value("learner", "env_steps"))
        waits = self.waiting(now)
        if self.tty:
            shown = min(trained, self.total) if self.total else trained
            self.bar.set_postfix({**self.fields(), **waits}, refresh=False)
            self.bar.update(shown - self.bar.n)     # through update, so tqdm measures the rate and time left
            self.bar.refresh()
            return
        fields = self.fields()
        if fields["policy_v"] < 1:
            return                       # nothing trained yet: the first line comes with the first version
        new_batch = trained != self._last_logged_steps and now - self._last_log >= self.min_gap_s
        if not new_batch and now < self._next_log:
            return                       # the supervisor calls this 5 times a second; log lines are rarer
        self._next_log, self._last_log, self._last_logged_steps = now + self.every_s, now, trained
        budget = f"/{self.total}" if self.total else ""
        line = (f"progress: {trained}{budget} env steps trained ({self.pace(trained, now)}); "
                + ", ".join(f"{k} {v}" for k, v in fields.items()))
        if waits:
            line += (f"; last {_duration(min(self.window_s, now - self._waits[0][0]))}: actors waited for weights "
                     f"{waits['actors_wait_weights']}, the learner for chunks/labels {waits['learner_wait_data']}")
        log.info("%s", line)

    def close(self) -> None:
        self.bar.close()
