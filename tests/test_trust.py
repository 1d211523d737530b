"""Defence in depth on a real router (issue 16): sizes checked before decoding, only known stats counted."""
from __future__ import annotations

import os
import time

import numpy as np

from common.summary import StatsBoard
from common.supervisor import SUPERVISED_SERVICES, build_children
from common.transport import INCARNATION_ENV, Node, wait_for
from common.wire import Segment, Stats, encode
from tests.bus import wait_subscribed


def test_an_oversized_payload_is_refused_before_it_is_decoded(bus):
    receiver, sender = bus.node("preference", "p0"), bus.node("actor", "a0")
    inbox = receiver.subscribe(receiver.keys.segments_all(), Segment, capacity=4, when_full="drop_oldest",
                               max_bytes=64 * 1024)
    assert wait_subscribed(sender, sender.keys.segments("a0"))
    # noise does not compress: 96 KiB of frames and a 96 KiB clip field put the payload past 64 KiB
    frames = np.random.default_rng(0).integers(0, 256, (8, 64, 64, 3), dtype=np.uint8)
    seg = Segment(segment_id="s0", actor_id="a0", obs_thwc=frames, view_webm=frames.tobytes(),
                  env_reward_t=np.zeros(8, np.float32))
    assert len(encode(seg)) > 64 * 1024
    sender.session.put(sender.keys.segments("a0"), encode(seg))
    small = Segment(segment_id="s1", actor_id="a0", obs_thwc=frames[:1], view_webm=b"",
                    env_reward_t=np.zeros(1, np.float32))
    sender.session.put(sender.keys.segments("a0"), encode(small))
    item = inbox.get(timeout=5)
    assert item is not None and item[1].segment_id == "s1"
    assert receiver.counters.get("rejected_cause/segments/too_big") == 1   # refused as too big, never decoded


def _stats_node(bus, service, node_id, incarnation=None) -> Node:
    if incarnation is not None:
        os.environ[INCARNATION_ENV] = incarnation
    try:
        return bus.node(service, node_id)
    finally:
        os.environ.pop(INCARNATION_ENV, None)


def test_only_the_launched_learner_s_stats_count(bus):
    """One forged stats/learner/... message with env_steps 1e9 used to end a ``launch.py all`` run and write its
    numbers into summary.json."""
    board = StatsBoard(bus.router, bus.cfg.run.name, guarded=SUPERVISED_SERVICES)
    board.expect("learner", "learner", "feedc0de")
    real = _stats_node(bus, "learner", "learner", "feedc0de")
    assert real.incarnation == "feedc0de" and INCARNATION_ENV not in os.environ
    real.counters.set("env_steps", 640)
    forger = bus.node("mallory", "m0")
    forged = Stats(service="learner", node_id="learner", counters={"env_steps": 1e9}, text={"incarnation": "guess"})
    elsewhere = Stats(service="learner", node_id="learner", counters={"env_steps": 2e9},
                      text={"incarnation": "feedc0de"})
    stranger = Stats(service="learner", node_id="l-9", counters={"env_steps": 3e9}, text={"incarnation": "x"})
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and board.untrusted < 3:
        forger.session.put(forger.keys.stats("learner", "learner"), encode(forged))
        forger.session.put(forger.keys.stats("mallory", "m0"), encode(elsewhere))   # not its own key
        forger.session.put(forger.keys.stats("learner", "l-9"), encode(stranger))   # a learner never started
        time.sleep(0.2)
    assert wait_for(lambda: board.value("learner", "env_steps") == 640, 5), board.summary(0)["nodes"]
    summary = board.summary(1.0)
    assert summary["env_steps"] == 640 and summary["stats_untrusted"] >= 3
    assert summary["nodes"]["learner/learner"]["env_steps"] == 640 and "learner/l-9" not in summary["nodes"]


def test_launch_all_names_every_child_s_node_so_its_stats_can_be_expected(tmp_path):
    from common.config import Config
    cfg = Config()
    cfg.actor.num_actors = 2
    children = build_children(cfg, tmp_path / "config.toml", "synthetic", tmp_path)
    nodes = {c.name: c.node for c in children}
    assert nodes == {"preference": ("preference", "preference-0"), "reward": ("reward", "reward-0"),
                     "learner": ("learner", "learner"), "actor-0": ("actor", "actor-0"),
                     "actor-1": ("actor", "actor-1"), "labeller": ("label", "synthetic-0")}


def test_a_true_reward_baseline_starts_no_reward_or_preference_service(tmp_path):
    from common.config import Config
    for reward, services in (("env", {"learner", "actor-0"}), ("env-sign", {"learner", "actor-0"}),
                             ("survival", {"learner", "actor-0"}),
                             ("model", {"preference", "reward", "learner", "actor-0"})):
        cfg = Config()
        cfg.actor.num_actors, cfg.learner.reward = 1, reward
        assert {c.name for c in build_children(cfg, tmp_path / "config.toml", "none", tmp_path)} == services, reward


def test_a_labeller_asks_and_labels_only_on_keys_of_its_own_id(bus, tmp_path):
    """Ids were client-chosen strings on one shared key; now each labeller has its own keys (an ACL ties them
    to the authenticated user) and a request naming another labeller than its key is refused and counted."""
    from common.wire import LabelAck, LabelSubmit, PairOffer, PairRequest
    from preference_service.core import PreferenceCore
    from preference_service.service import PreferenceShell

    service = bus.node("preference", "p0")
    core = PreferenceCore(tmp_path, bus.cfg.preference)
    PreferenceShell(bus.cfg, core, service)
    mallory = bus.node("label", "mallory")
    assert wait_for(lambda: bool(mallory.query(mallory.keys.pairs_next("mallory"), PairRequest(labeller="mallory"),
                                               PairOffer, 1.0)), 10)
    assert mallory.query(mallory.keys.pairs_next("alice"), PairRequest(labeller="mallory"), PairOffer) == []
    assert mallory.query(mallory.keys.pairs_next("mallory"), PairRequest(labeller="alice"), PairOffer) == []
    forged = LabelSubmit(label_id="l1", pair_id="p", lease_id="q", choice="left", labeller="alice")
    assert mallory.query(mallory.keys.labels("mallory"), forged, LabelAck) == []
    assert service.counters.get("rejected_cause/pairs/labeller") == 2
    assert service.counters.get("rejected_cause/labels/labeller") == 1
    core.close()
