"""TrueSkill 1v1 against hand-computed values and the reference numbers of the TrueSkill paper's defaults;
win rates and their Wilson intervals (preference_service/ratings.py, used by ``launch.py compare``)."""
from __future__ import annotations

import math

import pytest

from preference_service.ratings import Rating, TrueSkill, head_to_head, rate_games, wilson_interval


def test_first_win_without_draws_or_dynamics_by_hand():
    # τ = 0, p_draw = 0: ε = 0, t = 0, so v = φ(0)/Φ(0) = 0.3989423/0.5 and w = v²
    beta, sigma = 25 / 6, 25 / 3
    c = math.sqrt(2 * beta ** 2 + 2 * sigma ** 2)          # 13.176
    v = (1 / math.sqrt(2 * math.pi)) / 0.5                # 0.797885
    w = v * v                                             # 0.636620
    mu_w = 25 + sigma ** 2 / c * v                        # 29.2052
    sig_w = math.sqrt(sigma ** 2 * (1 - sigma ** 2 / c ** 2 * w))   # 7.1944
    winner, loser = TrueSkill(tau=0.0, draw_probability=0.0).rate_1vs1(Rating(), Rating())
    assert winner.mu == pytest.approx(mu_w, abs=1e-9) and winner.mu == pytest.approx(29.2052, abs=1e-4)
    assert loser.mu == pytest.approx(50 - mu_w, abs=1e-9)
    assert winner.sigma == pytest.approx(sig_w, abs=1e-9) == loser.sigma
    assert sig_w == pytest.approx(7.1944, abs=1e-4)


def test_defaults_match_trueskills_published_first_game():
    # trueskill.org / the Python package's docs: rate_1vs1(Rating(), Rating()) with the default environment
    winner, loser = TrueSkill().rate_1vs1(Rating(), Rating())
    assert (round(winner.mu, 3), round(winner.sigma, 3)) == (29.396, 7.171)
    assert (round(loser.mu, 3), round(loser.sigma, 3)) == (20.604, 7.171)
    a, b = TrueSkill().rate_1vs1(Rating(), Rating(), drawn=True)
    assert (round(a.mu, 3), round(a.sigma, 3)) == (25.0, 6.458) == (round(b.mu, 3), round(b.sigma, 3))


def test_draw_between_unequal_players_pulls_them_together_by_hand():
    model = TrueSkill(tau=0.0, draw_probability=0.1)
    strong, weak = Rating(30.0, 4.0), Rating(20.0, 6.0)
    c = math.sqrt(2 * model.beta ** 2 + 16 + 36)
    t = 10 / c
    eps = 0.12566134685507402 * math.sqrt(2) * model.beta / c         # Φ⁻¹(0.55)·√2·β/c
    phi = lambda x: math.exp(-x * x / 2) / math.sqrt(2 * math.pi)      # noqa: E731
    cdf = lambda x: 0.5 * (1 + math.erf(x / math.sqrt(2)))            # noqa: E731
    denom = cdf(eps - t) - cdf(-eps - t)
    v = (phi(-eps - t) - phi(eps - t)) / denom
    a, b = model.rate_1vs1(strong, weak, drawn=True)
    assert v < 0 and a.mu == pytest.approx(30 + 16 / c * v, abs=1e-9) and b.mu == pytest.approx(20 - 36 / c * v, abs=1e-9)
    assert a.mu < 30 and b.mu > 20


def test_rate_games_ranks_the_winner_first_and_ignores_incomparable():
    games = [("A", "B", "left"), ("B", "A", "right"), ("A", "C", "left"), ("C", "B", "left"),
             ("A", "B", "incomparable")]
    ratings = rate_games(["A", "B", "C"], games)
    assert ratings["A"].mu > ratings["C"].mu > ratings["B"].mu
    assert rate_games(["A", "B"], [("A", "B", "incomparable")]) == {"A": Rating(), "B": Rating()}


def test_head_to_head_and_wilson_interval():
    games = [("A", "B", "left"), ("B", "A", "right"), ("B", "A", "left"), ("A", "B", "equal"),
             ("A", "B", "incomparable"), ("A", "C", "right")]
    h = head_to_head("A", "B", games)
    assert (h["wins"], h["losses"], h["ties"], h["incomparable"]) == (2, 1, 1, 1)
    assert h["win_rate"] == pytest.approx(2 / 3) and h["win_rate_ties_half"] == pytest.approx(2.5 / 4)
    # Wilson 95 %: 2 of 3 -> centre (2/3 + 1.9208/3)/(1 + 3.8416/3), half-width as the formula
    low, high = wilson_interval(2, 3)
    assert (round(low, 4), round(high, 4)) == (0.2077, 0.9385)
    assert wilson_interval(0, 0) == (0.0, 1.0) and wilson_interval(10, 10)[1] == 1.0
