"""Whole ``launch.py all`` systems for the benchmarks: start them, place their processes, read their metrics.

Placement stands in for separate hosts on one machine. ``taskset`` puts each system's training side (learner,
actors) on the first half of the CPUs and its labelling side (reward, preference, labeller; the router lives in
the supervisor) on the other half. When several systems run at once, each side of each system also gets its own
CPU control group of equal weight, so the systems split a shared CPU evenly whatever their thread counts: one
that waits gives its share to the others, one that does extra work pays for it from its own share.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# small, fast settings so a run trains several iterations on a CPU; these benchmarks are about flow, not size
SMALL = ["actor.chunk_len=32", "learner.batch_chunks=4", "learner.minibatch_chunks=4", "learner.aux_every=2",
         "learner.aux_epochs=1", "learner.checkpoint_every=1000", "policy.impala_chans=[8,16,16]",
         "policy.hidsize=64", "policy.cnn_outsize=64", "policy.n_blocks=1", "policy.memory_len=32",
         "actor.num_actors=2", "actor.segment_every=50"]

TRAINING_SIDE = ("learner", "actor")


def cpu_halves() -> tuple[str, str]:
    """(training CPUs, labelling CPUs) as taskset lists; on one CPU both are that CPU."""
    cpus = sorted(os.sched_getaffinity(0))
    half = max(1, len(cpus) // 2)
    return ",".join(map(str, cpus[:half])), ",".join(map(str, cpus[half:] or cpus))


class CpuGroups:
    """Equal-weight CPU cgroups, one per name (cgroup v1 ``cpu`` or v2); ``available`` False where neither works."""

    def __init__(self, names: list[str]):
        self.dirs: dict[str, Path] = {}
        self.root = next((p for p in (Path("/sys/fs/cgroup/cpu"), Path("/sys/fs/cgroup"))
                          if (p / "cpu.shares").is_file() or "cpu" in _read(p / "cgroup.subtree_control").split()),
                         None)
        try:
            for name in names:
                path = self.root / f"hppg-bench-{os.getpid()}-{name}"
                path.mkdir()
                self.dirs[name] = path
        except (OSError, TypeError):
            self.close()
        self.available = bool(self.dirs)

    def add(self, name: str, pid: int) -> None:
        if self.available:
            try:
                (self.dirs[name] / "cgroup.procs").write_text(str(pid))
            except OSError:
                pass  # the process ended before it was moved

    def close(self) -> None:
        """Move what is left back to the root group and remove the groups."""
        for path in self.dirs.values():
            for pid in _read(path / "cgroup.procs").split():
                try:
                    (self.root / "cgroup.procs").write_text(pid)
                except OSError:
                    pass
            try:
                path.rmdir()
            except OSError:
                pass
        self.dirs = {}


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except OSError:
        return ""


class Placement:
    """A thread that pins (and groups) every process of the given run directories as it appears."""

    def __init__(self, run_dirs: dict[str, Path], pin: bool = True, group: bool = False):
        self.run_dirs, self.pin = run_dirs, pin
        self.groups = CpuGroups([f"{n}-{side}" for n in run_dirs for side in ("training", "labelling")]
                                if group else [])
        self._stop = threading.Event()
        self._placed: dict[int, tuple[str, str]] = {}   # pid -> (system, side) it was placed as
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> "Placement":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.groups.close()

    def _loop(self) -> None:
        """Place each process by its command as it is now: a child seen between fork and exec still shows its
        parent's command (``all``, the labelling side), so a process whose side changes is placed again."""
        training, labelling = cpu_halves()
        while not self._stop.wait(0.5):
            for proc in Path("/proc").iterdir():
                placed = self._side(proc) if proc.name.isdigit() else None
                if placed is None or self._placed.get(int(proc.name)) == placed:
                    continue
                name, side = placed
                self.groups.add(f"{name}-{side}", int(proc.name))
                if self.pin:
                    cpus = training if side == "training" else labelling
                    subprocess.run(["taskset", "-a", "-p", "-c", cpus, proc.name], capture_output=True)
                self._placed[int(proc.name)] = placed

    def _side(self, proc: Path) -> tuple[str, str] | None:
        """(system name, "training" | "labelling") of a ``launch.py`` process of one of the runs, else None."""
        try:
            words = [a.decode(errors="replace") for a in (proc / "cmdline").read_bytes().split(b"\0")]
        except OSError:
            return None
        script = next((i for i, w in enumerate(words) if w.endswith("launch.py")), None)
        if script is None or script + 1 >= len(words):
            return None
        name = next((n for n, d in self.run_dirs.items()
                     if any(w == str(d) or w.startswith(str(d) + os.sep) for w in words)), None)
        if name is None:
            return None
        return name, "training" if words[script + 1] in TRAINING_SIDE else "labelling"


def start_all(run_dir: Path, sets: list[str], labeller: str) -> subprocess.Popen:
    """Start ``launch.py all`` (no step limit) in ``run_dir``, its log beside it."""
    argv = [sys.executable, str(ROOT / "launch.py"), "all", "--run-dir", str(run_dir), "--labeller", labeller,
            "--max-env-steps", "100000000"]
    for item in sets:
        argv += ["--set", item]
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    log = open(run_dir.parent / f"{run_dir.name}.log", "wb")
    return subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def stop_all(*procs: subprocess.Popen, timeout: float = 60.0) -> None:
    """SIGTERM to all in order (each supervisor shuts its system down cleanly), SIGKILL to any still up after
    ``timeout`` seconds."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def results(run_dir: Path) -> dict:
    """The learner's metric lines and the run's summary."""
    metrics = run_dir / "metrics" / "learner.jsonl"
    lines = [json.loads(l) for l in metrics.read_text().splitlines()] if metrics.is_file() else []
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    return {"lines": lines, "summary": summary}


def run_all(run_dir: Path, seconds: float, sets: list[str], labeller: str, pin: bool = True) -> dict:
    """Run one ``launch.py all`` for ``seconds`` (placed as on separate hosts unless ``pin`` is False)."""
    with Placement({"run": run_dir}, pin=pin):
        proc = start_all(run_dir, sets, labeller)
        try:
            proc.wait(timeout=seconds)
        except subprocess.TimeoutExpired:
            pass
        stop_all(proc)
    return results(run_dir)
