"""One valid instance of every wire message, for codec and service tests."""
from __future__ import annotations

import numpy as np

from common import wire
from common.video import encode_webm


def traj_chunk(T: int = 8, size: int = 16, actor: str = "actor-0", version: int = 1) -> wire.TrajChunk:
    rng = np.random.default_rng(T)
    return wire.TrajChunk(
        actor_id=actor, env_index=0, chunk_index=3, policy_version=version, action_heads=["action"],
        obs_thwc=rng.integers(0, 255, (T, size, size, 3), dtype=np.uint8),
        actions_ta=rng.integers(0, 17, (T, 1)).astype(np.int64),
        behaviour_logp_t=-rng.random(T, dtype=np.float32), behaviour_value_t=rng.random(T, dtype=np.float32),
        first_t=np.eye(1, T, 2, dtype=bool)[0], env_reward_t=np.zeros(T, np.float32),
        next_obs_hwc=np.zeros((size, size, 3), np.uint8), next_first=False,
        state_arrays=[np.zeros((1, 4, 2), np.float32), np.ones((1, 4), bool)],
        episode_returns=[1.5], episode_lengths=[120])


def segment(L: int = 5, size: int = 16, view: int = 32, seg_id: str = "s0") -> wire.Segment:
    rng = np.random.default_rng(L)
    rewards = rng.random(L, dtype=np.float32)
    return wire.Segment(segment_id=seg_id, actor_id="actor-0", policy_version=2, start_step=100,
                        obs_thwc=rng.integers(0, 255, (L, size, size, 3), dtype=np.uint8),
                        view_webm=encode_webm(rng.integers(0, 255, (L, view, view, 3), dtype=np.uint8), 10.0),
                        env_reward_t=rewards, true_return=float(rewards.sum()))


def preference(seq: int = 1, L: int = 5, size: int = 16) -> wire.Preference:
    a, b = segment(L, size, seg_id="sa"), segment(L, size, seg_id="sb")
    return wire.Preference(seq=seq, label_id=f"l{seq}", pair_id=f"p{seq}", segment_a_id="sa", segment_b_id="sb",
                           mu=1.0, labeller="alice", obs_a_thwc=a.obs_thwc, obs_b_thwc=b.obs_thwc,
                           true_return_a=1.0, true_return_b=0.0)


def all_messages() -> list[wire.Message]:
    return [
        traj_chunk(), segment(), preference(),
        wire.WeightsAnnounce(kind="policy", version=3, digest="ab", size=10),
        wire.WeightsBlob(kind="reward", version=3, digest="ab", blob=b"\x00" * 10),
        wire.WeightsPartRequest(kind="policy", version=0, offset=8 << 20),
        wire.WeightsPart(kind="policy", version=4, digest="ab", total_size=20, offset=10, data=b"\x01" * 10),
        wire.PairRequest(labeller="bob", want_clips=False),
        wire.PairOffer(status="ok", pair_id="p1", lease_id="q1", lease_expires_s=30.0, left_segment_id="sa",
                       right_segment_id="sb", left_clip=b"v1", right_clip=b"v2", clip_mime="video/webm",
                       task_text="do", labelled=1, waiting=2, left_env_reward_t=np.zeros(5, np.float32),
                       right_env_reward_t=np.ones(5, np.float32)),
        wire.PairOffer(status="none", message="nothing waiting"),
        wire.LabelSubmit(label_id="l1", pair_id="p1", lease_id="q1", choice="left", labeller="bob", time_taken_s=2.5),
        wire.LabelAck(label_id="l1", status="stored"),
        wire.Stats(service="learner", node_id="learner-0", counters={"env_steps": 10.0}, text={"a": "b"}, final=True),
    ]
