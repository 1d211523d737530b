"""What ``launch.py eval`` writes: per-episode records into a report dict, the newest reward model's scores beside
the true reward, and the PNG plots. Pure apart from reading a reward checkpoint and drawing files."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from common.config import Config
from learner.eval_metrics import CRAFTER_ACHIEVEMENTS, crafter_score, pearson, success_rates
from learner.eval_rollout import EpisodeRecord

log = logging.getLogger(__name__)


def newest_reward_scorer(run_dir: str | Path, cfg: Config):
    """The reward model of ``<run_dir>/reward/checkpoint.pt`` (the newest version the reward service saved),
    built under the reward config saved there; None when the run has none."""
    run_dir = Path(run_dir)
    path = run_dir / "reward" / "checkpoint.pt"
    if not path.is_file():
        return None
    import dataclasses
    import json

    import torch
    from reward_service.trainer import RewardTrainer
    saved = run_dir / "config.reward.toml"
    reward_cfg = _load(saved, cfg) if saved.is_file() else cfg
    state = torch.load(path, map_location="cpu", weights_only=True)
    # the net and ensemble as the checkpoint records them, whatever the config's defaults are now
    members = int(state.get("ensemble_size", reward_cfg.reward.ensemble_size))   # older checkpoints: the config's
    trainer = RewardTrainer(dataclasses.replace(reward_cfg.reward, arch=state["arch"], ensemble_size=members,
                                                form=state.get("form", "frame")),
                            json.loads(state["arch_kwargs"]))
    trainer.load_state_dict(state)
    return trainer.scorer()


def _load(path: Path, fallback: Config) -> Config:
    import argparse
    from common.config import ConfigError, load_config
    try:
        return load_config(argparse.Namespace(config=str(path), overrides=[]))
    except ConfigError as exc:
        log.warning("%s unreadable (%s); using the evaluation config's reward section", path, exc)
        return fallback


def episode_entry(index: int, ep: EpisodeRecord, video: str | None, predicted_t: np.ndarray | None) -> dict:
    entry = {"episode": index, "seed": ep.seed, "return": round(ep.total, 4), "length": ep.length,
             "achievements": ep.unlocked, "video": video}
    if ep.achievement_steps:
        entry["achievement_steps"] = ep.achievement_steps   # name -> the steps its count rose (first, then repeats)
    if ep.blocks_placed is not None:
        entry["blocks_placed"] = ep.blocks_placed
    if predicted_t is not None:
        entry["reward_correlation"] = pearson(predicted_t, ep.rewards_t)
        entry["predicted_reward_t"] = [float(r) for r in predicted_t]
        entry["true_reward_t"] = [float(r) for r in ep.rewards_t]
    return entry


def summarise(episodes: list[EpisodeRecord], entries: list[dict], crafter: bool,
              predicted: list[np.ndarray] | None, reward_version: int | None) -> dict:
    """The report's totals: returns, achievements' success rates and Crafter score, reward correlation."""
    returns = [ep.total for ep in episodes]
    out = {"episodes": len(episodes), "mean_return": round(float(np.mean(returns)), 3),
           "std_return": round(float(np.std(returns)), 3), "returns": [round(r, 2) for r in returns]}
    if crafter:
        rates = success_rates([ep.unlocked for ep in episodes])
        out["success_rates"] = {k: round(v, 2) for k, v in rates.items()}
        out["crafter_score"] = round(crafter_score(rates), 4)
    blocks = [e["blocks_placed"] for e in entries if "blocks_placed" in e]
    if blocks:
        out["mean_blocks_placed"] = round(float(np.mean(blocks)), 2)
    out["reward_version"] = reward_version
    if predicted is not None:
        out["reward_correlation"] = pearson(np.concatenate(predicted), np.concatenate([e.rewards_t for e in episodes]))
        out["reward_correlation_returns"] = pearson([float(p.sum()) for p in predicted], returns)
    return out


def plot_reward(path: Path, predicted_t: np.ndarray, true_t: np.ndarray, title: str) -> Path:
    """Predicted reward per step (left axis) next to the true reward (right axis)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.4))
    steps = np.arange(len(true_t))
    ax.plot(steps, predicted_t, lw=1.0, color="tab:blue", label="predicted r̂(o_t)")
    ax.set_xlabel("step")
    ax.set_ylabel("predicted (normalised)", color="tab:blue")
    twin = ax.twinx()
    twin.plot(steps, true_t, lw=1.0, color="tab:orange", label="true reward")
    twin.set_ylabel("true reward", color="tab:orange")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_success_rates(path: Path, rates_percent: dict[str, float], score: float) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 3.8))
    names = list(CRAFTER_ACHIEVEMENTS)
    ax.bar(range(len(names)), [rates_percent[n] for n in names], color="tab:green")
    ax.set_xticks(range(len(names)), names, rotation=70, fontsize=7)
    ax.set_ylim(0, 100)
    ax.set_ylabel("success rate (%)")
    ax.set_title(f"Crafter achievements (score {score:.2f})")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt
