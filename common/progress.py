"""Progress of a whole run (``launch.py all``) from the services' stats: a tqdm bar on a terminal, else a log
line when the learner first reports and then every ``every_s`` seconds (log files and CI stay readable)."""
from __future__ import annotations

import logging
import sys
import time

from tqdm import tqdm

log = logging.getLogger("hppg.all")


class RunProgress:
    def __init__(self, board, total_steps: int, every_s: float = 60.0, stream=None):
        self.board, self.total, self.every_s = board, int(total_steps), every_s
        stream = stream or sys.stderr
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.bar = tqdm(total=self.total or None, unit="step", desc="trained", file=stream, dynamic_ncols=True,
                        disable=not self.tty, smoothing=0.05)
        self._next_log = 0.0

    def fields(self) -> dict:
        b = self.board
        returns = [s.counters["mean_return_last20"] for s in b.nodes("actor") if "mean_return_last20" in s.counters]
        return {"policy_v": int(b.value("learner", "policy_version")),
                "reward_v": int(b.max_value("learner", "reward_version")),
                "labels": int(b.value("preference", "labels_stored")),
                "return": round(sum(returns) / len(returns), 2) if returns else None}

    def update(self) -> None:
        now = time.monotonic()
        if not self.tty and now < self._next_log:
            return                       # the supervisor calls this 5 times a second; log lines are rarer
        trained = int(self.board.value("learner", "env_steps"))
        fields = self.fields()
        if self.tty:
            self.bar.n = min(trained, self.total) if self.total else trained
            self.bar.set_postfix(fields, refresh=False)
            self.bar.refresh()
            return
        if fields["policy_v"] >= 1:
            self._next_log = now + self.every_s
            budget = f"/{self.total}" if self.total else ""
            log.info("progress: %d%s env steps trained, %s", trained, budget,
                     ", ".join(f"{k} {v}" for k, v in fields.items()))

    def close(self) -> None:
        self.bar.close()
