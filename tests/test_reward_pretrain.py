"""Pretraining: epochs over the first labels with early stopping, demonstration ≻ agent pairs read from real
demonstration files, and the thesis' figure 4.2 as a PNG."""
import json

import numpy as np
import pytest

from common.config import RewardConfig
from common.data.crafter_demos import write_episode
from reward_service.figures import plot_reward_over_episode
from reward_service.pretrain import DEMO_SEQ_BASE, demo_preferences, load_demo_episodes, pretrain
from reward_service.synthetic import known_reward_frames, known_reward_preferences
from reward_service.trainer import RewardTrainer, net_kwargs

TINY = {"input_hw": 16, "channels": [8, 16], "hidden": 32, "dropout": 0.0}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def trainer_for(**overrides):
    settings = dict(arch="small", arch_kwargs=json.dumps(TINY), batch_size=16, val_fraction=0.25,
                    eval_every=1000, min_prefs=2)
    cfg = RewardConfig(**{**settings, **overrides})
    return RewardTrainer(cfg, net_kwargs(cfg), seed=0)


def test_pretrain_epochs_on_first_labels_with_early_stopping():
    trainer = trainer_for()
    for sample in known_reward_preferences(120, seed=21):
        trainer.add(sample)
    before = trainer.evaluate()["val_loss"]
    logs = pretrain(trainer, epochs=12, patience=3, show_progress=False)
    epochs = [entry for entry in logs if "epoch" in entry]
    assert 1 <= len(epochs) <= 12
    assert all("val_loss" in e for e in epochs)              # validated after every epoch
    steps_per_epoch = -(-trainer.buffer.n_train // 16)
    assert trainer.step == len(epochs) * steps_per_epoch
    best = min(e["val_loss"] for e in epochs)
    assert logs[-1]["val_loss"] == pytest.approx(best, rel=1e-5)   # the best epoch's weights are restored
    assert best < before


def _demo_and_agent_frames(rng, n, good):
    """Demonstrations show many red squares (+1 each), the agent blue ones (−1)."""
    frames, rewards = known_reward_frames(4 * n, 16, rng)
    order = np.argsort(rewards)
    pick = order[-n:] if good else order[:n]
    return frames[np.sort(pick)]


def test_demonstration_pairs_teach_demo_over_agent(tmp_path):
    rng = np.random.default_rng(5)
    for k in range(2):   # real demonstration files, the BC format (lossless video + jsonl), read back
        write_episode(tmp_path / f"demo{k}", _demo_and_agent_frames(rng, 40, good=True), np.zeros(40, int))
    demos = load_demo_episodes(tmp_path, size=16)
    assert len(demos) == 2 and demos[0].shape == (40, 16, 16, 3) and demos[0].dtype == np.uint8
    agent_segments = [_demo_and_agent_frames(rng, 4, good=False) for _ in range(30)]
    prefs = demo_preferences(demos, agent_segments, 160, np.random.default_rng(0))
    assert len(prefs) == 160 and all(p.seq >= DEMO_SEQ_BASE for p in prefs)
    assert {p.mu for p in prefs} == {0.0, 1.0}                 # the demo lands on both sides
    for p in prefs[:10]:   # μ points at the demonstration side
        demo_side = p.obs_a_thwc if p.mu == 1.0 else p.obs_b_thwc
        assert any(np.array_equal(demo_side, d[i:i + 4]) for d in demos for i in range(37))

    trainer = trainer_for(val_fraction=0.0)
    for sample in known_reward_preferences(4, seed=1):         # a few real labels
        trainer.add(sample)
    pretrain(trainer, epochs=6, demo_prefs=prefs, show_progress=False)
    assert len(trainer.buffer) == 4 and trainer.last_seq == 4  # demo pairs gone, sequence untouched
    scorer = trainer.scorer()
    fresh_demo = _demo_and_agent_frames(np.random.default_rng(77), 40, good=True)
    fresh_agent = _demo_and_agent_frames(np.random.default_rng(78), 40, good=False)
    assert scorer.score(fresh_demo).mean() > scorer.score(fresh_agent).mean() + 0.5

    path = plot_reward_over_episode(scorer, fresh_agent, tmp_path / "fig4_2.png", fresh_demo)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demonstration_pairs_never_evict_real_labels():
    """The buffer is capacity-bounded; demo pairs join it for pretraining only and must not push labels out."""
    rng = np.random.default_rng(3)
    demos = [_demo_and_agent_frames(rng, 20, good=True)]
    agent_segments = [_demo_and_agent_frames(rng, 4, good=False) for _ in range(5)]
    prefs = demo_preferences(demos, agent_segments, 10, np.random.default_rng(0))
    trainer = trainer_for(buffer_size=6, val_fraction=0.0)
    for sample in known_reward_preferences(6, seed=1):
        trainer.add(sample)
    labels_before = trainer.buffer.seqs("train")
    seen_during = []
    fit_epochs = trainer.fit_epochs                              # the real training, observed as it starts

    def observed(*args, **kwargs):
        seen_during.append(trainer.buffer.seqs("train"))
        return fit_epochs(*args, **kwargs)
    trainer.fit_epochs = observed
    pretrain(trainer, epochs=1, demo_prefs=prefs, show_progress=False)
    assert set(labels_before) <= set(seen_during[0]) and len(seen_during[0]) == 16   # trained on both
    assert trainer.buffer.seqs("train") == labels_before and len(trainer.buffer) == 6
    trainer.add(known_reward_preferences(7, seed=1)[-1])         # capacity still applies to labels afterwards
    assert trainer.buffer.seqs("train") == labels_before[1:] + [7]
