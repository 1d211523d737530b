"""``launch.py eval``: a checkpoint is evaluated under the config its learner saved, in a real subprocess on
real Crafter; ``--random`` is the baseline. A policy of non-default size proves the saved config was used
(the default config's policy could not load the checkpoint's weights)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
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


# ---------------------------------------------------------------- issue 20: what eval writes

def test_crafter_score_on_hand_made_success_rates():
    from learner.eval_metrics import CRAFTER_ACHIEVEMENTS, crafter_score, success_rates
    # exp(mean(ln(1 + s))) - 1: ln 4 and ln 16 average to ln 8, so the score is 7
    assert crafter_score({"collect_wood": 3.0, "place_table": 15.0}) == pytest.approx(7.0)
    zeros = dict.fromkeys(CRAFTER_ACHIEVEMENTS, 0.0)
    assert crafter_score(zeros) == 0.0
    assert crafter_score({**zeros, "collect_wood": 100.0}) == pytest.approx(101 ** (1 / 22) - 1)
    assert crafter_score(dict.fromkeys(CRAFTER_ACHIEVEMENTS, 100.0)) == pytest.approx(100.0)
    rates = success_rates([["collect_wood"], ["collect_wood", "place_table"], [], []])
    assert rates["collect_wood"] == 50.0 and rates["place_table"] == 25.0 and rates["wake_up"] == 0.0
    with pytest.raises(ValueError, match="percentages"):
        crafter_score({"collect_wood": 0.5 * 300})
    with pytest.raises(ValueError, match="unknown achievements"):
        success_rates([["fly"]])


def _tiny_run(tmp_path, reward_version: int | None = None, reward_frame_channels: int = 3):
    cfg = Config()
    cfg.policy.hidsize, cfg.policy.n_blocks, cfg.policy.heads, cfg.policy.memory_len = 32, 1, 2, 8
    cfg.policy.impala_chans, cfg.policy.cnn_outsize = [4, 8, 8], 32
    cfg.env.view_size = 64
    cfg.reward.ensemble_size = 2
    save_resolved(cfg, tmp_path, "learner")
    torch.manual_seed(0)
    policy = make_policy(cfg.policy, gym.spaces.Discrete(17))
    save_checkpoint(tmp_path, {"learner": {"policy": policy.state_dict()}}, version=3)
    if reward_version is not None:
        from reward_service.trainer import RewardTrainer, net_kwargs
        # 3: a model of RGB frames, as runs trained before env.event_memory (on here) have
        trainer = RewardTrainer(cfg.reward, net_kwargs(cfg.reward, cfg.env.size, reward_frame_channels))
        trainer.version = reward_version
        (tmp_path / "reward").mkdir()
        torch.save(trainer.state_dict(), tmp_path / "reward" / "checkpoint.pt")
    return cfg


def test_eval_writes_achievements_score_videos_and_predicted_vs_true_reward(tmp_path):
    import numpy as np
    from learner.eval_metrics import crafter_score, pearson
    _tiny_run(tmp_path, reward_version=4)
    out = tmp_path / "report"
    line = _eval("--run-dir", str(tmp_path), "--episodes", "2", "--set", "env.max_episode_steps=40",
                 "--out", str(out))
    report = json.loads((out / "eval.json").read_text())
    assert line["out"] == str(out) and line["crafter_score"] == report["crafter_score"]
    assert line["reward_version"] == 4 and report["episodes"] == 2
    episodes = report["per_episode"]
    rates = report["success_rates"]
    assert len(rates) == 22
    for name, rate in rates.items():     # success rate = share of episodes that unlocked it
        assert rate == pytest.approx(100.0 * sum(name in e["achievements"] for e in episodes) / 2)
    assert report["crafter_score"] == pytest.approx(crafter_score(rates), abs=1e-4)
    pooled_pred, pooled_true = [], []
    for k, e in enumerate(episodes):
        assert e["seed"] == 12345 + k and 1 <= e["length"] <= 40
        assert len(e["predicted_reward_t"]) == len(e["true_reward_t"]) == e["length"]
        assert e["return"] == pytest.approx(sum(e["true_reward_t"]), abs=1e-3)
        expected = pearson(e["predicted_reward_t"], e["true_reward_t"])
        assert e["reward_correlation"] == (None if expected is None else pytest.approx(expected, abs=1e-4))
        video = (out / e["video"]).read_bytes()
        assert video[:4] == b"\x1a\x45\xdf\xa3" and len(video) > 500            # a WebM file
        assert (out / e["reward_plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        pooled_pred += e["predicted_reward_t"]
        pooled_true += e["true_reward_t"]
        for name, at in e.get("achievement_steps", {}).items():   # the first unlock is the step paid +1
            assert name in e["achievements"] and e["true_reward_t"][at[0]] > 0.5
    assert (out / "achievements.png").read_bytes()[:4] == b"\x89PNG"
    expected = pearson(pooled_pred, pooled_true)
    assert report["reward_correlation"] == (None if expected is None else pytest.approx(expected, abs=1e-3))
    assert len(np.unique(pooled_pred)) > 1          # the reward model really scored each frame


def test_eval_without_reward_model_reports_no_correlation(tmp_path):
    _tiny_run(tmp_path)
    line = _eval("--run-dir", str(tmp_path), "--episodes", "1", "--set", "env.max_episode_steps=15", "--no-video")
    report = json.loads((Path(line["out"]) / "eval.json").read_text())
    assert line["reward_version"] is None and "reward_correlation" not in line
    assert report["per_episode"][0]["video"] is None and "predicted_reward_t" not in report["per_episode"][0]
    assert Path(line["out"]).parent == tmp_path / "eval"


def test_eval_with_a_damaged_reward_checkpoint_fails_naming_it(tmp_path):
    _tiny_run(tmp_path)
    (tmp_path / "reward").mkdir()
    (tmp_path / "reward" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "eval", "--run-dir", str(tmp_path),
                           "--episodes", "1"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 2 and "cannot load the reward model" in done.stderr
    assert str(tmp_path / "reward" / "checkpoint.pt") in done.stderr


def test_a_reward_model_of_event_memory_frames_needs_them_from_the_env(tmp_path):
    _tiny_run(tmp_path, reward_version=1, reward_frame_channels=5)
    done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "eval", "--run-dir", str(tmp_path), "--episodes",
                           "1", "--set", "env.event_memory=off"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 2 and "frames of 5 channels" in done.stderr and "env.event_memory" in done.stderr


def test_the_reward_model_is_rebuilt_as_its_checkpoint_records_it_not_as_todays_config(tmp_path):
    """A run's reward net may differ from the config eval runs under (other settings, older defaults)."""
    import numpy as np
    from learner.eval_report import newest_reward_scorer
    from reward_service.trainer import RewardTrainer, net_kwargs
    trained = Config()
    trained.reward.ensemble_size, trained.reward.arch = 2, "small"
    trained.reward.arch_kwargs = json.dumps({"channels": [4, 8], "hidden": 16})
    trainer = RewardTrainer(trained.reward, net_kwargs(trained.reward, trained.env.size))
    (tmp_path / "reward").mkdir()
    torch.save(trainer.state_dict(), tmp_path / "reward" / "checkpoint.pt")
    scorer = newest_reward_scorer(tmp_path, Config())          # no config.reward.toml; defaults ask for another net
    frames = np.zeros((3, 64, 64, 3), np.uint8)
    assert scorer is not None and scorer.score(frames).shape == (3,)


def test_rollout_records_the_steps_each_achievement_count_rose():
    """achievement_steps: first unlock and every repeat, from the env's running counts (crafter's info)."""
    from learner.eval_rollout import random_agent, rollout

    class CountingEnv(gym.Env):
        observation_space, action_space = gym.spaces.Box(0, 255, (4, 4, 3), "uint8"), gym.spaces.Discrete(2)
        rises = {1: "wake_up", 3: "collect_wood", 4: "wake_up"}

        def reset(self, *, seed=None, options=None):
            self.t, self.counts = 0, {"wake_up": 0, "collect_wood": 0}
            return self.observation_space.sample(), {}

        def step(self, action):
            if self.t in self.rises:
                self.counts[self.rises[self.t]] += 1
            self.t += 1
            return self.observation_space.sample(), 0.0, False, self.t == 6, {"achievements": dict(self.counts)}

    env = CountingEnv()
    ep = rollout(env, random_agent(env.action_space, 0), seed=0, max_steps=10)
    assert ep.length == 6 and ep.unlocked == ["collect_wood", "wake_up"]
    assert ep.achievement_steps == {"wake_up": [1, 4], "collect_wood": [3]}
