"""Every loss of learner.losses against values computed by hand on tiny tensors, and KL signs."""
import math

import pytest
import torch

from learner import losses


def test_clipped_surrogate_hand_values():
    # ratios 1.5, 0.5, 1.1, 0.7 with advantages +1, +1, -2, -1 and ε = 0.2
    ratio = torch.tensor([[1.5, 0.5, 1.1, 0.7]])
    adv = torch.tensor([[1.0, 1.0, -2.0, -1.0]])
    logp_old = torch.tensor([[-1.0, -2.0, -0.5, -1.5]])
    logp_new = logp_old + ratio.log()
    # min(r·A, clip(r)·A): 1.5→min(1.5,1.2)=1.2; 0.5→min(0.5,0.8)=0.5; 1.1→min(-2.2,-2.2)=-2.2;
    # 0.7→min(-0.7,-0.8)=-0.8
    expected = -(1.2 + 0.5 - 2.2 - 0.8) / 4
    got = losses.clipped_surrogate_loss(logp_new, logp_old, adv, 0.2)
    assert float(got) == pytest.approx(expected, abs=1e-6)


def test_decoupled_surrogate_weights_each_step_by_proximal_over_behaviour():
    # π_old (proximal) centres the clip; w = π_prox/π_behaviour multiplies each step's clipped term
    ratio = torch.tensor([[1.5, 0.5, 1.1, 0.7]])
    adv = torch.tensor([[1.0, 1.0, -2.0, -1.0]])
    logp_prox = torch.tensor([[-1.0, -2.0, -0.5, -1.5]])
    weight = torch.tensor([[2.0, 0.5, 1.0, 0.25]])
    logp_behaviour = logp_prox - weight.log()
    logp_new = (logp_prox + ratio.log()).requires_grad_(True)
    # the same min terms as above (1.2, 0.5, -2.2, -0.8), each times its weight
    expected = -(2.0 * 1.2 + 0.5 * 0.5 + 1.0 * -2.2 + 0.25 * -0.8) / 4
    got = losses.clipped_surrogate_loss(logp_new, logp_prox, adv, 0.2, logp_behaviour)
    assert float(got.detach()) == pytest.approx(expected, abs=1e-6)
    got.backward()
    # the weight is a constant: step 0 is clipped (no gradient), step 1 gets -w·r·A/N = -(0.5·0.5·1)/4
    assert float(logp_new.grad[0, 0]) == 0.0
    assert float(logp_new.grad[0, 1]) == pytest.approx(-0.5 * 0.5 / 4, abs=1e-6)
    # on-policy (behaviour = proximal) it is the thesis' objective
    same = losses.clipped_surrogate_loss(logp_new.detach(), logp_prox, adv, 0.2, logp_prox)
    assert float(same) == pytest.approx(float(losses.clipped_surrogate_loss(logp_new.detach(), logp_prox, adv, 0.2)))


def test_surrogate_gradient_raises_logp_of_positive_advantage():
    logp_old = torch.tensor([[-1.0, -1.0]])
    logp_new = logp_old.clone().requires_grad_(True)
    losses.clipped_surrogate_loss(logp_new, logp_old, torch.tensor([[2.0, -1.0]]), 0.2).backward()
    # minimising: d/dlogp = -r·A/N, so gradient descent raises logp where A > 0 and lowers it where A < 0
    assert logp_new.grad[0, 0] < 0 < logp_new.grad[0, 1]


def test_entropy_bonus_hand_value():
    ent = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    assert float(losses.entropy_bonus_loss(ent, 0.01)) == pytest.approx(-0.025)


def _logp(*rows):
    return torch.tensor([[list(rows)]]).log()


def test_kl_loss_hand_value_direction_and_heads():
    p = {"a": _logp(0.5, 0.5), "b": _logp(0.9, 0.1)}
    q = {"a": _logp(0.25, 0.75), "b": _logp(0.5, 0.5)}
    kl_a = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    kl_b = 0.9 * math.log(0.9 / 0.5) + 0.1 * math.log(0.1 / 0.5)
    assert float(losses.kl_loss(p, q, 0.3)) == pytest.approx(0.3 * (kl_a + kl_b), rel=1e-5)
    # KL(π_ref ‖ π) is not symmetric: the reversed direction gives a different number
    reversed_kl = 0.25 * math.log(0.25 / 0.5) + 0.75 * math.log(0.75 / 0.5)
    assert float(losses.kl_loss({"a": q["a"]}, {"a": p["a"]}, 1.0)) == pytest.approx(reversed_kl, rel=1e-5)
    assert abs(reversed_kl - kl_a) > 1e-3


def test_kl_loss_gradient_only_through_new_policy():
    ref_logits = torch.tensor([[[0.3, -0.2, 1.0]]], requires_grad=True)
    new_logits = torch.tensor([[[1.0, 0.0, -1.0]]], requires_grad=True)
    loss = losses.kl_loss({"a": ref_logits.log_softmax(-1)}, {"a": new_logits.log_softmax(-1)}, 1.0)
    loss.backward()
    assert ref_logits.grad is None and new_logits.grad.abs().sum() > 0


@pytest.mark.parametrize("which", ["prior", "clone"])
def test_kl_terms_decrease_when_minimised(which):
    torch.manual_seed(0)
    ref = {"buttons": torch.randn(2, 3, 5).log_softmax(-1), "camera": torch.randn(2, 3, 4).log_softmax(-1)}
    logits = {h: torch.randn_like(v).requires_grad_(True) for h, v in ref.items()}
    coef = 0.2 if which == "prior" else 1.0
    optim = torch.optim.SGD(list(logits.values()), lr=1.0 / coef)
    values = []
    for _ in range(50):
        new = {h: v.log_softmax(-1) for h, v in logits.items()}
        if which == "prior":
            loss = losses.kl_loss(ref, new, coef)
        else:
            zero = torch.zeros(2, 3)
            loss, _ = losses.aux_joint_loss(zero, zero, ref, new, 1.0)
        values.append(float(loss.detach()))
        optim.zero_grad()
        loss.backward()
        optim.step()
    assert values[-1] < 0.1 * values[0]
    assert all(b <= a + 1e-7 for a, b in zip(values, values[1:]))


def test_clipped_value_loss_hand_values():
    v_old = torch.tensor([[0.0, 0.0, 1.0]])
    v_new = torch.tensor([[1.0, 0.1, 0.5]])
    target = torch.tensor([[2.0, -1.0, 0.0]])
    # step 0: clipped V = 0 + clip(1, -.2, .2) = 0.2 → (0.2-2)² = 3.24 vs unclipped (1-2)² = 1 → 3.24
    # step 1: diff 0.1 inside the clip → both (0.1+1)² = 1.21
    # step 2: clipped V = 1 + clip(-0.5) = 0.8 → 0.64 vs unclipped 0.25 → 0.64
    expected = 0.5 * (3.24 + 1.21 + 0.64) / 3
    assert float(losses.clipped_value_loss(v_new, v_old, target, 0.2)) == pytest.approx(expected, abs=1e-6)
    # unclipped larger: V_old = 1.9 near the target, V moved far away: clipped (1.7-2)²=.09, unclipped (1-2)²=1
    got = losses.clipped_value_loss(torch.tensor([[1.0]]), torch.tensor([[1.9]]), torch.tensor([[2.0]]), 0.2)
    assert float(got) == pytest.approx(0.5 * 1.0)
    # clip off: plain ½·MSE
    assert float(losses.clipped_value_loss(v_new, v_old, target, 0.0)) == pytest.approx(
        0.5 * (1.0 + 1.21 + 0.25) / 3, abs=1e-6)


def test_aux_joint_loss_hand_value():
    aux_v = torch.tensor([[1.0, 3.0]])
    target = torch.tensor([[0.0, 1.0]])
    before = {"action": _logp(0.5, 0.5).expand(1, 2, 2)}
    new = {"action": _logp(0.8, 0.2).expand(1, 2, 2)}
    kl = 0.5 * math.log(0.5 / 0.8) + 0.5 * math.log(0.5 / 0.2)
    loss, parts = losses.aux_joint_loss(aux_v, target, before, new, 2.0)
    assert float(parts["aux_value"]) == pytest.approx(0.5 * (1 + 4) / 2)
    assert float(parts["aux_kl"]) == pytest.approx(kl, rel=1e-5)
    assert float(loss) == pytest.approx(1.25 + 2.0 * kl, rel=1e-5)
