"""The deploy/ presets: each loads and validates, and the PPO preset builds the models it names and learns."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

from common.config import build_arg_parser, critic_policy_config, load_config
from common.models.factory import make_policy
from learner.ppg import PPGLearner
from tests.ppg_fixtures import make_streams, train_on_colour_task

ROOT = Path(__file__).resolve().parent.parent
PRESETS = sorted((ROOT / "deploy").glob("*.toml"))

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# what a preset's header says to give on the command line with it
NEEDS = {"vpt-finetune.toml": ["--set", "policy.model_file=foundation-model-1x.model"]}


def _load(path: Path):
    argv = ["--config", str(path), *NEEDS.get(path.name, [])]
    return load_config(build_arg_parser("t", "t").parse_args(argv))


def test_there_are_presets_and_each_loads_and_validates():
    assert {p.name for p in PRESETS} >= {"crafter.toml", "crafter-ppo.toml", "vpt-finetune.toml"}
    for path in PRESETS:
        _load(path)   # raises ConfigError naming the setting on an unknown key or a bad value


def test_the_ppo_preset_is_a_feed_forward_nature_cnn_with_a_small_critic_and_no_aux_phase():
    cfg = _load(ROOT / "deploy" / "crafter-ppo.toml")
    policy = make_policy(cfg.policy, gymnasium.spaces.Discrete(17))
    critic = make_policy(critic_policy_config(cfg), gymnasium.spaces.Discrete(17))
    assert policy.initial_state(1) == () and critic.initial_state(1) == ()   # both feed-forward
    assert type(policy.net.img_process.cnn).__name__ == "NatureCNN"
    assert type(critic.net.img_process.cnn).__name__ == "ImpalaCNN"
    assert sum(p.numel() for p in critic.parameters()) < sum(p.numel() for p in policy.parameters()) / 10
    assert cfg.learner.aux_epochs == 0 and cfg.learner.policy_value_coef == 0.5 and cfg.actor.chunks_ahead == 0


def test_a_learner_with_the_ppo_presets_settings_learns_the_colour_task():
    """The preset's models and learner settings on 64×64 colour frames (reward 1 for naming the colour shown);
    only the lr is raised so that 30 iterations suffice."""
    torch.manual_seed(0)
    cfg = _load(ROOT / "deploy" / "crafter-ppo.toml")
    learner_cfg = dataclasses.replace(cfg.learner, lr=1e-3, critic_lr=1e-3, batch_chunks=8)
    policy = make_policy(cfg.policy, gymnasium.spaces.Discrete(4))
    critic = make_policy(critic_policy_config(cfg), gymnasium.spaces.Discrete(4))
    learner = PPGLearner(policy, critic, learner_cfg)
    means, metrics = train_on_colour_task(learner, make_streams(policy, 4, size=cfg.policy.img_size), 30)
    assert all("policy_value_loss" in m for m in metrics) and len(learner.buffer) == 0   # shared value loss, no aux B
    assert np.mean(means[:4]) < 0.35 and np.mean(means[-4:]) > 0.45, means
