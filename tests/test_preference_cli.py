"""``launch.py preference --export/--import`` (offline, no Zenoh) and the task instructions."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from common.config import PreferenceConfig
from common.wire import PairRequest
from preference_service.core import PreferenceCore
from preference_service.tasks import BUILD_VILLAGE_HOUSE, CRAFTER, task_text
from tests.test_preference_core import label_for, make_segment

REPO = Path(__file__).resolve().parents[1]


def run_service(*args):
    return subprocess.run([sys.executable, "-m", "preference_service.service", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=60)


def test_export_then_import_into_another_run(tmp_path):
    core = PreferenceCore(tmp_path / "a", PreferenceConfig(), rng=np.random.default_rng(0))
    for i in range(4):
        core.add_segment(make_segment(f"s{i}"))
    for choice in ("left", "right"):
        core.submit_label(label_for(core.next_pair(PairRequest(labeller="ann")), "ann", choice))
    core.close()
    out = tmp_path / "labels.jsonl"
    done = run_service("--run-dir", str(tmp_path / "a"), "--export", str(out))
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1])["exported"] == 2
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert [x["choice"] for x in lines] == ["left", "right"] and {x["labeller"] for x in lines} == {"ann"}
    done = run_service("--run-dir", str(tmp_path / "b"), "--import", str(out))
    assert done.returncode == 0 and json.loads(done.stdout.splitlines()[-1])["imported"] == {"imported": 2}
    out.write_text("{broken\n")
    bad = run_service("--run-dir", str(tmp_path / "c"), "--import", str(out))
    assert bad.returncode == 1 and "labels.jsonl:1" in bad.stderr
    bad = run_service("--set", "preference.selection=psychic")
    assert bad.returncode == 2 and "preference.selection" in bad.stderr


def test_task_text_per_environment():
    assert task_text("crafter") == CRAFTER
    assert task_text("minerl:MineRLBasaltBuildVillageHouse-v0") == BUILD_VILLAGE_HOUSE
    assert "next to the path through the village" in BUILD_VILLAGE_HOUSE   # thesis appendix A.1
    assert task_text("crafter", override="Just survive.") == "Just survive."
