"""An ensemble of reward networks (Christiano et al. 2017: 3 members), each on its own bootstrap resample,
with a shared held-out validation split and an L2 strength adapted per member so validation loss stays near
training loss.

Bootstrap in a stream: preferences arrive one by one, so instead of redrawing resamples we give each preference a
Poisson(1) count per member (Oza & Russell's online bagging; as the data grows this is the same distribution as a
bootstrap resample).  Counts and the validation split are drawn from ``(seed, seq)`` alone, so a restarted
service that replays the same preferences rebuilds exactly the same split and resamples.
"""
from __future__ import annotations

import json
import math

import numpy as np
import torch
from torch import nn

from common.models.reward_net import build_reward_net
from reward_service.reward_form import check_form, input_channels, net_input


def is_validation(seed: int, seq: int, val_fraction: float) -> bool:
    """Whether preference ``seq`` belongs to the held-out validation split (deterministic in (seed, seq))."""
    return bool(np.random.default_rng([seed, seq, 0]).random() < val_fraction)


def bootstrap_counts(seed: int, seq: int, n_members: int) -> np.ndarray:
    """How often preference ``seq`` appears in each member's bootstrap resample: Poisson(1) counts [M]."""
    return np.random.default_rng([seed, seq, 1]).poisson(1.0, size=n_members).astype(np.float32)


class RewardEnsemble(nn.Module):
    """``n_members`` independent reward networks of one architecture; all rebuildable from (arch, kwargs, M,
    form). ``form`` says how outputs become returns and step rewards (:mod:`reward_service.reward_form`)."""

    def __init__(self, arch: str, arch_kwargs: dict, n_members: int, seed: int = 0, form: str = "frame"):
        super().__init__()
        if n_members < 1:
            raise ValueError(f"reward.ensemble_size must be >= 1, got {n_members}")
        self.arch, self.arch_kwargs, self.form = arch, dict(arch_kwargs), check_form(form)
        if input_channels(form) != 3:   # two frames stacked; kept in arch_kwargs, so the blob rebuilds this net
            self.arch_kwargs.setdefault("in_channels", input_channels(form))
        members = []
        with torch.random.fork_rng(devices=[]):  # distinct, reproducible initialisations; caller's RNG untouched
            for m in range(n_members):
                torch.manual_seed(seed * 1000 + m)
                members.append(build_reward_net(arch, **self.arch_kwargs))
        self.members = nn.ModuleList(members)

    @property
    def n_members(self) -> int:
        return len(self.members)

    @property
    def frame_channels(self) -> int:
        """Channels of the frames the nets score: 3 (RGB), or 5 with env.event_memory's."""
        in_channels = int(self.arch_kwargs.get("in_channels", input_channels(self.form)))
        return in_channels // 2 if self.form == "transition" else in_channels

    def member_rewards(self, frames_nhwc: torch.Tensor, lengths: list[int] | None = None) -> torch.Tensor:
        """Raw per-frame rewards of every member -> [M, N]; ``lengths`` cut the frames into runs of consecutive
        frames (the transition form pairs each frame with the next one of its run; None = one run)."""
        return self.member_outputs(net_input(self.rows_read(frames_nhwc), lengths, self.form))

    def _band_rows(self, frames_nhwc) -> int:
        """The bottom rows the nets read where they read no others (the inventory net: Crafter's inventory band),
        for frames (numpy or torch [N,H,W,C]) at the nets' size or already cut to those rows; 0 otherwise: the
        nets read more, or resize frames of another size first, so their rows are not the band's."""
        member = self.members[0]
        rows, side = getattr(member, "rows_read", 0), getattr(member, "input_hw", 0)
        at_net_size = len(frames_nhwc.shape) == 4 and tuple(frames_nhwc.shape[1:3]) in ((side, side), (rows, side))
        return rows if rows and at_net_size else 0

    def rows_read(self, frames_nhwc):
        """The frames cut to the bottom rows the nets read where they read no others (:meth:`_band_rows`):
        pairing and scoring then move a quarter of the bytes. Other frames are left whole."""
        rows = self._band_rows(frames_nhwc)
        return frames_nhwc[:, -rows:] if rows else frames_nhwc

    def _changed_pairs(self, inputs_nhwc: torch.Tensor) -> torch.Tensor | None:
        """bool [N]: which pairs' read rows differ between their two frames; None where the nets do not pay a pair
        with equal rows exactly 0 (no ``still_zero``, more than the bottom rows read, frames to be resized)."""
        rows, channels = self._band_rows(inputs_nhwc), getattr(self.members[0], "in_channels", 0)
        if not (rows and getattr(self.members[0], "still_zero", False) and inputs_nhwc.shape[-1] == channels):
            return None
        seen = inputs_nhwc[:, -rows:]
        return (seen[..., :channels // 2] != seen[..., channels // 2:]).flatten(1).any(1)

    def member_outputs(self, inputs_nhwc: torch.Tensor) -> torch.Tensor:
        """Every member's output on net inputs (frames, or :func:`net_input`'s pairs) -> [M, N].

        Nets that read only the bottom rows with ``still_zero`` (r̂ = w·(h(o_t, o_{t+1}) − h(o_t, o_t)), the
        inventory net in the transition form) pay exactly 0 for a pair whose rows are equal in both frames, and
        such a pair adds nothing to any gradient: only the pairs whose rows changed are run (in Crafter about one
        step in eight changes an inventory cell)."""
        changed_n = self._changed_pairs(inputs_nhwc)
        if changed_n is None or bool(changed_n.all()):
            return torch.stack([member(inputs_nhwc) for member in self.members])
        index = changed_n.nonzero().view(-1)
        rewards_mn = torch.zeros((self.n_members, len(inputs_nhwc)), device=inputs_nhwc.device,
                                 dtype=self.members[0].head[-1].weight.dtype)
        if len(index):
            changed = inputs_nhwc[index]
            rewards_mn = rewards_mn.index_copy(1, index, torch.stack([member(changed) for member in self.members]))
        return rewards_mn

    def l2_penalty(self, member: int) -> torch.Tensor:
        """Σ w² over the member's weight matrices/kernels (biases and norm scales are not decayed)."""
        params = [p for name, p in self.members[member].named_parameters() if p.dim() > 1]
        return sum((p * p).sum() for p in params)

    def describe(self) -> dict[str, str]:
        """Metadata (str -> str) that rebuilds this ensemble with no config."""
        return {"arch": self.arch, "arch_kwargs": json.dumps(self.arch_kwargs, sort_keys=True),
                "ensemble_size": str(self.n_members), "form": self.form}


class AdaptiveL2:
    """Per-member L2 strength kept so that val loss / train loss ∈ [low, high] (Christiano et al.: 1.1–1.5).

    After each validation: ratio > high (overfitting) -> strength × factor; ratio < low -> strength ÷ factor.
    """

    def __init__(self, n_members: int, initial: float, low: float = 1.1, high: float = 1.5,
                 factor: float = 1.5, minimum: float = 1e-8, maximum: float = 1.0, enabled: bool = True):
        if not 0 < low <= high:
            raise ValueError(f"adaptive L2 needs 0 < low <= high, got {low}, {high}")
        self.strength = [float(initial)] * n_members
        self.low, self.high, self.factor = low, high, factor
        self.minimum, self.maximum, self.enabled = minimum, maximum, enabled

    def update(self, member: int, train_loss: float, val_loss: float) -> float:
        if self.enabled and math.isfinite(train_loss) and math.isfinite(val_loss) and train_loss > 0:
            ratio = val_loss / train_loss
            if ratio > self.high:
                self.strength[member] = min(self.strength[member] * self.factor, self.maximum)
            elif ratio < self.low:
                self.strength[member] = max(self.strength[member] / self.factor, self.minimum)
        return self.strength[member]
