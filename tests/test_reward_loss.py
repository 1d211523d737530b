"""The Bradley–Terry loss (thesis eq. 3.9–3.11) against hand-computed values, incl. "equal" and random response."""
import math

import pytest
import torch

from reward_service.bt_loss import bradley_terry_loss, preference_log_probs, preference_prob
import numpy as np

from reward_service.reward_form import input_channels, net_input, segment_returns, step_rewards


def t(*values):
    return torch.tensor(values, dtype=torch.float64)


# R_a = 2, R_b = 1:  P̂(a ≻ b) = e²/(e² + e¹) = σ(1) = 0.7310585786
# with ε = 0.1:       P(a ≻ b) = 0.05 + 0.9 · 0.7310585786 = 0.7079527208
@pytest.mark.parametrize("mu, eps, expected", [
    (1.0, 0.0, 0.3132616875),   # −log σ(1)
    (0.0, 0.0, 1.3132616875),   # −log σ(−1)
    (0.5, 0.0, 0.8132616875),   # "equal": −(½ log σ(1) + ½ log σ(−1))
    (1.0, 0.1, 0.3453779661),   # −log 0.7079527208
    (0.0, 0.1, 1.2308395746),   # −log 0.2920472792
    (0.5, 0.1, 0.7881087704),   # −(½ log 0.7079527208 + ½ log 0.2920472792)
])
def test_loss_matches_hand_computed(mu, eps, expected):
    loss = bradley_terry_loss(t(2.0), t(1.0), t(mu), random_response=eps)
    assert loss.item() == pytest.approx(expected, abs=1e-9)


def test_probabilities_follow_eq_3_10_and_3_11():
    ra, rb = t(0.3, -1.0, 5.0), t(1.2, -1.0, 2.0)
    p_a = preference_prob(ra, rb)
    expected = torch.exp(ra) / (torch.exp(ra) + torch.exp(rb))
    assert torch.allclose(p_a, expected, atol=1e-12)
    log_a, log_b = preference_log_probs(ra, rb, random_response=0.1)
    assert torch.allclose(log_a.exp() + log_b.exp(), torch.ones(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(log_a.exp(), 0.05 + 0.9 * expected, atol=1e-12)


def test_stable_for_huge_segment_sums():
    """Sums of 50 per-frame rewards can be large; the naive exp/(exp+exp) of the thesis' code gives NaN."""
    ra = torch.tensor([1000.0, -1000.0], dtype=torch.float32, requires_grad=True)
    rb = torch.tensor([-1000.0, 1000.0], dtype=torch.float32)
    naive = torch.exp(ra) / (torch.exp(ra) + torch.exp(rb))
    assert torch.isnan(naive).any()
    loss = bradley_terry_loss(ra, rb, torch.tensor([0.0, 0.0]), random_response=0.1)
    # label contradicts a confident model: the random-response floor caps the loss at −log(ε/2)
    assert loss[0].item() == pytest.approx(-math.log(0.05), rel=1e-6)
    assert loss[1].item() == pytest.approx(-math.log(0.95), rel=1e-6)
    loss.sum().backward()
    assert torch.isfinite(ra.grad).all()
    no_floor = bradley_terry_loss(ra.detach(), rb, torch.tensor([0.0, 0.0]), random_response=0.0)
    assert torch.isfinite(no_floor).all() and no_floor[0].item() == pytest.approx(2000.0)


def test_equal_label_pulls_returns_together():
    ra = torch.tensor([3.0], requires_grad=True)
    rb = torch.tensor([1.0], requires_grad=True)
    bradley_terry_loss(ra, rb, torch.tensor([0.5])).sum().backward()
    assert ra.grad.item() > 0 > rb.grad.item()          # descent lowers R_a, raises R_b
    ra2 = torch.tensor([2.0], requires_grad=True)
    bradley_terry_loss(ra2, torch.tensor([2.0]), torch.tensor([0.5])).sum().backward()
    assert ra2.grad.item() == pytest.approx(0.0, abs=1e-7)  # at equality the gradient vanishes


def test_random_response_out_of_range_rejected():
    with pytest.raises(ValueError, match="random_response"):
        bradley_terry_loss(t(1.0), t(0.0), t(1.0), random_response=1.0)


def test_segment_returns_per_form():
    rewards_mn = torch.tensor([[1.0, 2.0, 3.0, 10.0, 20.0, 0.5],
                               [0.0, 0.0, 1.0, -1.0, 1.0, 4.0]])    # two members; segments of 3, 2, 1 frames
    assert segment_returns(rewards_mn, [3, 2, 1], "frame").tolist() == [[6.0, 30.0, 0.5], [1.0, 0.0, 4.0]]
    # potential: what changed from the first frame to the last (a one-frame segment: nothing)
    assert segment_returns(rewards_mn, [3, 2, 1], "potential").tolist() == [[2.0, 10.0, 0.0], [1.0, 2.0, 0.0]]
    # transition: output n is g(o_n, o_{n+1}); a segment's last frame has no next one and is left out
    assert segment_returns(rewards_mn, [3, 2, 1], "transition").tolist() == [[3.0, 10.0, 0.0], [0.0, -1.0, 0.0]]
    with pytest.raises(ValueError, match="lengths"):
        segment_returns(rewards_mn, [3, 2], "frame")
    with pytest.raises(ValueError, match="form"):
        segment_returns(rewards_mn, [3, 2, 1], "delta")


def test_potential_step_rewards_telescope_to_the_segment_return_and_stop_at_episode_ends():
    phi_mt1 = torch.tensor([[0.0, 1.0, 1.0, 3.0, -2.0]])          # o_0 … o_4: four steps
    no_cut = torch.zeros(4, dtype=torch.bool)
    steps = step_rewards(phi_mt1, no_cut, "potential")
    assert steps.tolist() == [[1.0, 0.0, 2.0, -5.0]]
    assert steps.sum() == segment_returns(phi_mt1, [5], "potential").sum()     # Σ_t φ(o_{t+1}) − φ(o_t) telescopes
    cut = torch.tensor([False, False, True, False])                  # o_3 is a reset frame: no reward for step 2
    assert step_rewards(phi_mt1, cut, "potential").tolist() == [[1.0, 0.0, 0.0, -5.0]]
    assert step_rewards(phi_mt1, cut, "frame").tolist() == [[0.0, 1.0, 1.0, 3.0]]   # f(o_t), t < T
    # potential-state: φ of the state reached; at the cut the episode's own last frame, not the reset frame
    assert step_rewards(phi_mt1, cut, "potential-state").tolist() == [[1.0, 1.0, 1.0, -2.0]]
    assert segment_returns(phi_mt1, [5], "potential-state").tolist() == [[-2.0]]
    with pytest.raises(ValueError, match="frames"):
        step_rewards(phi_mt1, torch.zeros(3, dtype=torch.bool), "potential")


def test_change_form_shows_the_net_only_the_signed_difference_of_each_frame_and_the_next():
    frames_nhwc = np.array([0, 255, 255, 10, 40], np.uint8).reshape(5, 1, 1, 1).repeat(3, axis=-1)
    diff = net_input(frames_nhwc, [3, 2], "change")
    assert diff.shape == (5, 1, 1, 3) and diff.dtype == np.uint8 and input_channels("change") == 3
    # (next − this) // 2 + 128: +255 -> 255, nothing changed (and a run's last frame, self-paired) -> 128
    assert diff[:, 0, 0, 0].tolist() == [255, 128, 128, 143, 128]
    assert net_input(np.array([255, 0], np.uint8).reshape(2, 1, 1, 1), None, "change")[0, 0, 0, 0] == 0
    assert torch.equal(net_input(torch.from_numpy(frames_nhwc), [3, 2], "change"), torch.from_numpy(diff))
    # two still steps in different states are one input: no state value can be read from it
    still = np.stack([np.full((2, 2, 3), v, np.uint8) for v in (7, 7, 200, 200)])
    still_diff = net_input(still, [2, 2], "change")
    assert (still_diff == 128).all()
    assert step_rewards(torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([False, True]), "change").tolist() == [[1.0, 0.0]]
    assert segment_returns(torch.tensor([[1.0, 2.0, 3.0]]), [3], "change").tolist() == [[3.0]]


def test_transition_form_pairs_each_frame_with_the_next_of_its_run_and_pays_the_step_not_the_cut():
    frames_nhwc = np.arange(5, dtype=np.uint8).reshape(5, 1, 1, 1).repeat(3, axis=-1)   # frame k is all k
    pairs = net_input(frames_nhwc, [3, 2], "transition")
    assert pairs.shape == (5, 1, 1, 6) and input_channels("transition") == 6 and input_channels("frame") == 3
    assert pairs[:, 0, 0, 0].tolist() == [0, 1, 2, 3, 4] and pairs[:, 0, 0, 3].tolist() == [1, 2, 2, 4, 4]
    assert torch.equal(net_input(torch.from_numpy(frames_nhwc), None, "transition")[:, 0, 0, 3],
                       torch.tensor([1, 2, 3, 4, 4], dtype=torch.uint8))             # one run, torch as numpy
    assert net_input(frames_nhwc, [3, 2], "frame") is frames_nhwc
    with pytest.raises(ValueError, match="lengths"):
        net_input(frames_nhwc, [3, 3], "transition")
    g_mt1 = torch.tensor([[0.5, 0.0, 2.0, -1.0, 9.0]])            # g(o_t, o_{t+1}) for t < 4; o_4's self-pair
    cut = torch.tensor([False, False, True, False])               # o_3 is a reset frame: step 2 pays nothing
    assert step_rewards(g_mt1, cut, "transition").tolist() == [[0.5, 0.0, 0.0, -1.0]]
    assert step_rewards(g_mt1, torch.zeros(4, dtype=torch.bool), "transition").sum() == \
        segment_returns(g_mt1, [5], "transition").sum()              # a clip's return is what its steps pay


def test_label_smoothing_caps_the_margin_of_a_certain_preference_at_the_same_finite_value():
    """With s > ε the loss of a pair labelled "a" is minimised where P(a ≻ b) = 1 − s/2 (bt_loss.py), whatever
    the pair; without smoothing it keeps falling as the margin grows."""
    eps, s = 0.1, 0.2
    optimum = math.log(((1 - s / 2 - eps / 2) / (1 - eps)) / (1 - (1 - s / 2 - eps / 2) / (1 - eps)))
    margins = torch.linspace(0.0, 12.0, 2401)
    smoothed = bradley_terry_loss(margins, torch.zeros_like(margins), torch.ones_like(margins), eps, s)
    assert abs(float(margins[smoothed.argmin()]) - optimum) < 0.01
    assert float(smoothed[-1]) > float(smoothed.min()) + 0.01      # a larger margin costs: the cap is real
    plain = bradley_terry_loss(margins, torch.zeros_like(margins), torch.ones_like(margins), eps)
    assert int(plain.argmin()) == len(margins) - 1                  # no smoothing: the largest margin wins
    equal = bradley_terry_loss(margins, torch.zeros_like(margins), torch.full_like(margins, 0.5), eps, s)
    assert int(equal.argmin()) == 0                                 # "equal" still pulls the returns together


def test_label_smoothing_out_of_range_rejected():
    with pytest.raises(ValueError, match="label_smoothing"):
        bradley_terry_loss(t(1.0), t(0.0), t(1.0), label_smoothing=1.0)
