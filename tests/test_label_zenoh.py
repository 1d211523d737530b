"""The preference service as a real subprocess behind a real Zenoh router (loopback, free port, no multicast).

- kill -9 between a label's commit and its ack: the client retries, exactly one label is stored.
- eight simulated labellers (real ``launch.py label --synthetic`` subprocesses) at once: no pair leased to
  two of them at the same time, and every acked label is in the database.
"""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from common.transport import Node, wait_for
from common.video import encode_webm
from common.wire import LabelSubmit, PairOffer, PairRequest, Preference, Segment
from preference_service.label_client import LabelLink
from preference_service.service import FAULT_KILL_AFTER_COMMIT
from tests.bus import Bus

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)


class LabelBus(Bus):
    """The shared test bus plus helpers to start the preference service and talk to it."""

    def __init__(self, tmp_path: Path):
        super().__init__(tmp_path / "run", run_name=f"t{uuid.uuid4().hex[:8]}")
        self.tmp = tmp_path
        self.run_name = self.cfg.run.name
        self.run_dir = Path(self.cfg.run.run_dir)

    @property
    def db_path(self) -> Path:
        return self.run_dir / "preference" / "preferences.sqlite"

    def common_args(self) -> list[str]:
        return ["--connect", self.endpoint, "--run-name", self.run_name, "--run-dir", str(self.run_dir),
                "--set", "transport.stats_every_s=0.5"]

    def start(self, module: str, args: list[str], env: dict | None = None, log_name: str = "") -> subprocess.Popen:
        log = open(self.tmp / f"{log_name or module}.{len(self.procs)}.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", module, *self.common_args(), *args], cwd=REPO,
                                env={**os.environ, **(env or {})}, stdout=subprocess.PIPE, stderr=log, text=True)
        self.procs.append(proc)
        return proc

    def start_service(self, *extra: str, env: dict | None = None) -> subprocess.Popen:
        proc = self.start("preference_service.service", list(extra), env=env, log_name="preference")
        return proc

    def node(self, name: str) -> Node:
        return super().node("test", name)

    def wait_ready(self, node: Node, timeout: float = 30.0) -> None:
        """The service answers pairs/next (its segment subscriber is declared before its queryables)."""
        def answered():
            return bool(node.query(node.keys.pairs_next("probe"), PairRequest(labeller="probe", want_clips=False),
                                   PairOffer, timeout=1.0))
        assert wait_for(answered, timeout, interval=0.2), "preference service did not come up"

    def publish_segments(self, node: Node, n: int, length: int = 6, view: int = 64, seed: int = 0) -> None:
        pub = node.publisher(node.keys.segments("actor-t"), reliable=True)
        rng = np.random.default_rng(seed)
        for i in range(n):
            obs = rng.integers(0, 255, (length, 64, 64, 3), dtype=np.uint8)
            frames = np.repeat(np.repeat(obs[:, :, :, :], view // 64, axis=1), view // 64, axis=2)
            rewards = np.zeros(length, np.float32)
            rewards[rng.integers(length)] = float(i % 4)
            pub.put(Segment(segment_id=f"seg{seed}-{i}", actor_id="actor-t", policy_version=1, start_step=i * 10,
                            obs_thwc=obs, view_webm=encode_webm(frames, 10.0), env_reward_t=rewards, true_return=float(rewards.sum())))
            if i % 8 == 7 or i == n - 1:   # segments may drop by design (small inbox): pace like an actor
                assert wait_for(lambda: self.count("segments") >= min(i + 1, n), 30.0, 0.1), "segments lost"

    def count(self, table: str, where: str = "") -> int:
        if not self.db_path.exists():
            return 0
        con = sqlite3.connect(str(self.db_path), timeout=10)
        try:
            return con.execute(f"SELECT COUNT(*) FROM {table} {where}").fetchone()[0]
        except sqlite3.OperationalError:
            return 0
        finally:
            con.close()


@pytest.fixture
def bus(tmp_path):
    b = LabelBus(tmp_path)
    yield b
    b.close()


def test_kill_9_between_commit_and_ack_stores_exactly_one_label(bus):
    service = bus.start_service(env={FAULT_KILL_AFTER_COMMIT: "1"})
    node = bus.node("client")
    bus.wait_ready(node)
    bus.publish_segments(node, 4)
    link = LabelLink(node, "ann", query_timeout_s=2.0)
    offer = link.next_pair(want_clips=False)
    assert offer.status == "ok"
    label = LabelSubmit(label_id=uuid.uuid4().hex, pair_id=offer.pair_id, lease_id=offer.lease_id, choice="left",
                        labeller="ann", time_taken_s=2.0)
    result = {}
    sender = threading.Thread(target=lambda: result.setdefault("ack", link.submit(label, retry_for_s=90.0,
                                                                                     retry_every_s=0.3)))
    sender.start()
    assert service.wait(timeout=30) == -signal.SIGKILL          # died after the commit, before any ack
    assert bus.count("labels") == 1                              # the commit survived kill -9
    time.sleep(1.0)                                              # the client keeps retrying meanwhile
    assert "ack" not in result
    bus.start_service()                                          # same run dir, same database
    sender.join(timeout=60)
    assert result["ack"].status == "duplicate"                   # the retry found the committed label
    assert node.counters.get("label_retries") >= 1
    assert bus.count("labels") == 1 and bus.count("prefs") == 1
    # the preference never went out on prefs before the kill; replay from 0 delivers it
    replay = node.query(node.keys.prefs_since(0), None, Preference, timeout=5.0)
    assert [(p.seq, p.label_id, p.mu) for p in replay] == [(1, label.label_id, 1.0)]


def test_eight_simulated_labellers_never_share_a_pair(bus):
    bus.start_service("--set", "preference.double_label_fraction=0.3", "--set", "preference.lease_s=30")
    node = bus.node("client")
    bus.wait_ready(node)
    bus.publish_segments(node, 40)
    per_labeller = 4
    labellers = [bus.start("preference_service.label_client",
                           ["--synthetic", "oracle", "--labeller", f"lab{i}", "--max-labels", str(per_labeller),
                            "--set", "label.poll_s=0.2"], log_name=f"lab{i}") for i in range(8)]
    reports = []
    for proc in labellers:
        out, _ = proc.communicate(timeout=90)
        assert proc.returncode == 0
        reports.append(json.loads(out.strip().splitlines()[-1]))
    acked = sum(r.get("stored", 0) + r.get("duplicate", 0) for r in reports)
    assert acked == 8 * per_labeller
    assert bus.count("labels") == acked                          # nothing lost, nothing doubled
    con = sqlite3.connect(str(bus.db_path))
    rows = con.execute(
        "SELECT l.pair_id, l.issued_at, COALESCE(b.stored_at, l.expires_at), l.labeller FROM leases l "
        "LEFT JOIN labels b ON b.lease_id = l.lease_id WHERE l.labeller != 'probe' "
        "ORDER BY l.pair_id, l.issued_at").fetchall()
    choices = dict(con.execute("SELECT choice, COUNT(*) FROM labels GROUP BY choice").fetchall())
    con.close()
    by_pair: dict[str, list] = {}
    for pair_id, issued, ended, who in rows:
        by_pair.setdefault(pair_id, []).append((issued, ended, who))
    for leases in by_pair.values():
        for (_, prev_end, prev_who), (issued, _, who) in zip(leases, leases[1:]):
            assert issued >= prev_end, "a pair was leased to two labellers at once"
            assert who != prev_who
    assert set(choices) <= {"left", "right", "equal"}          # the oracle never skips
    # bad input over the wire: a label for an unknown pair is refused and stores nothing
    ack = LabelLink(node, "lab0").submit(LabelSubmit(label_id=uuid.uuid4().hex, pair_id="nopair", lease_id="nolease",
                                                     choice="left", labeller="lab0"))
    assert ack.status == "error" and "unknown pair" in ack.message
    assert bus.count("labels") == acked


def test_disagreement_selection_uses_the_newest_reward_weights(bus):
    from common.transport import WeightsPublisher
    from reward_service.ensemble import RewardEnsemble
    from reward_service.normalise import RewardNormaliser
    from reward_service.scoring import export_weights

    node = bus.node("reward-feed")
    ensemble = RewardEnsemble("small", {"input_hw": 64, "channels": [4], "hidden": 4, "dropout": 0.0}, 3)
    WeightsPublisher(node, "reward").publish(1, export_weights(ensemble, RewardNormaliser(3), 1, 0))
    bus.start_service("--set", "preference.selection=disagreement", "--set", "preference.pairs_per_batch=1",
                      "--set", "preference.oversample=10", "--set", "preference.random_share=0")
    bus.wait_ready(node)
    bus.publish_segments(node, 12)
    link = LabelLink(node, "ann", query_timeout_s=10.0)
    offer = _wait_offer(link)
    con = sqlite3.connect(str(bus.db_path))
    method = con.execute("SELECT method FROM pairs WHERE pair_id=?", (offer.pair_id,)).fetchone()[0]
    con.close()
    assert method == "disagreement"


def _wait_offer(link: LabelLink, timeout: float = 30.0) -> PairOffer:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        offer = link.next_pair(want_clips=False)
        if offer.status == "ok":
            return offer
        time.sleep(0.2)
    raise AssertionError("no pair offered")


def test_malformed_and_oversized_segments_are_counted_and_dropped(bus):
    from common.summary import StatsBoard

    board = StatsBoard(bus.router, bus.run_name)
    bus.start_service("--set", "preference.max_segment_mb=0.5")
    node = bus.node("actor-feed")
    bus.wait_ready(node)
    node.session.put(node.keys.segments("actor-bad"), b"\x93garbage")
    big = np.zeros((80, 64, 64, 3), np.uint8)                       # 0.94 MiB of frames > the 0.5 MiB cap
    node.publisher(node.keys.segments("actor-big"), reliable=True).put(Segment(
        segment_id="big", actor_id="actor-big", obs_thwc=big, view_webm=encode_webm(big[:2], 10.0),
        env_reward_t=np.zeros(80, np.float32)))
    bus.publish_segments(node, 2)                                    # the service keeps working
    # wait for the stats that say so, not for a time: the database is written before the next stats go out
    assert wait_for(lambda: board.value("preference", "rejected/segments/actor-bad") == 1
                    and board.value("preference", "rejected/segments/actor-big") == 1
                    and board.value("preference", "segments_received") == 2, 30.0), board.summary(0)["nodes"]
    assert bus.count("segments") == 2 and bus.count("segments", "WHERE segment_id='big'") == 0
