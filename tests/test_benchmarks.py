"""The benchmarks' own logic: nonblocking's timing and placement (hand-made metric lines, real processes) and
the benchmarks' settings checks."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import nonblocking  # noqa: E402
from _systems import Placement, cpu_halves  # noqa: E402


def line(t: float, steps: int, reward_version: int = 0) -> dict:
    return {"time": t, "env_steps": steps, "reward_version": reward_version}


def test_steps_between_interpolates_inside_iterations():
    lines = [line(0.0, 0), line(10.0, 100), line(20.0, 300)]
    assert nonblocking.steps_between(lines, 5.0, 15.0) == pytest.approx(150.0)   # 50 -> 200
    assert nonblocking.steps_between(lines, 0.0, 20.0) == pytest.approx(300.0)


def test_labelled_modes_are_timed_from_their_first_scored_iteration():
    lines = [line(1.0, 128), line(2.0, 256), line(3.0, 384, reward_version=2), line(4.0, 512, reward_version=2)]
    assert nonblocking.timed_from(lines, labelled=True) == 3.0
    assert nonblocking.timed_from(lines, labelled=False) == 1.0
    assert nonblocking.timed_from(lines[:2], labelled=True) is None


def test_a_waiting_mode_measures_slower_over_the_common_window():
    steady = [line(float(t), 100 * t) for t in range(11)]
    waits = [line(0.0, 0), line(5.0, 100), line(10.0, 200)]       # trains one step in five seconds' worth
    rates = nonblocking.rates({"none": steady, "seed_mode": waits}, 2.0, 8.0)
    assert rates["none"] == pytest.approx(100.0)
    assert rates["seed_mode"] == pytest.approx(20.0)


def test_placement_tells_each_runs_sides_apart(tmp_path):
    run, sibling = tmp_path / "run", tmp_path / "run-2"
    sleeper = "import time; time.sleep(60)"
    procs = [subprocess.Popen([sys.executable, "-c", sleeper, "launch.py", role, "--config", str(d / "config.toml")])
             for role, d in (("learner", run), ("reward", run), ("actor", sibling))]
    try:
        placement = Placement({"a": run}, pin=False)
        deadline = time.monotonic() + 10
        sides = [None] * len(procs)
        while time.monotonic() < deadline and None in sides[:2]:
            sides = [placement._side(Path(f"/proc/{p.pid}")) for p in procs]
            time.sleep(0.05)
        assert sides == [("a", "training"), ("a", "labelling"), None]   # run-2 is not a part of run
    finally:
        for p in procs:
            p.kill()
            p.wait()


def _cpus(text: str) -> set[int]:
    return {int(c) for c in text.split(",")}


def _wait_for_affinity(pid: int, cpus: set[int], seconds: float = 10.0) -> set[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and os.sched_getaffinity(pid) != cpus:
        time.sleep(0.05)
    return os.sched_getaffinity(pid)


def test_placement_moves_a_child_whose_command_changes_at_exec(tmp_path):
    """A child seen between fork and exec shows its parent's command (``all``: labelling side); once it has
    exec'd into a learner it must be moved to the training CPUs."""
    run, go = tmp_path / "run", tmp_path / "go"
    exec_learner = (f"import os, sys, time\nwhile not os.path.exists({str(go)!r}): time.sleep(0.05)\n"
                    f"os.execv(sys.executable, [sys.executable, '-c', 'import time; time.sleep(60)', 'launch.py', "
                    f"'learner', '--config', {str(run / 'config.toml')!r}])")
    proc = subprocess.Popen([sys.executable, "-c", exec_learner, "launch.py", "all", "--run-dir", str(run)])
    training, labelling = (_cpus(c) for c in cpu_halves())
    try:
        with Placement({"a": run}, pin=True):
            assert _wait_for_affinity(proc.pid, labelling) == labelling
            go.touch()
            assert _wait_for_affinity(proc.pid, training) == training
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize("argv, setting", [(["--labels-per-aux", "0"], "--labels-per-aux"),
                                           (["--seconds", "-5"], "--seconds")])
def test_bad_benchmark_settings_fail_at_start_naming_the_setting(argv, setting, capsys):
    with pytest.raises(SystemExit) as exit_info:
        nonblocking.main(argv)
    assert exit_info.value.code == 2 and f"{setting} must be" in capsys.readouterr().err   # not just the usage line


@pytest.mark.parametrize("argv, setting", [(["--repeats", "0"], "--repeats"), (["--threads", "0"], "--threads")])
def test_bad_replay_speed_settings_fail_at_start_naming_the_setting(argv, setting, capsys):
    import replay_speed
    with pytest.raises(SystemExit) as exit_info:
        replay_speed.main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and f"{setting} must be >= 1" in err
