"""Reward-service metrics: JSON lines in ``<run_dir>/metrics/reward.jsonl`` plus TensorBoard ``reward/*`` scalars."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path


class RewardMetrics:
    def __init__(self, run_dir: str | Path, tensorboard: bool = True):
        folder = Path(run_dir) / "metrics"
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / "reward.jsonl"
        self._fh = open(self.path, "a", buffering=1)
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self._tb = SummaryWriter(str(Path(run_dir) / "tensorboard" / "reward"))
            except ImportError:   # tensorboard is optional; the JSON lines are the record
                self._tb = None

    def write(self, kind: str, step: int, values: dict) -> None:
        record = {"time": round(time.time(), 3), "kind": kind, "step": int(step)}
        for key, value in values.items():
            if isinstance(value, float) and not math.isfinite(value):
                value = None
            record[key] = value
        self._fh.write(json.dumps(record) + "\n")
        if self._tb is not None:
            for key, value in values.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                    self._tb.add_scalar(f"reward/{key}", value, step)

    def close(self) -> None:
        self._fh.close()
        if self._tb is not None:
            self._tb.close()
