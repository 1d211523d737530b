"""``launch.py eval``: a checkpoint is evaluated under the config its learner saved, in a real subprocess on
real Crafter; ``--random`` is the baseline. A policy of non-default size proves the saved config was used
(the default config's policy could not load the checkpoint's weights)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import torch

from common.config import Config, save_resolved
from common.models.factory import make_policy
from learner.checkpoint import save_checkpoint

ROOT = Path(__file__).resolve().parent.parent


def _eval(*args: str) -> dict:
    done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "eval", *args], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_eval_uses_the_learners_saved_config(tmp_path):
    cfg = Config()
    cfg.policy.hidsize, cfg.policy.n_blocks, cfg.policy.heads, cfg.policy.memory_len = 32, 1, 2, 8
    cfg.policy.impala_chans, cfg.policy.cnn_outsize = [4, 8, 8], 32
    save_resolved(cfg, tmp_path, "learner")
    torch.manual_seed(0)
    policy = make_policy(cfg.policy, gym.spaces.Discrete(17))
    save_checkpoint(tmp_path, {"learner": {"policy": policy.state_dict()}}, version=7)
    line = _eval("--run-dir", str(tmp_path), "--episodes", "2", "--set", "env.max_episode_steps=30")
    assert line["eval"].endswith("learner-00000007.pt")
    assert line["config"] == str(tmp_path / "config.learner.toml")
    assert line["episodes"] == 2 and all(abs(r) <= 30 for r in line["returns"])  # crafter: ±0.1 health, +1 achievements


def test_eval_without_checkpoint_fails_naming_the_folder(tmp_path):
    done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "eval", "--run-dir", str(tmp_path)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 2 and "no learner checkpoint in" in done.stderr and str(tmp_path) in done.stderr


def test_eval_random_baseline(tmp_path):
    line = _eval("--random", "--episodes", "2", "--set", "env.max_episode_steps=25", "--run-dir", str(tmp_path))
    assert line["eval"] == "random" and line["episodes"] == 2 and line["config"] is None
