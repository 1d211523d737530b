"""The training core: learns a known reward to >= 90 % held-out accuracy, bootstrap and split, adaptive L2,
buffer and sequencer, checkpoint round trip."""
import dataclasses
import io
import json

import numpy as np
import pytest
import torch

from common.config import RewardConfig
from reward_service.buffer import PreferenceBuffer, PreferenceSample, PreferenceSequencer, SkippedSeq
from reward_service.ensemble import AdaptiveL2, bootstrap_counts, is_validation
from reward_service.synthetic import gained_item_preferences, known_reward_preferences
from reward_service.scoring import RewardScorer
from reward_service.trainer import RewardTrainer, net_kwargs

TINY = {"input_hw": 16, "channels": [8, 16], "hidden": 32, "dropout": 0.0}


def tiny_cfg(**overrides) -> RewardConfig:
    """The thesis' frame form with Christiano et al.'s ε unless a test asks for another."""
    cfg = RewardConfig(arch="small", arch_kwargs=json.dumps(TINY), batch_size=16, val_fraction=0.25,
                       steps_per_pref=1, eval_every=50, min_prefs=4, form="frame", random_response=0.1)
    for key, value in overrides.items():
        setattr(cfg, key, value)
    return cfg


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_ensemble_learns_known_reward_to_90_percent_held_out():
    cfg = tiny_cfg()
    trainer = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
    for sample in known_reward_preferences(320, segment_len=4, side=16, seed=1):
        trainer.add(sample)
    assert trainer.buffer.n_val > 50 and trainer.prefs_trained == 320
    before = trainer.evaluate()
    trainer.train_some(250)
    after = trainer.evaluate()
    assert before["val_acc"] < 0.8
    assert after["val_acc"] >= 0.9, after
    assert after["oracle_agreement"] >= 0.9 and after["label_oracle_agreement"] == 1.0
    assert after["val_loss"] < before["val_loss"]
    # a second, untouched set from the same known reward: the ensemble generalises beyond its validation split
    fresh = PreferenceBuffer(1000, cfg.ensemble_size, 0.0)
    for sample in known_reward_preferences(100, segment_len=4, side=16, seed=99, first_seq=1):
        fresh.add(sample)
    scorer = trainer.scorer()
    batch = fresh.batch(fresh.seqs("train"), bootstrap=False)
    rewards = scorer.score(batch.frames_nhwc)
    returns = np.bincount(batch.segment_index_n, weights=rewards)
    pred_a_better = returns[0::2] > returns[1::2]
    decided = batch.mu_b != 0.5
    assert (pred_a_better == (batch.mu_b > 0.5))[decided].mean() >= 0.9


def test_potential_form_learns_what_changed_in_a_clip_where_the_frame_form_cannot():
    accuracy = {}
    scorers = {}
    for form in ("frame", "potential-state", "transition", "change", "potential"):
        cfg = tiny_cfg(form=form)
        trainer = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
        for sample in gained_item_preferences(320, segment_len=4, side=16, seed=1):
            trainer.add(sample)
        trainer.train_some(300)
        accuracy[form] = trainer.evaluate()["val_acc"]
        blob_scorer = RewardScorer.from_weights(trainer.export_weights())
        assert blob_scorer.form == form                             # the form travels with the weights
        scorers[form] = blob_scorer
    assert accuracy["potential"] >= 0.9 and accuracy["potential-state"] >= 0.9 and accuracy["frame"] < 0.8, accuracy
    assert accuracy["transition"] >= 0.9 and accuracy["change"] >= 0.9, accuracy
    # the scorer's step rewards: φ(o_{t+1}) − φ(o_t), normalised; nothing across an episode start
    sample = gained_item_preferences(1, segment_len=4, side=16, seed=5)[0]
    frames = sample.obs_a_thwc
    raw_mt = torch.from_numpy(blob_scorer.member_rewards(frames))
    cut = np.array([False, True, False])
    got = blob_scorer.score_steps([(frames, cut)])[0]
    want = blob_scorer.normaliser.apply(raw_mt[:, 1:] - raw_mt[:, :-1]).numpy()
    assert np.allclose(got[[0, 2]], want[[0, 2]], atol=1e-5) and got[1] == blob_scorer.normaliser.apply(
        torch.zeros(len(raw_mt), 1, dtype=raw_mt.dtype)).item()
    # transition: g(o_t, o_{t+1}) from the two frames stacked, normalised (centred on the median step); 0 at the cut
    transition = scorers["transition"]
    pairs = np.concatenate([frames[:-1], frames[1:]], -1)
    with torch.no_grad():
        raw_mt = transition.ensemble.member_outputs(torch.from_numpy(pairs))
    got = transition.score_steps([(frames, cut)])[0]
    want = transition.normaliser.apply(raw_mt).numpy()
    assert np.allclose(got[[0, 2]], want[[0, 2]], atol=1e-5) and got[1] == 0.0


def test_training_steps_are_earned_by_preferences():
    cfg = tiny_cfg(steps_per_pref=3, min_prefs=4, val_fraction=0.0)
    trainer = RewardTrainer(cfg, net_kwargs(cfg))
    prefs = known_reward_preferences(4, seed=2)
    for sample in prefs[:2]:
        trainer.add(sample)
    assert trainer.train_some(100) == []         # not enough training preferences yet
    for sample in prefs[2:] + known_reward_preferences(6, seed=3, first_seq=5):
        trainer.add(sample)
    assert trainer.ready
    assert len(trainer.train_some(1000)) == trainer.step == 30   # 10 preferences × 3 steps, then it idles
    assert trainer.train_some(1000) == []


def test_bootstrap_counts_and_split_are_deterministic_per_seq():
    assert np.array_equal(bootstrap_counts(0, 17, 3), bootstrap_counts(0, 17, 3))
    counts = np.stack([bootstrap_counts(0, s, 3) for s in range(1, 4001)])
    assert counts.mean() == pytest.approx(1.0, abs=0.05)          # Poisson(1): a bootstrap resample's counts
    assert (counts == 0).mean() == pytest.approx(np.exp(-1), abs=0.03)
    assert not np.array_equal(counts[:, 0], counts[:, 1])          # members see different resamples
    val = [is_validation(0, s, 0.2) for s in range(1, 4001)]
    assert np.mean(val) == pytest.approx(0.2, abs=0.03)
    assert val == [is_validation(0, s, 0.2) for s in range(1, 4001)]


def test_bootstrap_counts_weight_the_member_losses():
    """A member whose count is 0 for every pair of a batch gets no data gradient, only its L2 term."""
    cfg = tiny_cfg(l2_init=0.0, ensemble_size=2, batch_size=4, min_prefs=1)
    trainer = RewardTrainer(cfg, net_kwargs(cfg))
    sample = known_reward_preferences(1, seed=5)[0]
    trainer.add(sample)
    entry = trainer.buffer._entries[sample.seq]
    entry.counts_m[:] = [0.0, 2.0]
    trainer.buffer._train = [sample.seq]
    trainer.buffer._val = []
    before = [p.detach().clone() for p in trainer.ensemble.members[0].parameters()]
    trainer.train_step()
    after = list(trainer.ensemble.members[0].parameters())
    assert all(torch.equal(a, b) for a, b in zip(before, after))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trainer.ensemble.members[1].parameters())


def test_adaptive_l2_keeps_val_near_train():
    l2 = AdaptiveL2(2, initial=1e-3, low=1.1, high=1.5, factor=2.0)
    assert l2.update(0, train_loss=0.2, val_loss=0.5) == pytest.approx(2e-3)    # overfitting: stronger
    assert l2.update(1, train_loss=0.5, val_loss=0.5) == pytest.approx(5e-4)    # underfitting: weaker
    assert l2.update(1, train_loss=0.5, val_loss=0.65) == pytest.approx(5e-4)   # in band: unchanged
    off = AdaptiveL2(1, initial=1e-3, enabled=False)
    assert off.update(0, 0.1, 1.0) == 1e-3


def test_sequencer_orders_dedupes_and_reports_gaps():
    prefs = {p.seq: p for p in known_reward_preferences(6, seed=4)}
    seq = PreferenceSequencer(last_seq=0)

    def released(p, **kw):
        return [r.seq for r in seq.offer(p, **kw)[1]]

    assert released(prefs[1]) == [1]
    assert released(prefs[3]) == [] and seq.gap_after == 1       # 2 is missing: ask prefs/since/1
    assert released(prefs[4]) == []
    assert released(prefs[2]) == [2, 3, 4] and seq.gap_after is None
    assert seq.offer(prefs[2]) == ("duplicate", []) and seq.duplicates == 1
    assert seq.last_seq == 4


def _claim(pref: PreferenceSample, seq: int, label: str) -> PreferenceSample:
    return dataclasses.replace(pref, seq=seq, label_id=label)


def test_sequencer_rejects_far_ahead_and_prunes_unconfirmed_hints():
    pref = known_reward_preferences(1, seed=4)[0]
    clock = [100.0]
    seq = PreferenceSequencer(last_seq=0, max_ahead=1000, clock=lambda: clock[0])
    assert seq.offer(_claim(pref, 10**9, "far")) == ("ahead", [])          # never held at all
    assert seq.offer(_claim(pref, 500, "hint")) == ("queued", []) and seq.gap_after == 0
    clock[0] = 101.0
    assert seq.prune_unconfirmed(asked_at=101.0) == 1                      # the store's tail did not have it
    assert seq.n_pending == 0 and seq.gap_after is None


def test_sequencer_conflicting_claims_are_resolved_by_the_store():
    pref = known_reward_preferences(1, seed=4)[0]
    seq = PreferenceSequencer(last_seq=0)
    assert seq.offer(_claim(pref, 2, "forged")) == ("queued", [])
    assert seq.offer(_claim(pref, 2, "real")) == ("conflict", [])          # two hints disagree: trust neither
    assert seq.n_pending == 0 and seq.gap_after == 0                       # ... and fetch it
    assert seq.offer(_claim(pref, 2, "forged")) == ("conflict", [])
    outcome, ready = seq.offer(_claim(pref, 1, "one"), authoritative=True)
    assert outcome == "queued" and [r.label_id for r in ready] == ["one"]
    outcome, ready = seq.offer(_claim(pref, 2, "real"), authoritative=True)
    assert outcome == "queued" and [r.label_id for r in ready] == ["real"]
    assert seq.offer(_claim(pref, 2, "forged")) == ("conflict", [])        # after release: still counted
    assert seq.offer(_claim(pref, 2, "real")) == ("duplicate", [])


def test_sequencer_releases_skipped_seqs_so_nothing_waits():
    pref = known_reward_preferences(1, seed=4)[0]
    seq = PreferenceSequencer(last_seq=0)
    assert seq.offer(_claim(pref, 2, "two"))[1] == []
    outcome, ready = seq.offer(SkippedSeq(seq=1, label_id="gone", reason="clip missing"), authoritative=True)
    assert [type(r).__name__ for r in ready] == ["SkippedSeq", "PreferenceSample"] and seq.last_seq == 2


def test_buffer_keeps_newest_and_shares_segment_frames():
    buf = PreferenceBuffer(capacity=3, n_members=3, val_fraction=0.0)
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    for seq in range(1, 6):
        buf.add(PreferenceSample(seq=seq, obs_a_thwc=frames, obs_b_thwc=frames + seq, mu=1.0,
                                 segment_a="shared", segment_b=f"b{seq}"))
    assert len(buf) == 3 and buf.seqs("train") == [3, 4, 5]
    assert len(buf._frames) == 4                 # "shared" once + b3, b4, b5
    batch = buf.batch([4], bootstrap=False)
    assert batch.frames_nhwc.shape == (4, 8, 8, 3) and batch.segment_index_n.tolist() == [0, 0, 1, 1]
    assert int(batch.frames_nhwc[2, 0, 0, 0]) == 4
    with pytest.raises(ValueError, match="frames"):
        buf.add(PreferenceSample(seq=9, obs_a_thwc=np.zeros((2, 4, 4, 3), np.uint8),
                                 obs_b_thwc=np.zeros((2, 4, 4, 3), np.uint8), mu=1.0))
    with pytest.raises(ValueError, match="mu"):
        buf.add(PreferenceSample(seq=9, obs_a_thwc=frames, obs_b_thwc=frames, mu=1.5))


def test_checkpoint_round_trip_resumes_exactly():
    cfg = tiny_cfg(eval_every=10)
    a = RewardTrainer(cfg, net_kwargs(cfg), seed=3)
    prefs = known_reward_preferences(40, seed=6)
    for sample in prefs:
        a.add(sample)
    a.train_some(25)
    a.export_weights()
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)   # checkpoints load without unpickling arbitrary objects
    b = RewardTrainer(cfg, net_kwargs(cfg), seed=3)
    b.load_state_dict(state)
    for sample in prefs:                          # the shell replays the buffer window after a restart
        b.add(sample)
    assert (b.step, b.version, b.last_seq, b.prefs_trained, b.budget) == (25, 1, 40, 40, a.budget)
    assert b.l2.strength == a.l2.strength
    b.rng = np.random.default_rng([3, 7])
    a.rng = np.random.default_rng([3, 7])
    la, lb = a.train_step(), b.train_step()
    assert la["train_loss"] == pytest.approx(lb["train_loss"], rel=1e-6)
    for pa, pb in zip(a.ensemble.parameters(), b.ensemble.parameters()):
        assert torch.allclose(pa, pb, atol=1e-6)
    other = tiny_cfg(arch_kwargs=json.dumps({**TINY, "hidden": 16}))
    with pytest.raises(ValueError, match="checkpoint is for reward net"):
        RewardTrainer(other, net_kwargs(other)).load_state_dict(state)
    potential = tiny_cfg(eval_every=10, form="potential")
    with pytest.raises(ValueError, match="potential form"):
        RewardTrainer(potential, net_kwargs(potential)).load_state_dict(state)


def test_bad_reward_settings_fail_naming_the_setting():
    from common.config import Config, ConfigError, apply_setting

    for key, value in (("reward.random_response", "1.0"), ("reward.label_smoothing", "-0.1"),
                       ("reward.sparsity", "-1"), ("reward.augment_shift", "-1"), ("reward.val_fraction", "-0.1"),
                       ("reward.arch_kwargs", "{not json"), ("reward.arch_kwargs", "[1, 2]"),
                       ("reward.ensemble_size", "0"), ("reward.arch", "resnet")):
        cfg = Config()
        apply_setting(cfg, key, value)
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            cfg.validate()
    cfg = Config()
    apply_setting(cfg, "reward.form", "potential")
    apply_setting(cfg, "reward.sparsity", "0.1")
    with pytest.raises(ConfigError, match=r"reward\.sparsity: needs a form whose return sums step rewards"):
        cfg.validate()
    bad_arch = tiny_cfg(arch="resnet")
    with pytest.raises(ValueError, match="unknown reward network 'resnet'"):
        RewardTrainer(bad_arch, net_kwargs(bad_arch))


def test_a_model_published_before_any_validation_pair_is_judged_at_the_first_validation_with_pairs():
    """The first weights go out after min_prefs labels, before any pair is held out; with no pairs to judge by
    nothing is published, and once held-out pairs exist both models are scored on them."""
    cfg = tiny_cfg(val_fraction=0.5, eval_max_pairs=8, eval_every=10_000, publish_every=10_000, steps_per_pref=0)
    trainer = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
    samples = known_reward_preferences(120, segment_len=4, side=16, seed=4)
    train_only = [s for s in samples if not is_validation(trainer.seed, s.seq, cfg.val_fraction)]
    for sample in train_only[:6]:
        trainer.add(sample)
    trainer.budget = 2
    trainer.train_some(2)
    assert "val_loss" not in trainer.evaluate() and trainer.should_publish()   # version 0 goes out unjudged
    trainer.export_weights()
    assert trainer.version == 1 and trainer.published is not None
    trainer.budget = 3
    trainer.train_some(3)
    trainer.evaluate()
    assert not trainer.should_publish()                         # still no validation pair: nothing to go by
    added = {s.seq for s in train_only[:6]}
    for sample in samples:
        if sample.seq not in added:
            trainer.add(sample)
    trainer.budget = 3
    trainer.train_some(3)
    ev = trainer.evaluate()
    assert ev["gate_n"] == 8 and ev["gate_loss"] == pytest.approx(ev["val_loss"])   # the same newest pairs


def _trainer_with_a_published_model(eval_max_pairs: int, preferences: int, steps: int):
    """A trainer on known-reward preferences, trained ``steps`` and its first model published (the gate's rival)."""
    cfg = tiny_cfg(val_fraction=0.5, eval_max_pairs=eval_max_pairs, eval_every=10_000, publish_every=10_000,
                   steps_per_pref=0)
    trainer = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
    for sample in known_reward_preferences(preferences, segment_len=4, side=16, seed=4):
        trainer.add(sample)
    trainer.budget = steps
    trainer.train_some(steps)
    trainer.evaluate()
    assert trainer.should_publish()                             # version 0: the first model always goes out
    trainer.export_weights()
    return cfg, trainer


def test_the_gate_scores_the_published_weights_on_the_newest_held_out_pairs_beside_the_new_ones():
    """Both models are judged on the same pairs, and on the newest ones (the clips the policy makes now), not on
    the pairs held out when the published model went out: a model kept out by those old pairs left the policy on
    weights of a few hundred labels for the rest of a run."""
    cfg, trainer = _trainer_with_a_published_model(eval_max_pairs=8, preferences=120, steps=2)
    first = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
    first.load_state_dict(trainer.state_dict())                 # the weights that went out, held apart
    trainer.budget = 150
    trainer.train_some(150)
    newer = [s for s in known_reward_preferences(400, segment_len=4, side=16, seed=5, first_seq=1000)
             if is_validation(trainer.seed, s.seq, cfg.val_fraction)][:8]
    for sample in newer:                                        # new held-out pairs: the window moves onto them
        trainer.add(sample)
        first.add(sample)
    ev = trainer.evaluate()
    seqs = [s.seq for s in newer]
    assert trainer.buffer.seqs("val")[-8:] == seqs and ev["gate_n"] == 8
    assert ev["gate_published_loss"] == pytest.approx(float(np.mean(first._eval_split(seqs)["loss_b"])))
    assert ev["gate_loss"] == pytest.approx(float(np.mean(trainer._eval_split(seqs)["loss_b"])))
    assert ev["gate_acc"] > ev["gate_published_acc"] and trainer.should_publish()   # 150 steps more: it won
    trainer.export_weights()
    ev = trainer.evaluate()                                     # the copy is the weights that went out now
    assert trainer.version == 2 and ev["gate_loss"] == pytest.approx(ev["gate_published_loss"])
    restored = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
    restored.load_state_dict(trainer.state_dict())
    assert restored.published is None                           # a restart re-serves the checkpointed weights ...
    restored.export_weights(new_version=False)
    for name, tensor in restored.ensemble.state_dict().items():   # ... and judges the next model against them
        assert torch.equal(restored.published.state_dict()[name], tensor)


def test_the_first_model_trained_on_the_learners_warm_up_label_goes_out_at_once_without_a_gate():
    """reward.publish_at_warmup: the learner passes over every env step until a model that has seen label number
    learner.reward_warmup_labels arrives, so that model goes out after its first step, with or without a
    validation to judge it by; once out, the gate and publish_every decide again."""
    cfg, trainer = _trainer_with_a_published_model(eval_max_pairs=8, preferences=40, steps=2)
    more = known_reward_preferences(10, segment_len=4, side=16, seed=6, first_seq=1000)
    trainer.publish_at_seq = more[5].seq
    for sample in more[:5]:
        trainer.add(sample)
    trainer.budget = 1
    trainer.train_some(1)
    assert not trainer.should_publish()                         # not yet: no validation this step, no label 6
    trainer.add(more[5])
    assert not trainer.should_publish()                         # the label is in, the model not yet trained on it
    trainer.budget = 1
    trainer.train_some(1)
    assert trainer.should_publish()
    trainer.export_weights()
    assert trainer.version == 2
    trainer.add(more[6])
    trainer.budget = 1
    trainer.train_some(1)
    assert not trainer.should_publish()                         # the gate again
    restored = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
    restored.load_state_dict(trainer.state_dict())
    restored.publish_at_seq, restored.budget = more[5].seq, 1
    restored.train_some(1)
    assert not restored.should_publish()                        # a restart past the label re-serves, no bypass


def test_the_gate_publishes_the_model_that_orders_more_pairs_right_and_the_loss_decides_only_ties():
    """The learner rescales r̂ to a fixed std, so a model's confidence is thrown away: a near-constant published
    model (loss ≈ ln 2 on every pair) must not keep out one that orders more held-out pairs right but is
    overconfident on a few (a higher loss)."""
    def passed(acc, published_acc, loss, published_loss, n=16):
        return RewardTrainer._gate_passed({"gate_acc": acc, "gate_published_acc": published_acc, "gate_loss": loss,
                                           "gate_published_loss": published_loss, "gate_n": n})
    assert passed(0.75, 0.70, 0.9, 0.69)           # one pair more right, at a far higher loss: out it goes
    assert not passed(0.70, 0.75, 0.5, 0.69)       # one fewer right, at a far lower loss: kept out
    assert passed(0.75, 0.75, 0.60, 0.69) and not passed(0.75, 0.75, 0.70, 0.69)   # as many right: the loss
    assert passed(float("nan"), 0.75, 0.60, 0.69) and not passed(0.7, float("nan"), 0.70, 0.69)   # no strict pair
    assert passed(0.5, 0.75, 0.9, 0.69, n=RewardTrainer.MIN_GATE_PAIRS - 1)   # too few pairs to judge by

def test_sparsity_pulls_the_steps_no_label_needs_to_zero_and_keeps_the_events():
    """reward.sparsity = λ: training adds λ·Σ_t |r̂_t| over a pair's steps — hand-checked on one batch — and a
    transition model of the gained-item task then pays ≈ 0 where no item arrives, and the arrivals above it."""
    cfg = tiny_cfg(form="transition", sparsity=0.05)
    trainer = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
    for sample in gained_item_preferences(320, segment_len=4, side=16, seed=1):
        trainer.add(sample)
    batch = trainer.buffer.batch(trainer.buffer.seqs("train")[:6], bootstrap=False)
    with torch.no_grad():
        _, _, plain_mb = trainer._member_pair_losses(batch)                  # validation: the BT loss alone
        _, _, sparse_mb = trainer._member_pair_losses(batch, training=True)
        rewards_mn = trainer.ensemble.member_rewards(torch.from_numpy(batch.frames_nhwc), [4] * 12)
    counted_mn = rewards_mn.reshape(len(rewards_mn), 12, 4)[:, :, :3].abs().sum(-1)   # a segment's last is unpaired
    assert torch.allclose(sparse_mb - plain_mb, 0.05 * (counted_mn[:, 0::2] + counted_mn[:, 1::2]), atol=1e-5)
    trainer.train_some(300)
    assert trainer.evaluate()["val_acc"] >= 0.9
    quiet, arrival = [], []
    for sample in gained_item_preferences(60, segment_len=4, side=16, seed=7):
        for clip in (sample.obs_a_thwc, sample.obs_b_thwc):
            items_t = ((clip[..., 0] == 230) & (clip[..., 1] == 30)).reshape(len(clip), -1).sum(1)
            with torch.no_grad():
                r_t = trainer.ensemble.member_rewards(torch.from_numpy(clip)).mean(0).numpy()
            for t in range(len(clip) - 1):
                (arrival if items_t[t + 1] > items_t[t] else quiet).append(r_t[t])
    assert np.abs(quiet).mean() < 0.25, np.abs(quiet).mean()       # without λ this one drifts to ≈ 0.75
    assert np.mean(arrival) - np.mean(quiet) > 0.5


@pytest.mark.parametrize("form", ["frame", "transition"])
def test_a_checkpoint_holds_a_normaliser_fit_on_its_own_weights(form):
    """Weights trained on after the last validation, checkpointed: a scorer rebuilt from the checkpoint pays the
    recent frames rewards centred as the normaliser promises (mean 0, or median 0 for events), not offset by
    the drift since the last fit."""
    cfg = tiny_cfg(eval_every=10_000, form=form, lr=3e-3)
    trainer = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
    for sample in known_reward_preferences(80, segment_len=4, side=16, seed=2):
        trainer.add(sample)
    trainer.train_some(5)
    trainer.export_weights()                       # the normaliser fit on step 5's weights
    trainer.train_some(60)                         # no validation since: the weights moved on
    segments = trainer.buffer.recent_segments(cfg.norm_segments)

    def centre_of(state: dict) -> float:
        b = RewardTrainer(cfg, net_kwargs(cfg), seed=0)
        b.load_state_dict(state)
        scorer = b.scorer()
        if form == "frame":
            return float(scorer.score(np.concatenate(segments)).mean())
        return float(np.median(np.concatenate([scorer.score_episode(seg) for seg in segments])))

    stale = centre_of(trainer.state_dict())
    assert abs(centre_of(trainer.checkpoint_state())) < 0.05 and trainer.normaliser_step == trainer.step == 65
    assert abs(stale) > 0.2                        # what the checkpoint held before (the test can fail)
