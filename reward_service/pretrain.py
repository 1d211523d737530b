"""Pretraining the reward ensemble: on the first labels, and from demonstrations.

* On labels — the thesis (§3.3.3) pretrains for 200 epochs on ~1000 preferences gathered before RL starts;
  :func:`pretrain` does that with validation after every epoch and early stopping.
* From demonstrations — the thesis' future work: a demonstration segment should be preferred over an agent
  segment.  :func:`demo_preferences` builds such pairs (demo ≻ agent, μ on whichever side the demo is drawn);
  they join the buffer (train and validation, split as usual) outside its capacity, for pretraining only, and
  are removed afterwards, so continuous training sees only real labels and has lost none to them.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from reward_service.buffer import PreferenceSample
from reward_service.trainer import RewardTrainer

log = logging.getLogger("hppg.reward.pretrain")

DEMO_SEQ_BASE = 1 << 40   # sequence numbers of demonstration pairs: far above any real preference's


def load_demo_episodes(demo_dir: str | Path, size: int, max_episodes: int = 64,
                       max_frames: int = 5000) -> list[np.ndarray]:
    """Frames uint8 [T,size,size,3] of up to ``max_episodes`` demonstrations (the BC format: .mp4 + .jsonl)."""
    from common.data.basalt import iter_video_frames, open_video, prepare_frame
    from common.data.loader import find_episodes

    episodes, warnings = find_episodes(demo_dir)
    for warning in warnings:
        log.warning("%s", warning)
    out = []
    for episode in episodes[:max_episodes]:
        frames = []
        for video, _jsonl in episode.recordings:
            cap, n_frames = open_video(video)
            frames += [prepare_frame(f, size) for f in iter_video_frames(cap, video, min(n_frames, max_frames))]
        if frames:
            out.append(np.stack(frames[:max_frames]))
    return out


def demo_preferences(demo_episodes: list[np.ndarray], agent_segments: list[np.ndarray], n_pairs: int,
                     rng: np.random.Generator, first_seq: int = DEMO_SEQ_BASE) -> list[PreferenceSample]:
    """``n_pairs`` preferences "demonstration segment ≻ agent segment"; the demo's window has the agent
    segment's length and lands left or right at random."""
    demo_episodes = [ep for ep in demo_episodes if len(ep) > 0]
    if not demo_episodes or not agent_segments or n_pairs <= 0:
        return []
    out = []
    for i in range(n_pairs):
        agent = agent_segments[rng.integers(len(agent_segments))]
        episode = demo_episodes[rng.integers(len(demo_episodes))]
        length = min(len(agent), len(episode))
        start = int(rng.integers(0, len(episode) - length + 1))
        demo = episode[start:start + length]
        agent = agent[:length]
        if episode.shape[1:] != agent.shape[1:]:
            raise ValueError(f"demonstration frames {episode.shape[1:]} differ from agent frames {agent.shape[1:]}")
        demo_left = bool(rng.integers(2))
        a, b = (demo, agent) if demo_left else (agent, demo)
        out.append(PreferenceSample(seq=first_seq + i, obs_a_thwc=a, obs_b_thwc=b, mu=1.0 if demo_left else 0.0,
                                    segment_a=f"demo-pair-{i}-a", segment_b=f"demo-pair-{i}-b",
                                    pair_id=f"demo-pair-{i}", labeller="demonstration"))
    return out


def pretrain(trainer: RewardTrainer, epochs: int, patience: int = 0,
             demo_prefs: list[PreferenceSample] | None = None, show_progress: bool = True,
             should_stop=None) -> list[dict]:
    """Train ``epochs`` epochs on everything buffered, plus the demo pairs (removed again afterwards)."""
    from tqdm import tqdm

    demo_prefs = demo_prefs or []
    for sample in demo_prefs:       # beside the labels, outside the capacity: no real label is pushed out
        trainer.buffer.add(sample, extra=True)
    try:
        with tqdm(total=epochs, desc="reward pretrain", unit="epoch", disable=not show_progress) as bar:
            logs = trainer.fit_epochs(epochs, patience=patience, progress=bar, should_stop=should_stop)
    finally:
        trainer.buffer.discard([s.seq for s in demo_prefs])
    return logs
