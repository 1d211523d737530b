"""The learner's rewards: chunks scored on arrival, re-scored when newer weights arrive."""
import json
import time

import numpy as np
import pytest
import torch

from common.wire import TrajChunk
from learner.replay import Chunk
from learner.rewards import ChunkRewards, NoRewardModel, SeedGate
from reward_service.ensemble import RewardEnsemble
from reward_service.normalise import RewardNormaliser
from reward_service.scoring import RewardScorer

TINY = {"input_hw": 16, "channels": [8, 8], "hidden": 16}


def _chunks(n: int, rng, T: int = 4) -> list[Chunk]:
    return [Chunk(actor_id="a.0", seq=i, policy_version=0, obs_thwc=rng.integers(0, 256, (T, 16, 16, 3), np.uint8),
                  first_t=np.zeros(T, bool), actions={"action": np.zeros(T, np.int64)},
                  behaviour_logp_t=np.zeros(T, np.float32), next_obs_hwc=np.zeros((16, 16, 3), np.uint8),
                  next_first=False, policy_state=[], env_reward_t=np.full(T, 7.0, np.float32)) for i in range(n)]


def _scorer(version: int, seed: int, frames: np.ndarray, kwargs: dict = TINY, form: str = "frame") -> RewardScorer:
    ensemble = RewardEnsemble("small", kwargs, 3, seed=seed, form=form)
    normaliser = RewardNormaliser(3)
    with torch.no_grad():
        normaliser.fit(ensemble.eval().member_rewards(torch.from_numpy(frames)).numpy())
    return RewardScorer(ensemble, normaliser, version=version)


def test_potential_form_rewards_each_step_by_the_change_to_its_next_frame_and_not_across_episodes():
    rng = np.random.default_rng(3)
    chunks = _chunks(2, rng)
    chunks[0].first_t[2] = True                                  # o_2 starts an episode: step 1 crosses it
    chunks[1].next_first = True                                  # the frame after chunk 1 is a reset frame
    for c in chunks:
        c.next_obs_hwc = rng.integers(0, 256, (16, 16, 3), np.uint8)
    scorer = _scorer(1, 0, np.concatenate([c.obs_thwc for c in chunks]), form="potential")
    source = ChunkRewards("model")
    source.set_scorer(scorer)
    got = source.rewards(chunks)
    zero = scorer.normaliser.apply(torch.zeros(3, 1, dtype=torch.float32)).item()   # "nothing changed"
    for chunk, reward_t, cut in zip(chunks, got, ([1], [3])):
        raw_mt = torch.from_numpy(scorer.member_rewards(np.concatenate([chunk.obs_thwc, chunk.next_obs_hwc[None]])))
        want = scorer.normaliser.apply(raw_mt[:, 1:] - raw_mt[:, :-1]).numpy()   # φ(o_{t+1}) − φ(o_t)
        want[cut] = zero
        np.testing.assert_allclose(reward_t, want, atol=1e-5)
    assert source.frames_scored == 8


def test_chunks_scored_on_arrival_are_not_scored_again_until_newer_weights():
    rng = np.random.default_rng(0)
    early, late = _chunks(3, rng), _chunks(2, rng)
    frames = np.concatenate([c.obs_thwc for c in early + late])
    v1, v2 = _scorer(1, 0, frames), _scorer(2, 1, frames)
    source = ChunkRewards("model")
    source.score_on_arrival(early)                               # no weights yet: nothing scored, nothing to train
    assert source.frames_scored == 0 and all(c.reward_version == -1 for c in early)
    assert not source.ready and source.version == 0 and source.pref_seq == 0
    with pytest.raises(NoRewardModel):                           # never a made-up (zero) reward
        source.rewards(early)

    source.set_scorer(v1)
    source.score_on_arrival(early)
    assert source.frames_scored == 12 and all(c.reward_version == 1 for c in early)
    got = source.rewards(early)                                  # already scored by the newest: no second pass
    assert source.frames_scored == 12
    np.testing.assert_allclose(np.concatenate(got), v1.score(frames[:12]), atol=1e-6)

    source.set_scorer(v2)                                        # newer weights: the batch is re-scored by them
    source.score_on_arrival(late)
    got = source.rewards(early + late)
    assert source.frames_scored == 12 + 8 + 12 and source.version == 2
    np.testing.assert_allclose(np.concatenate(got), v2.score(frames), atol=1e-6)
    assert not np.allclose(np.concatenate(got), v1.score(frames), atol=1e-3)
    assert all(c.reward_version == 2 for c in early + late)


def test_env_mode_uses_the_env_reward_and_never_scores():
    rng = np.random.default_rng(1)
    chunks = _chunks(2, rng)
    source = ChunkRewards("env")
    source.set_scorer(_scorer(1, 0, chunks[0].obs_thwc))
    source.score_on_arrival(chunks)
    assert [r.tolist() for r in source.rewards(chunks)] == [[7.0] * 4] * 2 and source.frames_scored == 0


def test_env_sign_mode_pays_the_sign_of_the_env_reward_with_no_reward_model():
    rng = np.random.default_rng(1)
    chunks = _chunks(1, rng)
    chunks[0].env_reward_t = np.array([1.0, -0.1, 0.0, 0.1], np.float32)   # an achievement, a health point lost, ...
    source = ChunkRewards("env-sign")
    assert source.ready                                                    # nothing to wait for
    assert source.rewards(chunks)[0].tolist() == [1.0, -1.0, 0.0, 1.0] and source.frames_scored == 0


def test_survival_mode_pays_every_step_alive_the_same_with_no_reward_model():
    chunks = _chunks(1, np.random.default_rng(1))
    chunks[0].env_reward_t = np.array([1.0, -0.1, 0.0, 0.1], np.float32)
    source = ChunkRewards("survival")
    assert source.ready and source.rewards(chunks)[0].tolist() == [1.0] * 4 and source.frames_scored == 0


def test_the_learner_shell_scores_chunks_as_they_arrive(bus):
    """ChunkPool's drain thread scores each accepted chunk with the scorer held then; taking the batch costs
    no second pass while the weights stay the same."""
    from learner.intake import BatchSelector, ChunkIntake, policy_signature
    from learner.service import ChunkPool, build_learner
    from tests.test_learner_service import InProcessActor

    learner, obs_shape = build_learner(bus.cfg, seed=5)
    heads, template = policy_signature(learner.policy, obs_shape)
    intake = ChunkIntake(heads, template, obs_shape, bus.cfg.actor.chunk_len)
    node = bus.node("learner", "l0")
    inbox = node.subscribe(node.keys.traj_all(), TrajChunk, capacity=8, when_full="block")
    actor = InProcessActor(bus)
    rng = np.random.default_rng(4)
    scorer = _scorer(1, 0, rng.integers(0, 256, (32, *obs_shape), np.uint8),
                     kwargs={"channels": [8, 8], "hidden": 16, "in_channels": obs_shape[-1]})   # the env's frames
    rewards = ChunkRewards("model")
    rewards.set_scorer(scorer)
    pool = ChunkPool(node, inbox, intake, BatchSelector(learner.cfg.max_policy_lag),
                     lambda: learner.counters.policy_version, 8, rewards)
    try:
        T = bus.cfg.actor.chunk_len
        deadline = time.monotonic() + 30
        while rewards.frames_scored < 2 * T and time.monotonic() < deadline:
            actor.send_chunk()
            time.sleep(0.3)
        assert rewards.frames_scored >= 2 * T                    # scored on the drain thread, before any take
        batch, _ = pool.take(2, timeout=5)
        assert batch is not None and all(c.reward_version == 1 for c in batch)
        scored_before = rewards.frames_scored
        got = rewards.rewards(batch)
        assert rewards.frames_scored == scored_before             # no second pass for the same version
        np.testing.assert_allclose(np.concatenate(got), scorer.score(np.concatenate([c.obs_thwc for c in batch])),
                                   atol=1e-6)
    finally:
        node.stop.set()
        pool._thread.join(timeout=5)


def test_seed_gate_waits_for_a_model_trained_on_k_newer_labels_also_after_a_restart():
    gate = SeedGate(3)                       # a restarted learner: its reward model has already seen 10 labels
    assert gate.target(10) == 13
    assert not gate.passes(10) and not gate.passes(12)
    assert gate.passes(13) and gate.mark == 13
    assert gate.target(13) == 16 and not gate.passes(15) and gate.passes(17) and gate.mark == 17
    fresh = SeedGate(2)                      # no reward model yet: K labels from the start
    assert not fresh.passes(0) and not fresh.passes(1) and fresh.passes(2)


def test_the_disagreement_penalty_pays_less_where_the_members_disagree_more_than_usual():
    normaliser = RewardNormaliser(3)                       # identity statistics: z_m = r_m, std_ens = 1, d̄ = 0
    rewards_mn = torch.tensor([[1.0, 3.0], [1.0, 0.0], [1.0, 0.0]])   # frame 0: members agree; frame 1: they do not
    assert normaliser.apply(rewards_mn).tolist() == [1.0, 1.0]       # the same mean
    std_1 = float(np.std([3.0, 0.0, 0.0]))                           # √2 (population std over the members)
    np.testing.assert_allclose(normaliser.apply(rewards_mn, 0.5).numpy(), [1.0, 1.0 - 0.5 * std_1], rtol=1e-6)
    # through the learner's scoring, with statistics fit on these very frames: each step's reward moves by
    # −κ·(its members' std − their mean std on the fit's frames), so those frames keep their mean
    rng = np.random.default_rng(4)
    chunks = _chunks(2, rng)
    scorer = _scorer(1, 0, np.concatenate([c.obs_thwc for c in chunks]))
    stats = scorer.normaliser
    assert stats.disagreement_mean > 0
    plain, penalised = ChunkRewards("model"), ChunkRewards("model", disagreement_coef=1.0)
    for source in (plain, penalised):
        source.set_scorer(scorer)
    same_chunks = _chunks(2, np.random.default_rng(4))                # the same frames, scored apart
    r_plain, r_pess = plain.rewards(chunks), penalised.rewards(same_chunks)
    for chunk, plain_t, pess_t in zip(chunks, r_plain, r_pess):
        raw_mt = torch.from_numpy(scorer.member_rewards(chunk.obs_thwc)).double()
        z_mt = (raw_mt - torch.from_numpy(stats.mean_m)[:, None]) / torch.from_numpy(stats.std_m)[:, None]
        spread_t = z_mt.std(0, unbiased=False).numpy()
        want = plain_t - (spread_t - stats.disagreement_mean) * (stats.target_std / stats.std_ens)
        np.testing.assert_allclose(pess_t, want, atol=1e-5)
    assert np.concatenate(r_pess).mean() == pytest.approx(np.concatenate(r_plain).mean(), abs=1e-5)
    # the centre travels with the weights; blobs from before it was kept read as 0
    again = RewardNormaliser.from_json(stats.to_json(), 3)
    assert again.disagreement_mean == pytest.approx(stats.disagreement_mean)
    old = json.loads(stats.to_json())
    del old["disagreement_mean"]
    assert RewardNormaliser.from_json(json.dumps(old), 3).disagreement_mean == 0.0
    for forged in (-1.0, float("nan")):                  # a received centre that would raise every reward: refused
        bad = dict(old, disagreement_mean=forged)
        with pytest.raises(ValueError, match="disagreement_mean|finite"):
            RewardNormaliser.from_json(json.dumps(bad), 3)
