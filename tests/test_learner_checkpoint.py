"""Learner checkpoints (learner.checkpoint + PPGLearner.state_dict): atomic files, retention, fallback,
and a resumed learner that is the same learner."""
import numpy as np
import pytest
import torch

from common.config import LearnerConfig
from learner import checkpoint
from learner.ppg import PPGLearner
from tests.ppg_fixtures import GRUPolicy, collect_round, make_streams

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def trained_learner(iterations=2):
    cfg = LearnerConfig(batch_chunks=2, minibatch_chunks=1, aux_every=2, aux_epochs=1, lr=1e-2)
    learner = PPGLearner(GRUPolicy(seed=0), GRUPolicy(seed=1), cfg)
    streams = make_streams(learner.policy, 2)
    for _ in range(iterations):
        chunks = collect_round(streams, 8, learner.counters.policy_version)
        learner.iteration(chunks, [c.env_reward_t for c in chunks])
    return learner, streams


def test_save_keep_and_load_latest(tmp_path):
    learner, _ = trained_learner()
    for version in (1, 2, 3, 4):
        checkpoint.save_checkpoint(tmp_path, {"learner": learner.state_dict(), "v": version}, version, keep=2)
    names = [p.name for p in checkpoint.list_checkpoints(tmp_path)]
    assert names == ["learner-00000003.pt", "learner-00000004.pt"]
    assert not [p for p in checkpoint.checkpoint_dir(tmp_path).iterdir() if "tmp" in p.name]
    state, path = checkpoint.load_latest(tmp_path)
    assert state["v"] == 4 and path.name == "learner-00000004.pt"


def test_damaged_newest_checkpoint_falls_back_to_older(tmp_path):
    learner, _ = trained_learner(1)
    checkpoint.save_checkpoint(tmp_path, {"learner": learner.state_dict(), "v": 1}, 1)
    newest = checkpoint.save_checkpoint(tmp_path, {"learner": learner.state_dict(), "v": 2}, 2)
    newest.write_bytes(newest.read_bytes()[:100])          # torn file (e.g. a disk error)
    state, path = checkpoint.load_latest(tmp_path)
    assert state["v"] == 1
    assert checkpoint.load_latest(tmp_path / "nothing-here") is None


def test_restored_learner_matches_original(tmp_path):
    learner, streams = trained_learner()
    checkpoint.save_checkpoint(tmp_path, {"learner": learner.state_dict()}, learner.counters.policy_version)
    state, _ = checkpoint.load_latest(tmp_path)          # weights_only load: tensors and plain numbers only
    cfg = learner.cfg
    restored = PPGLearner(GRUPolicy(seed=5), GRUPolicy(seed=6), cfg)
    restored.load_state_dict(state["learner"])
    assert vars(restored.counters) == vars(learner.counters)
    assert restored.counters.policy_version == 2 and restored.counters.aux_phases == 1
    for a, b in zip(learner.policy.state_dict().values(), restored.policy.state_dict().values()):
        assert torch.equal(a, b)
    assert restored.policy_optim.state_dict()["state"].keys() == learner.policy_optim.state_dict()["state"].keys()
    # the same next update from the same data and generator state
    chunks = collect_round(streams, 8, learner.counters.policy_version)
    rewards = [c.env_reward_t for c in chunks]
    for lrn in (learner, restored):
        lrn.generator.manual_seed(0)
        lrn.critic_carry.reset()
        lrn.prior_carry.reset()
    m1 = learner.iteration(chunks, rewards)
    m2 = restored.iteration(chunks, rewards)
    assert m1["policy_loss"] == pytest.approx(m2["policy_loss"], abs=1e-6)
    for a, b in zip(learner.policy.parameters(), restored.policy.parameters()):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    assert np.isfinite(m1["value_loss"])
