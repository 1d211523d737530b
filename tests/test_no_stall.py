"""Nothing stalls reward training: segments of mixed lengths, a preference whose frames are gone, a forged
and a far-ahead sequence number — with the real preference and reward services as subprocesses on a real
Zenoh router. The test process plays the actors (``segments/*``) and a labeller (``pairs/next``, ``labels``).
"""
from __future__ import annotations

import json
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from common.transport import wait_for
from common.video import encode_webm
from common.wire import LabelSubmit, LabelAck, PairOffer, PairRequest, Preference, Segment, Stats
from tests.test_reward_service import configure

pytestmark = pytest.mark.timeout(180)
SIDE = 16


def segment(i: int, length: int, rng: np.random.Generator) -> Segment:
    obs = rng.integers(0, 255, (length, SIDE, SIDE, 3), dtype=np.uint8)
    rewards = rng.random(length, dtype=np.float32)
    return Segment(segment_id=f"L{length}-{i}", actor_id=f"actor-{length}", policy_version=1, start_step=i * 30,
                   obs_thwc=obs, view_webm=encode_webm(obs, 10.0), env_reward_t=rewards, true_return=float(rewards.sum()))


def label_one(node, labeller: str = "oracle-t") -> tuple[PairOffer, LabelAck] | None:
    offers = node.query(node.keys.pairs_next(labeller), PairRequest(labeller=labeller, want_clips=False), PairOffer, 5.0)
    if not offers or offers[0].status != "ok":
        return None
    offer = offers[0]
    left, right = offer.left_env_reward_t.sum(), offer.right_env_reward_t.sum()
    submit = LabelSubmit(label_id=uuid.uuid4().hex, pair_id=offer.pair_id, lease_id=offer.lease_id,
                         choice="left" if left >= right else "right", labeller=labeller)
    acks = node.query(node.keys.labels(labeller), submit, LabelAck, 10.0)
    return offer, acks[0]


def test_mixed_lengths_missing_frames_and_forged_seqs_never_stall_reward_training(bus):
    configure(bus)
    bus.cfg.env.size = SIDE
    run_dir = Path(bus.cfg.run.run_dir)
    node = bus.node("test", "actors-and-labeller")
    stats = node.subscribe(node.keys.stats("reward", "reward-0"), Stats, capacity=64, when_full="drop_oldest")
    latest: dict = {}

    def reward_counters() -> dict:
        for _, msg in stats.drain():
            latest.update(msg.counters)
        return latest

    bus.spawn("preference", log_name="preference")
    bus.spawn("reward", log_name="reward")
    probe = PairRequest(labeller="probe", want_clips=False)
    assert wait_for(lambda: bool(node.query(node.keys.pairs_next("probe"), probe, PairOffer, 1.0)), 60, interval=0.3), \
        bus.log("preference")                # up: its segment subscriber is declared before its queryables
    assert wait_for(lambda: "last_seq" in reward_counters(), 60, interval=0.3), bus.log("reward")
    pub = node.publisher(node.keys.segments("actor-mixed"), reliable=True)
    rng = np.random.default_rng(0)
    for i in range(16):                      # actors with segment_len 25 and 17 (hosts with other configs)
        for length in (25, 17):
            pub.put(segment(i, length, rng))
    assert wait_for(lambda: label_one(node, "probe") is not None, 60, interval=0.5), bus.log("preference")

    labels, lengths = 1, []
    for _ in range(9):
        got = label_one(node)
        assert got is not None and got[1].status == "stored", got
        offer, _ = got
        lengths.append((len(offer.left_env_reward_t), len(offer.right_env_reward_t)))
        labels += 1
    assert all(a == b for a, b in lengths), lengths            # pairs are made of equal-length segments
    assert {a for a, _ in lengths} <= {25, 17}

    # the frames of the next pair vanish between pairing and labelling (a lost disk, an outside hand)
    offer = node.query(node.keys.pairs_next("oracle-t"), PairRequest(labeller="oracle-t", want_clips=False), PairOffer, 5.0)[0]
    (run_dir / "preference" / "clips" / f"{offer.left_segment_id}.obs.npz").unlink()
    ack = node.query(node.keys.labels("oracle-t"), LabelSubmit(label_id=uuid.uuid4().hex, pair_id=offer.pair_id,
                                                     lease_id=offer.lease_id, choice="left", labeller="oracle-t"),
                     LabelAck, 10.0)[0]
    assert ack.status == "stored"
    labels += 1
    lost = labels

    # forged preferences: one far ahead, one early claiming the next real seq
    fake = np.zeros((17, SIDE, SIDE, 3), np.uint8)
    forger = node.publisher(node.keys.prefs(), reliable=True)
    for seq in (10**9, lost + 1):
        forger.put(Preference(seq=seq, label_id=f"forged-{seq}", pair_id="p-forged", segment_a_id="a",
                              segment_b_id="b", mu=1.0, labeller="mallory", obs_a_thwc=fake, obs_b_thwc=fake[:9]))
    time.sleep(0.5)
    for _ in range(2):
        got = label_one(node)
        assert got is not None and got[1].status == "stored", got
        labels += 1

    def trained_all() -> bool:
        c = reward_counters()
        return c.get("last_seq", 0) >= labels and c.get("pending_prefs", 1) == 0
    assert wait_for(trained_all, 90, interval=0.3), (reward_counters(), bus.log("reward")[-3000:])
    c = reward_counters()
    # the preferences whose frames are gone (that pair, and any later one reusing the segment) are moved past;
    # every other one is trained once, the probe's included: each seq accounted for exactly once
    assert c["prefs_skipped"] >= 1 and c["prefs_trained"] + c["prefs_skipped"] == labels
    assert c.get("rejected_cause/prefs/seq_ahead", 0) == 1
    assert c.get("rejected_cause/prefs/seq_conflict", 0) + c.get("prefs_unconfirmed_dropped", 0) >= 1
    assert wait_for(lambda: reward_counters().get("reward_version", 0) >= 1, 60, interval=0.3), bus.log("reward")
    assert "Traceback" not in bus.log("preference") and "Traceback" not in bus.log("reward")
    assert "cannot be rebuilt" in bus.log("preference")
    summary = json.dumps(reward_counters())
    assert "rejected/prefs" in summary
