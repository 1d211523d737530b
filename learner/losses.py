"""Every PPG loss of thesis §3.3 as a pure function on tensors; each returns a scalar to MINIMISE.

Shapes: per-step tensors are ``[B,T]`` (whole chunks), log-prob dicts are ``{head: [B,T,n]}`` as in
``common.models.policy_api``. Means are over all B·T steps.

Sign conventions are the point of this module. The thesis writes the policy objective (eq. 3.4) as
``L = −min(...) − β_s·S[π] − λ·KL(π_old ‖ π)`` and its code minimises exactly that, i.e. it *maximises*
the KL to the prior (vpt-notes §3.7 bug 4). Here the KL terms are ADDED, so minimising pulls π
towards the reference distribution.
"""
from __future__ import annotations

import torch

from common.models.policy_api import kl_divergence


def clipped_surrogate_loss(logp_new_bt: torch.Tensor, logp_old_bt: torch.Tensor,
                           advantage_bt: torch.Tensor, clip_eps: float,
                           logp_behaviour_bt: torch.Tensor | None = None) -> torch.Tensor:
    """−E[w·min(r·Â, clip(r, 1−ε, 1+ε)·Â)] with r = exp(log π − log π_old)  (eq. 3.1–3.3, first term of 3.4).

    ``logp_behaviour_bt`` None: w = 1 and π_old is the policy that acted (the thesis). Given: the decoupled
    objective of Hilton et al. (2021, "Batch size-invariance for policy optimization", eq. 2): π_old is the
    *proximal* policy (the learner's policy when the policy phase starts), which centres the clip, and
    w = π_old/π_behaviour is the importance weight, a constant, that corrects for the actors having acted with
    an older version (asynchronous actors run one batch ahead). On-policy both forms are the same.
    """
    ratio_bt = torch.exp(logp_new_bt - logp_old_bt)                                  # eq. 3.1
    unclipped_bt = ratio_bt * advantage_bt                                           # eq. 3.2
    clipped_bt = torch.clamp(ratio_bt, 1.0 - clip_eps, 1.0 + clip_eps) * advantage_bt  # eq. 3.3
    surrogate_bt = torch.min(unclipped_bt, clipped_bt)
    if logp_behaviour_bt is not None:
        surrogate_bt = torch.exp(logp_old_bt - logp_behaviour_bt).detach() * surrogate_bt
    return -surrogate_bt.mean()


def entropy_bonus_loss(entropy_bt: torch.Tensor, beta_s: float) -> torch.Tensor:
    """−β_s·E[S[π]]  (eq. 3.4, second term): minimising it raises the entropy."""
    return -beta_s * entropy_bt.mean()


def kl_loss(logp_reference: dict[str, torch.Tensor], logp_new: dict[str, torch.Tensor],
            coef: float) -> torch.Tensor:
    """coef·E[KL(π_ref ‖ π)], expectation under the fixed reference, gradient only through π.

    Policy phase: π_ref = π_prior (the policy training started from), coef = λ (eq. 3.4's third term
    with the sign corrected). Aux phase: π_ref = π before the aux phase, coef = β_clone (eq. 2.3).
    """
    reference = {head: lp.detach() for head, lp in logp_reference.items()}
    return coef * kl_divergence(reference, logp_new).mean()


def clipped_value_loss(value_new_bt: torch.Tensor, value_old_bt: torch.Tensor,
                       value_target_bt: torch.Tensor, clip_eps: float) -> torch.Tensor:
    """½·E[max((V − V̂_targ)², (V_clipped − V̂_targ)²)] with V_clipped = V_old + clip(V − V_old, −ε, ε).

    Eq. 3.5 as printed, V_clipped = V_old + clip·(V − V_old), multiplies by the clip constant instead of
    clipping the difference; that is not the PPO2 value clipping the thesis' code implements, so we use
    the standard form. Eq. 3.6–3.8: the loss is the max of the clipped and unclipped squared errors.
    The ½ follows eq. 2.2. ``clip_eps <= 0`` turns clipping off (plain ½·MSE).
    """
    unclipped_bt = (value_new_bt - value_target_bt) ** 2                              # eq. 3.7
    if clip_eps <= 0:
        return 0.5 * unclipped_bt.mean()
    value_clipped_bt = value_old_bt + torch.clamp(value_new_bt - value_old_bt, -clip_eps, clip_eps)
    clipped_bt = (value_clipped_bt - value_target_bt) ** 2                            # eq. 3.6
    return 0.5 * torch.max(unclipped_bt, clipped_bt).mean()                           # eq. 3.8


def aux_value_loss(aux_value_bt: torch.Tensor, value_target_bt: torch.Tensor) -> torch.Tensor:
    """L_aux = ½·E[(V_θπ(s_t) − V̂_targ)²]  (eq. 2.4): the policy network's own value head."""
    return 0.5 * ((aux_value_bt - value_target_bt) ** 2).mean()


def aux_joint_loss(aux_value_bt: torch.Tensor, value_target_bt: torch.Tensor,
                   logp_before_aux: dict[str, torch.Tensor], logp_new: dict[str, torch.Tensor],
                   beta_clone: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_joint = L_aux + β_clone·E[KL(π_before_aux ‖ π)]  (eq. 2.3); returns (loss, its parts unscaled)."""
    value_part = aux_value_loss(aux_value_bt, value_target_bt)
    kl_part = kl_loss(logp_before_aux, logp_new, 1.0)
    return value_part + beta_clone * kl_part, {"aux_value": value_part.detach(), "aux_kl": kl_part.detach()}
