"""nonblocking: learner env steps trained/s with a slow labeller (1 label / 5 s) ÷ with no labeller at all,
both measured here with ``launch.py all`` on Crafter; seed mode (``learner.wait_for_labels=K``, the thesis'
blocking loop) beside it with the same slow labeller.

Throughput is read from the learner's metrics (``metrics/learner.jsonl``): env steps trained between its
first and last iteration ÷ the time between them (start-up excluded), summed over rounds; in the labelled modes
from the first iteration scored by a reward model on (before it they train on zero reward and score nothing,
as the no-labeller mode always does), so the ratio also charges them for scoring r̂(o_t). Each run is stopped
after a fixed wall-clock budget with SIGTERM (the supervisor shuts everything down cleanly). The three modes
run in rounds, the order reversed every other round (none, slow, seed, then seed, slow, none, ...), so a
change in machine load during the benchmark falls on every mode alike.

``--pin`` (default) places the processes as if on separate hosts, in every mode alike: learner and actors on
the first half of the CPUs, reward service, preference service, labeller and router on the other half
(``taskset``, all threads). Without it, on a small machine the reward model's training shares the learner's
cores and the ratio measures that CPU share rather than blocking; ``--no-pin`` measures exactly that.

    python benchmarks/nonblocking.py [--quick]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGET = 0.95

# small, fast settings so a run trains several iterations on a CPU; the ratio is about blocking, not size
SMALL = ["actor.chunk_len=32", "learner.batch_chunks=4", "learner.minibatch_chunks=4", "learner.aux_every=2",
         "learner.aux_epochs=1", "learner.checkpoint_every=1000", "policy.impala_chans=[8,16,16]",
         "policy.hidsize=64", "policy.cnn_outsize=64", "policy.n_blocks=1", "policy.memory_len=32",
         "actor.num_actors=2", "actor.segment_every=50"]


TRAINING_SIDE = ("learner", "actor")


def _cpu_halves() -> tuple[str, str]:
    cpus = sorted(os.sched_getaffinity(0))
    half = max(1, len(cpus) // 2)
    return ",".join(map(str, cpus[:half])), ",".join(map(str, cpus[half:] or cpus))


def _pin_children(run_dir: Path, stop: threading.Event) -> None:
    """Pin every process of this run (and all its threads) to its side's CPUs, again as children restart."""
    training, labelling = _cpu_halves()
    pinned: set[int] = set()
    while not stop.wait(1.0):
        for proc in Path("/proc").iterdir():
            if not proc.name.isdigit() or int(proc.name) in pinned:
                continue
            try:
                argv = (proc / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            words = [a.decode(errors="replace") for a in argv]
            if not any(str(run_dir) in w for w in words) or "launch.py" not in " ".join(words):
                continue
            command = words[words.index(next(w for w in words if w.endswith("launch.py"))) + 1]
            cpus = training if command in TRAINING_SIDE else labelling
            if subprocess.run(["taskset", "-a", "-p", "-c", cpus, proc.name], capture_output=True).returncode == 0:
                pinned.add(int(proc.name))


def run_all(run_dir: Path, seconds: float, sets: list[str], labeller: str, pin: bool = True) -> dict:
    """Run ``launch.py all`` for ``seconds``; return the learner's metric lines and the summary."""
    argv = [sys.executable, str(ROOT / "launch.py"), "all", "--run-dir", str(run_dir), "--labeller", labeller,
            "--max-env-steps", "100000000"]
    for item in sets:
        argv += ["--set", item]
    log = open(run_dir.parent / f"{run_dir.name}.log", "wb")
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    stop = threading.Event()
    pinner = threading.Thread(target=_pin_children, args=(run_dir, stop), daemon=True)
    if pin:
        pinner.start()
    try:
        proc.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    stop.set()
    metrics = run_dir / "metrics" / "learner.jsonl"
    lines = [json.loads(l) for l in metrics.read_text().splitlines()] if metrics.is_file() else []
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    return {"lines": lines, "summary": summary}


def scored(lines: list[dict]) -> list[dict]:
    """The iterations from the first one trained on reward-model scores on (all of them when none ever was).

    A labelled run trains on zero reward, scoring nothing, until the reward service's first model (~15 labels,
    over a minute at 1 label / 5 s); counting that start would credit the labelled modes with skipped work.
    """
    start = next((i for i, l in enumerate(lines) if l.get("reward_version", 0) > 0), None)
    return lines if start is None else lines[start:]


def steps_and_seconds(lines: list[dict]) -> tuple[float, float]:
    """Env steps trained between the first and the last iteration, and the seconds between them."""
    if len(lines) < 2:
        return 0.0, 0.0
    first, last = lines[0], lines[-1]
    return float(last["env_steps"] - first["env_steps"]), float(last["time"] - first["time"])


def throughput(rounds: list[list[dict]]) -> float | None:
    """Env steps trained per second over all rounds of one mode (None when no round trained twice)."""
    parts = [steps_and_seconds(scored(lines)) for lines in rounds]
    seconds = sum(t for _, t in parts)
    return sum(n for n, _ in parts) / seconds if seconds > 0 else None


def per_mode_mean(runs: dict, value) -> dict:
    """Mode -> mean of ``value(line)`` over all its learner lines, 2 decimals (None for a mode with none)."""
    return {k: (round(sum(value(l) for l in r["lines"]) / len(r["lines"]), 2) if r["lines"] else None)
            for k, r in runs.items()}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="3 modes × 4 minutes instead of 3 × 10 minutes (3 rounds each)")
    parser.add_argument("--seconds", type=float, default=None, help="wall-clock budget per mode (all rounds)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds the budget is split into (order alternates)")
    parser.add_argument("--labels-per-aux", type=int, default=5, help="K of seed mode (learner.wait_for_labels)")
    parser.add_argument("--keep", default="", help="keep the run directories under this folder")
    parser.add_argument("--no-pin", dest="pin", action="store_false",
                        help="leave all processes on all CPUs (on a small machine: measures CPU sharing too)")
    args = parser.parse_args(argv)
    seconds = args.seconds or (240.0 if args.quick else 600.0)
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="hppg-nonblocking-"))
    base.mkdir(parents=True, exist_ok=True)
    slow = ["label.delay_s=5"]
    modes = {
        "none": (SMALL, "none"),
        "slow_labeller": (SMALL + slow, "synthetic"),
        "seed_mode": (SMALL + slow + [f"learner.wait_for_labels={args.labels_per_aux}"], "synthetic"),
    }
    rounds = max(1, args.rounds)
    results: dict[str, list[dict]] = {name: [] for name in modes}
    for k in range(rounds):
        order = list(modes) if k % 2 == 0 else list(reversed(modes))
        for name in order:
            sets, labeller = modes[name]
            results[name].append(run_all(base / f"{name}-{k}", seconds / rounds, sets, labeller, args.pin))
    runs = {name: {"lines": [l for r in rs for l in r["lines"]], "summary": rs[-1]["summary"],
                   "rounds": [r["lines"] for r in rs]} for name, rs in results.items()}
    rates = {name: throughput(r["rounds"]) for name, r in runs.items()}
    ratio = rates["slow_labeller"] / rates["none"] if rates["none"] and rates["slow_labeller"] is not None else None
    seed_ratio = rates["seed_mode"] / rates["none"] if rates["none"] and rates["seed_mode"] is not None else None
    # each round's slow ÷ none: neighbours in time, so their spread shows how noisy this machine was
    round_ratios = [round(s / n, 3) if n and s else None for s, n in
                    ((throughput([a]), throughput([b])) for a, b in zip(runs["slow_labeller"]["rounds"], runs["none"]["rounds"]))]
    label_wait = sum(l.get("label_wait_seconds", 0.0) for l in runs["seed_mode"]["lines"])
    print(json.dumps({
        "bench": "nonblocking", "ratio": None if ratio is None else round(ratio, 3), "target": TARGET,
        "met": ratio is not None and ratio >= TARGET,
        "seed_mode_ratio": None if seed_ratio is None else round(seed_ratio, 3),
        "round_ratios": round_ratios,
        "steps_per_s": {k: None if v is None else round(v, 2) for k, v in rates.items()},
        "iterations": {k: len(r["lines"]) for k, r in runs.items()},
        "labels_stored_last_round": {k: r["summary"].get("labels_stored") for k, r in runs.items()},
        "reward_version_used": {k: (r["lines"][-1].get("reward_version") if r["lines"] else None)
                                for k, r in runs.items()},
        # share of each mode's iterations trained on reward-model scores (only those are timed, see scored())
        "scored_fraction": per_mode_mean(runs, lambda l: l.get("reward_version", 0) > 0),
        "seed_mode_label_wait_s": round(label_wait, 1),
        # the learner's own view: seconds it waited for labels, and its mean compute per iteration (on a shared
        # machine the runs' CPU share differs, which moves the ratio both ways; waiting is what blocking means)
        "label_wait_s": {k: round(sum(l.get("label_wait_seconds", 0.0) for l in r["lines"]), 1) for k, r in runs.items()},
        "mean_train_s": per_mode_mean(runs, lambda l: l["train_seconds"]),
        "mean_train_cpu_s": per_mode_mean(runs, lambda l: l.get("train_cpu_seconds", 0.0)),
        "seconds_per_mode": seconds, "rounds": rounds, "pinned": args.pin and dict(zip(("training", "labelling"), _cpu_halves())),
        "labels_per_aux": args.labels_per_aux, "quick": args.quick, "runs_dir": str(base)}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
