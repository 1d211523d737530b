"""Generalised Advantage Estimation (Schulman et al. 2016) over batches of whole chunks.

Thesis §3.3.1 computes Â and V̂_targ "with GAE"; table 3.2 gives γ = 0.99, λ = 0.95.

Episode ends come from the ``first`` flags only: step t is the last step of its episode when the step
after it starts a new one, i.e. ``done_t = first_{t+1}`` (for the chunk's last step, ``next_first``).
At a done step we neither bootstrap from the next value (it belongs to the next episode) nor carry
the advantage across. Time-limit truncations are treated as terminal, as in the thesis (Crafter's
10 000-step limit is rarely reached).
"""
from __future__ import annotations

import torch


def dones_from_first(first_bt: torch.Tensor, next_first_b: torch.Tensor) -> torch.Tensor:
    """done_t = first_{t+1} -> bool [B,T]."""
    return torch.cat([first_bt[:, 1:], next_first_b[:, None]], dim=1).bool()


@torch.no_grad()
def gae_advantages(reward_bt: torch.Tensor, value_bt: torch.Tensor, next_value_b: torch.Tensor,
                   done_bt: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (advantage_bt, value_target_bt), value_target = advantage + value (the λ-return).

    δ_t = r_t + γ·V(s_{t+1})·(1 − done_t) − V(s_t);   Â_t = δ_t + γλ·(1 − done_t)·Â_{t+1}.
    """
    reward_bt = reward_bt.float()
    value_bt = value_bt.float()
    not_done_bt = (~done_bt.bool()).float()
    next_values_bt = torch.cat([value_bt[:, 1:], next_value_b.float()[:, None]], dim=1)
    delta_bt = reward_bt + gamma * next_values_bt * not_done_bt - value_bt
    advantage_bt = torch.zeros_like(delta_bt)
    running_b = torch.zeros_like(delta_bt[:, 0])
    for t in range(delta_bt.shape[1] - 1, -1, -1):
        running_b = delta_bt[:, t] + gamma * lam * not_done_bt[:, t] * running_b
        advantage_bt[:, t] = running_b
    return advantage_bt, advantage_bt + value_bt
