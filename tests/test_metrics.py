"""The shared MetricsLog: JSON lines and TensorBoard events, non-finite values kept out of TensorBoard."""
from __future__ import annotations

import json

from common.metrics import MetricsLog


def test_metrics_are_json_lines_and_tensorboard_events(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    metrics = MetricsLog(tmp_path, "preference")
    metrics.write(None, {"labels_stored": 3.0, "segments_received": 7.0, "bad": float("nan")})
    metrics.write(None, {"labels_stored": 5.0, "segments_received": 9.0, "flag": True}, kind="tick")
    metrics.write(10, {"labels_stored": 6})
    metrics.close()
    lines = [json.loads(x) for x in (tmp_path / "metrics" / "preference.jsonl").read_text().splitlines()]
    assert [x["labels_stored"] for x in lines] == [3.0, 5.0, 6] and lines[0]["bad"] is None
    assert [x["step"] for x in lines] == [1, 2, 10] and lines[1]["kind"] == "tick"
    events = EventAccumulator(str(tmp_path / "tensorboard" / "preference"))
    events.Reload()
    assert [(e.step, e.value) for e in events.Scalars("preference/labels_stored")] == [(1, 3.0), (2, 5.0), (10, 6.0)]
    assert "preference/bad" not in events.Tags()["scalars"] and "preference/flag" not in events.Tags()["scalars"]
