"""`launch.py all` end to end: every service its own process, a real router, a simulated labeller."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.supervisor import STOP_GRACE_S

ROOT = Path(__file__).resolve().parent.parent
# whole runs: on a loaded 2-core machine one takes longer than the suite's 300 s default (the runs' own waits
# below are 600 s)
pytestmark = pytest.mark.timeout(900)
SMALL = ["--set", "actor.chunk_len=32", "--set", "actor.segment_every=30", "--set", "actor.segment_len=10",
         "--set", "transport.stats_every_s=0.5"]


def _all(run_dir: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "launch.py"), "all", "--run-dir", str(run_dir),
                             "--labeller", "synthetic", *SMALL, *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _stop(proc: subprocess.Popen) -> None:
    """However a test ends (a pytest timeout included), leave no supervisor behind; its children then stop by
    themselves (their supervisor is gone)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=STOP_GRACE_S + 5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _logs(run_dir: Path) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in sorted(run_dir.glob("logs/*.log")))


def test_all_trains_to_the_step_budget_and_writes_summary(tmp_path):
    run_dir = tmp_path / "run"
    proc = _all(run_dir, "--max-env-steps", "2500", "--num-actors", "2")
    try:
        out, _ = proc.communicate(timeout=600)
    finally:
        _stop(proc)
    assert proc.returncode == 0, out + _logs(run_dir)
    assert "labellers connect with" in out
    progress = [line for line in out.splitlines() if "progress:" in line]   # not a tty: log lines, no bar
    assert progress and re.search(r"/2500 env steps trained \([\d.]+ steps/s over .*, ~.* left\); policy_v",
                                  progress[0]), out
    assert "killing it" not in out, out + _logs(run_dir)    # a clean run: every service stopped in its grace period
    assert "services stopped: " in out, out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["env_steps"] >= 2500, summary
    assert summary["learner_updates"] >= 1 and summary["policy_version"] >= 1
    assert len(summary["actors"]) == 2 and all(a["policy_version"] >= 1 for a in summary["actors"]), summary
    assert summary["segments_received"] > 0 and summary["pairs_served"] > 0
    assert summary["rejected"] == {} and summary["stats_rejected"] == 0, summary
    for key in ("reward_version", "labels_stored", "wall_seconds", "dropped", "chunks_stale_dropped"):
        assert key in summary
    assert 0 <= summary["learner_reward_version"] <= summary["reward_version"], summary  # learner uses a published one
    assert (run_dir / "config.toml").is_file()


def test_all_restarts_a_dead_child_and_stops_cleanly_on_sigterm(tmp_path):
    run_dir = tmp_path / "run"
    proc = _all(run_dir, "--num-actors", "1")
    try:
        actor_pid = _wait_for_pid(proc, "actor-0", timeout=120)
        time.sleep(3)
        os.kill(actor_pid, signal.SIGKILL)
        seen = _read_until(proc, "restarted actor-0", timeout=120)
        assert "restarted actor-0" in seen, seen + _logs(run_dir)
        started = time.time()
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=STOP_GRACE_S + 5)
        assert time.time() - started < STOP_GRACE_S + 5
        assert "killing it" not in rest, rest + _logs(run_dir)        # every service stopped in its grace period
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["restarts"]["actor-0"] == 1
    finally:
        _stop(proc)
    leftovers = subprocess.run(["pgrep", "-f", str(run_dir)], capture_output=True, text=True).stdout.split()
    assert leftovers == [], "children outlived the supervisor"


def test_three_quick_ctrl_c_stop_everything_at_once_and_write_summary(tmp_path):
    """A handler that takes a lock deadlocks when a second signal lands inside the first (seen: zombies, no
    summary, SIGTERM ignored). Three SIGINTs in 0.3 s: stop, exit now, kill -- and the summary is written."""
    run_dir = tmp_path / "run"
    proc = _all(run_dir, "--num-actors", "2")
    try:
        _wait_for_pid(proc, "labeller", timeout=120)
        actor_log = run_dir / "logs" / "actor-0.log"
        deadline = time.time() + 240                       # services up: the actor acts with the learner's weights
        while time.time() < deadline and "acting with policy version" not in actor_log.read_text(errors="replace"):
            time.sleep(0.5)
        for _ in range(3):
            proc.send_signal(signal.SIGINT)
            time.sleep(0.1)
        out, _ = proc.communicate(timeout=STOP_GRACE_S)
    finally:
        _stop(proc)
    assert proc.returncode == 0, out
    assert "SIGINT: killing the services" in out, out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["reason"] == "interrupted", summary
    leftovers = subprocess.run(["pgrep", "-f", str(run_dir)], capture_output=True, text=True).stdout.split()
    assert leftovers == [], "children outlived the supervisor"


def _read_until(proc, needle: str, timeout: float) -> str:
    seen, deadline = "", time.time() + timeout
    while time.time() < deadline and needle not in seen:
        line = proc.stdout.readline()
        if not line:
            break
        seen += line
    return seen


def _wait_for_pid(proc, name: str, timeout: float) -> int:
    deadline = time.time() + timeout
    while time.time() < deadline:
        line = proc.stdout.readline()
        match = re.search(rf"started {name} \(pid (\d+)\)", line)
        if match:
            return int(match.group(1))
    raise AssertionError(f"{name} never started")


def test_killed_learner_resumes_from_its_checkpoint_and_all_resume_continues_a_run(tmp_path):
    run_dir = tmp_path / "run"
    fast = ["--set", "learner.batch_chunks=8", "--set", "learner.checkpoint_every=1", "--num-actors", "2"]
    proc = _all(run_dir, "--max-env-steps", "1024", *fast)
    try:
        learner_pid = _wait_for_pid(proc, "learner", timeout=120)
        deadline = time.time() + 300
        while time.time() < deadline and not list((run_dir / "checkpoints").glob("learner-*.pt")):
            time.sleep(0.5)
        assert list((run_dir / "checkpoints").glob("learner-*.pt")), _logs(run_dir)
        os.kill(learner_pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=600)
    finally:
        _stop(proc)
    assert proc.returncode == 0 and "restarted learner" in out, out + _logs(run_dir)
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert re.search(r"resumed from \S+learner-\d{8}\.pt: \d+ env steps", learner_log), learner_log
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["restarts"]["learner"] == 1 and summary["env_steps"] >= 1024, summary
    first_version = summary["policy_version"]

    proc = _all(run_dir, "--resume", "--max-env-steps", "1536", *fast)   # the same run, 512 steps further
    try:
        out, _ = proc.communicate(timeout=600)
    finally:
        _stop(proc)
    assert proc.returncode == 0, out + _logs(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert 1536 <= summary["env_steps"] < 1024 + 1536, summary          # counted on from the checkpoint
    assert summary["policy_version"] > first_version, summary           # versions only grow in a run dir
    assert all(a["policy_version"] > first_version for a in summary["actors"]), summary

    # the README's command again in the same run dir, without --resume or --fresh: refused, nothing touched
    checkpoints = sorted((run_dir / "checkpoints").glob("learner-*.pt"))
    proc = _all(run_dir, "--max-env-steps", "1536", *fast)
    try:
        out, _ = proc.communicate(timeout=120)
    finally:
        _stop(proc)
    assert proc.returncode == 2 and "--resume" in out and "--fresh" in out, out
    assert sorted((run_dir / "checkpoints").glob("learner-*.pt")) == checkpoints
