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

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["--set", "actor.chunk_len=32", "--set", "actor.segment_every=30", "--set", "actor.segment_len=10",
         "--set", "transport.stats_every_s=0.5"]


def _all(run_dir: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "launch.py"), "all", "--run-dir", str(run_dir),
                             "--labeller", "synthetic", *SMALL, *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _logs(run_dir: Path) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in sorted(run_dir.glob("logs/*.log")))


def test_all_trains_to_the_step_budget_and_writes_summary(tmp_path):
    run_dir = tmp_path / "run"
    proc = _all(run_dir, "--max-env-steps", "2500", "--num-actors", "2")
    try:
        out, _ = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError(_logs(run_dir))
    assert proc.returncode == 0, out + _logs(run_dir)
    assert "labellers connect with" in out
    progress = [line for line in out.splitlines() if "progress:" in line]   # not a tty: log lines, no bar
    assert progress and "/2500 env steps trained, policy_v" in progress[0], out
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


def test_all_restarts_a_dead_child_and_stops_on_sigterm_within_10s(tmp_path):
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
        proc.wait(timeout=10)
        assert time.time() - started < 10
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["restarts"]["actor-0"] == 1
    finally:
        if proc.poll() is None:
            proc.kill()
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
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "restarted learner" in out, out + _logs(run_dir)
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert re.search(r"resumed from \S+learner-\d{8}\.pt: \d+ env steps", learner_log), learner_log
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["restarts"]["learner"] == 1 and summary["env_steps"] >= 1024, summary
    first_version = summary["policy_version"]

    proc = _all(run_dir, "--resume", "--max-env-steps", "1536", *fast)   # the same run, 512 steps further
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out + _logs(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert 1536 <= summary["env_steps"] < 1024 + 1536, summary          # counted on from the checkpoint
    assert summary["policy_version"] > first_version, summary           # versions only grow in a run dir
    assert all(a["policy_version"] > first_version for a in summary["actors"]), summary
