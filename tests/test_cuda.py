"""``learner.device=cuda`` and ``reward.device=cuda``: the same math on the GPU as on the CPU.

Runs only where CUDA is present (skipped elsewhere): one PPG iteration of the real small VPT policy on the GPU
(ratio π/π_old = 1 before the update, the published blob loads into a CPU actor's policy), and the reward
service's trainer and scorer on the GPU agreeing with the CPU scorer built from the same weights blob.
"""
import copy
import json

import numpy as np
import pytest
import torch

from common.config import LearnerConfig, RewardConfig
from common.weights_blob import unpack_state
from learner.ppg import PPGLearner
from learner.service import policy_blob
from reward_service.scoring import RewardScorer
from reward_service.synthetic import known_reward_frames, known_reward_preferences
from reward_service.trainer import RewardTrainer, net_kwargs
from tests.ppg_fixtures import collect_round, make_streams, small_vpt_policy

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_ppg_iteration_on_cuda_matches_the_behaviour_policy_and_publishes_cpu_weights():
    cfg = LearnerConfig(batch_chunks=4, minibatch_chunks=2, lr=3e-3, critic_lr=3e-3, aux_lr=3e-3, aux_every=1,
                        device="cuda")
    actor_policy = small_vpt_policy(seed=0)
    learner = PPGLearner(copy.deepcopy(actor_policy), small_vpt_policy(seed=1), cfg, device="cuda")
    chunks = collect_round(make_streams(actor_policy, 4), 12)        # acted on the CPU
    metrics = learner.iteration(chunks, [c.env_reward_t for c in chunks])
    assert metrics["ratio_max_abs_dev_first"] < 1e-4                 # GPU replay of CPU actions: same log-probs
    assert "aux_joint_loss" in metrics and np.isfinite(metrics["aux_joint_loss"])
    assert next(learner.policy.parameters()).is_cuda
    tensors, _ = unpack_state(policy_blob(learner.policy, 1))
    actor_policy.load_state_dict(tensors, strict=True)              # a CPU actor takes the GPU learner's weights
    for name, value in actor_policy.state_dict().items():
        torch.testing.assert_close(value, learner.policy.state_dict()[name].cpu())


def test_reward_trainer_and_scorer_on_cuda_agree_with_the_cpu():
    tiny = {"input_hw": 16, "channels": [8, 16], "hidden": 32, "dropout": 0.3}
    cfg = RewardConfig(arch="small", form="frame", arch_kwargs=json.dumps(tiny), batch_size=8, eval_every=10,
                       min_prefs=2, device="cuda")
    trainer = RewardTrainer(cfg, net_kwargs(cfg), seed=1)
    for sample in known_reward_preferences(40, seed=11):
        trainer.add(sample)
    trainer.train_some(20)
    blob = trainer.export_weights()
    frames, _ = known_reward_frames(200, 16, np.random.default_rng(0))
    on_gpu = RewardScorer.from_weights(blob, device="cuda").score(frames)
    on_cpu = RewardScorer.from_weights(blob, device="cpu").score(frames)
    assert np.allclose(on_gpu, on_cpu, atol=1e-4)
