"""Simulated teachers against B-Pref's definitions (reward_model.get_label)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from preference_service.teachers import PRESETS, Teacher, TeacherParams, make_params, visible_rewards


def answers(teacher, left, right, n):
    return [teacher.choose(np.asarray(left, np.float32), np.asarray(right, np.float32)) for _ in range(n)]


def test_oracle_prefers_higher_return_and_ties_are_equal():
    oracle = Teacher(make_params("oracle"))
    assert oracle.choose(np.array([0, 1.0]), np.array([0, 0.0])) == "left"
    assert oracle.choose(np.array([0, 0.1]), np.array([1.0, 0.0])) == "right"
    assert oracle.choose(np.array([0.1, 0.2]), np.array([0.2, 0.1])) == "equal"   # float sums, exact tie
    assert oracle.choose(np.zeros(5), np.zeros(5)) == "equal"


def test_noisy_teacher_follows_bradley_terry_probabilities():
    teacher = Teacher(make_params("noisy"), rng=np.random.default_rng(0))
    got = answers(teacher, [0.0], [1.0], 4000)
    assert set(got) <= {"left", "right"}
    expected_right = 1 / (1 + math.exp(-1.0))       # softmax(β·[0, 1])[1] with β = 1
    assert got.count("right") / len(got) == pytest.approx(expected_right, abs=0.03)


def test_mistake_teacher_flips_ten_percent():
    teacher = Teacher(make_params("mistake"), rng=np.random.default_rng(1))
    got = answers(teacher, [2.0], [0.0], 4000)
    assert got.count("right") / len(got) == pytest.approx(0.1, abs=0.02)


def test_myopic_teacher_weights_later_steps_more():
    myopic = Teacher(make_params("myopic"))
    oracle = Teacher(make_params("oracle"))
    early_big = np.array([1.0] + [0.0] * 9)         # 1.0 at t=0, weighted 0.9^9 ≈ 0.387
    late_small = np.array([0.0] * 9 + [0.6])        # 0.6 at t=9, weight 1
    assert oracle.choose(early_big, late_small) == "left"
    assert myopic.choose(early_big, late_small) == "right"


def test_skip_and_equal_thresholds_scale_with_seen_returns():
    skip = Teacher(make_params("skip"), scale_floor=0.0)
    for _ in range(10):
        skip.choose(np.array([5.0]), np.array([5.0]))   # mean |segment return| = 5 → skip threshold 0.5
    assert skip.scale == pytest.approx(5.0, rel=0.1)
    assert skip.choose(np.array([0.4]), np.array([0.2])) == "incomparable"   # neither above 0.5
    assert skip.choose(np.array([0.9]), np.array([0.2])) == "left"
    equal = Teacher(make_params("equal"), scale_floor=0.0)
    for _ in range(10):
        equal.choose(np.array([5.0]), np.array([5.0]))
    assert equal.choose(np.array([3.0]), np.array([3.3])) == "equal"          # |Δ| 0.3 < 0.5
    assert equal.choose(np.array([3.0]), np.array([4.0])) == "right"


def test_presets_are_b_prefs_and_bad_parameters_fail():
    assert PRESETS["noisy"].beta == 1.0 and PRESETS["myopic"].gamma == 0.9
    assert PRESETS["mistake"].eps_mistake == PRESETS["skip"].eps_skip == PRESETS["equal"].eps_equal == 0.1
    assert make_params("oracle", eps_mistake=0.3).eps_mistake == 0.3
    with pytest.raises(ValueError, match="unknown synthetic teacher"):
        make_params("psychic")
    with pytest.raises(ValueError, match="gamma"):
        Teacher(TeacherParams(gamma=1.5))
    with pytest.raises(ValueError, match="eps_skip"):
        Teacher(TeacherParams(eps_skip=-0.1))


def test_a_clip_is_judged_by_the_steps_whose_outcome_it_shows():
    """A clip is the frames before its L steps; the last step's outcome lies in the frame after it, so the
    simulated labeller (label_client.run_synthetic) counts the first L − 1 rewards only."""
    oracle = Teacher(make_params("oracle"))
    unseen_wood = np.array([0, 0, 0, 1.0], np.float32)      # the wood arrives in the frame after the clip
    seen_wood = np.array([0, 0, 1.0, 0], np.float32)
    nothing = np.zeros(4, np.float32)
    assert visible_rewards(unseen_wood).tolist() == [0, 0, 0]
    assert oracle.choose(visible_rewards(unseen_wood), visible_rewards(nothing)) == "equal"
    assert oracle.choose(visible_rewards(seen_wood), visible_rewards(nothing)) == "left"
    assert oracle.choose(visible_rewards(np.array([1.0], np.float32)), visible_rewards(nothing[:1])) == "equal"
