"""Pure evaluation measures: achievement success rates, the Crafter score, predicted-vs-true reward correlation,
and the thesis' blocks-placed count for MineRL. No env, no torch: plain lists and arrays in, numbers out.

Crafter score (Hafner 2021, ``analysis/common.py``): with s_i the success rate of achievement i in percent
(the share of episodes that unlocked it at least once), S = exp(mean_i ln(1 + s_i)) − 1 over all 22
achievements — a geometric mean with a 1 % offset, so rare achievements count as much as common ones.
"""
from __future__ import annotations

import math
from typing import Iterable, Mapping, Sequence

import numpy as np

# crafter.constants.achievements, fixed here so the score never depends on which crafter build is installed
CRAFTER_ACHIEVEMENTS = (
    "collect_coal", "collect_diamond", "collect_drink", "collect_iron", "collect_sapling", "collect_stone",
    "collect_wood", "defeat_skeleton", "defeat_zombie", "eat_cow", "eat_plant", "make_iron_pickaxe",
    "make_iron_sword", "make_stone_pickaxe", "make_stone_sword", "make_wood_pickaxe", "make_wood_sword",
    "place_furnace", "place_plant", "place_stone", "place_table", "wake_up")


def unlocked(achievement_counts: Mapping[str, int]) -> list[str]:
    """Names unlocked at least once, from crafter's ``info["achievements"]`` (name -> count this episode)."""
    return sorted(name for name, count in achievement_counts.items() if int(count) > 0)


def success_rates(episodes_unlocked: Sequence[Iterable[str]],
                  achievements: Sequence[str] = CRAFTER_ACHIEVEMENTS) -> dict[str, float]:
    """Percent of episodes that unlocked each achievement (0..100); an empty run gives all zeros."""
    sets = [set(names) for names in episodes_unlocked]
    unknown = set().union(*sets) - set(achievements) if sets else set()
    if unknown:
        raise ValueError(f"unknown achievements {sorted(unknown)}")
    n = len(sets)
    return {name: (100.0 * sum(name in s for s in sets) / n if n else 0.0) for name in achievements}


def crafter_score(rates_percent: Mapping[str, float]) -> float:
    """S = exp(mean ln(1 + s_i)) − 1, s_i in percent (the Crafter paper's score; 0 when nothing is unlocked)."""
    if not rates_percent:
        raise ValueError("crafter_score needs at least one success rate")
    values = np.asarray(list(rates_percent.values()), np.float64)
    if not np.all((values >= 0.0) & (values <= 100.0)):
        raise ValueError(f"success rates must be percentages in [0, 100], got {values.tolist()}")
    return float(np.exp(np.mean(np.log1p(values))) - 1.0)


def pearson(x_t: Sequence[float], y_t: Sequence[float]) -> float | None:
    """Pearson correlation of two equal-length series; None when either is constant or shorter than 2."""
    x, y = np.asarray(x_t, np.float64), np.asarray(y_t, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"series of different lengths: {x.shape} vs {y.shape}")
    if len(x) < 2 or x.std() == 0.0 or y.std() == 0.0:
        return None
    value = float(np.corrcoef(x, y)[0, 1])
    return value if math.isfinite(value) else None


def blocks_placed(use_pressed_t: Sequence[bool]) -> int:
    """The thesis' measure for BuildVillageHouse (§4.1): blocks placed in an episode. MineRL 1.0 reports no
    placements, so this counts the steps whose sent action pressed ``use`` (each places at most one block
    with a block in hand)."""
    return int(np.count_nonzero(np.asarray(use_pressed_t, bool)))
