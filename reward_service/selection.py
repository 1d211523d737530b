"""Active pair selection by ensemble disagreement (Christiano et al. 2017, §2.2.4).

For each candidate pair (σ1, σ2) every member m predicts P_m(σ1 ≻ σ2) = sigmoid(R1_m − R2_m) (eq. 3.10, from the
member's raw returns, the scale it was trained on); pairs whose members disagree most — the largest variance of
P_m across members — are the most informative to label.  The preference service draws 10× more candidates than
it needs and serves the top of this ranking (``preference.selection = disagreement``).
"""
from __future__ import annotations

import numpy as np

from reward_service.reward_form import FRAME_CHANNELS


def pair_disagreement(scorer, candidates: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Variance across members of P(σ1 ≻ σ2) for each candidate -> float64 [K].

    ``scorer`` is a :class:`reward_service.scoring.RewardScorer`; each candidate is two uint8 segment arrays
    [L,H,W,3] (lengths may differ).  All frames go through the networks in one batched pass.
    """
    if not candidates:
        return np.zeros(0)
    segments = []
    for k, pair in enumerate(candidates):
        if len(pair) != 2:
            raise ValueError(f"candidate {k}: expected a pair of segments, got {len(pair)} items")
        for seg in pair:
            if not isinstance(seg, np.ndarray) or seg.dtype != np.uint8 or seg.ndim != 4 or seg.shape[-1] not in FRAME_CHANNELS:
                raise ValueError(f"candidate {k}: segments must be uint8 [L,H,W,3 or 5], got "
                                 f"{getattr(seg, 'dtype', type(seg))} {getattr(seg, 'shape', '')}")
            segments.append(seg)
    returns_ms = scorer.member_segment_returns(segments)   # R in the ensemble's form (reward_service.reward_form)
    diff_mk = returns_ms[:, 0::2] - returns_ms[:, 1::2]
    p_mk = 0.5 * (1.0 + np.tanh(0.5 * diff_mk))  # sigmoid, without overflow for large |diff|
    return p_mk.var(axis=0)


def rank_pairs_by_disagreement(scorer, candidates: list[tuple[np.ndarray, np.ndarray]]) -> list[int]:
    """Candidate indices, most disagreement first (ties keep candidate order)."""
    return np.argsort(-pair_disagreement(scorer, candidates), kind="stable").tolist()
