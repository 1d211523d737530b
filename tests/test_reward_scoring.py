"""Weights blob -> RewardScorer: self-describing, eval mode, normalised; bad blobs rejected; disagreement ranking."""
import json

import numpy as np
import pytest
import safetensors.torch
import torch

from common.config import RewardConfig
from common.weights_blob import pack_state, read_metadata
from reward_service.ensemble import RewardEnsemble
from reward_service.normalise import RewardNormaliser
from reward_service.scoring import RewardScorer, RewardWeightsError, export_weights
from reward_service.selection import DisagreementRanker
from reward_service.synthetic import known_reward_frames, known_reward_preferences
from reward_service.trainer import RewardTrainer, net_kwargs

TINY = {"input_hw": 16, "channels": [8, 16], "hidden": 32, "dropout": 0.3}


@pytest.fixture(scope="module")
def trained():
    torch.set_num_threads(1)
    cfg = RewardConfig(arch="small", form="frame", arch_kwargs=json.dumps(TINY), batch_size=8, eval_every=10,
                       min_prefs=2, norm_target_std=0.5)
    trainer = RewardTrainer(cfg, net_kwargs(cfg), seed=1)
    for sample in known_reward_preferences(40, seed=11):
        trainer.add(sample)
    trainer.train_some(20)
    return trainer


def test_blob_rebuilds_the_scorer_with_no_config(trained):
    blob = trained.export_weights()
    meta = read_metadata(blob)
    assert meta["arch"] == "small" and json.loads(meta["arch_kwargs"]) == TINY
    assert meta["ensemble_size"] == "3" and meta["version"] == str(trained.version) and meta["pref_seq"] == "40"
    scorer = RewardScorer.from_weights(blob)
    assert scorer.version == trained.version and scorer.pref_seq == 40 and scorer.n_members == 3
    frames, _ = known_reward_frames(300, 16, np.random.default_rng(0))
    got = scorer.score(frames)
    assert got.dtype == np.float32 and got.shape == (300,)
    assert np.allclose(got, trained.scorer().score(frames), atol=1e-5)
    assert np.array_equal(got, scorer.score(frames))            # eval mode: dropout (p=0.3) is off
    assert all(not m.training for m in scorer.ensemble.modules())
    small_batches = RewardScorer.from_weights(blob, batch_size=7).score(frames)
    assert np.allclose(small_batches, got, atol=1e-5)


def test_rewards_are_normalised_over_recent_segments(trained):
    trained.refit_normaliser()
    scorer = RewardScorer.from_weights(trained.export_weights())
    recent = np.concatenate(trained.buffer.recent_segments(200))
    rewards = scorer.score(recent)
    assert abs(rewards.mean()) < 1e-3                            # not biased negative (thesis fig. 4.2)
    assert rewards.std() == pytest.approx(0.5, rel=1e-3)         # reward.norm_target_std


def test_normaliser_standardises_each_member_then_the_mean():
    rng = np.random.default_rng(0)
    raw = np.stack([rng.normal(-5, 2, 1000), rng.normal(30, 0.1, 1000)])
    norm = RewardNormaliser(2, target_std=2.0)
    norm.fit(raw)
    out = norm.apply(torch.from_numpy(raw)).numpy()
    assert out.mean() == pytest.approx(0.0, abs=1e-9) and out.std() == pytest.approx(2.0, rel=1e-9)
    again = RewardNormaliser.from_json(norm.to_json(), 2)
    assert np.allclose(again.apply(torch.from_numpy(raw)).numpy(), out)
    with pytest.raises(ValueError, match="positive"):
        RewardNormaliser.from_json(json.dumps({"mean": [0, 0], "std": [1, 0], "std_ens": 1, "target_std": 1,
                                               "n_fit": 3}), 2)


def test_median_centred_normaliser_pays_the_typical_step_zero_and_events_their_size():
    """Rewards of events (reward.form=transition): most steps change nothing; centred on the median they pay 0,
    the rare event pays positive, and the statistics travel in the blob's JSON like the mean-centred ones."""
    raw = np.array([[0.2] * 95 + [5.2] * 5, [1.0] * 95 + [3.0] * 5])       # two members, 5 % of steps are events
    norm = RewardNormaliser(2)
    norm.fit(raw, centre="median")
    out = norm.apply(torch.from_numpy(raw)).numpy()
    assert np.allclose(out[:95], 0.0) and (out[95:] > 3).all() and out.std() == pytest.approx(1.0, rel=1e-9)
    mean_centred = RewardNormaliser(2)
    mean_centred.fit(raw)
    assert (mean_centred.apply(torch.from_numpy(raw)).numpy()[:95] < -0.2).all()   # what the median avoids
    again = RewardNormaliser.from_json(norm.to_json(), 2)
    assert np.allclose(again.apply(torch.from_numpy(raw)).numpy(), out)
    with pytest.raises(ValueError, match="centre"):
        norm.fit(raw, centre="mode")


def test_bad_blobs_are_rejected_with_clear_errors(trained):
    blob = trained.export_weights()
    with pytest.raises(RewardWeightsError, match="too short|header"):
        RewardScorer.from_weights(blob[:5])
    with pytest.raises(RewardWeightsError):
        RewardScorer.from_weights(blob[: len(blob) // 2])                      # truncated
    tensors = safetensors.torch.load(blob)
    meta = read_metadata(blob)
    with pytest.raises(RewardWeightsError, match="format"):
        RewardScorer.from_weights(pack_state(tensors, {**meta, "format": "hppg-policy/1"}))
    with pytest.raises(RewardWeightsError, match="do not match"):
        RewardScorer.from_weights(pack_state(tensors, {**meta, "arch_kwargs": json.dumps({**TINY, "hidden": 8})}))
    with pytest.raises(RewardWeightsError, match="do not match"):
        RewardScorer.from_weights(pack_state(tensors, {**meta, "arch": "resnet"}))
    with pytest.raises(RewardWeightsError, match="bad metadata"):
        RewardScorer.from_weights(pack_state(tensors, {k: v for k, v in meta.items() if k != "norm"}))
    with pytest.raises(RewardWeightsError, match="reward form"):
        RewardScorer.from_weights(pack_state(tensors, {**meta, "form": "delta"}))
    poisoned = dict(tensors)
    key = next(k for k in poisoned if k.endswith("weight"))
    poisoned[key] = torch.full_like(poisoned[key], float("nan"))
    with pytest.raises(RewardWeightsError, match="non-finite"):
        RewardScorer.from_weights(pack_state(poisoned, meta))
    scorer = RewardScorer.from_weights(blob)
    with pytest.raises(ValueError, match="uint8"):
        scorer.score(np.zeros((2, 16, 16, 3), np.float32))


def _bias_only_scorer(biases):
    """Members whose reward is a constant bias per frame: R1 − R2 = b_m · (L1 − L2)."""
    ens = RewardEnsemble("small", {"input_hw": 8, "channels": [4], "hidden": 4, "dropout": 0.0}, len(biases))
    for member, bias in zip(ens.members, biases):
        last = member.head[-1]
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.constant_(last.bias, bias)
    return RewardScorer.from_weights(export_weights(ens, RewardNormaliser(len(biases)), 1, 0))


def test_disagreement_ranking_prefers_pairs_members_disagree_on():
    scorer = _bias_only_scorer([-1.0, 0.0, 1.0])
    seg = lambda n: np.zeros((n, 8, 8, 3), np.uint8)  # noqa: E731
    frames = {"a3": seg(3), "b3": seg(3), "c5": seg(5), "d4": seg(4), "e2": seg(2), "f2": seg(2)}
    by_id = [("a3", "b3"), ("c5", "a3"), ("b3", "d4"), ("e2", "f2")]
    var = DisagreementRanker(scorer).pair_disagreement(by_id, frames.__getitem__)
    sig = lambda x: 1 / (1 + np.exp(-x))  # noqa: E731
    expected_1 = np.var([sig(-2), 0.5, sig(2)])   # L1 − L2 = 2: members predict σ(−2), ½, σ(2)
    assert var[1] == pytest.approx(expected_1) and var[0] == 0.0 and var[3] == 0.0
    assert var[2] == pytest.approx(np.var([sig(1), 0.5, sig(-1)]))
    # ranked on segment ids, each segment read and scored once per weights
    reads = []

    def frames_of(segment_id):
        reads.append(segment_id)
        return frames[segment_id]
    ranker = DisagreementRanker(scorer)
    assert ranker(by_id, frames_of) == [1, 2, 0, 3]
    assert sorted(reads) == sorted(frames) and ranker.segments_scored == 6   # a3, b3 in two candidates: read once
    assert ranker([("d4", "c5"), ("e2", "a3")], frames_of) == [0, 1] and len(reads) == 6   # none read again
    assert ranker([], frames_of) == []


def test_members_that_agree_give_no_disagreement():
    scorer = _bias_only_scorer([0.7, 0.7, 0.7])
    rng = np.random.default_rng(0)
    frames = {f"{side}{k}": rng.integers(0, 255, (4 if side == "a" else 2, 8, 8, 3), dtype=np.uint8)
              for k in range(5) for side in "ab"}
    candidates = [(f"a{k}", f"b{k}") for k in range(5)]
    assert np.allclose(DisagreementRanker(scorer).pair_disagreement(candidates, frames.__getitem__), 0.0)
    with pytest.raises(ValueError, match="segment s1: segments must be uint8"):
        DisagreementRanker(scorer)([("s1", "s2")], lambda segment_id: np.zeros((2, 8, 8, 3)))


def test_thesis_net_trains_and_travels_with_its_batchnorm_statistics():
    cfg = RewardConfig(arch="thesis", form="frame", arch_kwargs=json.dumps({"input_hw": 64}), ensemble_size=2,
                       batch_size=4, eval_every=1000, min_prefs=2)
    trainer = RewardTrainer(cfg, net_kwargs(cfg), seed=2)
    for sample in known_reward_preferences(8, segment_len=3, side=16, seed=12):
        trainer.add(sample)
    trainer.train_some(3)
    blob = trainer.export_weights()
    assert any(k.endswith("running_mean") for k in safetensors.torch.load(blob))
    scorer = RewardScorer.from_weights(blob)
    frames, _ = known_reward_frames(6, 16, np.random.default_rng(1))
    assert np.allclose(scorer.score(frames), trainer.scorer().score(frames), atol=1e-5)
    assert np.array_equal(scorer.score(frames), scorer.score(frames))   # BN + Dropout2d(0.5) in eval mode
