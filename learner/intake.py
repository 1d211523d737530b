"""The learner's intake: wire chunks → the core's :class:`learner.replay.Chunk` (:class:`ChunkIntake`), and
which of them are trained when (:class:`BatchSelector`: future versions rejected, stale dropped, freshest first).

``ChunkIntake`` turns validated wire ``TrajChunk`` messages into chunks.
The wire layer already checked types, dtypes, finiteness and symbolic shapes; this checks what only the
learner knows: the chunk length, the frame shape, the action heads and their ranges, and that the policy
state has this policy's layout. A chunk that fails is rejected with a reason (counted by the shell) and
never reaches training.
"""
from __future__ import annotations

import collections

import numpy as np
import torch

from common.models.policy_api import state_to_arrays
from common.wire import TrajChunk
from learner.replay import Chunk


class ChunkRejected(ValueError):
    """A chunk that does not fit this learner's policy or config."""


def policy_signature(policy: torch.nn.Module, obs_shape: tuple[int, ...]) -> tuple[dict[str, int], list[np.ndarray]]:
    """(head name -> number of choices, state template arrays for batch 1) by one dummy forward."""
    state = policy.initial_state(1)
    with torch.no_grad():
        out, _ = policy(torch.zeros((1, 1, *obs_shape), dtype=torch.uint8), torch.ones(1, 1, dtype=torch.bool), state)
    return {head: int(lp.shape[-1]) for head, lp in out.logp.items()}, state_to_arrays(state)


def stream_id(msg: TrajChunk) -> str:
    """One recurrent stream per (actor, env): the unit the critic/prior state is carried along."""
    return f"{msg.actor_id}.{msg.env_index}"


class ChunkIntake:
    def __init__(self, head_sizes: dict[str, int], state_template: list[np.ndarray], obs_shape: tuple[int, ...],
                 chunk_len: int):
        self.head_sizes, self.state_template = dict(head_sizes), state_template
        self.obs_shape, self.chunk_len = tuple(obs_shape), int(chunk_len)

    def convert(self, msg: TrajChunk) -> Chunk:
        T = msg.first_t.shape[0]
        if T != self.chunk_len:
            raise ChunkRejected(f"chunk length {T}, expected actor.chunk_len={self.chunk_len}")
        if tuple(msg.obs_thwc.shape[1:]) != self.obs_shape:
            raise ChunkRejected(f"frames {msg.obs_thwc.shape[1:]}, expected {self.obs_shape}")
        if sorted(msg.action_heads) != sorted(self.head_sizes) or len(set(msg.action_heads)) != len(msg.action_heads):
            raise ChunkRejected(f"action heads {msg.action_heads}, expected {sorted(self.head_sizes)}")
        if msg.actions_ta.shape != (T, len(msg.action_heads)):
            raise ChunkRejected(f"actions shape {msg.actions_ta.shape}, expected {(T, len(msg.action_heads))}")
        actions = {}
        for column, head in enumerate(msg.action_heads):
            values = msg.actions_ta[:, column]
            if values.min(initial=0) < 0 or values.max(initial=0) >= self.head_sizes[head]:
                raise ChunkRejected(f"action head {head!r} out of range [0, {self.head_sizes[head]})")
            actions[head] = values.astype(np.int64)
        if len(msg.state_arrays) != len(self.state_template):
            raise ChunkRejected(f"{len(msg.state_arrays)} state arrays, this policy has {len(self.state_template)}")
        for i, (got, want) in enumerate(zip(msg.state_arrays, self.state_template)):
            if got.shape != want.shape or got.dtype != want.dtype:
                raise ChunkRejected(f"state array {i}: {got.dtype}{list(got.shape)}, expected "
                                    f"{want.dtype}{list(want.shape)}")
        if np.any(msg.behaviour_logp_t > 1e-4):
            raise ChunkRejected("behaviour log-probabilities must be <= 0")
        return Chunk(actor_id=stream_id(msg), seq=int(msg.chunk_index), policy_version=int(msg.policy_version),
                     obs_thwc=msg.obs_thwc, first_t=msg.first_t.astype(bool), actions=actions,
                     behaviour_logp_t=msg.behaviour_logp_t.astype(np.float32), next_obs_hwc=msg.next_obs_hwc,
                     next_first=bool(msg.next_first), policy_state=list(msg.state_arrays),
                     env_reward_t=msg.env_reward_t.astype(np.float32))


class BatchSelector:
    """Intake policy between arrival and training: which pending chunks are kept, dropped, trained next.

    * A chunk claiming a policy version above the learner's (lag < 0: a version this learner never
      published, e.g. an actor still holding weights of another run) is rejected and counted
      (``chunks_future_rejected``); it would otherwise sort first as the "freshest" and be trained first.
    * A chunk more than ``max_policy_lag`` versions old is dropped and counted (``chunks_dropped``, with its
      lag in ``dropped_lag_histogram``); so is the oldest beyond ``max_pending`` (a learner slower than its
      actors must not buffer without bound).
    * Freshest first: when the learner is the bottleneck it trains on data from the newest policies and lets
      old data age out, instead of working through a FIFO backlog whose lag only grows. Ties keep each
      stream's chunks in order. Each trained chunk's lag goes into ``lag_histogram``.

    Pure (no Zenoh, no torch); the shell calls it under its pool lock. What corrects for chunks trained at
    lag ≥ 1 is the learner's PPO ratio π/π_behaviour (docs/architecture.md, "Lag").
    """

    def __init__(self, max_policy_lag: int):
        self.max_policy_lag = int(max_policy_lag)
        self.chunks_dropped = 0            # stale or beyond the pending cap
        self.chunks_future_rejected = 0    # claimed a version the learner never published
        self.lag_histogram: collections.Counter[int] = collections.Counter()          # trained chunks
        self.dropped_lag_histogram: collections.Counter[int] = collections.Counter()  # dropped chunks

    def trim(self, pending: list[Chunk], version: int, max_pending: int | None = None) -> list[Chunk]:
        """Reject future chunks, drop stale ones and the oldest beyond ``max_pending``; the rest freshest first."""
        fresh = []
        for chunk in pending:
            lag = version - chunk.policy_version
            if lag < 0:
                self.chunks_future_rejected += 1
            elif lag > self.max_policy_lag:
                self._drop(lag)
            else:
                fresh.append(chunk)
        fresh.sort(key=lambda c: (-c.policy_version, c.actor_id, c.seq))
        if max_pending is not None and len(fresh) > max_pending:
            for chunk in fresh[max_pending:]:
                self._drop(version - chunk.policy_version)
            fresh = fresh[:max_pending]
        return fresh

    def select(self, pending: list[Chunk], n: int, version: int,
               max_pending: int | None = None) -> tuple[list[Chunk] | None, list[Chunk]]:
        """The ``n`` freshest chunks to train on next: (batch or None, chunks kept waiting)."""
        fresh = self.trim(pending, version, max_pending)
        if len(fresh) < n:
            return None, fresh
        batch, rest = fresh[:n], fresh[n:]
        for chunk in batch:
            self.lag_histogram[version - chunk.policy_version] += 1
        return batch, rest

    def _drop(self, lag: int) -> None:
        self.chunks_dropped += 1
        self.dropped_lag_histogram[lag] += 1

    def state_dict(self) -> dict:
        return {"chunks_dropped": self.chunks_dropped, "chunks_future_rejected": self.chunks_future_rejected,
                "lag_histogram": {int(k): int(v) for k, v in self.lag_histogram.items()},
                "dropped_lag_histogram": {int(k): int(v) for k, v in self.dropped_lag_histogram.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.chunks_dropped = int(state.get("chunks_dropped", 0))
        self.chunks_future_rejected = int(state.get("chunks_future_rejected", 0))
        self.lag_histogram = collections.Counter({int(k): int(v) for k, v in state.get("lag_histogram", {}).items()})
        self.dropped_lag_histogram = collections.Counter(
            {int(k): int(v) for k, v in state.get("dropped_lag_histogram", {}).items()})
