"""A shortened fault run (benchmarks/faults.py): kill -9 the reward service and the preference service of a
running ``launch.py all``; each recovers, no label is lost, reward training goes on."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(600)


def test_short_fault_run_recovers_and_loses_no_label():
    out = subprocess.run([sys.executable, str(REPO / "benchmarks" / "faults.py"), "--faults", "reward,preference",
                          "--timeout", "120", "--after", "5"], capture_output=True, text=True, timeout=580, cwd=REPO)
    lines = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    faults = {r["fault"]: r for r in lines if "fault" in r}
    assert set(faults) == {"reward", "preference"}, (out.stdout, out.stderr[-3000:])
    for name, result in faults.items():
        assert result["recovered"] == "yes" and result["labels_lost"] == 0, result
        assert result["reward_prefs_after"] + result["reward_steps_after"] > 0, result   # training goes on
    assert lines[-1]["all_recovered_no_label_lost"] is True


def test_bad_fault_names_fail_at_start():
    out = subprocess.run([sys.executable, str(REPO / "benchmarks" / "faults.py"), "--faults", "reward,zenohd"],
                         capture_output=True, text=True, timeout=60, cwd=REPO)
    assert out.returncode == 2 and "--faults" in out.stderr and "zenohd" in out.stderr
