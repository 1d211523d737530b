"""Flow control between actors and the learner: credit, so that actors produce what the learner will train.

Each policy version the learner publishes means it consumed one batch (``learner.batch_chunks`` chunks); an
actor's *share* of a batch is ``ceil(batch / (actors alive × envs per actor))`` chunk rounds. An actor holds
credit in chunk rounds: every new version grants one share per version advanced, every round sent spends one,
and it waits for the next version when credit runs out. It starts with ``1 + ahead`` shares and never holds
more, so it runs at most ``ahead`` batches ahead of the learner:

* ``ahead = 0``: actors produce exactly one batch per version and wait while the learner trains (nothing
  trained is older than one version; on a small machine the learner gets the whole CPU while it trains);
* ``ahead = 1``: actors produce the next batch while the learner trains on this one (pipelined: chunks are
  trained at lag 1; the choice when actors and learner are on different machines).

Inflow per version equals what the learner consumes, so nothing piles up to be dropped as stale (the earlier
"one round of slack per version" made two surplus chunks per version with two actors: 10 % of a 200k-step run
was produced only to be dropped at lag 5).
"""
from __future__ import annotations


class ChunkCredit:
    def __init__(self, share: int, ahead: int):
        if share < 0 or ahead < 0:
            raise ValueError(f"ChunkCredit: share and ahead must be >= 0, got {share}, {ahead}")
        self.ahead = ahead
        self.share = share                     # 0 = no limit
        self.credit = (1 + ahead) * share

    @property
    def limited(self) -> bool:
        return self.share > 0

    def spend(self) -> None:
        self.credit -= 1

    def exhausted(self) -> bool:
        return self.limited and self.credit <= 0

    def on_new_version(self, versions_advanced: int, share: int | None = None) -> None:
        """The learner published ``versions_advanced`` new versions (≥ 1); ``share`` may change with the
        number of actors alive."""
        if share is not None:
            self.share = share
        if self.limited:
            cap = (1 + self.ahead) * self.share
            self.credit = min(cap, self.credit + max(1, versions_advanced) * self.share)
