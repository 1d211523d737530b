"""Thesis table 4.1 (one segment preferred / no preference / incomparable) for a labelling run: counted from the
preference database by the real core, carried in its stats over a real router into ``summary.json``'s
``table_4_1`` and printed by a real ``launch.py status`` subprocess."""
from __future__ import annotations

import json
import subprocess
import sys
import time


from common.summary import StatsBoard, format_table_4_1, table_4_1
from common.wire import PairRequest
from tests.bus import ROOT
from tests.test_preference_core import label_for, make_core, make_segment


def test_table_4_1_counts_and_percentages():
    table = table_4_1({"left": 150, "right": 113, "equal": 698, "incomparable": 39})   # the thesis' 1000 labels
    assert table["one_segment_preferred"] == {"count": 263, "percent": 26.3}
    assert table["no_preference"] == {"count": 698, "percent": 69.8}
    assert table["incomparable"] == {"count": 39, "percent": 3.9}
    assert table["total"] == {"count": 1000, "percent": 100.0}
    assert table_4_1({})["total"] == {"count": 0, "percent": 0.0}
    lines = format_table_4_1(table)
    assert lines[0].split()[-3:] == ["263", "26.3", "%"] and "Total" in lines[-1]


def _label_some(core, choices):
    for i in range(2 * len(choices)):
        core.add_segment(make_segment(f"s{i}", rewards=(float(i), 0.0)))
    for choice in choices:
        offer = core.next_pair(PairRequest(labeller="ann"))
        assert offer.status == "ok"
        ack, _ = core.submit_label(label_for(offer, "ann", choice))
        assert ack.status == "stored"


def test_core_stats_count_every_label_in_the_database(tmp_path):
    core = make_core(tmp_path)
    _label_some(core, ["left", "right", "equal", "equal", "incomparable"])
    core.close()
    again = make_core(tmp_path)            # a restarted service counts what the database holds
    stats = again.stats()
    assert stats["labels_total_left"] == 1 and stats["labels_total_right"] == 1
    assert stats["labels_total_equal"] == 2 and stats["labels_total_incomparable"] == 1
    again.close()


def test_summary_and_status_show_table_4_1(bus, tmp_path):
    core = make_core(tmp_path / "run")
    _label_some(core, ["left", "equal", "equal", "incomparable"])
    board = StatsBoard(bus.router, bus.cfg.run.name)
    bus.node("preference", "preference-0").extra_stats = core.stats
    deadline = time.time() + 20
    while time.time() < deadline and not board.nodes("preference"):
        time.sleep(0.1)
    table = board.summary(wall_seconds=1.0)["table_4_1"]
    board.close()
    assert table["one_segment_preferred"]["count"] == 1 and table["no_preference"] == {"count": 2, "percent": 50.0}
    assert table["incomparable"]["count"] == 1 and table["total"]["count"] == 4
    cmd = [sys.executable, str(ROOT / "launch.py"), "status", "--config", str(bus.config_file()), "--wait", "1.5"]
    text = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert text.returncode == 0, text.stderr
    assert "table 4.1" in text.stdout
    row = next(line for line in text.stdout.splitlines() if "No preference" in line)
    assert row.split()[-3:] == ["2", "50.0", "%"], text.stdout
    as_json = subprocess.run(cmd + ["--json"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert json.loads(as_json.stdout)["table_4_1"]["total"]["count"] == 4
    core.close()
