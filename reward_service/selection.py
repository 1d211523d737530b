"""Active pair selection by ensemble disagreement (Christiano et al. 2017, §2.2.4).

For each candidate pair (σ1, σ2) every member m predicts P_m(σ1 ≻ σ2) = sigmoid(R1_m − R2_m) (eq. 3.10, from the
member's raw returns, the scale it was trained on); pairs whose members disagree most — the largest variance of
P_m across members — are the most informative to label.  The preference service draws 10× more candidates than
it needs and serves the top of this ranking (``preference.selection = disagreement``).
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from reward_service.reward_form import FRAME_CHANNELS


def _check_segment(what: str, seg) -> np.ndarray:
    if not isinstance(seg, np.ndarray) or seg.dtype != np.uint8 or seg.ndim != 4 or seg.shape[-1] not in FRAME_CHANNELS:
        raise ValueError(f"{what}: segments must be uint8 [L,H,W,3 or 5], got "
                         f"{getattr(seg, 'dtype', type(seg))} {getattr(seg, 'shape', '')}")
    return seg


def disagreement(returns_a_mk: np.ndarray, returns_b_mk: np.ndarray) -> np.ndarray:
    """Variance across members m of P_m(σ1 ≻ σ2) = sigmoid(R1_m − R2_m) (eq. 3.10) -> float64 [K]."""
    p_mk = 0.5 * (1.0 + np.tanh(0.5 * (returns_a_mk - returns_b_mk)))  # sigmoid, without overflow for large |diff|
    return p_mk.var(axis=0)


class DisagreementRanker:
    """The preference service's ranker for one set of reward weights: candidate pairs of segment ids, most
    disagreement first. Each segment is read and scored once: its member returns are kept by id while these
    weights are in use (the service makes a new ranker when new weights arrive), so the segments that wait
    unpaired across rankings, and one drawn into several candidates, are not scored again."""

    def __init__(self, scorer):
        self.scorer = scorer   # reward_service.scoring.RewardScorer
        self.returns_by_id: dict[str, np.ndarray] = {}   # segment id -> member returns [M]
        self.segments_scored = 0

    def pair_disagreement(self, candidates: Sequence[tuple[str, str]],
                          frames_of: Callable[[str], np.ndarray]) -> np.ndarray:
        """Variance across members of P(σ1 ≻ σ2) for each candidate -> float64 [K]; ``frames_of(id)``: a
        segment's uint8 frames [L,H,W,C] (lengths may differ), read only for ids not scored before, all of them
        through the networks in one batched pass."""
        if not candidates:
            return np.zeros(0)
        new_ids = list(dict.fromkeys(sid for pair in candidates for sid in pair if sid not in self.returns_by_id))
        if new_ids:
            segments = [_check_segment(f"segment {sid}", frames_of(sid)) for sid in new_ids]
            returns_ms = self.scorer.member_segment_returns(segments)   # R in the ensemble's form (reward_form)
            for k, sid in enumerate(new_ids):
                self.returns_by_id[sid] = returns_ms[:, k]
            self.segments_scored += len(new_ids)
        returns_a_mk = np.stack([self.returns_by_id[a] for a, _ in candidates], 1)
        returns_b_mk = np.stack([self.returns_by_id[b] for _, b in candidates], 1)
        return disagreement(returns_a_mk, returns_b_mk)

    def __call__(self, candidates: Sequence[tuple[str, str]], frames_of: Callable[[str], np.ndarray]) -> list[int]:
        """Candidate indices, most disagreement first (ties keep candidate order)."""
        return np.argsort(-self.pair_disagreement(candidates, frames_of), kind="stable").tolist()
