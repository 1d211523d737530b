"""Random-shift augmentation of reward-model training clips (``reward.augment_shift``).

A reward net fit to ~1000 labelled clips from the policy's own states can key on where things happen to sit in
those frames.  Shifting each clip by up to ``pad`` pixels (edge-replicated, as DrQ's random shift; Kostrikov et
al. 2020) asks it to find the event wherever it is on screen.  Every frame of one clip gets the same shift, so
the pairs of consecutive frames the transition and change forms score stay aligned.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def shift_segments(frames_nhwc: torch.Tensor, lengths: list[int], pad: int, rng: np.random.Generator) -> torch.Tensor:
    """Frames [N,H,W,C] of segments packed back to back (``lengths``), each segment moved by its own random
    (dy, dx) ∈ [−pad, pad]², the border filled by edge replication; pad 0 returns the frames as they are."""
    if pad <= 0:
        return frames_nhwc
    if sum(lengths) != len(frames_nhwc):
        raise ValueError(f"segment lengths {lengths} do not pack {len(frames_nhwc)} frames")
    height, width = frames_nhwc.shape[1:3]
    padded = F.pad(frames_nhwc.permute(0, 3, 1, 2).float(), (pad, pad, pad, pad), mode="replicate")
    padded = padded.to(frames_nhwc.dtype).permute(0, 2, 3, 1)
    out, start = torch.empty_like(frames_nhwc), 0
    for length in lengths:
        y, x = (int(v) for v in rng.integers(0, 2 * pad + 1, size=2))
        out[start:start + length] = padded[start:start + length, y:y + height, x:x + width]
        start += length
    return out
