"""Service metrics: one JSON line per record in ``<run_dir>/metrics/<name>.jsonl`` plus TensorBoard scalars
``<name>/<key>`` under ``<run_dir>/tensorboard/<name>``."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path


class MetricsLog:
    def __init__(self, run_dir: str | Path, name: str, tensorboard: bool = True):
        self.name = name
        folder = Path(run_dir) / "metrics"
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / f"{name}.jsonl"
        self._fh = open(self.path, "a", buffering=1)
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self._tb = SummaryWriter(str(Path(run_dir) / "tensorboard" / name))
            except ImportError:  # tensorboard missing: the JSON lines are the record
                self._tb = None

    def write(self, step: int, values: dict, kind: str | None = None) -> None:
        record = {"time": round(time.time(), 3), "step": int(step)}
        if kind is not None:
            record["kind"] = kind
        for key, value in values.items():
            if isinstance(value, float) and not math.isfinite(value):
                value = None
            record[key] = value
        self._fh.write(json.dumps(record) + "\n")
        if self._tb is not None:
            for key, value in values.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                    self._tb.add_scalar(f"{self.name}/{key}", value, step)

    def close(self) -> None:
        self._fh.close()
        if self._tb is not None:
            self._tb.close()
