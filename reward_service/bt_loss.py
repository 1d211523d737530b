"""The Bradley–Terry preference loss of the thesis (eq. 3.9–3.11), numerically stable, with random response.

Eq. 3.10/3.11 give P̂(σ1 ≻ σ2) = exp R1 / (exp R1 + exp R2) with R = Σ_t r̂(o_t) over a segment
(or φ(last) − φ(first) with ``reward.form=potential``: :mod:`reward_service.reward_form`).  Written as a
softmax of segment sums it overflows for long segments (the thesis' code did exactly that, vpt-notes §3.4), so we
use log P̂(σ1 ≻ σ2) = R1 − logsumexp(R1, R2) = logsigmoid(R1 − R2).

Random response (Christiano et al. 2017): the labeller answers uniformly at random with probability ε, so
P(σ1 ≻ σ2) = ε/2 + (1 − ε)·P̂_BT(σ1 ≻ σ2), and in log space
log P = logaddexp(log(ε/2), log(1 − ε) + logsigmoid(R1 − R2)), which is finite for any R1 − R2.

Eq. 3.9: loss = −(μ(1) log P(σ1 ≻ σ2) + μ(2) log P(σ2 ≻ σ1)), with μ = (1, 0) for "left", (0, 1) for "right",
(½, ½) for "equal"; "incomparable" is never a training sample (the preference service does not send it).

Label smoothing (``reward.label_smoothing`` = s): μ → (1 − s)·μ + s/2.  A deterministic teacher (the oracle)
orders every pair it can tell apart with certainty, so any kind of pair the net can separate — a clip with an
achievement against one with nothing, or with a health point lost — has its loss minimised only as R1 − R2 → ∞,
and the margin a kind reaches grows with how often it is sampled, not with how much reward its events carry.
With s > ε the optimum is finite: P(σ1 ≻ σ2) = 1 − s/2, i.e. R1 − R2 = logit((1 − s/2 − ε/2) / (1 − ε)), the
same for every kind, so a frequent kind of comparison no longer outweighs a rare one.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def preference_log_probs(return_a: torch.Tensor, return_b: torch.Tensor,
                         random_response: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """(log P(a ≻ b), log P(b ≻ a)) under Bradley–Terry with an ε random-response floor (eq. 3.10/3.11)."""
    if not 0.0 <= random_response < 1.0:
        raise ValueError(f"random_response must be in [0, 1), got {random_response}")
    diff = return_a - return_b
    log_bt_a, log_bt_b = F.logsigmoid(diff), F.logsigmoid(-diff)
    if random_response == 0.0:
        return log_bt_a, log_bt_b
    log_floor = torch.full_like(diff, math.log(random_response / 2))
    log_keep = math.log1p(-random_response)
    return (torch.logaddexp(log_floor, log_keep + log_bt_a),
            torch.logaddexp(log_floor, log_keep + log_bt_b))


def preference_prob(return_a: torch.Tensor, return_b: torch.Tensor, random_response: float = 0.0) -> torch.Tensor:
    """P(a ≻ b) (eq. 3.10), optionally with the random-response floor."""
    return preference_log_probs(return_a, return_b, random_response)[0].exp()


def bradley_terry_loss(return_a: torch.Tensor, return_b: torch.Tensor, mu_a: torch.Tensor,
                       random_response: float = 0.1, label_smoothing: float = 0.0) -> torch.Tensor:
    """Per-pair cross-entropy of eq. 3.9 ([B]); ``mu_a`` = μ(1) ∈ [0, 1] (1 = a preferred, ½ = equal), smoothed
    towards ½ by ``label_smoothing``."""
    if not 0.0 <= label_smoothing < 1.0:
        raise ValueError(f"label_smoothing must be in [0, 1), got {label_smoothing}")
    log_p_a, log_p_b = preference_log_probs(return_a, return_b, random_response)
    mu_a = (1.0 - label_smoothing) * mu_a + label_smoothing / 2
    return -(mu_a * log_p_a + (1.0 - mu_a) * log_p_b)

