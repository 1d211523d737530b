"""Simulated teachers: B-Pref's models of irrational labellers (Lee et al. 2021, ``reward_model.get_label``).

A teacher sees both segments' true per-step rewards and answers ``left``, ``right``, ``equal`` or
``incomparable`` (our "skip": stored, never published as a preference). Parameters, as in B-Pref:

- β (``beta``): rationality. β ≤ 0 (or inf) answers deterministically by the larger (discounted) return;
  β > 0 samples P(right) = softmax(β·[R_left, R_right])[1]  (Bradley–Terry, B-Pref's "noisy": β = 1).
- γ (``gamma``): myopia; step t of L is weighted γ^(L-1-t), so later steps count more (B-Pref's "myopic": 0.9).
- ε_mistake: the answer is flipped with this probability (B-Pref's "mistake": 0.1).
- ε_skip: a pair is skipped when neither segment's return exceeds ε_skip · scale (B-Pref's "skip": 0.1).
- ε_equal: "equal" when |R_left − R_right| < ε_equal · scale (B-Pref's "equal": 0.1).

B-Pref scales the two thresholds by the mean episode return × segment/episode length, i.e. the expected
return of one segment; online we do not know that in advance, so ``scale`` is the running mean of |return|
over the segments this teacher has seen (≥ a small floor). Skip and equal compare undiscounted returns,
as B-Pref does. Exact ties (|ΔR| ≤ 1e-6) are always "equal": the oracle of issue 2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

TIE_TOLERANCE = 1e-6


@dataclass
class TeacherParams:
    beta: float = -1.0         # ≤ 0: perfectly rational; > 0: Bradley–Terry sampling with this β
    gamma: float = 1.0         # myopic discount on earlier steps
    eps_mistake: float = 0.0   # probability of flipping the answer
    eps_skip: float = 0.0      # skip when both returns < eps_skip·scale
    eps_equal: float = 0.0     # equal when |ΔR| < eps_equal·scale


# B-Pref's README teachers
PRESETS: dict[str, TeacherParams] = {
    "oracle": TeacherParams(),
    "noisy": TeacherParams(beta=1.0),
    "mistake": TeacherParams(eps_mistake=0.1),
    "skip": TeacherParams(eps_skip=0.1),
    "equal": TeacherParams(eps_equal=0.1),
    "myopic": TeacherParams(gamma=0.9),
}


def make_params(kind: str, **overrides) -> TeacherParams:
    """The preset ``kind`` with any non-None override applied; raises ValueError for an unknown kind."""
    if kind not in PRESETS:
        raise ValueError(f"unknown synthetic teacher {kind!r}: choose one of {', '.join(PRESETS)}")
    for name, value in overrides.items():
        if value is not None and not math.isfinite(value) and not (name == "beta" and value == math.inf):
            raise ValueError(f"teacher {name} must be finite, got {value}")
    return replace(PRESETS[kind], **{k: v for k, v in overrides.items() if v is not None})


class Teacher:
    """Answers pairs from true per-step rewards; see the module docstring."""

    def __init__(self, params: TeacherParams, rng: np.random.Generator | None = None, scale_floor: float = 0.1):
        if not 0.0 < params.gamma <= 1.0:
            raise ValueError(f"teacher gamma must be in (0, 1], got {params.gamma}")
        for name in ("eps_mistake", "eps_skip", "eps_equal"):
            if not 0.0 <= getattr(params, name) <= 1.0:
                raise ValueError(f"teacher {name} must be in [0, 1], got {getattr(params, name)}")
        self.params = params
        self.rng = rng or np.random.default_rng()
        self.scale_floor = scale_floor
        self._abs_return_sum = 0.0
        self._returns_seen = 0

    @property
    def scale(self) -> float:
        """Expected |return| of one segment (running mean), the unit of the skip/equal thresholds."""
        mean = self._abs_return_sum / self._returns_seen if self._returns_seen else 0.0
        return max(mean, self.scale_floor)

    def choose(self, rewards_left_t: np.ndarray, rewards_right_t: np.ndarray) -> str:
        p = self.params
        r_left = np.asarray(rewards_left_t, np.float64)
        r_right = np.asarray(rewards_right_t, np.float64)
        sum_left, sum_right = float(r_left.sum()), float(r_right.sum())
        self._abs_return_sum += abs(sum_left) + abs(sum_right)
        self._returns_seen += 2
        if p.eps_skip > 0 and max(sum_left, sum_right) <= p.eps_skip * self.scale:
            return "incomparable"
        if abs(sum_left - sum_right) <= TIE_TOLERANCE or abs(sum_left - sum_right) < p.eps_equal * self.scale:
            return "equal"
        disc_left = _discounted(r_left, p.gamma)
        disc_right = _discounted(r_right, p.gamma)
        if 0 < p.beta < math.inf:
            z = p.beta * (disc_right - disc_left)   # softmax over [left, right], entry of right
            prob_right = 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0
            right = bool(self.rng.random() < prob_right)
        else:
            if abs(disc_left - disc_right) <= TIE_TOLERANCE:   # myopic weighting made them equal
                return "equal"
            right = disc_right > disc_left
        if p.eps_mistake > 0 and self.rng.random() < p.eps_mistake:
            right = not right
        return "right" if right else "left"


def visible_rewards(rewards_t: np.ndarray) -> np.ndarray:
    """The rewards of the steps a clip shows the outcome of: a clip is the frames o_0 … o_{L−1} before each of its
    L steps, so step L−1's outcome is in o_L, which neither the person watching nor the reward model sees (the
    transition form scores the L−1 pairs of consecutive frames).  A teacher that counted it would order some
    clips by an event no one can see in them."""
    return np.asarray(rewards_t)[:-1]


def _discounted(rewards_t: np.ndarray, gamma: float) -> float:
    """Σ_t γ^(L-1-t) r_t (B-Pref's myopic teacher: earlier steps discounted more)."""
    if gamma == 1.0:
        return float(rewards_t.sum())
    length = len(rewards_t)
    weights = gamma ** np.arange(length - 1, -1, -1, dtype=np.float64)
    return float((weights * rewards_t).sum())
