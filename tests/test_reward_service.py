"""The reward service as a real subprocess on a real Zenoh router: gap filling, kill -9 and restart lose no
preference and count none twice, weights published with the sequence number seen, bad messages counted.

The test process plays the preference service's side of the contract (``prefs`` publisher + the
``prefs/since/<n>`` queryable over a list of stored preferences), so the test controls exactly which
preferences were published, which were lost, and when.
"""
import json
import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from common.transport import WeightsFollower, wait_for
from common.weights_blob import read_metadata
from common.wire import PREFS_PAGE, Keys, Preference, Stats
from reward_service.scoring import RewardScorer
from reward_service.synthetic import known_reward_preferences

pytestmark = pytest.mark.timeout(150)


def to_wire(sample) -> Preference:
    return Preference(seq=sample.seq, label_id=f"label-{sample.seq}", pair_id=sample.pair_id,
                      segment_a_id=sample.segment_a, segment_b_id=sample.segment_b, mu=sample.mu,
                      labeller="oracle", obs_a_thwc=sample.obs_a_thwc, obs_b_thwc=sample.obs_b_thwc,
                      true_return_a=sample.true_return_a, true_return_b=sample.true_return_b)


class PreferenceSide:
    """What the preference service offers the reward service: stored preferences, live and by replay."""

    def __init__(self, node):
        self.node, self.stored, self.lock = node, [], threading.Lock()
        self.pub = node.publisher(node.keys.prefs(), reliable=True)
        node.serve(node.keys.prefs_since_all(), None, self._since)
        self.stats = node.subscribe(node.keys.stats("reward", "reward-0"), Stats, capacity=64,
                                    when_full="drop_oldest")
        self.latest: dict = {}

    def _since(self, _request, short_key):
        after = Keys.seq_from_prefs_since(short_key)
        with self.lock:
            return [p for p in self.stored if p.seq > after][:PREFS_PAGE]

    def store(self, prefs, publish=True, skip=()):
        for pref in prefs:
            with self.lock:
                self.stored.append(pref)
            if publish and pref.seq not in skip:
                self.pub.put(pref)

    def counters(self) -> dict:
        for _, msg in self.stats.drain():
            self.latest = msg.counters
        return self.latest

    def wait(self, predicate, timeout=60.0) -> bool:
        return wait_for(lambda: predicate(self.counters()), timeout, interval=0.1)


def configure(bus):
    rc = bus.cfg.reward
    rc.arch, rc.arch_kwargs = "small", json.dumps({"input_hw": 16, "channels": [8, 16], "hidden": 32, "dropout": 0.0})
    rc.batch_size, rc.eval_every, rc.publish_every, rc.steps_per_pref = 8, 5, 10, 2
    rc.min_prefs, rc.val_fraction, rc.checkpoint_every_s, rc.figure_every = 4, 0.2, 0.3, 1
    bus.cfg.env.size = 16
    bus.cfg.env.event_memory = "off"   # the known-reward task's RGB frames


def test_kill9_and_restart_lose_no_preference(bus):
    configure(bus)
    side = PreferenceSide(bus.node("preference", "stand-in"))
    prefs = [to_wire(s) for s in known_reward_preferences(60, segment_len=4, side=16, seed=3)]
    first = bus.spawn("reward", log_name="reward-1")
    assert side.wait(lambda c: "last_seq" in c, 60), bus.log("reward-1")

    side.store(prefs[:30], skip={7, 8, 30})        # 7, 8 and the tail (30) never arrive live: filled by query
    bus.nodes[0].session.put(bus.nodes[0].keys.prefs(), b"\x93not a preference")
    assert side.wait(lambda c: c.get("last_seq") == 30 and c.get("reward_version", 0) >= 1), \
        json.dumps(side.counters())
    assert side.counters().get("rejected/prefs", 0) >= 1 and side.counters()["prefs_trained"] == 30
    ckpt = bus.cfg.run.run_dir + "/reward/checkpoint.pt"
    assert wait_for(lambda: os.path.exists(ckpt), 10)
    version_before = side.counters()["reward_version"]

    os.kill(first.pid, signal.SIGKILL)               # no chance to checkpoint or say goodbye
    first.wait(timeout=10)
    side.store(prefs[30:50])                         # labelled while the reward service is down: lost live
    second = bus.spawn("reward", log_name="reward-2")
    assert side.wait(lambda c: c.get("last_seq", 0) >= 50, 60), bus.log("reward-2")
    side.store(prefs[50:60], skip={55})
    done = side.wait(lambda c: c.get("last_seq") == 60 and c.get("buffer_prefs") == 60
                     and c.get("reward_version", 0) > version_before)
    c = side.counters()
    assert done, (c, bus.log("reward-2"))
    assert c["prefs_trained"] == 60                  # every preference once: none lost, none counted twice
    assert c["pending_prefs"] == 0

    follower, blobs = WeightsFollower(bus.nodes[0], "reward"), []

    def latest_has_seen_all() -> bool:   # the next publication after seq 60 carries pref_seq 60
        blob = follower.poll(force_query=True, timeout=5)
        blobs[:] = [blob] if blob is not None else blobs
        return bool(blobs) and read_metadata(blobs[0].blob)["pref_seq"] == "60"
    assert wait_for(latest_has_seen_all, 30, interval=0.5), bus.log("reward-2")
    scorer = RewardScorer.from_weights(blobs[0].blob)
    assert scorer.version == blobs[0].version > version_before
    assert scorer.score(prefs[0].obs_a_thwc).shape == (4,)

    second.send_signal(signal.SIGTERM)
    assert second.wait(timeout=20) == 0, bus.log("reward-2")
    log_text = bus.log("reward-2")
    assert "resumed from" in log_text
    metrics = [json.loads(line) for line in open(bus.cfg.run.run_dir + "/metrics/reward.jsonl")]
    assert any(m["kind"] == "eval" and m.get("val_acc") is not None for m in metrics)
    assert os.path.getsize(bus.cfg.run.run_dir + "/reward/fig4_2.png") > 1000


def test_unknown_setting_fails_at_start(bus):
    proc = bus.spawn("reward", "--set", "reward.no_such_knob=1", log_name="reward-bad")
    assert proc.wait(timeout=60) == 2
    assert "reward.no_such_knob" in bus.log("reward-bad")


def test_pretrain_mode_on_first_labels_and_demonstrations(bus, tmp_path):
    from common.data.crafter_demos import write_episode
    from reward_service.synthetic import known_reward_frames

    configure(bus)
    frames, _ = known_reward_frames(40, 16, np.random.default_rng(0))
    write_episode(tmp_path / "demos" / "demo0", frames, np.zeros(40, int))
    rc = bus.cfg.reward
    rc.pretrain_labels, rc.pretrain_epochs, rc.pretrain_patience, rc.pretrain_wait_s = 20, 4, 0, 60.0
    rc.demo_dir, rc.demo_pairs, rc.publish_every = str(tmp_path / "demos"), 30, 100000
    rc.pretrain = True          # the setting `launch.py all --set reward.pretrain=true` passes (= --pretrain)
    side = PreferenceSide(bus.node("preference", "stand-in"))
    side.store([to_wire(s) for s in known_reward_preferences(20, segment_len=4, side=16, seed=8)], publish=False)
    proc = bus.spawn("reward", log_name="reward-pre")   # finds the 20 labels by replay
    assert side.wait(lambda c: c.get("reward_version", 0) >= 1, 90), bus.log("reward-pre")
    c = side.counters()
    assert c["prefs_trained"] == 20 and c["buffer_prefs"] == 20    # demonstration pairs were removed again
    metrics = [json.loads(line) for line in open(bus.cfg.run.run_dir + "/metrics/reward.jsonl")]
    assert [m["epoch"] for m in metrics if m["kind"] == "pretrain"] == [1, 2, 3, 4]
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0, bus.log("reward-pre")
    state = torch.load(bus.cfg.run.run_dir + "/reward/checkpoint.pt", weights_only=True)
    assert state["counters"]["pretrained"] == 1
    assert "+30 demonstration pairs" in bus.log("reward-pre")
    assert os.path.getsize(bus.cfg.run.run_dir + "/reward/fig4_2.png") > 1000


def test_corrupt_checkpoint_is_moved_aside_and_versions_keep_growing(bus):
    """A damaged checkpoint used to raise (UnpicklingError, not ValueError) at every start: a crash loop."""
    configure(bus)
    reward_dir = Path(bus.cfg.run.run_dir) / "reward"
    reward_dir.mkdir(parents=True)
    (reward_dir / "checkpoint.pt").write_bytes(b"PK\x03\x04 torn in half")
    (reward_dir / "published_version").write_text("7")
    side = PreferenceSide(bus.node("preference", "stand-in"))
    side.store([to_wire(s) for s in known_reward_preferences(12, segment_len=4, side=16, seed=5)], publish=False)
    proc = bus.spawn("reward", log_name="reward-corrupt")
    assert side.wait(lambda c: c.get("last_seq") == 12 and c.get("reward_version", 0) >= 8, 90), \
        (side.counters(), bus.log("reward-corrupt"))                # replayed from the store, versions above 7
    assert proc.poll() is None
    assert not (reward_dir / "checkpoint.pt").exists() or torch.load(reward_dir / "checkpoint.pt", weights_only=True)
    assert list(reward_dir.glob("checkpoint.corrupt-*.pt"))
    assert "unreadable" in bus.log("reward-corrupt")
