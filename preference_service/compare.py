"""The pure part of ``launch.py compare``: matching clips of several agents, the pairs people judge, the results.

Every agent plays episode k from the same seed; clip j of episode k covers the same steps
[j·stride, j·stride + L) for every agent (kept only where all of them were still playing), so each pair shows
two agents in the same world at the same time. Each clip position gives one pair per two agents, the sides
drawn at random (a labeller's left bias cannot favour an agent). Segments carry the agent's letter as their
``actor_id``, so the results are recomputed from the evaluation database alone.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from common.video import encode_webm
from common.wire import Segment
from learner.eval_rollout import EpisodeRecord
from preference_service.ratings import head_to_head, rate_games


@dataclass(frozen=True)
class ClipPlan:
    clip_len: int
    clips_per_episode: int
    max_steps: int

    def __post_init__(self):
        if self.clip_len < 1 or self.clips_per_episode < 1:
            raise ValueError(f"clip length and clips per episode must be ≥ 1, got {self.clip_len}, "
                             f"{self.clips_per_episode}")
        if self.clip_len * self.clips_per_episode > self.max_steps:
            raise ValueError(f"{self.clips_per_episode} clips of {self.clip_len} steps do not fit in "
                             f"env.max_episode_steps={self.max_steps}")

    @property
    def stride(self) -> int:
        return self.max_steps // self.clips_per_episode

    def starts(self) -> list[int]:
        return [j * self.stride for j in range(self.clips_per_episode)]

    def in_clip(self, t: int) -> bool:
        """Whether step t belongs to a clip (its viewing frame must be kept)."""
        return t < self.stride * self.clips_per_episode and t % self.stride < self.clip_len


def segment_id(agent: str, episode: int, start: int) -> str:
    return f"{agent}-e{episode:03d}-t{start:06d}"


def cut_segments(agent: str, episode: int, record: EpisodeRecord, plan: ClipPlan, common_len: int,
                 fps: float = 10.0) -> list[Segment]:
    """The agent's clips of one episode at the plan's positions that lie within ``common_len`` steps."""
    out = []
    for start in plan.starts():
        stop = start + plan.clip_len
        if stop > common_len:
            break
        rewards_t = record.rewards_t[start:stop].astype(np.float32)
        out.append(Segment(segment_id=segment_id(agent, episode, start), actor_id=agent, policy_version=0,
                           start_step=start, obs_thwc=record.obs_thwc[start:stop],
                           view_webm=encode_webm(np.stack([record.views[t] for t in range(start, stop)]), fps),
                           env_reward_t=rewards_t, true_return=float(rewards_t.sum())))
    return out


def plan_pairs(agents: list[str], episodes: int, starts_by_episode: dict[int, list[int]],
               rng: np.random.Generator) -> list[tuple[str, str]]:
    """(left segment id, right segment id) for every clip position and every two agents, sides at random."""
    pairs = []
    for episode in range(episodes):
        for start in starts_by_episode.get(episode, []):
            for a, b in itertools.combinations(agents, 2):
                left, right = (a, b) if rng.random() < 0.5 else (b, a)
                pairs.append((segment_id(left, episode, start), segment_id(right, episode, start)))
    return pairs


def results(agents: list[str], games: list[tuple[str, str, str]]) -> dict:
    """Head-to-head win rates for every two agents; TrueSkill ratings (μ, σ, μ − 3σ) when more than two."""
    out = {"games": len(games), "head_to_head": [head_to_head(a, b, games) for a, b in itertools.combinations(agents, 2)]}
    if len(agents) > 2:
        ratings = rate_games(agents, games)
        out["trueskill"] = {a: {"mu": round(r.mu, 3), "sigma": round(r.sigma, 3), "conservative": round(r.conservative, 3)}
                            for a, r in sorted(ratings.items(), key=lambda kv: -kv[1].conservative)}
    return out
