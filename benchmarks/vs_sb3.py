"""HPPG's PPG learner against stable-baselines3 PPO on Crafter: env steps/s and mean true return (target ≥ 1.0).

In one run: SB3 PPO (``_sb3_arm.py``: CnnPolicy, 2 envs, n_steps 512, batch 256, 4 epochs, lr 3e-4, ent 0.01)
and ``launch.py all --labeller none --set learner.reward=env`` with the default Crafter settings, the same
env-step budget each, with equal CPU in one of two placements:

- ``--placement shared`` (default): both at once, each in its own CPU control group of equal weight, so while
  both train each gets half the machine whatever its process and thread counts, and the machine's drift falls on
  both. Speed is env steps trained per second over the window in which both train (from the later first progress
  point to the earlier last one). SB3 gets 1 torch thread (its share is one core).
- ``--placement alone``: SB3 first, then HPPG, each with the whole machine (SB3 with torch's default threads),
  as a user trying both would run them; each speed is over its own training. Drift between the two is not
  cancelled.

In the shared placement HPPG's arm runs one actor × 16 envs (``actor.num_actors=1``, ``actor.envs_per_actor=16``,
the config's choice where a run gets one core; ``--set`` overrides it), as SB3's runs one torch thread.
``--seed N`` seeds both arms' training (SB3's ``seed``, HPPG's ``run.seed``); the evaluation seeds stay the same.
Both arms see the same observations: SB3 plays on the RGB frames HPPG's policy reads (``_sb3_arm.policy_frames_env``),
not the reward net's event-memory channels that Crafter's frames carry by default.

The ratio is HPPG's speed ÷ SB3's. Afterwards each arm's final policy plays
``--episodes`` episodes on the same seeds (stochastic actions; HPPG through ``launch.py eval``). Prints one JSON
line per arm (speed, mean ± std return, mean episode length, Crafter score, success rates) and the result line.
Both arms repeat at a given ``--seed``: SB3's is seeded and single-threaded, and HPPG's one actor steps its
16 envs in lockstep and fills each learner batch alone, always with the weights one version back
(``actor.chunks_ahead = 1``: it waits for them where it is ahead), so on one machine a run's returns come out the
same every time and only the speeds move with the machine's load. With several actors
(``--set actor.num_actors=2``) the order in which their chunks reach the learner varies, and so do the returns.
The spread across training seeds is what ``--seed`` measures. Needs ``pip install -e '.[peers]'``.

    python benchmarks/vs_sb3.py                 # 200k env steps each, 50 episodes (about 25-35 min on 2 cores)
    python benchmarks/vs_sb3.py --seed 1        # the same at another training seed of both arms
    python benchmarks/vs_sb3.py --quick         # 15k steps, 5 episodes: a pipeline check (< 10 min)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import ROOT, report
from _systems import CpuGroups

EVAL_SEED = 12345
MIN_STEPS = 10240      # ten SB3 rollouts: fewer leave too few progress points inside the window both arms train
ONE_CORE_FLEET = ["actor.num_actors=1", "actor.envs_per_actor=16"]   # HPPG's arm in the shared placement


def interpolate(points: list[tuple[float, float]], t: float) -> float:
    """Env steps at time ``t`` from (time, steps) points, linear between them, clamped at the ends."""
    times, steps = zip(*sorted(points))
    return float(np.interp(t, times, steps))


def window_rates(progress: dict[str, list[tuple[float, float]]]) -> tuple[dict[str, float], float]:
    """Steps/s of each arm over the window in which all arms train: from the latest first progress point (each
    arm's first point already lies past its start-up) to the earliest last one. Returns (rates, window seconds)."""
    start = max(pts[0][0] for pts in progress.values())
    end = min(pts[-1][0] for pts in progress.values())
    if end <= start:
        raise ValueError("the arms never trained at the same time")
    rates = {arm: (interpolate(pts, end) - interpolate(pts, start)) / (end - start) for arm, pts in progress.items()}
    if min(rates.values()) <= 0:
        raise ValueError(f"an arm reported no progress inside the {end - start:.1f} s both trained: give more --steps")
    return rates, end - start


def hppg_progress(run_dir: Path) -> list[tuple[float, float]]:
    path = run_dir / "metrics" / "learner.jsonl"
    lines = [json.loads(l) for l in path.read_text().splitlines()] if path.is_file() else []
    return [(l["time"], l["step"]) for l in lines if "time" in l and "step" in l]


def sb3_progress(out: Path) -> list[tuple[float, float]]:
    path = out / "progress.jsonl"
    lines = [json.loads(l) for l in path.read_text().splitlines()] if path.is_file() else []
    return [(l["time"], l["steps"]) for l in lines][1:]   # the first point is the process start


def summarise(evaluation: dict) -> dict:
    """An arm's evaluation line: mean ± std return, mean episode length, Crafter score and success rates (%)."""
    returns, lengths = evaluation["returns"], evaluation["lengths"]
    return {"mean_return": round(float(np.mean(returns)), 3), "std_return": round(float(np.std(returns)), 3),
            "episodes": len(returns), "mean_length": round(float(np.mean(lengths)), 1),
            "crafter_score": evaluation.get("crafter_score"), "success_rates": evaluation.get("success_rates", {})}


def hppg_evaluation(line: dict) -> dict:
    """``launch.py eval``'s printed line, with the lengths and success rates of its eval.json."""
    report = json.loads((Path(line["out"]) / "eval.json").read_text())
    return {**line, "lengths": [e["length"] for e in report["per_episode"]],
            "success_rates": report.get("success_rates", {})}


def alone_rates(progress: dict[str, list[tuple[float, float]]]) -> tuple[dict[str, float], float]:
    """Steps/s of each arm over its own training, from its first progress point to its last (start-up excluded);
    the window returned is the shorter arm's."""
    rates, spans = {}, []
    for arm, pts in progress.items():
        (t0, s0), (t1, s1) = pts[0], pts[-1]
        if t1 <= t0:
            raise ValueError(f"the {arm} arm reported too little progress to time")
        rates[arm], spans = (s1 - s0) / (t1 - t0), spans + [t1 - t0]
    return rates, min(spans)


class Arm:
    """One arm's training process (and evaluation, for HPPG), in its own CPU group."""

    def __init__(self, name: str, argv: list[str], eval_argv: list[str] | None, log, prints_result: bool):
        self.name, self.argv, self.eval_argv, self.log, self.prints_result = name, argv, eval_argv, log, prints_result
        self.proc = self.eval_proc = None
        self.output, self.evaluation = "", None

    def start(self, groups: CpuGroups) -> None:
        self.proc = subprocess.Popen(self.argv, cwd=ROOT, stdout=subprocess.PIPE if self.prints_result else self.log,
                                     stderr=self.log, text=True)
        groups.add(self.name, self.proc.pid)        # children inherit the group

    def finish(self, groups: CpuGroups) -> None:
        if self.proc.returncode is not None:
            return
        self.output = self.proc.communicate()[0] or ""
        if self.eval_argv is not None and self.proc.returncode == 0:
            self.eval_proc = subprocess.Popen(self.eval_argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=self.log,
                                              text=True)
            groups.add(self.name, self.eval_proc.pid)   # its evaluation runs on the arm's own share too
            self.evaluation = json.loads(self.eval_proc.communicate()[0].strip().splitlines()[-1])

    def kill(self) -> None:
        for proc in (self.proc, self.eval_proc):
            if proc is not None and proc.poll() is None:
                proc.kill()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="15k steps and 5 episodes per arm (pipeline check)")
    parser.add_argument("--steps", type=int, default=None, help="env steps per arm (default 200000; quick 15000)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="evaluation episodes (default 50: a return's std is ~1.5, so 20 leave ±0.35; quick 5)")
    parser.add_argument("--seed", type=int, default=0, help="training seed of both arms (SB3 seed, HPPG run.seed)")
    parser.add_argument("--config", default=None, help="HPPG config file (default: the built-in Crafter defaults)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="HPPG setting, passed to launch.py all (e.g. --set learner.device=cuda)")
    parser.add_argument("--keep", type=Path, default=None, help="keep both arms' run directories here")
    parser.add_argument("--placement", choices=["shared", "alone"], default="shared",
                        help="shared: both at once, each in an equal-weight CPU group (drift falls on both); "
                             "alone: one after the other, each with the whole machine (what a user sees)")
    parser.add_argument("--sb3-threads", type=int, default=0,
                        help="SB3's torch threads (default: 1 when shared, its share being one core, where more "
                             "threads only spin; torch's own default when alone)")
    args = parser.parse_args()
    sb3_threads = args.sb3_threads or (1 if args.placement == "shared" else (os.cpu_count() or 1))
    steps = args.steps if args.steps is not None else (15000 if args.quick else 200000)
    episodes = args.episodes if args.episodes is not None else (5 if args.quick else 50)
    if steps < MIN_STEPS or episodes < 1:
        parser.error(f"--steps must be >= {MIN_STEPS} and --episodes >= 1")
    tmp = None if args.keep else tempfile.TemporaryDirectory()
    base = args.keep or Path(tmp.name)
    base.mkdir(parents=True, exist_ok=True)
    hppg_dir, sb3_dir = base / "hppg", base / "sb3"
    groups = CpuGroups(["hppg", "sb3"])
    hppg_argv = [sys.executable, str(ROOT / "launch.py"), "all", "--run-dir", str(hppg_dir), "--labeller", "none",
                 "--max-env-steps", str(steps), "--set", "learner.reward=env", "--set", f"run.seed={args.seed}"]
    fleet = ONE_CORE_FLEET if args.placement == "shared" else []     # --set after them wins
    hppg_argv += (["--config", args.config] if args.config else []) + [x for o in fleet + args.overrides
                                                                        for x in ("--set", o)]
    sb3_argv = [sys.executable, str(ROOT / "benchmarks" / "_sb3_arm.py"), "--steps", str(steps),
                "--episodes", str(episodes), "--eval-seed", str(EVAL_SEED), "--out", str(sb3_dir),
                "--threads", str(sb3_threads), "--seed", str(args.seed)]
    started = time.time()
    alone = args.placement == "alone"
    with open(base / "hppg.log", "wb") as hppg_log, open(base / "sb3.log", "wb") as sb3_log:
        hppg_eval_argv = [sys.executable, str(ROOT / "launch.py"), "eval", "--run-dir", str(hppg_dir),
                          "--episodes", str(episodes), "--seed", str(EVAL_SEED), "--no-video"]
        runs = [Arm("sb3", sb3_argv, None, sb3_log, prints_result=True),
                Arm("hppg", hppg_argv, hppg_eval_argv, hppg_log, prints_result=False)]
        try:
            for run in runs:
                run.start(groups)
                if alone:
                    run.finish(groups)      # one after the other, each with the whole machine
            for run in runs:
                run.finish(groups)
        finally:
            for run in runs:
                run.kill()
            groups.close()
    for run in runs:
        if run.proc.returncode != 0:
            sys.exit(f"the {run.name} arm failed (exit {run.proc.returncode}); see {base / (run.name + '.log')}")
    sb3_eval, hppg_eval = json.loads(runs[0].output.strip().splitlines()[-1]), hppg_evaluation(runs[1].evaluation)
    progress = {"hppg": hppg_progress(hppg_dir), "sb3": sb3_progress(sb3_dir)}
    rates, window = alone_rates(progress) if alone else window_rates(progress)
    arms = {"hppg": summarise(hppg_eval), "sb3": summarise(sb3_eval)}
    for arm in ("hppg", "sb3"):
        print(json.dumps({"bench": "vs_sb3", "arm": arm, "steps_per_s": round(rates[arm], 1), **arms[arm]}), flush=True)
    report("vs_sb3", rates["hppg"] / rates["sb3"], 1.0,
           return_met=arms["hppg"]["mean_return"] >= arms["sb3"]["mean_return"],
           hppg_return=arms["hppg"]["mean_return"], sb3_return=arms["sb3"]["mean_return"],
           crafter_score={arm: a["crafter_score"] for arm, a in arms.items()},
           steps_per_s={arm: round(r, 1) for arm, r in rates.items()}, window_s=round(window, 1),
           env_steps=steps, episodes=episodes, cpu_groups=groups.available, wall_s=round(time.time() - started),
           placement=args.placement, seed=args.seed, hppg_config=args.config or "defaults",
           overrides=fleet + args.overrides,
           sb3_threads=sb3_threads,
           quick=args.quick)
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
