"""The rollout actor's pure core: step envs with the policy, cut trajectory chunks and labelling segments.

No Zenoh here: :class:`RolloutCore` produces :class:`common.wire.TrajChunk` messages and :class:`SegmentFrames`
(a segment whose viewing clip is not encoded yet: the shell encodes it to a :class:`common.wire.Segment` off
the rollout loop); the service shell publishes them. Envs are stepped in lockstep with one batched policy call
(``B = envs_per_actor``, ``T = 1``). The policy state at each chunk's start travels with the chunk so the
learner replays it exactly (ratio π/π_old = 1 before an update).
"""
from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from common.envs.pool import EnvWorkers, LocalEnvs
from common.models import policy_api
from common.video import encode_webm
from common.wire import Segment, TrajChunk


class RolloutInterrupted(Exception):
    """``collect_chunk`` stopped mid-round because a stop was requested."""


@dataclass
class _SegmentRecorder:
    start_step: int
    obs: list = field(default_factory=list)
    view: list = field(default_factory=list)
    rewards: list = field(default_factory=list)


@dataclass
class SegmentFrames:
    """A finished segment with its raw viewing frames; :meth:`encode` makes the wire message (VP8/WebM clip,
    ~0.15 CPU-s for 25 frames at 256×256)."""
    segment_id: str
    actor_id: str
    policy_version: int
    start_step: int
    obs_thwc: np.ndarray             # uint8 [L,H,W,C] model-input frames
    view_thwc: np.ndarray            # uint8 [L,VH,VW,C] frames rendered for people
    env_reward_t: np.ndarray         # float32 [L] true rewards (oracle/metrics only)

    def encode(self, fps: float) -> Segment:
        return Segment(segment_id=self.segment_id, actor_id=self.actor_id, policy_version=self.policy_version,
                       start_step=self.start_step, obs_thwc=self.obs_thwc, view_webm=encode_webm(self.view_thwc, fps),
                       env_reward_t=self.env_reward_t, true_return=float(self.env_reward_t.sum()))


@dataclass
class EpisodeStats:
    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    achievements: dict[str, int] = field(default_factory=dict)


class RolloutCore:
    """Steps ``envs`` with ``policy``; call :meth:`collect_chunk` repeatedly."""

    def __init__(self, envs, policy, actor_id: str, chunk_len: int, segment_len: int, segment_every: int,
                 seed: int = 0, deterministic: bool = False, first_segments: int = 0, first_segment_every: int = 0):
        """``envs``: a list of envs (stepped here) or a :mod:`common.envs.pool` pool (LocalEnvs, EnvWorkers).
        Each env's first ``first_segments`` segments start ``first_segment_every`` steps apart on average (or
        ``segment_every``, if that is less), the rest ``segment_every``."""
        self.envs = envs if isinstance(envs, (LocalEnvs, EnvWorkers)) else LocalEnvs(envs)
        self.policy, self.actor_id = policy, actor_id
        self.chunk_len, self.segment_len, self.segment_every = chunk_len, segment_len, segment_every
        self.first_segments = first_segments
        self.first_segment_every = min(first_segment_every or segment_every, segment_every)   # never slower
        self.deterministic = deterministic
        self.record_segments = True   # the shell turns this off while nobody subscribes to segments
        self.policy_version = 0
        self.env_steps = 0
        self.chunks_made = 0
        self.generator = torch.Generator().manual_seed(seed)
        self.episodes = EpisodeStats()
        n = len(self.envs)
        self._obs = self.envs.reset([seed * 1000 + i for i in range(n)])
        self._first = np.ones(n, bool)
        self._ep_return = np.zeros(n)
        self._ep_len = np.zeros(n, int)
        self._ep_step = np.zeros(n, int)        # step within the current episode
        self._recorders: list[_SegmentRecorder | None] = [None] * n
        # Steps until each env's next segment starts. Gaps are drawn at random (mean start-to-start distance
        # segment_every) so clips come from every part of an episode, not only from steps that are multiples
        # of segment_every after a reset (which put every clip of short episodes at their start).
        self._segment_rng = np.random.default_rng(seed + 7919)
        self._segments_by_env = np.zeros(n, int)
        self._steps_to_segment = self._segment_rng.integers(0, max(1, self._segment_every(0)), size=n)
        self._segments_made = 0
        self._id_salt = os.urandom(8).hex()     # per process: a restarted actor's segment ids never repeat
        self._state = policy.initial_state(n)
        self.seconds = {"inference": 0.0, "env_step": 0.0}   # where collect_chunk's time went
        self.stop_requested: Callable[[], bool] = lambda: False   # checked before every batched step

    def set_policy_version(self, version: int) -> None:
        self.policy_version = version

    @torch.no_grad()
    def collect_chunk(self) -> tuple[list[TrajChunk], list[SegmentFrames]]:
        """Step every env ``chunk_len`` times; one chunk per env, plus any segments that completed.

        Raises :class:`RolloutInterrupted` as soon as ``stop_requested()`` (a round of many envs is long: a stop
        must not wait for it); the interrupted round's steps are dropped, so no chunk is sent half-filled, and the
        core is done (its envs and policy state are mid-round)."""
        n, T = len(self.envs), self.chunk_len
        state_arrays = policy_api.state_to_arrays(self._state)
        obs_nthwc = np.zeros((n, T, *self._obs[0].shape), np.uint8)
        first_nt = np.zeros((n, T), bool)
        logp_nt = np.zeros((n, T), np.float32)
        value_nt = np.zeros((n, T), np.float32)
        reward_nt = np.zeros((n, T), np.float32)
        actions: dict[str, np.ndarray] = {}
        finished: list[list[tuple[float, int]]] = [[] for _ in range(n)]
        segments: list[SegmentFrames] = []
        for t in range(T):
            if self.stop_requested():
                raise RolloutInterrupted(f"stop requested at step {t} of {T}")
            obs_bhwc = np.stack(self._obs)
            obs_nthwc[:, t], first_nt[:, t] = obs_bhwc, self._first
            started = time.perf_counter()
            out, self._state = self.policy(torch.from_numpy(obs_bhwc[:, None]),
                                           torch.from_numpy(self._first[:, None].copy()), self._state)
            action = policy_api.sample_actions(out.logp, self.generator, self.deterministic)
            logp_nt[:, t] = policy_api.action_logp(out.logp, action)[:, 0].numpy()
            value_nt[:, t] = out.value[:, 0].numpy()
            for head, a_b1 in action.items():
                actions.setdefault(head, np.zeros((n, T), np.int64))[:, t] = a_b1[:, 0].numpy()
            self.seconds["inference"] += time.perf_counter() - started
            env_actions = [int(action["action"][i, 0]) if set(action) == {"action"} else
                           {h: int(a[i, 0]) for h, a in action.items()} for i in range(n)]
            for i in range(n):
                self._maybe_start_segment(i)
            started = time.perf_counter()
            steps = self.envs.step(env_actions, [r is not None for r in self._recorders])
            self.seconds["env_step"] += time.perf_counter() - started   # step, any reset, views for clips
            for i, step in enumerate(steps):
                recorder = self._recorders[i]
                reward_nt[i, t] = step.reward
                self._ep_return[i] += step.reward
                self._ep_len[i] += 1
                self._ep_step[i] += 1
                if recorder is not None:
                    recorder.obs.append(self._obs[i])
                    recorder.view.append(step.view_hwc)
                    recorder.rewards.append(step.reward)
                    if len(recorder.obs) == self.segment_len:
                        segments.append(self._finish_segment(i, recorder))
                        self._segments_by_env[i] += 1
                        self._recorders[i] = None
                        self._draw_segment_gap(i)
                else:
                    self._steps_to_segment[i] -= 1
                self._first[i] = False
                if step.terminated or step.truncated:
                    finished[i].append((float(self._ep_return[i]), int(self._ep_len[i])))
                    self._record_episode(i, step.achievements)
                    self._ep_return[i], self._ep_len[i], self._ep_step[i] = 0.0, 0, 0
                    if self._recorders[i] is not None:   # segments never straddle an episode boundary
                        self._recorders[i] = None
                        self._draw_segment_gap(i)
                    self._first[i] = True
                self._obs[i] = step.obs_hwc
        self.env_steps += n * T
        heads = list(actions)
        chunks = []
        for i in range(n):
            chunks.append(TrajChunk(
                actor_id=self.actor_id, env_index=i, chunk_index=self.chunks_made, policy_version=self.policy_version,
                action_heads=heads, obs_thwc=obs_nthwc[i],
                actions_ta=np.stack([actions[h][i] for h in heads], axis=1),
                behaviour_logp_t=logp_nt[i], behaviour_value_t=value_nt[i], first_t=first_nt[i],
                env_reward_t=reward_nt[i], next_obs_hwc=np.asarray(self._obs[i], np.uint8),
                next_first=bool(self._first[i]), state_arrays=[a[i:i + 1] for a in state_arrays],
                episode_returns=[r for r, _ in finished[i]], episode_lengths=[l for _, l in finished[i]]))
        self.chunks_made += 1
        return chunks, segments

    def _maybe_start_segment(self, i: int) -> None:
        if self.record_segments and self._recorders[i] is None and self._steps_to_segment[i] <= 0:
            self._recorders[i] = _SegmentRecorder(start_step=int(self._ep_step[i]))

    def _segment_every(self, made: int) -> int:
        """The mean start-to-start gap after an env's ``made`` segments: faster for its first ones (the labels a
        reward warm-up waits for sooner; Christiano et al. 2017 also asked for labels faster early on)."""
        return self.first_segment_every if made < self.first_segments else self.segment_every

    def _draw_segment_gap(self, i: int) -> None:
        """Steps from the end of a segment to the next start: uniform in [0, 2·(every − segment_len)], so
        starts are ``every`` (:meth:`_segment_every`) apart on average."""
        spare = max(0, self._segment_every(int(self._segments_by_env[i])) - self.segment_len)
        self._steps_to_segment[i] = self._segment_rng.integers(0, 2 * spare + 1)

    def _finish_segment(self, i: int, rec: _SegmentRecorder) -> SegmentFrames:
        self._segments_made += 1
        raw = f"{self.actor_id}/{self._id_salt}/{i}/{self._segments_made}/{self.env_steps}".encode()
        return SegmentFrames(segment_id="s" + hashlib.blake2b(raw, digest_size=10).hexdigest(), actor_id=self.actor_id,
                             policy_version=self.policy_version, start_step=rec.start_step,
                             obs_thwc=np.stack(rec.obs).astype(np.uint8), view_thwc=np.stack(rec.view).astype(np.uint8),
                             env_reward_t=np.asarray(rec.rewards, np.float32))

    def _record_episode(self, i: int, achievements: dict | None) -> None:
        self.episodes.returns.append(float(self._ep_return[i]))
        self.episodes.lengths.append(int(self._ep_len[i]))
        for name, count in (achievements or {}).items():
            if count:
                self.episodes.achievements[name] = self.episodes.achievements.get(name, 0) + 1
