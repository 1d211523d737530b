"""Reward normalisation over recent segments.

Bradley–Terry fixes rewards only up to an additive constant (and the scale only through the data), so raw
outputs drift and, in the thesis, sat mostly below zero (fig. 4.2).  We standardise each member on frames from
the most recent segments, average the members' z-scores, and rescale that mean to ``target_std``:

    z_m = (r_m − mean_m) / std_m,   r = target_std · (Σ_m z_m / M) / std_ens

where ``std_ens`` is the std of the averaged z-scores on the same frames.  On those frames the result has
mean 0 and std ``target_std`` (Christiano et al. normalise to a fixed std).  Rewards of events (``reward.form =
transition``) are centred on the median instead (``fit(..., centre="median")``): most steps are ones in which
nothing happens, and they then pay 0, as in the env's own reward, rather than a small negative amount on every
step that would pay a policy for ending its episodes.  The statistics travel with the
weights, so every consumer turns raw outputs into the same rewards.
"""
from __future__ import annotations

import json
import math

import numpy as np
import torch

_MIN_STD = 1e-6
MAX_TARGET_STD = 1e3   # a normaliser received with weights may not scale rewards beyond this (a forged ×1e300)


class RewardNormaliser:
    def __init__(self, n_members: int, target_std: float = 1.0):
        if target_std <= 0:
            raise ValueError(f"reward.norm_target_std must be > 0, got {target_std}")
        self.mean_m = np.zeros(n_members, np.float64)
        self.std_m = np.ones(n_members, np.float64)
        self.std_ens = 1.0
        self.disagreement_mean = 0.0   # mean over the fit's frames of the members' std of z (the penalty's centre)
        self.target_std = float(target_std)
        self.n_fit = 0  # frames the statistics were computed on (0 = identity normalisation)

    def fit(self, member_rewards_mn: np.ndarray | torch.Tensor, centre: str = "mean") -> None:
        """Set the statistics from raw member rewards [M, N] on recent frames; ``centre``: mean | median (what
        each member's z-score subtracts; kept as ``mean_m``)."""
        r = np.asarray(member_rewards_mn, np.float64)
        if r.ndim != 2 or r.shape[0] != len(self.mean_m) or r.shape[1] < 2:
            raise ValueError(f"normaliser fit expects [{len(self.mean_m)}, N>=2] rewards, got {r.shape}")
        if centre not in ("mean", "median"):
            raise ValueError(f"normaliser centre: expected mean|median, got {centre!r}")
        self.mean_m = np.median(r, axis=1) if centre == "median" else r.mean(axis=1)
        self.std_m = np.maximum(r.std(axis=1), _MIN_STD)
        z_mn = self._z(r)
        self.std_ens = max(float(z_mn.mean(axis=0).std()), _MIN_STD)
        self.disagreement_mean = float(z_mn.std(axis=0).mean())
        self.n_fit = r.shape[1]

    def _z(self, r_mn):
        return (r_mn - self.mean_m[:, None]) / self.std_m[:, None]

    def apply(self, member_rewards_mn: torch.Tensor, disagreement_coef: float = 0.0) -> torch.Tensor:
        """Normalised ensemble reward [N] from raw member rewards [M, N] (torch, any device).

        ``disagreement_coef`` κ > 0 pays less where the members disagree more than usual: r = target_std ·
        (mean_m z_m − κ·(std_m z_m − d̄)) / std_ens, d̄ the mean disagreement on the fit's frames. States the labels
        did not pin down (where a policy would exploit the model) are worth less, while the recent frames keep mean
        0: an uncentred penalty would make every step cost and pay a policy for ending its episodes. κ = 0 is the
        plain mean."""
        mean = torch.as_tensor(self.mean_m, dtype=member_rewards_mn.dtype, device=member_rewards_mn.device)
        std = torch.as_tensor(self.std_m, dtype=member_rewards_mn.dtype, device=member_rewards_mn.device)
        z_mn = (member_rewards_mn - mean[:, None]) / std[:, None]
        ens_n = z_mn.mean(dim=0)
        if disagreement_coef > 0:
            ens_n = ens_n - disagreement_coef * (z_mn.std(dim=0, unbiased=False) - self.disagreement_mean)
        return ens_n * (self.target_std / self.std_ens)

    def to_json(self) -> str:
        return json.dumps({"mean": self.mean_m.tolist(), "std": self.std_m.tolist(), "std_ens": self.std_ens,
                           "disagreement_mean": self.disagreement_mean, "target_std": self.target_std,
                           "n_fit": self.n_fit})

    @classmethod
    def from_json(cls, text: str, n_members: int) -> "RewardNormaliser":
        """Stats received with reward weights: finite, stds ≥ the fit's floor, ``0 < target_std ≤ MAX_TARGET_STD``
        (else ValueError), so a received normaliser can never turn rewards into NaN or ±1e300."""
        data = json.loads(text)
        target_std = float(data["target_std"])
        if not (math.isfinite(target_std) and 0 < target_std <= MAX_TARGET_STD):
            raise ValueError(f"normalisation target_std {target_std} outside (0, {MAX_TARGET_STD:g}]")
        out = cls(n_members, target_std)
        mean, std = np.asarray(data["mean"], np.float64), np.asarray(data["std"], np.float64)
        if mean.shape != (n_members,) or std.shape != (n_members,):
            raise ValueError(f"normalisation stats for {n_members} members expected, got {mean.shape}/{std.shape}")
        std_ens = float(data["std_ens"])
        disagreement_mean = float(data.get("disagreement_mean", 0.0))   # weights from before it was kept: 0
        values = [*mean, *std, std_ens, disagreement_mean]
        if not all(math.isfinite(v) for v in values) or (std < _MIN_STD).any() or std_ens < _MIN_STD:
            raise ValueError(f"normalisation stats must be finite with positive stds (>= {_MIN_STD:g})")
        if disagreement_mean < 0:
            raise ValueError(f"normalisation disagreement_mean must be >= 0, got {disagreement_mean}")
        out.mean_m, out.std_m, out.std_ens, out.n_fit = mean, std, std_ens, int(data["n_fit"])
        out.disagreement_mean = disagreement_mean
        return out
