"""Judge a reward model on a run's stored labels, offline: does it weigh Crafter's events as the reward does?

Trains one reward model (the run's ``reward.*`` settings, with ``--set`` on top) on every preference stored in
``--run-dir``'s preference database, then scores ``--episodes`` episodes of uniformly random actions and prints
its mean normalised step reward by event: each achievement the first time and again, a health point lost or
gained, and steps where nothing happened. The ratio is the first achievements' mean r̂ above nothing, divided by
nothing's above a health point lost: Crafter's own reward puts it at 10 (+1 against 0.1); an arm's policy goes
where the model pays, so a model below 1 teaches it to guard its health before it collects.

    python benchmarks/reward_offline.py --run-dir runs/label-efficiency/oracle-1000-disagreement-s0 \\
        --steps 600 --set reward.form=transition --set reward.ensemble_size=1

Minutes on one core per 600 steps of one member; ``--quick``: 40 steps, 3 episodes (a pipeline check).
"""
from __future__ import annotations

import collections
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import _common  # noqa: F401  (repo importable)
from _common import report
from common.config import ConfigError, build_arg_parser, load_config, parse_config
from common.envs import make_env
from preference_service.core import PreferenceCore
from reward_service.service import to_sample
from reward_service.trainer import RewardTrainer, net_kwargs

TRUE_ACHIEVEMENT_TO_HEALTH = 10.0   # Crafter: +1 per achievement unlocked, 0.1 per health point


def stored_preferences(run_dir: Path, cfg) -> list:
    """Every preference in the run's store, oldest first (read from a copy: the run's files stay untouched)."""
    source = run_dir / "preference"
    if not (source / "preferences.sqlite").is_file():
        raise SystemExit(f"--run-dir: no preference database in {source}")
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copytree(source, Path(tmp) / "preference")
        core = PreferenceCore(tmp, cfg.preference)
        prefs, seq = [], 0
        while page := core.prefs_since(seq):
            prefs += page
            seq = page[-1].seq
        core.close()
    return prefs


def step_events(before: dict, info: dict) -> list[str]:
    """What one Crafter step did, from the achievement counters and health before and after it."""
    unlocked, counts = before["achievements"], info["achievements"]
    events = [f"{name} ({'first' if unlocked.get(name, 0) == 0 else 'again'})"
              for name, n in counts.items() if n > unlocked.get(name, 0)]
    health_before, health = before["health"], info["inventory"]["health"]
    events += ["health lost"] * (health < health_before) + ["health gained"] * (health > health_before)
    return events or ["nothing"]


def random_episodes(env_cfg, episodes: int, seed: int):
    """(frames [T,H,W,3] uint8, events per step) of uniformly random-action episodes."""
    env, rng = make_env(env_cfg, seed=seed), np.random.default_rng(seed)
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        state = {"achievements": {}, "health": 9}   # Crafter starts every episode at full health (9), nothing unlocked
        frames, events = [], []
        while True:
            frames.append(obs)
            obs, _r, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            events.append(step_events(state, info))
            state = {"achievements": dict(info["achievements"]), "health": info["inventory"]["health"]}
            if terminated or truncated:
                break
        yield np.stack(frames).astype(np.uint8), events
    env.close()


def by_event(scorer, episodes) -> tuple[dict[str, tuple[float, int]], float]:
    """Mean normalised r̂ and count of steps per event, and the std of r̂ over steps where nothing happened (what
    a policy can chase that no event pays: 0 for the env's reward)."""
    rewards = collections.defaultdict(list)
    for frames, events in episodes:
        for r, step in zip(scorer.score_episode(frames), events):
            for event in step:
                rewards[event].append(float(r))
    table = {e: (round(float(np.mean(v)), 3), len(v)) for e, v in sorted(rewards.items(), key=lambda kv: -np.mean(kv[1]))}
    return table, round(float(np.std(rewards["nothing"])), 3) if rewards["nothing"] else float("nan")


def weighting_ratio(table: dict[str, tuple[float, int]]) -> float:
    """(first achievements' r̂ − nothing's) ÷ (nothing's − a health point lost's), steps weighted; nan if any is absent."""
    firsts = [(m, n) for e, (m, n) in table.items() if e.endswith("(first)") and not e.startswith("wake_up")]
    if not firsts or "nothing" not in table or "health lost" not in table:
        return float("nan")
    first = sum(m * n for m, n in firsts) / sum(n for _, n in firsts)
    nothing, lost = table["nothing"][0], table["health lost"][0]
    return (first - nothing) / (nothing - lost) if nothing != lost else float("nan")


def main(argv: list[str] | None = None) -> None:
    parser = build_arg_parser("benchmarks/reward_offline.py", __doc__)
    parser.add_argument("--steps", type=int, default=600, help="training steps (default 600; quick 40)")
    parser.add_argument("--episodes", type=int, default=30, help="random-action episodes scored (default 30)")
    parser.add_argument("--quick", action="store_true", help="40 steps, 3 episodes")
    parser.add_argument("--seed", type=int, default=777)
    args, cfg = parse_config(parser, sys.argv[1:] if argv is None else argv)
    saved = Path(cfg.run.run_dir) / "config.reward.toml"
    if args.config is None and saved.is_file():
        args.config = str(saved)   # the run's own reward settings, with this command's --set on top
        try:
            cfg = load_config(args)
        except ConfigError as exc:
            parser.error(f"{saved}: {exc}")
    steps, episodes = (40, 3) if args.quick else (args.steps, args.episodes)
    if steps < 1 or episodes < 1:
        parser.error("--steps and --episodes must be >= 1")
    if cfg.env.spec != "crafter":
        parser.error(f"env.spec: the events are Crafter's, got {cfg.env.spec!r}")
    torch.set_num_threads(max(1, cfg.reward.threads))
    prefs = stored_preferences(Path(cfg.run.run_dir), cfg)
    trainer = RewardTrainer(cfg.reward, net_kwargs(cfg.reward, cfg.env.size, cfg.env.obs_channels), seed=cfg.run.seed)
    for pref in prefs:
        trainer.add(to_sample(pref))
    started = time.monotonic()
    trainer.budget = steps
    trainer.train_some(steps)
    train_s = time.monotonic() - started
    val = trainer.evaluate()
    table, nothing_std = by_event(trainer.scorer(), random_episodes(cfg.env, episodes, args.seed))
    report("reward_offline", weighting_ratio(table), TRUE_ACHIEVEMENT_TO_HEALTH, preferences=len(prefs),
           steps=trainer.step, train_s=round(train_s, 1), val_acc=val.get("val_acc"), form=cfg.reward.form,
           arch=cfg.reward.arch, arch_kwargs=cfg.reward.arch_kwargs, members=cfg.reward.ensemble_size,
           nothing_std=nothing_std, r_hat_by_event=table)


if __name__ == "__main__":
    main()
