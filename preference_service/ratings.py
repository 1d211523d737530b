"""Rating agents from people's comparisons: win rates with Wilson intervals, and TrueSkill as BASALT ranks agents.

TrueSkill (Herbrich, Minka & Graepel 2006) for one-on-one games, our own ~40 lines rather than the ``trueskill``
PyPI package (unmaintained since 2016; we need only 1v1 with draws, and the stdlib's NormalDist gives Φ, φ and
Φ⁻¹). Each agent is N(μ, σ²); before a game σ² grows by τ² (dynamics). With c² = 2β² + σ_w² + σ_l²,
t = (μ_w − μ_l)/c and the draw margin ε = Φ⁻¹((p_draw + 1)/2)·√2·β / c:

  win:  v = φ(t − ε)/Φ(t − ε),  w = v·(v + t − ε)
  draw: v = (φ(−ε − t) − φ(ε − t)) / (Φ(ε − t) − Φ(−ε − t)),
        w = v² + ((ε − t)·φ(ε − t) + (ε + t)·φ(ε + t)) / (Φ(ε − t) − Φ(−ε − t))
  μ_w ← μ_w + σ_w²/c·v,  μ_l ← μ_l − σ_l²/c·v,  σ² ← σ²·(1 − σ²/c²·w)

Defaults are TrueSkill's: μ = 25, σ = 25/3, β = σ/2, τ = σ/100, p_draw = 0.1. An agent's rank uses the
conservative μ − 3σ. "equal" answers are draws; "incomparable" answers are left out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

_N = NormalDist()
MU, SIGMA = 25.0, 25.0 / 3.0


@dataclass(frozen=True)
class Rating:
    mu: float = MU
    sigma: float = SIGMA

    @property
    def conservative(self) -> float:
        return self.mu - 3.0 * self.sigma


@dataclass(frozen=True)
class TrueSkill:
    beta: float = SIGMA / 2.0
    tau: float = SIGMA / 100.0
    draw_probability: float = 0.1

    def __post_init__(self):
        if not 0.0 <= self.draw_probability < 1.0:
            raise ValueError(f"draw_probability must be in [0, 1), got {self.draw_probability}")
        if self.beta <= 0 or self.tau < 0:
            raise ValueError(f"beta must be > 0 and tau ≥ 0, got {self.beta}, {self.tau}")

    def rate_1vs1(self, winner: Rating, loser: Rating, drawn: bool = False) -> tuple[Rating, Rating]:
        """New ratings of (winner, loser); with ``drawn`` the order does not matter."""
        var_w, var_l = winner.sigma ** 2 + self.tau ** 2, loser.sigma ** 2 + self.tau ** 2
        c = math.sqrt(2.0 * self.beta ** 2 + var_w + var_l)
        t = (winner.mu - loser.mu) / c
        eps = _N.inv_cdf((self.draw_probability + 1.0) / 2.0) * math.sqrt(2.0) * self.beta / c
        v, w = _draw_vw(t, eps) if drawn else _win_vw(t, eps)
        new_w = Rating(winner.mu + var_w / c * v, math.sqrt(var_w * max(1.0 - var_w / c ** 2 * w, 1e-12)))
        new_l = Rating(loser.mu - var_l / c * v, math.sqrt(var_l * max(1.0 - var_l / c ** 2 * w, 1e-12)))
        return new_w, new_l


def _win_vw(t: float, eps: float) -> tuple[float, float]:
    x = t - eps
    cdf = _N.cdf(x)
    v = _N.pdf(x) / cdf if cdf > 1e-300 else -x   # the limit of φ/Φ for very negative x
    return v, v * (v + x)


def _draw_vw(t: float, eps: float) -> tuple[float, float]:
    denom = _N.cdf(eps - t) - _N.cdf(-eps - t)
    if denom < 1e-300:   # a draw that the model found impossible: no information beyond a tiny step
        return 0.0, 0.0
    v = (_N.pdf(-eps - t) - _N.pdf(eps - t)) / denom
    w = v ** 2 + ((eps - t) * _N.pdf(eps - t) + (eps + t) * _N.pdf(eps + t)) / denom
    return v, w


def rate_games(agents: list[str], games: list[tuple[str, str, str]], model: TrueSkill | None = None) -> dict[str, Rating]:
    """Ratings after ``games`` in order, each (left agent, right agent, choice in left/right/equal/incomparable)."""
    model = model or TrueSkill()
    ratings = {a: Rating() for a in agents}
    for left, right, choice in games:
        if choice == "incomparable" or left == right:
            continue
        if choice == "right":
            left, right = right, left
        ratings[left], ratings[right] = model.rate_1vs1(ratings[left], ratings[right], drawn=choice == "equal")
    return ratings


def wilson_interval(wins: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a win rate wins/n (95 % with z = 1.96); (0, 1) when n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = wins / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def head_to_head(a: str, b: str, games: list[tuple[str, str, str]]) -> dict:
    """a against b: wins, losses, ties, incomparable; win rate over decisive games with its Wilson interval,
    and the rate counting a tie as half a win."""
    wins = losses = ties = incomparable = 0
    for left, right, choice in games:
        if {left, right} != {a, b}:
            continue
        if choice == "incomparable":
            incomparable += 1
        elif choice == "equal":
            ties += 1
        elif (choice == "left") == (left == a):
            wins += 1
        else:
            losses += 1
    decisive = wins + losses
    low, high = wilson_interval(wins, decisive)
    played = decisive + ties
    return {"a": a, "b": b, "wins": wins, "losses": losses, "ties": ties, "incomparable": incomparable,
            "win_rate": wins / decisive if decisive else None, "win_rate_ci95": [round(low, 4), round(high, 4)],
            "win_rate_ties_half": (wins + 0.5 * ties) / played if played else None}
