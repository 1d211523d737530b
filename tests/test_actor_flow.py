"""Credit flow control (actors/flow.py): inflow per version equals the learner's batch, bounded lead."""
from __future__ import annotations

import pytest

from actors.flow import ChunkCredit


def _simulate(n_actors: int, batch: int, ahead: int, versions: int) -> tuple[int, int]:
    """Actors send while they have credit; the learner trains a batch as soon as one is pending, FIFO.
    Returns (chunks left pending at the end, largest lag trained)."""
    share = -(-batch // n_actors)
    credits = [ChunkCredit(share, ahead) for _ in range(n_actors)]
    pending, version, max_lag = [], 0, 0
    for _ in range(versions):
        for credit in credits:                   # everything the actors may send at this version
            while not credit.exhausted():
                credit.spend()
                pending.append(version)
        assert len(pending) >= batch
        trained, pending = pending[:batch], pending[batch:]
        max_lag = max(max_lag, max(version - v for v in trained))
        version += 1
        for credit in credits:
            credit.on_new_version(1)
    return len(pending), max_lag


@pytest.mark.parametrize("ahead,expected_lag", [(0, 0), (1, 1), (2, 2)])
def test_inflow_matches_the_batch_and_lead_is_bounded(ahead, expected_lag):
    left, max_lag = _simulate(n_actors=2, batch=16, ahead=ahead, versions=200)
    assert left == ahead * 16          # a steady backlog of exactly `ahead` batches: nothing piles up
    assert max_lag == expected_lag


def test_credit_is_capped_and_version_jumps_do_not_bank_credit():
    credit = ChunkCredit(share=8, ahead=1)
    assert credit.credit == 16
    credit.on_new_version(5)           # the learner published five versions while we stepped: still at most 2 shares
    assert credit.credit == 16
    for _ in range(16):
        assert not credit.exhausted()
        credit.spend()
    assert credit.exhausted()
    credit.on_new_version(1, share=6)  # an actor joined: smaller share from now on
    assert credit.credit == 6


def test_no_limit_never_waits_and_bad_values_fail():
    credit = ChunkCredit(share=0, ahead=1)
    for _ in range(1000):
        credit.spend()
    assert not credit.exhausted()
    with pytest.raises(ValueError, match="share and ahead"):
        ChunkCredit(share=-1, ahead=0)
