"""Where the time goes in ``launch.py all`` on Crafter: each part's seconds per 1k env steps trained.

Runs the system (by default with the synthetic labeller and the reward model in the loop; ``--true-reward`` for
``--labeller none --set learner.reward=env``) and reads the timers every service keeps in its stats
(``seconds/<part>`` counters, in ``summary.json`` → ``nodes``):

- learner: ``prepare`` (critic and prior forward, GAE), ``policy_phase``, ``aux_phase``, ``reward_scoring`` (at
  take), ``score_on_arrival`` (drain thread), ``publish`` (weights), and ``waited_for_chunks_s``;
- actors (summed): ``inference``, ``env_step`` (steps, resets and the viewing frames segments ask for; with
  ``actor.env_workers`` the wait for the workers), ``publish``, ``load_weights``, and ``waited_for_weights_s``.

Prints one JSON line: per part, seconds per 1k env steps and share of that process's wall time, and every
service's process CPU seconds per 1k env steps (``seconds/process_cpu``, an actor's with its env workers'
``seconds/env_workers_cpu``: what each costs the host, whatever the contention).
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from _common import launch

LEARNER_PARTS = ("prepare", "policy_phase", "aux_phase", "reward_scoring", "score_on_arrival", "publish")
ACTOR_PARTS = ("inference", "env_step", "publish", "load_weights")


def breakdown(summary: dict) -> dict:
    """Per-part seconds per 1k trained env steps, and each part's share of its process's wall time."""
    steps = max(1, summary["env_steps"])
    wall = summary["wall_seconds"]
    nodes = summary["nodes"]
    learner = next(c for name, c in nodes.items() if name.startswith("learner/"))
    actors = [c for name, c in nodes.items() if name.startswith("actor/")]
    result = {"learner": {}, "actors": {}}
    for part in LEARNER_PARTS + ("waited_for_chunks_s",):
        secs = learner.get(part if part.endswith("_s") else f"seconds/{part}", 0.0)
        result["learner"][part.removesuffix("_s")] = {"s_per_1k_steps": round(1000 * secs / steps, 3),
                                                      "share": round(secs / wall, 3)}
    for part in ACTOR_PARTS + ("waited_for_weights_s",):
        key = part if part.endswith("_s") else f"seconds/{part}"
        secs = sum(a.get(key, 0.0) for a in actors)
        result["actors"][part.removesuffix("_s")] = {"s_per_1k_steps": round(1000 * secs / steps, 3),
                                                     "share": round(secs / (wall * max(1, len(actors))), 3)}
    result["process_cpu_s_per_1k_steps"] = {   # an actor's env workers are part of what it costs
        name: round(1000 * (c.get("seconds/process_cpu", 0.0) + c.get("seconds/env_workers_cpu", 0.0)) / steps, 3)
        for name, c in sorted(nodes.items())}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="6k env steps instead of 20k")
    parser.add_argument("--steps", type=int, default=0, help="env steps to run (overrides --quick's and the 20k)")
    parser.add_argument("--true-reward", action="store_true", help="no labeller, learner.reward=env")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    parser.add_argument("--keep", type=Path, default=None, help="keep the run directory here")
    args = parser.parse_args()
    if args.steps < 0:
        parser.error(f"--steps must be >= 0 (0: --quick's 6k or 20k), got {args.steps}")
    steps = args.steps or (6000 if args.quick else 20000)
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = args.keep or Path(tmp) / "run"
        mode = ["--labeller", "none", "--set", "learner.reward=env"] if args.true_reward else ["--labeller", "synthetic"]
        launch("all", "--run-dir", str(run_dir), "--max-env-steps", str(steps), *mode,
               *(x for o in args.overrides for x in ("--set", o)))
        summary = json.loads((run_dir / "summary.json").read_text())
    print(json.dumps({"bench": "time_breakdown", "env_steps": summary["env_steps"], "wall_s": summary["wall_seconds"],
                      "steps_per_s": round(summary["env_steps"] / summary["wall_seconds"], 1),
                      "true_reward": args.true_reward, **breakdown(summary), "overrides": args.overrides}), flush=True)


if __name__ == "__main__":
    main()
