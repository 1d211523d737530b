"""Label efficiency (DESIGN §7): does HPPG learn from labels? Normalised ratio (arm − random) ÷ (true-reward −
random) of the mean true Crafter return at equal env steps; target ≥ 0.8 for the oracle teacher at the largest
label budget with disagreement selection, and disagreement ≥ random selection at every budget.

Arms, each ``launch.py all`` from the same randomly initialised default policy under the built-in Crafter
defaults, one after the other:

- ``true-reward``: PPG on the env's reward (``learner.reward=env``, no labels);
- with ``--baselines`` (or named in ``--arms``), ``sign-reward``: PPG on the sign of the env's reward (``learner.reward=env-sign``): all that a teacher's order
  of clips with one event each conveys, the best a labelled arm can expect;
- ``oracle-<N>-<selection>``: the synthetic oracle teacher answering at most N pairs, picked by
  ``disagreement`` (ensemble variance, Christiano et al.) or ``random``; for every N in ``--labels``;
- ``<noise>-<N>-disagreement``: B-Pref's noisy teachers (``mistake``: 10 % flipped; ``equal``: "equal" below
  10 % of a segment's mean |return|) at the largest N;
- and ``survival-reward``: PPG on +1 per step alive (``learner.reward=survival``): what a reward that knows only that
  living is good teaches, the bar a reward model has to clear to have taught anything of the task;
- ``random``: uniformly random actions (evaluated only);
- with ``--frozen``, ``<arm>+frozen`` after each labelled arm: PPG from scratch on that arm's final reward model,
  held fixed: how much of the shortfall is the model's, and how much the weak models of a run's first labels.

An arm asks for its N labels over its whole run: about N/1.5 segments, which pair into at most
4/2 × N/1.5 ≈ 1.3 N pairs, and the teacher stops at N (``label.max_labels``). The reward warm-up's labels
(``learner.reward_warmup_labels``: 250, at most N/4, which the policy waits for) are cut at a mean gap of 1.5 × steps ÷ N ÷ 4 per env (``actor.first_segments``), the
rest evenly over the steps left (``actor.segment_every``; :meth:`Arm.segment_schedule`). Every arm's newest checkpoint plays ``--episodes`` episodes on the same seeds
(``launch.py eval``): mean and std of the true return, and the Crafter score (geometric mean of achievement
success rates). One JSON line per arm as it ends, then the result line; ``--keep DIR`` also writes
``DIR/arms.jsonl`` (every arm done there) and ``DIR/return_vs_steps.png`` (training return against env steps,
each arm averaged over its seeds: the arms ``--arms`` names, else every arm done).

An arm whose run and evaluation are already in ``--keep DIR`` is read, not run again, so a stopped run goes on
where it stopped; one evaluated on fewer than ``--episodes`` episodes (and random actions) plays them again from
the same checkpoint, so a keep dir can be measured more closely without training anew (``--arms`` picks arms by name; ``--summarise`` reports the arms done so far and runs nothing). Full run: 204 800 env steps (200 learner iterations) per arm,
9 training arms (true reward 12 min, a labelled arm 15, each with its 100 evaluation episodes), about 2.2 hours on
2 CPU cores. ``--quick``: 12k steps, 60 labels, no noisy arms, 5 episodes, a
pipeline check where nothing has learned much.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import _common  # noqa: F401  (repo importable)
from _common import evaluate, launch, report
from common.config import LABELS_PER_SEGMENT, Config
from reward_service.service import CHECKPOINT_FILE, PUBLISHED_FILE


FRONT_SPEEDUP = 4   # a labelled arm's warm-up segments come this many times faster than its others


@dataclass(frozen=True)
class Arm:
    name: str
    teacher: str = ""        # "" = true reward; oracle | mistake | equal
    labels: int = 0
    selection: str = ""      # disagreement | random
    reward: str = "env"      # an arm without a teacher: env (the true reward) | env-sign (its sign) | survival | model
    frozen_from: str = ""    # reward=model: the labelled arm whose final reward model this arm's PPG trains on

    def overrides(self, steps: int) -> list[str]:
        if not self.teacher:
            return ["--labeller", "none", "--set", f"learner.reward={self.reward}",
                    "--set", "actor.segment_every=1000000"]
        return ["--labeller", "synthetic", "--set", f"label.synthetic={self.teacher}",
                "--set", f"label.max_labels={self.labels}", "--set", f"preference.selection={self.selection}",
                "--set", "reward.publish_at_warmup=true", "--set", f"learner.reward_warmup_labels={self.warmup_labels()}",
                *self.segment_schedule(steps)]

    def warmup_labels(self) -> int:
        """The labels the policy waits for (``learner.reward_warmup_labels``, 250), at most a quarter of the arm's N:
        a budget of 250 waiting for all 250 trained only the half of its run after the warm-up's cap (seed 5)."""
        return min(Config().learner.reward_warmup_labels, self.labels // 4)

    def segment_schedule(self, steps: int) -> list[str]:
        """About 1.5 labels a segment: N/1.5 segments spread over the run, the warm-up's share of them
        (:meth:`warmup_labels`) FRONT_SPEEDUP times faster at the start."""
        defaults = Config()
        envs = defaults.actor.num_actors * defaults.actor.envs_per_actor
        warm = self.warmup_labels()
        first = round(warm / LABELS_PER_SEGMENT)
        first_every = max(1, round(LABELS_PER_SEGMENT * steps / self.labels / FRONT_SPEEDUP))
        rest_steps_per_env = steps / envs - math.ceil(first / envs) * first_every
        every = max(1, round(rest_steps_per_env / ((self.labels - warm) / LABELS_PER_SEGMENT / envs)))
        return ["--set", f"actor.first_segments={first}", "--set", f"actor.first_segment_every={first_every}",
                "--set", f"actor.segment_every={every}"]


BASELINES = ("sign-reward", "survival-reward")   # run with --baselines, or where --arms names them


def plan(labels: list[int], noisy: list[str]) -> list[Arm]:
    """The arms in the order they run: the claim's arms first, so a run stopped early still answers it (every
    arm; ``parse`` leaves out the BASELINES unless asked for)."""
    top = max(labels)
    arms = [Arm("true-reward"), Arm(f"oracle-{top}-disagreement", "oracle", top, "disagreement"),
            Arm(f"oracle-{top}-random", "oracle", top, "random"),
            Arm("sign-reward", reward="env-sign"),   # what ordered one-event clips can convey, at best
            Arm("survival-reward", reward="survival")]   # staying alive alone, the bar for a reward model
    arms += [Arm(f"oracle-{n}-disagreement", "oracle", n, "disagreement") for n in sorted(labels, reverse=True)[1:]]
    arms += [Arm(f"{kind}-{top}-disagreement", kind, top, "disagreement") for kind in noisy]
    arms += [Arm(f"oracle-{n}-random", "oracle", n, "random") for n in sorted(labels, reverse=True)[1:]]
    return arms


def frozen_arms(arms: list[Arm]) -> list[Arm]:
    """``--frozen``: after each labelled arm, PPG from scratch on that arm's final reward model, held fixed (no
    labels, no reward training): what the model trained on all N labels teaches, without the weak models of the
    run's first labels that the online arm learned from."""
    out = []
    for arm in arms:
        out.append(arm)
        if arm.teacher:
            out.append(Arm(f"{arm.name}+frozen", reward="model", frozen_from=arm.name))
    return out


def training_curve(run_dir: Path, bins: int = 20) -> list[tuple[int, float]]:
    """(env steps, mean true return of the episodes that ended in that bin) from the learner's metrics."""
    path = run_dir / "metrics" / "learner.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []
    rows = [r for r in rows if r.get("episodes")]
    if not rows:
        return []
    last = rows[-1]["env_steps"]
    curve = []
    for b in range(bins):
        lo, hi = last * b / bins, last * (b + 1) / bins
        inside = [r for r in rows if lo < r["env_steps"] <= hi]
        episodes = sum(r["episodes"] for r in inside)
        if episodes:
            curve.append((int(hi), sum(r["episode_return_mean"] * r["episodes"] for r in inside) / episodes))
    return curve


def final_training_return(run_dir: Path, share: float = 0.1) -> float | None:
    """Mean true return of the training episodes that ended in the run's last ``share`` of env steps (about 120
    episodes over 20 policy versions at 204 800 steps): the end of training measured past one checkpoint's luck."""
    curve = training_curve(run_dir, bins=round(1 / share))
    return round(curve[-1][1], 3) if curve else None


# Crafter's reward per step: +1 for an achievement unlocked, ±0.1 per health point gained or lost, else 0
EVENT_KINDS = {"achievement": lambda r: r >= 0.5, "health_gain": lambda r: (r > 0) & (r < 0.5),
               "health_loss": lambda r: (r < 0) & (r > -0.5), "nothing": lambda r: r == 0}


def r_hat_by_event(episodes: list[dict]) -> dict[str, float | None]:
    """Mean normalised r̂ of the evaluation's steps by what the true reward says happened in them: whether the
    model weighs the events as the return does (an achievement is worth ten health points)."""
    if not episodes or "predicted_reward_t" not in episodes[0]:
        return {}
    predicted = np.concatenate([np.asarray(e["predicted_reward_t"], float) for e in episodes])
    true = np.concatenate([np.asarray(e["true_reward_t"], float) for e in episodes])
    out = {}
    for kind, where in EVENT_KINDS.items():
        mask = where(true)
        out[kind] = round(float(predicted[mask].mean()), 3) if mask.any() else None
    out.update(r_hat_by_achievement(episodes))
    return out


def r_hat_by_achievement(episodes: list[dict]) -> dict[str, float]:
    """Mean normalised r̂ at the steps each achievement was first unlocked (``<name>``, paid +1 by the env) and
    made again (``<name> again``, paid nothing): which events the model sees, and whether it pays repeats."""
    steps: dict[str, list[float]] = {}
    for episode in episodes:
        predicted = episode["predicted_reward_t"]
        for name, at in episode.get("achievement_steps", {}).items():
            for k, t in enumerate(at):
                steps.setdefault(name if k == 0 else f"{name} again", []).append(predicted[t])
    return {name: round(float(np.mean(values)), 3) for name, values in sorted(steps.items())}


def run_diagnostics(run_dir: Path) -> dict:
    """How far the reward model trained (its steps, the last validation accuracy on held-out labels), how well
    its final version tracks the task (the correlation of predicted and true episode returns in the evaluation,
    its mean step reward by kind of event: :func:`r_hat_by_event`), and the achievements the evaluated policy
    unlocked (% of episodes, those above 0); the training return at the run's end (:func:`final_training_return`)."""
    path = run_dir / "metrics" / "reward.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []
    evals = [r for r in rows if r.get("kind") == "eval"]
    judged = sorted(run_dir.glob("eval/*/eval.json"))   # launch.py eval: r̂ against the true return per episode
    evaluation = json.loads(judged[-1].read_text()) if judged else {}
    corr = evaluation.get("reward_correlation_returns")
    return {"reward_train_steps": max((r.get("step", 0) for r in rows), default=0),
            "reward_val_acc": round(evals[-1]["val_acc"], 3) if evals else None,
            "r_hat_return_corr": round(corr, 3) if corr is not None else None,
            "r_hat_by_event": r_hat_by_event(evaluation.get("per_episode", [])),
            "success_rates": {k: v for k, v in evaluation.get("success_rates", {}).items() if v},
            "train_return_end": final_training_return(run_dir)}


def run_arm(arm: Arm, base: Path, steps: int, seed: int, episodes: str, extra: list[str]) -> dict:
    run_dir = base / f"{arm.name}-s{seed}"
    result_file = run_dir / "arm.json"
    if result_file.is_file():
        result = json.loads(result_file.read_text())
        if result.get("episodes", evaluated_episodes(run_dir)) >= int(episodes):
            return result
        # evaluated on fewer episodes than asked: the same policy again, under the settings it trained with
        result.update(scored(evaluate("--run-dir", str(run_dir), "--episodes", episodes, "--no-video", *extra),
                             episodes), **run_diagnostics(run_dir))
        result_file.write_text(json.dumps(result))
        return result
    started = time.monotonic()
    start = ["--fresh"]
    if arm.frozen_from:   # a run dir holding only the source arm's reward model: --resume makes its service serve it
        shutil.rmtree(run_dir, ignore_errors=True)
        (run_dir / "reward").mkdir(parents=True)
        for name in (CHECKPOINT_FILE, PUBLISHED_FILE):
            shutil.copy2(base / f"{arm.frozen_from}-s{seed}" / name, run_dir / name)
        start = ["--resume"]
    launch("all", "--run-dir", str(run_dir), *start, "--max-env-steps", str(steps), "--set", f"run.seed={seed}",
           *arm.overrides(steps), *extra)
    summary = json.loads((run_dir / "summary.json").read_text())
    score = evaluate("--run-dir", str(run_dir), "--episodes", episodes, "--no-video")
    result = {"arm": arm.name, "seed": seed, "teacher": arm.teacher or arm.reward, "labels_asked": arm.labels,
              "selection": arm.selection, "labels_stored": summary["labels_stored"],
              "env_steps": summary["env_steps"], **scored(score, episodes),
              "train_wall_seconds": round(time.monotonic() - started, 1), **run_diagnostics(run_dir),
              "curve": training_curve(run_dir)}
    result_file.write_text(json.dumps(result))
    return result


def scored(score: dict, episodes: str) -> dict:
    """An arm's line's fields from ``launch.py eval``'s JSON line."""
    return {"mean_return": score["mean_return"], "std_return": score["std_return"], "episodes": int(episodes),
            "crafter_score": score.get("crafter_score")}


def evaluated_episodes(run_dir: Path) -> int:
    """Episodes the newest evaluation of ``run_dir`` played (lines written before they carried the count)."""
    judged = sorted(run_dir.glob("eval/*/eval.json"))
    return json.loads(judged[-1].read_text()).get("episodes", 0) if judged else 0


def arms_done(base: Path) -> list[dict]:
    """Every arm done in ``base`` (tagged variants included), in the order they finished."""
    done = sorted(base.glob("*/arm.json"), key=lambda p: p.stat().st_mtime)
    return [{**run_diagnostics(p.parent), **json.loads(p.read_text())} for p in done]


def mean_curves(results: list[dict]) -> dict[str, tuple[list[int], list[float], list]]:
    """Per arm, in the order the arms first ended: its training curve averaged over its seeds (each seed's curve
    read at the env steps of the seed with the most points, by linear interpolation, where every seed has data),
    and the seeds."""
    by_arm: dict[str, list[dict]] = {}
    for r in results:
        if r.get("curve"):
            by_arm.setdefault(r["arm"], []).append(r)
    out = {}
    for name, runs in by_arm.items():
        curves = [np.asarray(r["curve"], dtype=float) for r in runs]
        lo, hi = max(c[0, 0] for c in curves), min(c[-1, 0] for c in curves)
        grid = max(curves, key=len)[:, 0]
        grid = grid[(grid >= lo) & (grid <= hi)]
        ys = np.mean([np.interp(grid, c[:, 0], c[:, 1]) for c in curves], axis=0)
        out[name] = ([int(x) for x in grid], [round(float(y), 6) for y in ys], [r.get("seed") for r in runs])
    return out


def plot(path: Path, results: list[dict], random_return: float) -> None:
    """Training return against env steps: one line per arm, averaged over the seeds it ran at."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    teacher = {r["arm"]: r.get("teacher") for r in results}
    fig, ax = plt.subplots(figsize=(8, 5))
    for name, (xs, ys, seeds) in mean_curves(results).items():
        baseline = teacher[name] in ("env", "env-sign", "survival")   # no teacher: drawn thick
        which = f"seed{'s' if len(seeds) > 1 else ''} {','.join(str(x) for x in seeds)}"
        ax.plot(xs, ys, label=f"{name} ({which})", lw=2 if baseline else 1.2,
                ls={"env-sign": ":", "survival": "-."}.get(teacher[name], "-"))
    ax.axhline(random_return, color="grey", ls="--", label="random actions")
    ax.set_xlabel("env steps")
    ax.set_ylabel("true return of training episodes (mean over seeds)")
    ax.set_title("Crafter: HPPG with simulated teachers vs true-reward PPG")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


TEACHERS = ("oracle", "noisy", "mistake", "equal", "skip", "myopic")   # preference_service/teachers.py


def _ints(parser: argparse.ArgumentParser, text: str, setting: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",")]
    except ValueError:
        parser.error(f"{setting} must be comma-separated integers, got {text!r}")
    return values


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="12k env steps per arm, 60 labels, 5 eval episodes")
    parser.add_argument("--steps", type=int, default=None, help="env steps per arm (default 204800; quick 12000)")
    parser.add_argument("--baselines", action="store_true",
                        help="also the sign-reward and survival-reward arms (about 13 min each at 204800 steps)")
    parser.add_argument("--labels", default=None, help="label budgets, comma-separated (default 250,500,1000)")
    parser.add_argument("--noisy", default=None, help="noisy teachers at the largest budget (default mistake,equal)")
    parser.add_argument("--seeds", default="", help="run seeds, comma-separated (each arm runs once per seed; "
                                                    "default 0); with --summarise, report only these seeds' arms")
    parser.add_argument("--arms", default="", help="run only these arms (comma-separated names; true-reward always)")
    parser.add_argument("--episodes", type=int, default=None, help="eval episodes per policy (default 100: at 20 an arm's "
                             "ratio moved by ±0.15-0.2 from the episodes alone; quick 5)")
    parser.add_argument("--keep", metavar="DIR", help="keep every run under DIR (and resume from it)")
    parser.add_argument("--summarise", action="store_true",
                        help="run nothing: the table, plot and result line from every arm done in --keep DIR")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="passed to every arm's launch.py all, e.g. --set learner.device=cuda")
    parser.add_argument("--tag", default="",
                        help="a variant of the labelled arms: they run as <arm>+TAG with the --set settings, beside "
                             "the untagged arms; the true-reward arm stays the plain one (the defaults' PPG)")
    parser.add_argument("--frozen", action="store_true",
                        help="after each labelled arm, an <arm>+frozen arm: PPG from scratch on that arm's final "
                             "reward model, held fixed (is the model good enough, if it had been there from the start?)")
    args = parser.parse_args(argv)
    args.steps = args.steps or (12_000 if args.quick else 204_800)
    args.labels = _ints(parser, args.labels or ("60" if args.quick else "250,500,1000"), "--labels")
    args.seeds = _ints(parser, args.seeds, "--seeds") if args.seeds else ([] if args.summarise else [0])
    args.noisy = [x for x in (args.noisy if args.noisy is not None else ("" if args.quick else "mistake,equal"))
                  .split(",") if x]
    args.episodes = args.episodes or (5 if args.quick else 100)
    for setting, bad in (("--steps must be >= 1024", args.steps < 1024), ("--episodes must be >= 1", args.episodes < 1),
                         ("--labels must each be >= 1", min(args.labels) < 1)):
        if bad:
            parser.error(setting)
    if set(args.noisy) - set(TEACHERS):
        parser.error(f"--noisy must name teachers among {','.join(TEACHERS)}, got {','.join(args.noisy)}")
    arms = plan(args.labels, args.noisy)
    if not args.baselines and not args.arms:
        arms = [a for a in arms if a.name not in BASELINES]
    if args.arms:
        wanted = set(args.arms.split(","))
        if wanted - {a.name for a in arms}:
            parser.error(f"--arms must name arms among {','.join(a.name for a in arms)}")
        arms = [a for a in arms if a.name in wanted or a.name == "true-reward"]
    if args.tag:
        arms = [a if not a.teacher else dataclasses.replace(a, name=f"{a.name}+{args.tag}") for a in arms]
    if args.frozen:
        arms = frozen_arms(arms)
    if args.summarise and not args.keep:
        parser.error("--summarise must come with --keep DIR")
    args.plan = arms
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse(argv)
    episodes = str(args.episodes)
    extra = [f"--set={o}" for o in args.overrides]
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.keep) if args.keep else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        random_file = base / "random.json"   # evaluated again where it played fewer episodes than asked
        if not random_file.is_file() or json.loads(random_file.read_text()).get("episodes", args.episodes) < args.episodes:
            random_file.write_text(json.dumps(evaluate("--random", "--episodes", episodes, "--no-video", "--out",
                                                       str(base / "random-eval"))))
        random_score = json.loads(random_file.read_text())
        results = []
        for seed in [] if args.summarise else args.seeds:
            for arm in args.plan:
                # a variant is judged against the defaults' PPG; a frozen arm runs its source arm's reward net
                shared = args.tag and not arm.teacher and not arm.frozen_from
                results.append(run_arm(arm, base, args.steps, seed, episodes, [] if shared else extra))
                print(json.dumps({k: v for k, v in results[-1].items() if k != "curve"}), flush=True)
        everything = arms_done(base) if args.keep else []   # from earlier invocations too
        if args.summarise:   # those of its --seeds, where given
            results = [r for r in everything if not args.seeds or r.get("seed") in args.seeds]
        if args.keep:   # the file holds every arm done; the plot the arms --arms names (with true-reward), or all
            (base / "arms.jsonl").write_text("".join(json.dumps(r) + "\n" for r in everything))
            shown = {a.name for a in args.plan} if args.arms else {r["arm"] for r in everything}
            plot(base / "return_vs_steps.png", [r for r in (results if args.summarise else everything)
                                                 if r["arm"] in shown], random_score["mean_return"])
    finish(results, random_score, args)


def _mean(results: list[dict], name: str, key: str = "mean_return") -> float:
    values = [r[key] for r in results if r["arm"] == name and r.get(key) is not None]
    return sum(values) / len(values) if values else math.nan


def _seeds(results: list[dict], name: str) -> set:
    return {r.get("seed") for r in results if r["arm"] == name}


def _mean_at_seeds(results: list[dict], name: str, seeds: set, key: str = "mean_return") -> float:
    """``name``'s mean over the runs at ``seeds``, each seed it lacks standing in at its mean over all its runs:
    an arm is judged against true-reward PPG at the seeds it ran at, not at seeds only PPG ran at."""
    everywhere = _mean(results, name, key)
    values = [_mean([r for r in results if r.get("seed") == seed], name, key) for seed in seeds]
    values = [everywhere if math.isnan(v) else v for v in values]
    return sum(values) / len(values) if values else everywhere


def _round(x: float, digits: int | None):
    return None if math.isnan(x) else round(x, digits)


def by_seed(results: list[dict], name: str, random_score: dict) -> tuple[dict, float | None]:
    """Per seed, the arm's normalised ratio against that seed's true-reward arm (the pooled one where a seed has
    none), and the ratio's standard error: across seeds where there are two or more (run-to-run spread, the larger
    noise here), else from the one run's evaluation episodes (:func:`eval_se`)."""
    low, pooled = random_score["mean_return"], _mean(results, "true-reward")
    truth = {r.get("seed"): r for r in results if r["arm"] == "true-reward"}
    ratios, one_run_se = {}, None
    for r in results:
        ref = truth.get(r.get("seed"), {"mean_return": pooled})
        if r["arm"] != name or ref["mean_return"] == low:
            continue
        ratio = (r["mean_return"] - low) / (ref["mean_return"] - low)
        ratios[r.get("seed")] = round(ratio, 3)
        one_run_se = 0.0 if name == "true-reward" else eval_se(r, ref, random_score, ratio)   # its own reference
    se = statistics.stdev(ratios.values()) / math.sqrt(len(ratios)) if len(ratios) >= 2 else one_run_se
    return ratios, None if se is None else round(se, 3)


def eval_se(arm: dict, truth: dict, random_score: dict, ratio: float) -> float | None:
    """Standard error of one run's ratio r = (a − c) ÷ (b − c) from its evaluation episodes, by the delta method:
    se_r² · (b − c)² = se_a² + r² · se_b² + (1 − r)² · se_c², with se = std ÷ √episodes of each mean."""
    n = arm.get("episodes") or random_score.get("episodes")
    stds = (arm.get("std_return"), truth.get("std_return"), random_score.get("std_return"))
    if not n or None in stds:
        return None
    se_a, se_b, se_c = (s / math.sqrt(n) for s in stds)
    gain = abs(truth["mean_return"] - random_score["mean_return"])
    return math.sqrt(se_a ** 2 + (ratio * se_b) ** 2 + ((1 - ratio) * se_c) ** 2) / gain


def mean_success_rates(runs: list[dict]) -> dict[str, float]:
    """Each achievement's % of evaluation episodes, averaged over the runs (a run without it counts 0)."""
    names = sorted({k for r in runs for k in r.get("success_rates") or {}})
    return {k: round(sum((r.get("success_rates") or {}).get(k, 0.0) for r in runs) / len(runs), 1) for k in names}


def summarise(results: list[dict], random_score: dict, labels: list[int], tag: str = "") -> dict:
    """The result line's fields: per arm its means over seeds and its normalised ratio (arm − random) ÷
    (true-reward − random), per seed and with its standard error (``by_seed``); the headline ratio (oracle,
    largest budget, disagreement); disagreement ≥ random. ``normalised_train_end`` is the same ratio of the
    training return at the runs' end (:func:`final_training_return`; random actions' evaluated return below)."""
    low = random_score["mean_return"]
    normalise = lambda arm, ppg: round((arm - low) / (ppg - low), 3) if ppg != low and not math.isnan(arm) else None
    names = sorted({r["arm"] for r in results}, key=[r["arm"] for r in results].index)
    table = {}
    for name in names:
        ratios, se = by_seed(results, name, random_score)
        seeds = _seeds(results, name)   # PPG at the arm's own seeds
        high = _mean_at_seeds(results, "true-reward", seeds)
        train_end = _mean(results, name, "train_return_end")
        table[name] = {"mean_return": _round(_mean(results, name), 3),
                       "crafter_score": _round(_mean(results, name, "crafter_score"), 3),
                       "labels_stored": _round(_mean(results, name, "labels_stored"), None),
                       "reward_train_steps": _round(_mean(results, name, "reward_train_steps"), None),
                       "r_hat_return_corr": _round(_mean(results, name, "r_hat_return_corr"), 3),
                       "success_rates": mean_success_rates([r for r in results if r["arm"] == name]),
                       "normalised": normalise(_mean(results, name), high),
                       "normalised_by_seed": ratios, "normalised_se": se,
                       "train_return_end": _round(train_end, 3),
                       "normalised_train_end": normalise(train_end, _mean_at_seeds(results, "true-reward", seeds,
                                                                                   "train_return_end"))}
    top, suffix = max(labels), f"+{tag}" if tag else ""
    headline = table.get(f"oracle-{top}-disagreement{suffix}", {}).get("normalised")
    dis_vs_random = {}
    for n in labels:   # at the seeds where both ran
        dis, rnd = f"oracle-{n}-disagreement{suffix}", f"oracle-{n}-random{suffix}"
        both = _seeds(results, dis) & _seeds(results, rnd)
        if both:
            dis_vs_random[n] = _mean_at_seeds(results, dis, both) >= _mean_at_seeds(results, rnd, both)
    return {"ratio": headline if headline is not None else math.nan, "disagreement_ge_random": dis_vs_random,
            "random_return": low, "random_crafter_score": random_score.get("crafter_score"), "table": table}


def finish(results: list[dict], random_score: dict, args) -> None:
    fields = summarise(results, random_score, args.labels, args.tag)
    # the arms' own env steps and seeds (--summarise reads runs made with other --steps)
    steps = sorted({r["env_steps"] for r in results if r.get("env_steps") is not None}) or [args.steps]
    seeds = sorted({r["seed"] for r in results if r.get("seed") is not None}) or args.seeds
    report("label_efficiency", fields.pop("ratio"), 0.8, **fields, env_steps=steps[0] if len(steps) == 1 else steps,
           seeds=seeds,
           episodes=args.episodes, overrides=args.overrides, tag=args.tag, quick=args.quick)


if __name__ == "__main__":
    main()
