"""Turn validated wire ``TrajChunk`` messages into the core's :class:`learner.replay.Chunk`.

The wire layer already checked types, dtypes, finiteness and symbolic shapes; this checks what only the
learner knows: the chunk length, the frame shape, the action heads and their ranges, and that the policy
state has this policy's layout. A chunk that fails is rejected with a reason (counted by the shell) and
never reaches training.
"""
from __future__ import annotations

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
