"""Where the learner's rewards come from: the newest reward-model weights it holds, or the env (baselines).

``reward=model``: chunks are scored **on arrival**, on the thread that drains ``traj/*``, with the newest
scorer held at that moment; each chunk keeps its r̂(o_t) and the version that scored it. When a batch is
taken, any chunk scored by an older version than the newest now held is scored again, so every batch is
still scored by the newest weights the learner holds (DESIGN: "the learner scores each batch with the newest
reward weights it holds"). Scoring leaves the training path when chunks arrive before their batch is complete
(a batch of several actor rounds, or ``actor.chunks_ahead`` ≥ 1) or the host has a spare core; when a whole
batch arrives at once on a busy core it costs the same as scoring at take. Until the first weights arrive the
learner does not train at all (:attr:`ChunkRewards.ready`): advantage normalisation would turn critic noise
on a zero reward into full-strength updates and the zeros would shrink the reward normaliser's variance. The
shell waits instead (stats ``waiting_for_reward``), while actors go on collecting.

Seed mode (``learner.wait_for_labels=K``, :class:`SeedGate`): the aux phase waits until the reward model in use
was trained on K labels newer than those of the model in use at the previous pass (weights carry the last
preference sequence number they have seen, ``pref_seq``) — algorithm 3.1's blocking loop.

Precision stays float32: bfloat16 scoring was measured ~3× faster on AMX CPUs but moves normalised rewards by
6–57 % of their std (an untrained ensemble's per-frame rewards differ far less than their common offset, and
bfloat16 keeps ~3 significant digits of the offset), so it is not offered.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from common.transport import Node, WeightsFollower
from learner.replay import Chunk

log = logging.getLogger("hppg.learner")


class NoRewardModel(RuntimeError):
    """Rewards were asked for before any reward-model weights arrived."""


class SeedGate:
    """Seed mode's condition: a reward model trained on ``k`` labels newer than at the previous pass.

    The first pass counts from the model held when it is first asked (none: 0), so a restarted learner waits
    for K labels beyond what its reward model has already seen instead of passing at once.
    """

    def __init__(self, k: int):
        self.k = int(k)
        self.mark: int | None = None       # pref_seq of the reward model in use at the previous pass

    def target(self, pref_seq_in_use: int) -> int:
        """The ``pref_seq`` the reward model in use must reach before the next aux phase."""
        if self.mark is None:
            self.mark = int(pref_seq_in_use)
        return self.mark + self.k

    def passes(self, pref_seq_in_use: int) -> bool:
        if pref_seq_in_use >= self.target(pref_seq_in_use):
            self.mark = int(pref_seq_in_use)
            return True
        return False


class ChunkRewards:
    """Pure core: score chunks with a swappable scorer; re-score what an older scorer scored."""

    def __init__(self, mode: str, disagreement_coef: float = 0.0):
        self.mode = mode
        self.disagreement_coef = disagreement_coef   # learner.reward_disagreement_coef (RewardNormaliser.apply)
        self.scorer = None                 # reward_service.scoring.RewardScorer, swapped whole by set_scorer
        self.frames_scored = 0             # steps scored by the reward model (arrival + re-scoring)

    @property
    def version(self) -> int:
        scorer = self.scorer
        return scorer.version if scorer is not None else 0

    @property
    def pref_seq(self) -> int:
        """The last preference sequence number the reward model in use has seen (0 without one)."""
        scorer = self.scorer
        return scorer.pref_seq if scorer is not None else 0

    @property
    def ready(self) -> bool:
        """Whether there is anything to train on: always with the env reward, else once a reward model is held."""
        return self.mode != "model" or self.scorer is not None

    def set_scorer(self, scorer) -> None:
        self.scorer = scorer               # one reference assignment: the drain thread sees old or new, whole

    def _score(self, scorer, chunks: list[Chunk]) -> None:
        if not chunks:
            return
        # each chunk's frames o_0 … o_T (its next_obs last) and where o_{t+1} starts an episode: r̂ in the model's form
        sequences = [(np.concatenate([c.obs_thwc, c.next_obs_hwc[None]]),
                      np.append(np.asarray(c.first_t[1:], bool), bool(c.next_first))) for c in chunks]
        for chunk, reward_t in zip(chunks, scorer.score_steps(sequences, self.disagreement_coef)):
            chunk.reward_t, chunk.reward_version = reward_t, scorer.version
            self.frames_scored += len(reward_t)

    def score_on_arrival(self, chunks: list[Chunk]) -> None:
        """Drain thread: score newly accepted chunks with the scorer held now (nothing to do without one)."""
        scorer = self.scorer
        if self.mode == "model" and scorer is not None:
            self._score(scorer, chunks)

    def rewards(self, chunks: list[Chunk]) -> list[np.ndarray]:
        """Per-step rewards of a batch, every chunk scored by the newest scorer held (stale ones re-scored)."""
        if self.mode == "env":
            return [c.env_reward_t for c in chunks]
        if self.mode == "env-sign":
            return [np.sign(c.env_reward_t).astype(np.float32) for c in chunks]
        if self.mode == "survival":   # a step alive pays 1, whatever happened in it
            return [np.ones_like(c.env_reward_t, dtype=np.float32) for c in chunks]
        scorer = self.scorer
        if scorer is None:
            raise NoRewardModel("no reward weights yet: the learner must wait (ChunkRewards.ready), never train on "
                                "a made-up reward")
        self._score(scorer, [c for c in chunks if c.reward_version != scorer.version])
        return [c.reward_t for c in chunks]


class RewardSource(ChunkRewards):
    """The shell: follows ``weights/reward`` (``reward=model``) and swaps in a scorer per new version."""

    def __init__(self, node: Node, mode: str, device: str, disagreement_coef: float = 0.0, frame_channels: int = 3):
        super().__init__(mode, disagreement_coef)
        self.node, self.device, self.frame_channels = node, device, frame_channels
        self._follower = WeightsFollower(node, "reward") if mode == "model" else None
        self._last_query = -float("inf")

    def refresh(self, force: bool = False) -> None:
        """Swap in newer announced weights; without any yet, also ask ``weights/reward/latest`` (every 10 s)."""
        if self._follower is None:
            return
        if self.scorer is None and time.monotonic() - self._last_query > 10.0:
            force = True
        if force:
            self._last_query = time.monotonic()
        from reward_service.scoring import RewardScorer, RewardWeightsError

        def load(blob) -> RewardScorer:   # RewardWeightsError: refused by the follower, counted
            scorer = RewardScorer.from_weights(blob.blob, device=self.device)
            if scorer.ensemble.frame_channels != self.frame_channels:
                raise RewardWeightsError(f"reward weights: nets for frames of {scorer.ensemble.frame_channels} "
                                         f"channels, the env's have {self.frame_channels} (env.event_memory)")
            scorer.version = blob.version
            return scorer
        scorer = self._follower.poll(force_query=force, timeout=2.0, load=load)
        if scorer is None:
            return
        self.set_scorer(scorer)
        log.info("scoring with reward model version %d", self.version)
