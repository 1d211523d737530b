"""How a reward network's per-frame output becomes a segment's return and a step's reward (``reward.form``).

- ``frame`` (the thesis, eq. 3.10): the net scores states, r̂_t = f(o_t), and a segment's return is
  R = Σ_t f(o_t) over its frames.
- ``potential``: the net scores a potential φ, and a step's reward is its change, r̂_t = φ(o_{t+1}) − φ(o_t)
  (the form of potential-based shaping, Ng et al. 1999). A segment's return telescopes to
  R = φ(o_last) − φ(o_first): it measures what changed within the clip. A teacher who prefers the clip in which
  something happened (Crafter's reward is +1 per achievement unlocked in the step, ±0.1 per health point) is
  then fit by a state feature (items held, health shown) instead of guessing from one frame whether the event
  fell inside the clip. Across an episode boundary (o_{t+1} a reset frame) the step's reward is 0.
  As an RL reward a potential difference says little: a discounted return of Δφ is −φ(o_0) plus
  (1 − γ)·Σ_t γ^t φ(o_t), the frame form's objective at a hundredth of its size beside the noise of every Δφ, and an
  episode's end stops the decline of what runs down by itself (food, drink, energy). On Crafter it learned
  less than random actions (docs/label-efficiency.md).
- ``potential-state``: fit as ``potential``, but the step's reward is the potential of the state it reached,
  r̂_t = φ(o_{t+1}) (φ(o_t) where o_{t+1} is a reset frame): the labels are read for what changed in a clip, and
  the policy is paid, like the frame form, for every step spent in a state the teacher's preferences value.

- ``transition``: the net scores each step from the frame and the next one, r̂_t = g(o_t, o_{t+1}) (the two
  frames stacked as 6 channels, :func:`net_input`), and a segment's return is R = Σ_t g(o_t, o_{t+1}) over its
  consecutive frames. An event (an item gained, a table placed, health lost) is what the net sees change, as the
  teacher judges it, and the policy is paid for the step that made it, not for every later step spent holding
  its result (what the frame form fits a teacher of events by: docs/label-efficiency.md). Across an episode
  boundary the step's reward is 0; a run's last frame, with no next one, is paired with itself and its output
  is never used.

- ``change``: as ``transition``, but the net sees only what changed, the signed difference o_{t+1} − o_t (halved
  and offset to mid-grey, so it stays a uint8 frame: :func:`net_input`). A function of the state alone (how near
  a tree, which items are held) cannot be read from it, so r̂_t cannot become the state value the transition form's
  nets drift to (docs/label-efficiency.md): a step is paid only for what it changed on screen.

All forms work on raw member outputs [M, N] (torch); the normaliser and the Bradley–Terry loss then see returns and
step rewards in the same units, whatever the form.
"""
from __future__ import annotations

import numpy as np
import torch

from common.config import REWARD_FORMS as FORMS
from common.envs.event_memory import MEMORY_CHANNELS

PAIRED_FORMS = ("transition", "change")   # a step's reward is read from o_t and o_{t+1}
FRAME_CHANNELS = (3, 3 + MEMORY_CHANNELS)  # an RGB frame, or one with env.event_memory's channels


def check_form(form: str) -> str:
    if form not in FORMS:
        raise ValueError(f"reward form: expected {'|'.join(FORMS)}, got {form!r}")
    return form


def input_channels(form: str, frame_channels: int = 3) -> int:
    """Channels of the reward net's input in ``form``: a frame of ``frame_channels`` (RGB, and env.event_memory's
    two) or a difference of two, or two frames stacked."""
    return 2 * frame_channels if check_form(form) == "transition" else frame_channels


def net_input(frames_nhwc, lengths: list[int] | None, form: str):
    """What the nets score per frame index (numpy or torch uint8, [N,H,W,C]): the frame itself; for
    ``transition`` the frame and the next one of its run stacked on the channel axis -> [N,H,W,2C]; for
    ``change`` their difference, (o_{t+1} − o_t) // 2 + 128 -> [N,H,W,C] (128: nothing changed). ``lengths`` cut
    the N frames into runs (segments, sequences; None = one run), whose last frame is paired with itself."""
    if check_form(form) not in PAIRED_FORMS:
        return frames_nhwc
    n = len(frames_nhwc)
    lengths = [n] if lengths is None else [int(x) for x in lengths]
    if sum(lengths) != n or min(lengths, default=1) < 1:
        raise ValueError(f"run lengths {lengths} do not pack {n} frames")
    next_n = np.arange(1, n + 1)
    last = np.cumsum(lengths) - 1
    next_n[last] = last
    if isinstance(frames_nhwc, torch.Tensor):
        following = frames_nhwc[torch.as_tensor(next_n, device=frames_nhwc.device)]
        if form == "change":
            return ((following.to(torch.int16) - frames_nhwc.to(torch.int16)).div(2, rounding_mode="floor")
                    + 128).to(torch.uint8)
        return torch.cat([frames_nhwc, following], -1)
    following = frames_nhwc[next_n]
    if form == "change":
        return ((following.astype(np.int16) - frames_nhwc.astype(np.int16)) // 2 + 128).astype(np.uint8)
    return np.concatenate([frames_nhwc, following], -1)


def segment_returns(rewards_mn: torch.Tensor, lengths: list[int], form: str) -> torch.Tensor:
    """R per segment -> [M, S] from member outputs [M, N] on segments packed back to back (``lengths`` sum to N).

    frame: Σ of the segment's outputs; transition, change: Σ of all but its last (self-paired) frame's; potential(-state):
    its last output minus its first (0 for one frame).
    """
    check_form(form)
    if sum(lengths) != rewards_mn.shape[-1] or min(lengths, default=1) < 1:
        raise ValueError(f"segment lengths {lengths} do not pack {rewards_mn.shape[-1]} frames")
    lengths_s = torch.as_tensor(lengths, device=rewards_mn.device)
    if form in PAIRED_FORMS:   # g(o_t, o_{t+1}) for every frame but the last of its segment
        keep_n = torch.ones(rewards_mn.shape[-1], dtype=torch.bool, device=rewards_mn.device)
        keep_n[torch.cumsum(lengths_s, 0) - 1] = False
        rewards_mn = rewards_mn * keep_n
    if form == "frame" or form in PAIRED_FORMS:
        index_n = torch.repeat_interleave(torch.arange(len(lengths), device=rewards_mn.device), lengths_s)
        out = torch.zeros(rewards_mn.shape[0], len(lengths), dtype=rewards_mn.dtype, device=rewards_mn.device)
        return out.index_add_(1, index_n, rewards_mn)
    last_s = torch.cumsum(lengths_s, 0) - 1
    first_s = last_s - lengths_s + 1
    return rewards_mn[:, last_s] - rewards_mn[:, first_s]


def step_rewards(rewards_mt1: torch.Tensor, cut_t: torch.Tensor, form: str) -> torch.Tensor:
    """Per-step rewards [M, T] of T steps from outputs [M, T+1] on their frames o_0 … o_T (o_T: the frame after
    the last step); ``cut_t[t]`` True where o_{t+1} starts a new episode.

    frame: f(o_t) for t < T; transition, change: g(o_t, o_{t+1}) (the outputs on :func:`net_input`'s pairs), 0 where cut;
    potential: φ(o_{t+1}) − φ(o_t), 0 where cut; potential-state: φ(o_{t+1}), φ(o_t) where cut.
    """
    check_form(form)
    if rewards_mt1.shape[-1] != cut_t.shape[-1] + 1:
        raise ValueError(f"step_rewards: {rewards_mt1.shape[-1]} frames for {cut_t.shape[-1]} steps")
    if form == "frame":
        return rewards_mt1[:, :-1]
    cut_1t = cut_t.to(rewards_mt1.device, torch.bool)[None]
    if form in PAIRED_FORMS:
        return rewards_mt1[:, :-1].masked_fill(cut_1t, 0.0)
    if form == "potential-state":
        return torch.where(cut_1t, rewards_mt1[:, :-1], rewards_mt1[:, 1:])
    delta_mt = rewards_mt1[:, 1:] - rewards_mt1[:, :-1]
    return delta_mt.masked_fill(cut_1t, 0.0)
