"""Label efficiency (DESIGN §7): (HPPG with a simulated teacher − random) ÷ (true-reward PPG − random), final
Crafter return at equal env steps; target ≥ 0.8.

Side by side in one run, both from the same randomly initialised default policy and the same learner
settings (the built-in Crafter defaults): (1) ``launch.py all`` with the synthetic labeller (oracle
teacher on the true return of each clip) and the learner on the reward model, (2) ``launch.py all`` with
``learner.reward=env``, then each run's newest checkpoint and uniformly random actions are evaluated over
the same seeds. The full run is 200k env steps per arm (hours on 2 CPU cores); ``--quick`` is 12k, where
neither arm has learned much and the ratio is mostly noise: it checks the pipeline, not the claim.

Returns are not timings, so the arms need not share the machine: ``--baseline-run DIR`` evaluates an existing
true-reward run (its newest checkpoint, under the config its learner saved) instead of training that arm.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import _common
from _common import evaluate, launch, report


def train(run_dir: Path, steps: int, *extra: str) -> dict:
    launch("all", "--run-dir", str(run_dir), "--max-env-steps", str(steps), *extra)
    return json.loads((run_dir / "summary.json").read_text())


def _checkpoint_steps(run_dir: Path) -> int:
    """Env steps trained by the newest checkpoint in ``run_dir`` (the baseline arm's budget)."""
    from learner.checkpoint import load_latest
    found = load_latest(run_dir)
    if found is None:
        raise SystemExit(f"--baseline-run: no learner checkpoint in {run_dir}/checkpoints")
    return int(found[0]["learner"]["counters"]["env_steps"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="12k env steps per arm, 5 eval episodes")
    parser.add_argument("--steps", type=int, default=None, help="env steps per arm (default 200000; quick 12000)")
    parser.add_argument("--episodes", type=int, default=None, help="eval episodes per policy (default 20; quick 5)")
    parser.add_argument("--keep", metavar="DIR", help="keep both run directories under DIR")
    parser.add_argument("--baseline-run", metavar="DIR",
                        help="an existing learner.reward=env run at the same env steps: evaluated, not trained")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="passed to both arms' launch.py all, e.g. --set learner.device=cuda")
    args = parser.parse_args()
    steps = args.steps or (12_000 if args.quick else 200_000)
    episodes = str(args.episodes or (5 if args.quick else 20))
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.keep) if args.keep else Path(tmp)
        started = time.monotonic()
        extra = [f"--set={o}" for o in args.overrides]
        if args.baseline_run:   # checked before hours of training, not after
            baseline_dir = Path(args.baseline_run)
            true_reward = {"env_steps": _checkpoint_steps(baseline_dir)}
        hppg = train(base / "hppg", steps, "--labeller", "synthetic", *extra)
        if not args.baseline_run:
            baseline_dir = base / "true-reward"
            true_reward = train(baseline_dir, steps, "--labeller", "none", "--set", "learner.reward=env",
                                "--set", "actor.segment_every=1000000", *extra)
        wall = time.monotonic() - started
        scores = {"hppg": evaluate("--run-dir", str(base / "hppg"), "--episodes", episodes),
                  "true-reward": evaluate("--run-dir", str(baseline_dir), "--episodes", episodes)}
        scores["random"] = evaluate("--random", "--episodes", episodes)
    mean = {name: s["mean_return"] for name, s in scores.items()}
    gain = mean["true-reward"] - mean["random"]
    ratio = (mean["hppg"] - mean["random"]) / gain if abs(gain) > 1e-9 else float("nan")
    report("label_efficiency", ratio, 0.8, return_hppg=mean["hppg"], return_true_reward=mean["true-reward"],
           return_random=mean["random"], std={n: s["std_return"] for n, s in scores.items()},
           env_steps={"hppg": hppg["env_steps"], "true-reward": true_reward["env_steps"]},
           baseline_run=args.baseline_run, labels_stored=hppg["labels_stored"], episodes=int(episodes), train_wall_seconds=round(wall, 1),
           overrides=args.overrides, quick=args.quick)


if __name__ == "__main__":
    main()
