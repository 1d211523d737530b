"""Generalised Advantage Estimation (Schulman et al. 2016) over batches of whole chunks.

Thesis §3.3.1 computes Â and V̂_targ "with GAE"; table 3.2 gives γ = 0.99, λ = 0.95.

Episode ends come from the ``first`` flags only: step t is the last step of its episode when the step
after it starts a new one, i.e. ``done_t = first_{t+1}`` (for the chunk's last step, ``next_first``).
At a done step we neither bootstrap from the next value (it belongs to the next episode) nor carry
the advantage across. Time-limit truncations are treated as terminal, as in the thesis (Crafter's
10 000-step limit is rarely reached).

A batch may hold several consecutive chunks of one stream (``actor.chunk_len`` shorter than a rollout):
``successor_b`` then links each to the next, and the λ-recursion runs on across the boundary as if the stream's
chunks were one (PPG computes GAE over each env's whole rollout), instead of restarting at every chunk end.
"""
from __future__ import annotations

import torch


def dones_from_first(first_bt: torch.Tensor, next_first_b: torch.Tensor) -> torch.Tensor:
    """done_t = first_{t+1} -> bool [B,T]."""
    return torch.cat([first_bt[:, 1:], next_first_b[:, None]], dim=1).bool()


def successors(streams: list[str], seqs: list[int]) -> torch.Tensor:
    """For chunks given by stream and sequence number: the index of the chunk that directly follows each one in
    its stream (seq + 1), or −1 where that chunk is not in the batch."""
    where = {(stream, seq): i for i, (stream, seq) in enumerate(zip(streams, seqs))}
    return torch.tensor([where.get((stream, seq + 1), -1) for stream, seq in zip(streams, seqs)], dtype=torch.long)


@torch.no_grad()
def gae_advantages(reward_bt: torch.Tensor, value_bt: torch.Tensor, next_value_b: torch.Tensor,
                   done_bt: torch.Tensor, gamma: float, lam: float,
                   successor_b: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (advantage_bt, value_target_bt), value_target = advantage + value (the λ-return).

    δ_t = r_t + γ·V(s_{t+1})·(1 − done_t) − V(s_t);   Â_t = δ_t + γλ·(1 − done_t)·Â_{t+1}, where for a chunk's
    last step Â_{t+1} is its successor's Â_0 (``successor_b``), else 0. V(s_{t+1}) there is ``next_value_b``.
    """
    reward_bt = reward_bt.float()
    value_bt = value_bt.float()
    not_done_bt = (~done_bt.bool()).float()
    next_values_bt = torch.cat([value_bt[:, 1:], next_value_b.float()[:, None]], dim=1)
    delta_bt = reward_bt + gamma * next_values_bt * not_done_bt - value_bt
    n = delta_bt.shape[0]
    successor_b = torch.full((n,), -1, dtype=torch.long) if successor_b is None else successor_b.long()
    # depth: chunks after this one in its run within the batch; a run's last chunk (depth 0) goes first
    depth_b = torch.zeros(n, dtype=torch.long)
    for _ in range(n):
        linked = successor_b >= 0
        deeper = torch.where(linked, depth_b[successor_b.clamp(min=0)] + 1, torch.zeros_like(depth_b))
        if torch.equal(deeper, depth_b):
            break
        depth_b = deeper
    else:
        raise ValueError("gae_advantages: successor links form a cycle")
    advantage_bt = torch.zeros_like(delta_bt)
    for depth in range(int(depth_b.max()) + 1 if n else 0):
        rows = torch.nonzero(depth_b == depth).view(-1)
        succ = successor_b[rows]
        running_b = torch.where(succ >= 0, advantage_bt[succ.clamp(min=0), 0], torch.zeros(len(rows)))
        for t in range(delta_bt.shape[1] - 1, -1, -1):
            running_b = delta_bt[rows, t] + gamma * lam * not_done_bt[rows, t] * running_b
            advantage_bt[rows, t] = running_b
    return advantage_bt, advantage_bt + value_bt
