"""Trajectory chunks and the replay buffer of whole chunks.

Recurrent replay decision
-------------------------
Minibatches are made of WHOLE chunks (time-ordered, ``[B,T]``), never of flattened steps: flattening is
how the thesis' code broke its recurrent context (vpt-notes §3.7 bug 1: 32 consecutive steps fed as 32
parallel rows).

*Policy.* The actor ships, with each chunk, the policy state at the chunk's start (``state_to_arrays``),
plus obs, actions, behaviour log-probs, first flags, policy version and the next obs/first for
bootstrapping. The learner replays the chunk from that stored state with the chunk's own first flags,
so before any update the recomputed log-probs equal the behaviour log-probs and the ratio is 1
(tested). No burn-in is needed and nothing is recomputed from older chunks.

*Critic and prior.* The actor does not run the critic (nor the frozen prior), so their states at a
chunk's start are produced here: the learner runs each actor's chunks through the critic and prior in
the order the actor sent them (per-actor sequence numbers) and carries each model's state from one
chunk into the next (:class:`StateCarry`). The state carried is the one computed when the chunk was
first scored (before the update, with the critic of that moment) and it is stored with the chunk, so
every later replay of the chunk (the policy phase's epochs, the aux phase) starts from the same state
and V_old is reproducible. When the previous chunk of that actor is missing (first chunk seen, a chunk
dropped for lag, a restart) the carry restarts from the zero state with ``first`` forced at the chunk's
first step, so no stale or foreign memory is used; that costs context at one chunk, not correctness.
We prefer this to a zero state at every chunk (which would blind a 128-frame-memory critic at every
chunk start) and to a burn-in prefix (which would cost extra forwards and need the previous frames).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from common.models.policy_api import State, cat_states, index_state


@dataclass
class Chunk:
    """One actor's T consecutive steps, as the learner core receives it (numpy, batch-free)."""
    actor_id: str
    seq: int                              # per-actor chunk sequence number (0, 1, 2, ...)
    policy_version: int                   # version of the weights that produced the actions
    obs_thwc: np.ndarray                  # uint8 [T,H,W,C]
    first_t: np.ndarray                   # bool [T]: True where an episode starts
    actions: dict[str, np.ndarray]        # head -> int64 [T]
    behaviour_logp_t: np.ndarray          # float32 [T]: log π_old(a_t|s_t) at acting time
    next_obs_hwc: np.ndarray              # uint8 [H,W,C]: the obs after the last step (bootstrap)
    next_first: bool                      # True when the last step ended its episode
    policy_state: list[np.ndarray]        # policy state at the chunk's start, batch axis of size 1
    env_reward_t: np.ndarray | None = None  # float32 [T]: true env reward (metrics / reward=env only)
    reward_t: np.ndarray | None = None    # float32 [T]: r̂(o_t), scored on arrival (learner/rewards.py)...
    reward_version: int = -1              # ...by this reward-model version (-1: not scored)

    @property
    def length(self) -> int:
        return int(self.first_t.shape[0])


class StateCarry:
    """Per-actor recurrent state of a model the actor does not run (critic, prior); see module doc."""

    def __init__(self):
        self._next: dict[str, tuple[int, State]] = {}

    def start_state(self, actor_id: str, seq: int) -> State | None:
        """The carried state if ``seq`` directly follows the last chunk seen from this actor, else None."""
        entry = self._next.get(actor_id)
        if entry is None or entry[0] != seq:
            return None
        return entry[1]

    def store(self, actor_id: str, seq: int, end_state: State) -> None:
        self._next[actor_id] = (seq + 1, end_state)

    def reset(self) -> None:
        self._next.clear()


@dataclass
class ChunkBatch:
    """N whole chunks as batch-first tensors ``[N,T,...]`` plus recurrent states with batch N.

    ``tensors`` holds every per-chunk/per-step field (action heads as ``action/<head>``, stored
    distributions as ``<name>/<head>``); ``states`` holds the start states by model name.
    """
    tensors: dict[str, torch.Tensor]
    states: dict[str, State] = field(default_factory=dict)

    @property
    def n_chunks(self) -> int:
        return int(next(iter(self.tensors.values())).shape[0])

    @property
    def n_steps(self) -> int:
        first = self.tensors["first"]
        return int(first.shape[0] * first.shape[1])

    def group(self, prefix: str) -> dict[str, torch.Tensor]:
        """The ``prefix/<head>`` tensors as a ``{head: tensor}`` dict."""
        cut = len(prefix) + 1
        return {k[cut:]: v for k, v in self.tensors.items() if k.startswith(prefix + "/")}

    def select(self, idx: torch.Tensor) -> "ChunkBatch":
        return ChunkBatch({k: v[idx] for k, v in self.tensors.items()},
                          {k: index_state(s, idx) for k, s in self.states.items()})

    @staticmethod
    def cat(batches: list["ChunkBatch"]) -> "ChunkBatch":
        keys = batches[0].tensors.keys()
        return ChunkBatch({k: torch.cat([b.tensors[k] for b in batches], 0) for k in keys},
                          {k: cat_states([b.states[k] for b in batches]) for k in batches[0].states})


def minibatch_indices(n_chunks: int, chunks_per_minibatch: int,
                      generator: torch.Generator | None = None) -> list[torch.Tensor]:
    """A shuffled partition of range(n_chunks) into minibatches of whole chunks (last one may be short)."""
    order = torch.randperm(n_chunks, generator=generator)
    size = max(1, int(chunks_per_minibatch))
    return [order[i:i + size] for i in range(0, n_chunks, size)]


class ReplayBuffer:
    """The aux-phase buffer B of algorithm 3.1: every prepared batch of the current phase, kept whole."""

    def __init__(self):
        self._batches: list[ChunkBatch] = []

    def add(self, batch: ChunkBatch) -> None:
        self._batches.append(batch)

    def clear(self) -> None:
        self._batches.clear()

    def __len__(self) -> int:
        return sum(b.n_chunks for b in self._batches)

    def all(self) -> ChunkBatch:
        if not self._batches:
            raise ValueError("replay buffer is empty")
        return ChunkBatch.cat(self._batches)
