"""A used run directory is never silently mixed with a new run: ``launch.py all`` asks for --resume or --fresh."""
from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from common.run_dir import RunDirInUse, check_run_dir, state_found

ROOT = Path(__file__).resolve().parent.parent


def _used_run_dir(run_dir: Path) -> Path:
    """The files a short run leaves (as the services write them), beside a file of the user's own."""
    (run_dir / "logs").mkdir(parents=True)
    (run_dir / "logs" / "learner.log").write_text("learner up\n")
    (run_dir / "learner_published_version").write_text("3")
    (run_dir / "checkpoints").mkdir()
    (run_dir / "checkpoints" / "learner-00000003.pt").write_bytes(b"ckpt")
    (run_dir / "preference").mkdir()
    sqlite3.connect(str(run_dir / "preference" / "preferences.sqlite")).close()
    (run_dir / "config.toml").write_text("[run]\n")
    (run_dir / "config.learner.toml").write_text("[run]\n")
    (run_dir / "summary.json").write_text("{}")
    (run_dir / "notes.txt").write_text("the user's own file")
    return run_dir


def test_a_new_or_empty_run_dir_needs_no_flag(tmp_path):
    assert check_run_dir(tmp_path / "new", resume=False, fresh=False) is None
    (tmp_path / "empty" / "checkpoints").mkdir(parents=True)      # an empty folder is no run
    assert state_found(tmp_path / "empty") == []
    assert check_run_dir(tmp_path / "empty", resume=False, fresh=False) is None


def test_a_used_run_dir_is_refused_naming_both_flags_and_left_untouched(tmp_path):
    run_dir = _used_run_dir(tmp_path / "run")
    before = sorted(p.relative_to(run_dir) for p in run_dir.rglob("*"))
    with pytest.raises(RunDirInUse) as err:
        check_run_dir(run_dir, resume=False, fresh=False)
    assert "--resume" in str(err.value) and "--fresh" in str(err.value), err.value
    assert "learner_published_version, checkpoints, preference" in str(err.value), err.value
    assert sorted(p.relative_to(run_dir) for p in run_dir.rglob("*")) == before
    assert check_run_dir(run_dir, resume=True, fresh=False) is None   # --resume continues it as it is
    assert sorted(p.relative_to(run_dir) for p in run_dir.rglob("*")) == before


def test_fresh_moves_the_previous_run_away_and_keeps_the_users_files(tmp_path):
    run_dir = _used_run_dir(tmp_path / "run")
    moved = check_run_dir(run_dir, resume=False, fresh=True)
    assert moved is not None and moved.parent == run_dir / "previous"
    assert sorted(p.name for p in run_dir.iterdir()) == ["notes.txt", "previous"]
    assert (moved / "checkpoints" / "learner-00000003.pt").read_bytes() == b"ckpt"   # nothing deleted
    assert (moved / "learner_published_version").read_text() == "3"
    assert {"config.toml", "config.learner.toml", "summary.json", "logs", "preference"} <= {p.name for p in moved.iterdir()}
    assert state_found(run_dir) == []
    (run_dir / "learner_published_version").write_text("0")
    second = check_run_dir(run_dir, resume=False, fresh=True)      # a second --fresh keeps both previous runs
    assert second != moved and moved.is_dir() and (second / "learner_published_version").is_file()


def test_launch_all_refuses_a_used_run_dir_and_contradicting_flags_at_start(tmp_path):
    run_dir = _used_run_dir(tmp_path / "run")
    for extra, expected in (([], "Give --resume to continue it, or --fresh to start a new run there"),
                            (["--resume", "--fresh"], "--resume and --fresh contradict each other")):
        done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "all", "--run-dir", str(run_dir), *extra],
                              capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert done.returncode == 2 and expected in done.stderr, done.stderr
        assert "Traceback" not in done.stderr
    assert (run_dir / "checkpoints" / "learner-00000003.pt").is_file()
