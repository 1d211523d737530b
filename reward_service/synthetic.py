"""Preferences from a known reward, for tests and benchmarks (no environment needed).

Each frame is dark noise with some 4×4 red squares (+1 each) and blue squares (−1 each) at random places; the
true per-frame reward is (#red − #blue).  A pair's label is the oracle's: μ = 1 if segment a has the higher true
return, 0 if b has, ½ when equal.

``gained_item_preferences``: the teacher of Crafter, whose reward comes with events. Each frame shows the red
squares held so far; the count starts anywhere and grows during the clip, and the clip with the larger gain is
preferred. Only what changed within a clip tells the label.
"""
from __future__ import annotations

import numpy as np

from reward_service.buffer import PreferenceSample

_SQUARE = 4


def known_reward_frames(n: int, side: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` frames uint8 [n,side,side,3] and their true rewards float32 [n]."""
    frames = rng.integers(0, 60, size=(n, side, side, 3), dtype=np.uint8)
    rewards = np.zeros(n, np.float32)
    for i in range(n):
        n_red, n_blue = rng.integers(0, 3), rng.integers(0, 2)
        for colour, count, value in ((0, n_red, 1.0), (2, n_blue, -1.0)):
            for _ in range(count):
                y, x = rng.integers(0, side - _SQUARE + 1, size=2)
                frames[i, y:y + _SQUARE, x:x + _SQUARE] = 30
                frames[i, y:y + _SQUARE, x:x + _SQUARE, colour] = 230
                rewards[i] += value
    return frames, rewards


def known_reward_preferences(n_pairs: int, segment_len: int = 4, side: int = 16, seed: int = 0,
                             first_seq: int = 1) -> list[PreferenceSample]:
    """``n_pairs`` oracle-labelled preferences with sequence numbers ``first_seq, first_seq + 1, ...``."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_pairs):
        frames, rewards = known_reward_frames(2 * segment_len, side, rng)
        ret_a, ret_b = float(rewards[:segment_len].sum()), float(rewards[segment_len:].sum())
        mu = 1.0 if ret_a > ret_b else 0.0 if ret_a < ret_b else 0.5
        seq = first_seq + i
        out.append(PreferenceSample(seq=seq, obs_a_thwc=frames[:segment_len], obs_b_thwc=frames[segment_len:],
                                    mu=mu, segment_a=f"s{seq}a", segment_b=f"s{seq}b", pair_id=f"p{seq}",
                                    labeller="oracle", true_return_a=ret_a, true_return_b=ret_b))
    return out


def _held_frame(count: int, side: int, rng: np.random.Generator) -> np.ndarray:
    frame = rng.integers(0, 60, size=(side, side, 3), dtype=np.uint8)
    per_row = side // _SQUARE
    for k in range(count):                       # squares fill a grid in order, like an inventory bar
        y, x = (k // per_row) * _SQUARE, (k % per_row) * _SQUARE
        frame[y:y + _SQUARE, x:x + _SQUARE] = 30
        frame[y:y + _SQUARE, x:x + _SQUARE, 0] = 230
    return frame


def gained_item_preferences(n_pairs: int, segment_len: int = 4, side: int = 16, seed: int = 0,
                            first_seq: int = 1) -> list[PreferenceSample]:
    """``n_pairs`` preferences by the items gained within each clip (true return = the gain)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_pairs):
        clips, gains = [], []
        for _ in range(2):
            start, gain = int(rng.integers(0, 6)), int(rng.integers(0, 3))
            when = np.sort(rng.integers(1, segment_len, size=gain))      # steps at which an item arrives
            counts = [start + int((when <= t).sum()) for t in range(segment_len)]
            clips.append(np.stack([_held_frame(c, side, rng) for c in counts]))
            gains.append(float(gain))
        mu = 1.0 if gains[0] > gains[1] else 0.0 if gains[0] < gains[1] else 0.5
        seq = first_seq + i
        out.append(PreferenceSample(seq=seq, obs_a_thwc=clips[0], obs_b_thwc=clips[1], mu=mu, segment_a=f"g{seq}a",
                                    segment_b=f"g{seq}b", pair_id=f"g{seq}", labeller="oracle",
                                    true_return_a=gains[0], true_return_b=gains[1]))
    return out
