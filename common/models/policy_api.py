"""The contract every policy in HPPG follows (actors, learner, BC all call only this).

A policy is an ``nn.Module`` with

    state = policy.initial_state(batch_size)              # recurrent memory, batch-first tensors
    out, state = policy(frames_bthwc, first_bt, state)    # frames uint8 [B,T,H,W,C] RGB; first bool [B,T]

``first_bt[b, t]`` is True where a new episode starts at step t: memory before it must not be used,
wherever t falls inside the chunk.  ``out`` is a :class:`PolicyOutput`.

Actions are dicts ``{head_name: LongTensor[B,T]}``; the log-probability of a joint action is the sum
over heads (VPT's DictActionHead does the same).  Discrete(n) spaces use one head named ``"action"``;
the MineRL space uses ``"buttons"`` (8641) and ``"camera"`` (121).

States cross process boundaries (an actor sends the state at the start of each trajectory chunk so
the learner replays exactly), so every policy also offers ``state_to_arrays`` / ``state_from_arrays``:
a flat list of numpy arrays, each with the batch on axis 0.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


@dataclass
class PolicyOutput:
    logp: dict[str, torch.Tensor]   # head -> [B,T,n] normalised log-probabilities (after temperature)
    value: torch.Tensor             # [B,T] denormalised value prediction
    value_normalized: torch.Tensor | None = None  # [B,T] raw head output before denormalisation


def action_logp(logp: dict[str, torch.Tensor], actions: dict[str, torch.Tensor]) -> torch.Tensor:
    """log π(a|s) of a joint action, summed over heads -> [B,T]."""
    total = None
    for head, lp_btn in logp.items():
        term = lp_btn.gather(-1, actions[head].long().unsqueeze(-1)).squeeze(-1)
        total = term if total is None else total + term
    return total


def entropy(logp: dict[str, torch.Tensor]) -> torch.Tensor:
    """H(π) summed over heads -> [B,T]."""
    return sum(-(lp.exp() * lp).sum(-1) for lp in logp.values())


def kl_divergence(logp_p: dict[str, torch.Tensor], logp_q: dict[str, torch.Tensor]) -> torch.Tensor:
    """KL(p ‖ q) = Σ p (log p − log q), summed over heads -> [B,T]; expectation under the first argument."""
    return sum((logp_p[h].exp() * (logp_p[h] - logp_q[h])).sum(-1) for h in logp_p)


def sample_actions(logp: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                   deterministic: bool = False) -> dict[str, torch.Tensor]:
    """Sample (or argmax) one index per head -> {head: LongTensor[B,T]}."""
    out = {}
    for head, lp in logp.items():
        if deterministic:
            out[head] = lp.argmax(-1)
        else:
            flat = lp.reshape(-1, lp.shape[-1]).exp()
            out[head] = torch.multinomial(flat, 1, generator=generator).reshape(lp.shape[:-1])
    return out


State = Any  # nested tuples/lists of batch-first tensors (or None); each policy documents its own


def flatten_state(state: State) -> list[torch.Tensor | None]:
    if isinstance(state, (tuple, list)):
        return [leaf for item in state for leaf in flatten_state(item)]
    return [state]


def unflatten_state(template: State, leaves: list) -> State:
    """Rebuild ``template``'s structure from leaves in ``flatten_state`` order."""
    it = iter(leaves)

    def build(node):
        if isinstance(node, (tuple, list)):
            return type(node)(build(n) for n in node)
        return next(it)
    return build(template)


def state_to_arrays(state: State) -> list[np.ndarray]:
    """Flatten a state to numpy arrays (None leaves become empty float32 arrays)."""
    return [np.zeros((0,), np.float32) if t is None else t.detach().cpu().numpy() for t in flatten_state(state)]


def state_from_arrays(template: State, arrays: list[np.ndarray]) -> State:
    leaves = [None if a.size == 0 and a.ndim == 1 else torch.from_numpy(np.ascontiguousarray(a)) for a in arrays]
    return unflatten_state(template, leaves)


def index_state(state: State, idx) -> State:
    """Select batch rows ``idx`` from every leaf."""
    return unflatten_state(state, [None if t is None else t[idx] for t in flatten_state(state)])


def cat_states(states: list[State]) -> State:
    """Concatenate states along the batch axis."""
    per_leaf = zip(*[flatten_state(s) for s in states])
    return unflatten_state(states[0], [None if leaves[0] is None else torch.cat(leaves, 0) for leaves in per_leaf])
