"""Lean wire messages on a real router: bf16 policy weights fetched, verified and loaded by an actor's code; segments
whose viewing clip the actor's SegmentSender encodes off the rollout loop."""
from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from actors.core import SegmentFrames
from actors.service import SegmentSender, load_policy_blob
from common.config import ConfigError, LearnerConfig
from common.envs import make_env
from common.models.factory import make_policy
from common.transport import WeightsFollower, WeightsPublisher, wait_for
from common.video import decode_webm
from common.wire import Segment
from learner.service import policy_blob


def test_bf16_policy_weights_are_half_the_bytes_and_load_as_the_rounded_weights(bus):
    env = make_env(bus.cfg.env, seed=0)
    torch.manual_seed(0)
    learner_policy = make_policy(bus.cfg.policy, env.action_space)
    actor_policy = make_policy(bus.cfg.policy, env.action_space)
    full, half = policy_blob(learner_policy, 3), policy_blob(learner_policy, 3, "bfloat16")
    assert 0.49 < len(half) / len(full) < 0.52
    publisher, actor = WeightsPublisher(bus.node("learner", "l0"), "policy"), bus.node("actor", "a0")
    publisher.publish(3, half)
    follower, fetched = WeightsFollower(actor, "policy"), []
    assert wait_for(lambda: fetched.append(follower.poll(force_query=True, timeout=2.0)) or fetched[-1], 30.0, 0.2)
    blob = fetched[-1]                                     # pieces reassembled, digest checked by the follower
    assert blob.version == 3 and actor.counters.get("bytes_fetched/weights/policy") == len(half)
    load_policy_blob(actor_policy, blob.blob)
    for (name, want), have in zip(learner_policy.state_dict().items(), actor_policy.state_dict().values()):
        assert have.dtype == want.dtype, name                         # the actor's model stays float32
        if want.dtype == torch.float32:
            assert torch.equal(have, want.to(torch.bfloat16).float()), name
            assert (have - want).abs().max() <= want.abs().max() * 2 ** -8 + 1e-30, name
        else:
            assert torch.equal(have, want), name


def test_publish_dtype_is_checked_at_start():
    with pytest.raises(ConfigError, match="learner.publish_dtype"):
        LearnerConfig(publish_dtype="fp8").validate()


def frames(segment_id: str, length: int = 6) -> SegmentFrames:
    rng = np.random.default_rng(len(segment_id))
    view = np.zeros((length, 64, 64, 3), np.uint8)
    view[:, 16:48, 16:48] = (200, 40, 40)
    return SegmentFrames(segment_id=segment_id, actor_id="actor-0", policy_version=1, start_step=0,
                         obs_thwc=rng.integers(0, 255, (length, 16, 16, 3), dtype=np.uint8), view_thwc=view,
                         env_reward_t=np.ones(length, np.float32))


def test_segment_sender_encodes_clips_off_the_loop_and_drops_the_oldest_when_behind(bus):
    actor, preference = bus.node("actor", "a0"), bus.node("preference", "p0")
    inbox = preference.subscribe(preference.keys.segments_all(), Segment, capacity=64)
    sender = SegmentSender(actor, actor.publisher(actor.keys.segments("a0"), reliable=True), fps=10.0, capacity=2)
    started = time.perf_counter()
    for i in range(12):                                   # far faster than clips encode
        sender.send(frames(f"s{i}"))
    assert time.perf_counter() - started < 0.5, "send must never wait for the encoder"
    got = {}
    assert wait_for(lambda: got.update({m.segment_id: m for _, m in inbox.drain()}) or "s11" in got, 30.0, 0.1)
    dropped = actor.counters.get("dropped/segments_encode")
    assert dropped >= 1 and len(got) + dropped == 12          # every segment was sent or counted, none lost
    sent = got["s11"]                                          # the newest always survives
    np.testing.assert_array_equal(sent.obs_thwc, frames("s11").obs_thwc)
    clip = decode_webm(sent.view_webm)
    assert clip.shape == (6, 64, 64, 3) and np.abs(clip[3, 32, 32].astype(int) - (200, 40, 40)).max() < 30
    assert sent.true_return == 6.0
    sender.close()
