"""Service metrics: one JSON line per record in ``<run_dir>/metrics/<name>.jsonl`` plus TensorBoard scalars
``<name>/<key>`` under ``<run_dir>/tensorboard/<name>``.

TensorBoard events are written with the ``tensorboard`` package's own event writer (the one torch's
SummaryWriter wraps): importing it takes 0.5 s, where SummaryWriter's import took 5 s here.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path


def _finite_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


class MetricsLog:
    def __init__(self, run_dir: str | Path, name: str, tensorboard: bool = True):
        self.name = name
        folder = Path(run_dir) / "metrics"
        folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / f"{name}.jsonl"
        self._fh = open(self.path, "a", buffering=1)
        self._step = 0
        self._tb = None
        if tensorboard:
            try:
                from tensorboard.summary.writer.event_file_writer import EventFileWriter
                self._tb = EventFileWriter(str(Path(run_dir) / "tensorboard" / name))
            except ImportError:  # tensorboard missing: the JSON lines are the record
                self._tb = None

    def write(self, step: int | None, values: dict, kind: str | None = None) -> None:
        """One record; ``step=None`` numbers records 1, 2, 3 …"""
        self._step = self._step + 1 if step is None else int(step)
        now = time.time()
        record = {"time": round(now, 3), "step": self._step}
        if kind is not None:
            record["kind"] = kind
        for key, value in values.items():
            record[key] = None if isinstance(value, float) and not math.isfinite(value) else value
        self._fh.write(json.dumps(record) + "\n")
        if self._tb is not None:
            from tensorboard.compat.proto.event_pb2 import Event
            from tensorboard.compat.proto.summary_pb2 import Summary
            scalars = [Summary.Value(tag=f"{self.name}/{k}", simple_value=float(v))
                       for k, v in values.items() if _finite_number(v)]
            if scalars:
                self._tb.add_event(Event(wall_time=now, step=self._step, summary=Summary(value=scalars)))
                self._tb.flush()

    def close(self) -> None:
        self._fh.close()
        if self._tb is not None:
            self._tb.close()
