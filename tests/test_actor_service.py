"""The actor as a real subprocess: waits for weights, publishes chunks/segments, picks up new versions."""
from __future__ import annotations

import os
import time

import numpy as np

from common.envs import make_env
from common.models.factory import make_policy
from common.transport import WeightsPublisher
from common.video import decode_webm
from common.weights_blob import pack_state
from common.wire import Segment, Stats, TrajChunk


def test_actor_streams_chunks_and_follows_weights(bus):
    bus.cfg.actor.chunk_len = 16
    bus.cfg.actor.segment_len = 5
    bus.cfg.actor.segment_every = 10
    learner = bus.node("learner", "l0")
    chunks = learner.subscribe(learner.keys.traj_all(), TrajChunk)
    segments = learner.subscribe(learner.keys.segments_all(), Segment, when_full="drop_oldest")
    stats = learner.subscribe(learner.keys.stats("actor", "actor-7"), Stats, when_full="drop_oldest")
    weights = WeightsPublisher(learner, "policy")
    policy = make_policy(bus.cfg.policy, make_env(bus.cfg.env).action_space)
    state_dict = policy.state_dict()
    bus.spawn("actor", "--id", "actor-7", log_name="actor")
    weights.publish(1, b"not safetensors")           # corrupt: counted, ignored, actor keeps waiting
    assert _wait_counter(stats, "rejected/weights/policy/latest", 1), bus.log("actor")
    assert chunks.get(timeout=1) is None, "the actor must not act before it has usable weights"
    weights.publish(2, pack_state(state_dict, {"version": "2"}))
    first = chunks.get(timeout=60)
    assert first is not None, bus.log("actor")
    key, chunk = first
    assert key == "traj/actor-7" and chunk.policy_version == 2 and chunk.obs_thwc.shape == (16, 64, 64, 5)
    assert chunk.first_t[0] and chunk.state_arrays and chunk.action_heads == ["action"]
    assert np.all(chunk.behaviour_logp_t <= 0)
    weights.publish(3, pack_state(state_dict, {"version": "3"}))
    versions = set()
    for _ in range(20):
        item = chunks.get(timeout=30)
        assert item is not None, bus.log("actor")
        versions.add(item[1].policy_version)
        if 3 in versions:
            break
    assert 3 in versions
    seg = segments.get(timeout=30)
    assert seg is not None and seg[1].obs_thwc.shape == (5, 64, 64, 5)
    assert decode_webm(seg[1].view_webm).shape == (5, 256, 256, 3)      # the clip, encoded by the actor
    assert np.isclose(seg[1].true_return, seg[1].env_reward_t.sum())
    assert _wait_counter(stats, "policy_version", 3)


def _wait_counter(stats_inbox, name: str, value: float, tries: int = 200) -> bool:
    for _ in range(tries):
        item = stats_inbox.get(timeout=1)
        if item is not None and item[1].counters.get(name) == value:
            return True
    return False


def _actor_on_a_stand_in_learner(bus, share: int, ahead: int):
    """An actor subprocess following weights from a test node; returns (chunk inbox, publish(version))."""
    bus.cfg.actor.chunk_len, bus.cfg.actor.envs_per_actor = 8, 1   # one chunk per round
    bus.cfg.actor.max_chunks_per_version, bus.cfg.actor.chunks_ahead = share, ahead
    learner = bus.node("learner", "l0")
    chunks = learner.subscribe(learner.keys.traj_all(), TrajChunk)
    weights = WeightsPublisher(learner, "policy")
    blob = pack_state(make_policy(bus.cfg.policy, make_env(bus.cfg.env).action_space).state_dict(), {})
    weights.publish(1, blob)
    bus.spawn("actor", "--id", "actor-3", log_name="actor")
    return chunks, lambda version: weights.publish(version, blob)


def _versions(chunks, n: int, bus) -> list[int]:
    got = [chunks.get(timeout=60)] + [chunks.get(timeout=30) for _ in range(n - 1)]
    assert all(g is not None for g in got), bus.log("actor")
    return [g[1].policy_version for g in got]


def test_actor_waits_for_a_new_version_after_its_chunk_budget(bus):
    chunks, publish = _actor_on_a_stand_in_learner(bus, share=2, ahead=0)
    assert _versions(chunks, 2, bus) == [1, 1]
    assert chunks.get(timeout=4) is None, "the actor must wait for version 2 after 2 chunks of version 1"
    publish(2)
    assert _versions(chunks, 1, bus) == [2]


def test_actor_runs_one_batch_ahead_with_chunks_ahead_1(bus):
    chunks, publish = _actor_on_a_stand_in_learner(bus, share=2, ahead=1)
    assert _versions(chunks, 4, bus) == [1, 1, 1, 1]       # this batch's share and the next one's
    assert chunks.get(timeout=4) is None, "two shares ahead: the actor must wait for version 2"
    publish(2)
    assert _versions(chunks, 2, bus) == [2, 2]
    assert chunks.get(timeout=4) is None, "version 2 grants one share: two chunks, then wait again"


def test_actor_keeps_collecting_while_the_learner_waits_for_its_first_reward_model(bus):
    """No reward model yet: the learner trains nothing and publishes no version; its stats say so, and actors go
    on past their share (segments are what the labels and that first reward model are made from)."""
    chunks, _publish = _actor_on_a_stand_in_learner(bus, share=2, ahead=0)
    learner = bus.nodes[0]
    assert _versions(chunks, 2, bus) == [1, 1]
    assert chunks.get(timeout=4) is None, "with a learner that trains, the actor waits after its share"
    learner.counters.set("waiting_for_reward", 1)            # the stand-in learner's stats now say it waits
    assert _versions(chunks, 4, bus) == [1, 1, 1, 1]
    learner.counters.set("waiting_for_reward", 0)
    # drain what was under way until the actor has read the new stats (0.3 s period; an 8-step chunk of the small
    # policy takes tens of ms, so a few dozen may come), then it must wait for version 2 again
    for _ in range(100):
        if chunks.get(timeout=6) is None:
            break
    else:
        raise AssertionError("the actor kept going after the learner stopped waiting")


def test_actor_nice_lowers_the_actor_process_priority(bus):
    """actor.nice: the actor process runs at that niceness above its parent's (so a reward service sharing the
    cores gets more of them), read back from the kernel."""
    bus.cfg.actor.nice = 7
    proc = bus.spawn("actor", "--id", "actor-nice", log_name="actor")
    want = os.getpriority(os.PRIO_PROCESS, 0) + 7
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if os.getpriority(os.PRIO_PROCESS, proc.pid) == want:
            break
        time.sleep(0.1)
    assert os.getpriority(os.PRIO_PROCESS, proc.pid) == want, bus.log("actor")
