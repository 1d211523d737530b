"""Env steps trained per second by `launch.py all` on Crafter ÷ raw env stepping (target ≥ 0.5).

In one run, one after the other: (1) `launch.py all` with a synthetic labeller (the default actor layout unless
``--actors`` or ``--set`` change it), its trained-steps rate taken from the learner's metrics between its first and
last iteration (start-up excluded); (2) the raw env ceiling: one process per core (``--raw-processes``) stepping
Crafter with random actions and nothing else, for a third of that wall time (at most a minute).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import tempfile
import time
from pathlib import Path

import _common
from _common import launch, report


def _random_steps(seconds: float, seed: int, out) -> None:
    from common.envs import make_env
    env = make_env("crafter", seed=seed)
    env.reset(seed=seed)
    steps, deadline = 0, time.monotonic() + seconds
    while time.monotonic() < deadline:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
        if terminated or truncated:
            env.reset()
    out.put(steps)


def raw_rate(processes: int, seconds: float) -> float:
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=_random_steps, args=(seconds, i, out)) for i in range(processes)]
    for p in procs:
        p.start()
    total = sum(out.get() for _ in procs)
    for p in procs:
        p.join()
    return total / seconds


def hppg_rate(run_dir: Path, actors: int, steps: int, overrides: list[str]) -> tuple[float, dict]:
    layout = ["--num-actors", str(actors)] if actors else []
    # no reward warm-up: its batches pass untrained, and this measures the env steps that are trained on
    launch("all", "--run-dir", str(run_dir), "--labeller", "synthetic", *layout, "--max-env-steps", str(steps),
           "--set=learner.reward_warmup_labels=0", *(f"--set={o}" for o in overrides))
    lines = [json.loads(x) for x in (run_dir / "metrics" / "learner.jsonl").read_text().splitlines()]
    lines = [x for x in lines if "step" in x and "time" in x]
    first, last = lines[0], lines[-1]
    rate = (last["step"] - first["step"]) / max(1e-9, last["time"] - first["time"])
    return rate, json.loads((run_dir / "summary.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a shorter run")
    parser.add_argument("--actors", type=int, default=0, help="actor processes (default: actor.num_actors)")
    parser.add_argument("--raw-processes", type=int, default=os.cpu_count() or 1,
                        help="processes stepping random actions for the raw ceiling (default: one per core)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="passed to launch.py all, e.g. --set learner.device=cuda")
    args = parser.parse_args()
    steps = 6000 if args.quick else 30000
    with tempfile.TemporaryDirectory() as tmp:
        started = time.monotonic()
        trained, summary = hppg_rate(Path(tmp) / "run", args.actors, steps, args.overrides)
        wall = time.monotonic() - started
    raw = raw_rate(args.raw_processes, min(60.0, wall / 3))
    report("end_to_end", trained / raw, 0.5, trained_steps_per_s=round(trained, 1), raw_steps_per_s=round(raw, 1),
           actors=args.actors or "default", raw_processes=args.raw_processes, env_steps=summary["env_steps"], wall_seconds=round(wall, 1),
           labels_stored=summary["labels_stored"], overrides=args.overrides, quick=args.quick)


if __name__ == "__main__":
    main()
