"""nonblocking: learner env steps trained/s with a slow labeller (1 label / 5 s) ÷ with no labeller at all,
both measured here with ``launch.py all`` on Crafter; seed mode (``learner.wait_for_labels=K``, the thesis'
blocking loop) beside it with the same slow labeller.

The three modes run at the same time, side by side, as three whole systems (each its own router, services and
run directory), so whatever the machine does during the run falls on all of them alike. Run one after another
on a small VM, the same mode's speed drifted by more than the effect measured (±10 % CPU time for identical
work between runs). Each system is placed as if on separate hosts (``_systems.Placement``): the training sides
(learner, actors) share the first half of the CPUs, the labelling sides (reward service, preference service,
labeller, router) the other half, and every side of every system has its own CPU control group of equal weight.
So the three training sides split their CPUs evenly: a learner that waits for labels hands its share to the
others (and so measures as slower), a learner that does extra work for the labels (scoring r̂(o_t), loading
new reward weights) pays for it from its own share. Control groups need root (cgroup v1 ``cpu`` or v2); without
them the systems share by thread count and the result line says ``"cpu_groups": false``.

Throughput is read from the learner's metrics (``metrics/learner.jsonl``): env steps trained, interpolated
between iterations, over one window common to all modes. The window opens when every labelled mode has trained
its first iteration (a model-reward learner trains nothing before the first reward model; the no-labeller mode
trains on the env reward, which costs no scoring, so the ratio charges the labelled modes for scoring) and closes
at the earliest last iteration. Seed mode waits before each aux phase for a reward model trained on K new labels
(algorithm 3.1), so its ratio measures the thesis' blocking loop itself.
The window is also cut in thirds, each with its own ratio, to show how steady the ratio was.

    python benchmarks/nonblocking.py [--quick]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402
from _systems import SMALL, Placement, cpu_halves, results, start_all, stop_all  # noqa: E402

TARGET = 0.95
LABELLED = ("slow_labeller", "seed_mode")


def timed_from(lines: list[dict], labelled: bool) -> float | None:
    """When a mode's timing may start: its first iteration, for a labelled mode its first scored one."""
    start = next((l for l in lines if not labelled or l.get("reward_version", 0) > 0), None)
    return None if start is None else start["time"]


def steps_between(lines: list[dict], t0: float, t1: float) -> float:
    """Env steps trained between times t0 and t1, linear between the iterations' (time, env_steps)."""
    times = np.array([l["time"] for l in lines])
    steps = np.array([l["env_steps"] for l in lines], dtype=float)
    return float(np.interp(t1, times, steps) - np.interp(t0, times, steps))


def rates(runs: dict[str, list[dict]], t0: float, t1: float) -> dict[str, float]:
    return {name: steps_between(lines, t0, t1) / (t1 - t0) for name, lines in runs.items()}


def mean_of(lines: list[dict], key: str) -> float | None:
    return round(sum(l.get(key, 0.0) for l in lines) / len(lines), 3) if lines else None


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="4 minutes instead of 10")
    parser.add_argument("--seconds", type=float, default=None, help="wall-clock length of the run")
    parser.add_argument("--labels-per-aux", type=int, default=5, help="K of seed mode (learner.wait_for_labels)")
    parser.add_argument("--keep", default="", help="keep the run directories under this folder")
    parser.add_argument("--no-pin", dest="pin", action="store_false",
                        help="leave all processes on all CPUs (on a small machine: measures CPU sharing too)")
    args = parser.parse_args(argv)
    if args.labels_per_aux < 1:
        parser.error("--labels-per-aux must be >= 1")
    if args.seconds is not None and args.seconds <= 0:
        parser.error("--seconds must be > 0")
    seconds = args.seconds or (240.0 if args.quick else 600.0)
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="hppg-nonblocking-"))
    slow = ["label.delay_s=5"]
    modes = {
        "none": (SMALL + ["learner.reward=env"], "none"),   # no labels at all: a model-reward learner would wait
        "slow_labeller": (SMALL + slow, "synthetic"),
        "seed_mode": (SMALL + slow + [f"learner.wait_for_labels={args.labels_per_aux}"], "synthetic"),
    }
    run_dirs = {name: base / name for name in modes}
    with Placement(run_dirs, pin=args.pin, group=True) as placement:
        procs = {name: start_all(run_dirs[name], *modes[name]) for name in modes}
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and all(p.poll() is None for p in procs.values()):
            time.sleep(1.0)
        stop_all(*procs.values())
        grouped = placement.groups.available
    found = {name: results(d) for name, d in run_dirs.items()}
    runs = {name: r["lines"] for name, r in found.items()}
    starts = [timed_from(lines, name in LABELLED) for name, lines in runs.items()]
    ends = [lines[-1]["time"] if lines else None for lines in runs.values()]
    if None in starts or None in ends or max(starts) >= min(ends):
        report("nonblocking", 0.0, TARGET, error="a mode never trained (or never on reward-model scores) inside "
               "the run; see the logs", runs_dir=str(base), iterations={k: len(v) for k, v in runs.items()})
        return 1
    t0, t1 = max(starts), min(ends)
    whole = rates(runs, t0, t1)
    if whole["none"] <= 0:
        report("nonblocking", 0.0, TARGET, error="the no-labeller mode trained nothing inside the window; see "
               "the logs", runs_dir=str(base), window_s=round(t1 - t0, 1))
        return 1
    cuts = np.linspace(t0, t1, 4)
    thirds = [rates(runs, a, b) for a, b in zip(cuts[:-1], cuts[1:])]
    in_window = {name: [l for l in lines if t0 <= l["time"] <= t1] for name, lines in runs.items()}
    report(
        "nonblocking", whole["slow_labeller"] / whole["none"], TARGET,
        seed_mode_ratio=round(whole["seed_mode"] / whole["none"], 3),
        third_ratios=[round(r["slow_labeller"] / r["none"], 3) if r["none"] else None for r in thirds],
        steps_per_s={k: round(v, 2) for k, v in whole.items()},
        window_s=round(t1 - t0, 1),
        iterations_in_window={k: len(v) for k, v in in_window.items()},
        reward_version_last={k: (v[-1].get("reward_version") if v else None) for k, v in runs.items()},
        labels_stored={k: r["summary"].get("labels_stored") for k, r in found.items()},
        # the learner's own view inside the window: seconds it waited for labels, its compute per iteration
        label_wait_s={k: round(sum(l.get("label_wait_seconds", 0.0) for l in v), 1) for k, v in in_window.items()},
        mean_train_s={k: mean_of(v, "train_seconds") for k, v in in_window.items()},
        mean_train_cpu_s={k: mean_of(v, "train_cpu_seconds") for k, v in in_window.items()},
        seconds=seconds, cpu_groups=grouped,
        pinned=args.pin and dict(zip(("training", "labelling"), cpu_halves())),
        labels_per_aux=args.labels_per_aux, quick=args.quick, runs_dir=str(base))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
