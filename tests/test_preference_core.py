"""The preference service's pure core and store on a real SQLite file and real clip files (no Zenoh)."""
from __future__ import annotations

import sqlite3
import threading
import zlib

import numpy as np
import pytest

from common.config import ConfigError, PreferenceConfig
from common.video import encode_webm
from common.wire import LabelSubmit, PairRequest, Segment, WireError, decode, encode, Preference
from preference_service.core import LabelImportError, PreferenceCore, new_id


class FakeClock:
    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def make_segment(seg_id: str, rewards=(0.0, 0.0, 1.0, 0.0), fill: int | None = None, actor: str = "actor-0"):
    length = len(rewards)
    rng = np.random.default_rng(zlib.crc32(seg_id.encode()))   # not hash(): the same frames in every process
    obs = rng.integers(0, 255, (length, 16, 16, 3), dtype=np.uint8) if fill is None else \
        np.full((length, 16, 16, 3), fill, np.uint8)
    view = np.repeat(np.repeat(obs, 2, axis=1), 2, axis=2)
    r = np.asarray(rewards, np.float32)
    return Segment(segment_id=seg_id, actor_id=actor, policy_version=3, start_step=0, obs_thwc=obs,
                   view_webm=encode_webm(view, 10.0), env_reward_t=r, true_return=float(r.sum()))


def make_core(tmp_path, clock=None, **cfg):
    return PreferenceCore(tmp_path, PreferenceConfig(**cfg), task_text="do well", clock=clock or FakeClock(),
                          rng=np.random.default_rng(0))


def label_for(offer, labeller, choice="left", label_id=None):
    return LabelSubmit(label_id=label_id or new_id(), pair_id=offer.pair_id, lease_id=offer.lease_id,
                       choice=choice, labeller=labeller, time_taken_s=1.5)


def db_count(core, table):
    con = sqlite3.connect(str(core.store.path))
    try:
        return con.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
    finally:
        con.close()


def test_segments_pairs_labels_prefs_round_trip(tmp_path):
    core = make_core(tmp_path)
    assert core.next_pair(PairRequest(labeller="ann")).status == "none"
    assert core.add_segment(make_segment("s1")) == "stored"
    assert core.add_segment(make_segment("s1")) == "duplicate"
    assert core.next_pair(PairRequest(labeller="ann")).status == "none"   # one segment is no pair
    core.add_segment(make_segment("s2", rewards=(0, 0, 0, 0)))
    offer = core.next_pair(PairRequest(labeller="ann"))
    assert offer.status == "ok" and {offer.left_segment_id, offer.right_segment_id} == {"s1", "s2"}
    assert offer.left_clip[:4] == b"\x1a\x45\xdf\xa3" and offer.right_clip[:4] == b"\x1a\x45\xdf\xa3"
    assert "webm" in offer.clip_mime and offer.task_text == "do well"
    assert 119 < offer.lease_expires_s <= 120
    decode(type(offer), encode(offer))                       # the offer satisfies the wire contract
    # the only pair is leased: nobody else gets it, and ann gets the same lease back
    assert core.next_pair(PairRequest(labeller="bob")).status == "none"
    again = core.next_pair(PairRequest(labeller="ann"))
    assert (again.pair_id, again.lease_id) == (offer.pair_id, offer.lease_id)

    ack, pref = core.submit_label(label_for(offer, "ann", "left", label_id="lab1"))
    assert ack.status == "stored"
    assert pref.seq == 1 and pref.mu == 1.0 and pref.segment_a_id == offer.left_segment_id
    left = make_segment("s1") if offer.left_segment_id == "s1" else make_segment("s2", rewards=(0, 0, 0, 0))
    np.testing.assert_array_equal(pref.obs_a_thwc, left.obs_thwc)
    assert pref.true_return_a == pytest.approx(left.true_return)
    decode(Preference, encode(pref))
    # retry of the same label id: duplicate, still exactly one label
    ack2, pref2 = core.submit_label(label_for(offer, "ann", "left", label_id="lab1"))
    assert ack2.status == "duplicate" and pref2 is None
    assert db_count(core, "labels") == 1 and db_count(core, "prefs") == 1
    assert [p.seq for p in core.prefs_since(0)] == [1] and core.prefs_since(1) == []
    assert core.stats()["labels_stored"] == 1


def test_a_preference_carries_the_true_return_of_the_steps_its_clips_show(tmp_path):
    core = make_core(tmp_path)
    core.add_segment(make_segment("s1", rewards=(0.0, 0.5, 0.0, 1.0)))   # the last step's outcome is unseen
    core.add_segment(make_segment("s2", rewards=(0.0, 0.0, 0.0, 0.0)))
    offer = core.next_pair(PairRequest(labeller="ann"))
    _, pref = core.submit_label(label_for(offer, "ann", "left"))
    returns = {pref.segment_a_id: pref.true_return_a, pref.segment_b_id: pref.true_return_b}
    assert returns == {"s1": pytest.approx(0.5), "s2": 0.0}


def test_bad_labels_get_clear_errors_and_store_nothing(tmp_path):
    clock = FakeClock()
    core = make_core(tmp_path, clock=clock, lease_s=10.0)
    for i in range(4):
        core.add_segment(make_segment(f"s{i}"))
    offer = core.next_pair(PairRequest(labeller="ann"))
    cases = {
        "unknown pair": LabelSubmit(label_id=new_id(), pair_id="nope", lease_id=offer.lease_id, choice="left",
                                    labeller="ann"),
        "unknown lease": LabelSubmit(label_id=new_id(), pair_id=offer.pair_id, lease_id="nope", choice="left",
                                     labeller="ann"),
        "another labeller": label_for(offer, "mallory"),
    }
    for expected, msg in cases.items():
        ack, pref = core.submit_label(msg)
        assert ack.status == "error" and expected in ack.message and pref is None
    assert db_count(core, "labels") == 0
    clock.t += 11.0                                            # the lease expires
    ack, _ = core.submit_label(label_for(offer, "ann"))
    assert ack.status == "error" and "expired" in ack.message
    assert db_count(core, "labels") == 0 and db_count(core, "prefs") == 0
    # the pair is re-issued to the next labeller, whose label is accepted
    reissued = core.next_pair(PairRequest(labeller="bob"))
    assert reissued.pair_id == offer.pair_id and reissued.lease_id != offer.lease_id
    ack, pref = core.submit_label(label_for(reissued, "bob", "equal"))
    assert ack.status == "stored" and pref.mu == 0.5
    # a used lease cannot carry a second, different label
    ack, _ = core.submit_label(label_for(reissued, "bob", "right"))
    assert ack.status == "error" and "already used" in ack.message
    assert db_count(core, "labels") == 1


def test_incomparable_is_stored_but_never_a_preference(tmp_path):
    core = make_core(tmp_path)
    for i in range(4):
        core.add_segment(make_segment(f"s{i}"))
    o1 = core.next_pair(PairRequest(labeller="ann"))
    ack, pref = core.submit_label(label_for(o1, "ann", "incomparable"))
    assert ack.status == "stored" and pref is None
    o2 = core.next_pair(PairRequest(labeller="ann"))
    assert o2.pair_id != o1.pair_id
    _, pref = core.submit_label(label_for(o2, "ann", "right"))
    assert pref.seq == 1 and pref.mu == 0.0                    # contiguous numbering skips incomparable
    assert db_count(core, "labels") == 2 and db_count(core, "prefs") == 1


def test_disk_is_bounded_by_evicting_old_unpaired_segments(tmp_path):
    clock = FakeClock()
    core = make_core(tmp_path, clock=clock, max_segments=3)
    for i in range(2):
        clock.t += 1
        core.add_segment(make_segment(f"old{i}"))
    offer = core.next_pair(PairRequest(labeller="ann"))       # pairs old0 + old1: they must survive
    core.submit_label(label_for(offer, "ann"))
    for i in range(5):
        clock.t += 1
        core.add_segment(make_segment(f"new{i}"))
    kept = {r[0] for r in core.store.db.execute("SELECT segment_id FROM segments")}
    assert kept == {"old0", "old1", "new2", "new3", "new4"}      # 3 never-paired + the labelled pair
    files = {p.name for p in core.clips.root.iterdir()}
    assert "new0.webm" not in files and "new0.obs.npz" not in files and "new4.webm" in files
    assert core.counters["segments_evicted"] == 2
    assert len(core.prefs_since(0)) == 1                        # a labelled pair's frames are still there


def test_disk_bytes_bound(tmp_path):
    one = make_core(tmp_path / "probe")
    one.add_segment(make_segment("probe"))
    per_segment = one.store.segment_totals()[1]
    budget_mb = 12 * per_segment / 2**20                           # room for about 12 segments
    core = make_core(tmp_path / "run", max_disk_mb=budget_mb)
    for i in range(30):
        core.add_segment(make_segment(f"s{i}"))
    count, nbytes = core.store.segment_totals()
    assert nbytes <= budget_mb * 2**20 and core.counters["segments_evicted"] > 0
    assert core.clips.disk_bytes() == nbytes and 8 <= count <= 12
    assert core.store.segment("s29") is not None                   # the newest stay


def test_new_segments_keep_flowing_when_labelled_ones_fill_the_store(tmp_path):
    core = make_core(tmp_path, max_segments=4, max_pairs_per_segment=1)
    for i in range(8):
        core.add_segment(make_segment(f"a{i}"))
        offer = core.next_pair(PairRequest(labeller="ann", want_clips=False))
        if offer.status == "ok":
            core.submit_label(label_for(offer, "ann"))
    labelled_before = core.store.count_labels()
    for i in range(6):                                               # all old segments are labelled now
        core.add_segment(make_segment(f"b{i}"))
    offer = core.next_pair(PairRequest(labeller="ann", want_clips=False))
    assert offer.status == "ok" and {offer.left_segment_id, offer.right_segment_id} <= {f"b{i}" for i in range(6)}
    assert labelled_before == 4 and core.store.count_unpaired() == 2   # 4 unpaired kept, 2 now paired


def test_double_labelled_pairs_go_to_two_distinct_labellers(tmp_path):
    core = make_core(tmp_path, double_label_fraction=1.0)
    core.add_segment(make_segment("a"))
    core.add_segment(make_segment("b"))
    first = core.next_pair(PairRequest(labeller="ann"))
    assert core.submit_label(label_for(first, "ann", "left"))[0].status == "stored"
    assert core.next_pair(PairRequest(labeller="ann")).status == "none"   # ann already labelled it
    second = core.next_pair(PairRequest(labeller="bob"))
    assert second.pair_id == first.pair_id
    core.submit_label(label_for(second, "bob", "right"))
    assert core.next_pair(PairRequest(labeller="cat")).status == "none"   # closed after two labels
    assert core.agreement() == {"pairs": 1.0, "rate": 0.0}


def test_export_import_json_lines(tmp_path):
    core = make_core(tmp_path / "a")
    for i in range(6):
        core.add_segment(make_segment(f"s{i}"))
    for choice in ("left", "equal", "incomparable"):
        offer = core.next_pair(PairRequest(labeller="ann"))
        core.submit_label(label_for(offer, "ann", choice))
    path = tmp_path / "labels.jsonl"
    assert core.export_jsonl(path) == 3
    other = make_core(tmp_path / "b")
    for i in range(6):                                         # same segments known there
        other.add_segment(make_segment(f"s{i}"))
    assert other.import_jsonl(path) == {"imported": 3, "prefs": 2}
    assert other.import_jsonl(path) == {"duplicate": 3}       # idempotent
    assert [p.mu for p in other.prefs_since(0)] == [p.mu for p in core.prefs_since(0)]
    bad = tmp_path / "bad.jsonl"
    bad.write_text(path.read_text() + '{"label_id": "x y", "choice": "left"}\n')
    third = make_core(tmp_path / "c")
    with pytest.raises(LabelImportError, match="bad.jsonl:4"):
        third.import_jsonl(bad)
    assert db_count(third, "labels") == 0                      # all or nothing


def test_disagreement_uses_the_ranker_and_falls_back_to_random(tmp_path):
    core = make_core(tmp_path, selection="disagreement", pairs_per_batch=1, oversample=10, random_share=0.0)
    for i in range(8):
        core.add_segment(make_segment(f"s{i}", fill=i * 30))
    calls = []

    def ranker(candidates, frames_of):   # stands in for ensemble disagreement: most different brightness first
        frames = [(frames_of(a), frames_of(b)) for a, b in candidates]
        calls.append(len(frames))
        gaps = [abs(float(a.mean()) - float(b.mean())) for a, b in frames]
        return list(np.argsort(gaps)[::-1])

    core.ranker = ranker
    offer = core.next_pair(PairRequest(labeller="ann"))
    assert calls == [10]
    pair = core.store.pair(offer.pair_id)
    assert pair.method == "disagreement"
    core.submit_label(label_for(offer, "ann"))

    def broken(candidates, frames_of):
        raise RuntimeError("scorer exploded")

    core.ranker = broken
    offer = core.next_pair(PairRequest(labeller="ann"))
    assert offer.status == "ok" and core.store.pair(offer.pair_id).method == "random"
    assert core.counters["ranker_errors"] == 1


def test_disagreement_picks_the_top_ranked_candidate(tmp_path):
    core = make_core(tmp_path, selection="disagreement", pairs_per_batch=2, oversample=10, random_share=0.0)
    for i in range(10):
        core.add_segment(make_segment(f"s{i}", fill=i * 25))
    seen = []

    def ranker(candidates, frames_of):
        frames = [(frames_of(a), frames_of(b)) for a, b in candidates]
        gaps = [abs(float(a.mean()) - float(b.mean())) for a, b in frames]
        seen.append(sorted(gaps, reverse=True))
        return list(np.argsort(gaps)[::-1])

    core.ranker = ranker
    offer = core.next_pair(PairRequest(labeller="ann"))
    left, right = (core._obs(offer.left_segment_id), core._obs(offer.right_segment_id))
    assert abs(float(left.mean()) - float(right.mean())) == pytest.approx(seen[0][0])
    assert core.counters["pairs_made_disagreement"] == 2      # a batch of the two best


def test_random_share_makes_that_share_of_pairs_at_random_and_the_rest_by_the_ranking(tmp_path):
    core = make_core(tmp_path, selection="disagreement", pairs_per_batch=4, oversample=5, random_share=0.5)
    for i in range(60):
        core.add_segment(make_segment(f"s{i}", fill=(i * 4) % 250))
    top_gaps = []

    def ranker(candidates, frames_of):   # most different brightness first
        frames = [(frames_of(a), frames_of(b)) for a, b in candidates]
        gaps = [abs(float(a.mean()) - float(b.mean())) for a, b in frames]
        order = list(np.argsort(gaps)[::-1])
        top_gaps.append({round(gaps[i], 3) for i in order[:4]})
        return order

    core.ranker = ranker
    methods = []
    for _ in range(24):   # every fourth request finds the pool empty and makes a batch of 4
        offer = core.next_pair(PairRequest(labeller="ann"))
        pair = core.store.pair(offer.pair_id)
        gap = round(abs(float(core._obs(pair.left_id).mean()) - float(core._obs(pair.right_id).mean())), 3)
        methods.append(pair.method)
        if pair.method == "disagreement":   # a ranked pair is one the ranker put in its batch's top 4
            assert gap in top_gaps[-1]
        core.submit_label(label_for(offer, "ann"))
    assert len(top_gaps) == 6 and len(methods) == 24
    made_random, made_ranked = core.counters["pairs_made_random"], core.counters["pairs_made_disagreement"]
    assert made_random + made_ranked == 24 and 6 <= made_random <= 18          # Binomial(24, ½): 99.3 %
    with pytest.raises(ConfigError, match="preference.random_share"):
        PreferenceConfig(random_share=1.5).validate()


def test_segment_with_inconsistent_lengths_or_no_webm_clip_is_rejected(tmp_path):
    core = make_core(tmp_path)
    seg = make_segment("s1")
    seg.env_reward_t = seg.env_reward_t[:2]
    with pytest.raises(WireError):
        core.add_segment(seg)
    not_a_clip = make_segment("s2")
    not_a_clip.view_webm = b"\x00" * 64
    with pytest.raises(WireError, match="not a WebM clip"):
        core.add_segment(not_a_clip)
    assert db_count(core, "segments") == 0 and core.counters["segments_rejected"] == 2
    assert not list((tmp_path / "clips").glob("s2*"))


@pytest.mark.parametrize("selection", ["random", "disagreement"])
def test_eight_concurrent_labellers_never_share_a_lease(tmp_path, selection):
    import time
    core = PreferenceCore(tmp_path, PreferenceConfig(double_label_fraction=0.5, selection=selection), clock=time.time,
                          rng=np.random.default_rng(0))
    # disagreement: ranking runs outside the core's lock, so threads interleave there too
    core.ranker = lambda candidates, frames_of: (time.sleep(0.003), list(range(len(candidates)))[::-1])[1]
    for i in range(40):
        core.add_segment(make_segment(f"s{i}", fill=i))
    holder: dict[str, str] = {}
    guard = threading.Lock()
    violations, stored = [], []

    def labeller(name: str):
        for _ in range(6):
            offer = core.next_pair(PairRequest(labeller=name, want_clips=False))
            if offer.status != "ok":
                continue
            with guard:
                if offer.pair_id in holder:
                    violations.append((offer.pair_id, holder[offer.pair_id], name))
                holder[offer.pair_id] = name
            time.sleep(0.002)                                  # "watching the clips"
            with guard:                                        # still leased until the label commits
                del holder[offer.pair_id]
            ack, _ = core.submit_label(label_for(offer, name, "left"))
            stored.append(ack.status)

    threads = [threading.Thread(target=labeller, args=(f"lab{i}",)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert violations == []
    assert len(stored) >= 40 and set(stored) == {"stored"}
    # from the database: each pair's leases were live one after another, never overlapping
    rows = core.store.db.execute(
        "SELECT l.pair_id, l.issued_at, COALESCE(b.stored_at, l.expires_at), l.labeller FROM leases l "
        "LEFT JOIN labels b ON b.lease_id = l.lease_id ORDER BY l.pair_id, l.issued_at").fetchall()
    by_pair: dict[str, list] = {}
    for pair_id, issued, ended, who in rows:
        by_pair.setdefault(pair_id, []).append((issued, ended, who))
    assert any(len(v) == 2 for v in by_pair.values())          # some pairs went to two labellers
    for leases in by_pair.values():
        for (_, prev_end, prev_who), (issued, _, who) in zip(leases, leases[1:]):
            assert issued >= prev_end and who != prev_who


def test_segments_are_reused_in_at_most_max_pairs_per_segment_pairs(tmp_path):
    for cap, expected_pairs in ((1, 2), (2, 4), (0, 6)):          # 4 segments: 6 distinct pairs in all
        core = make_core(tmp_path / str(cap), max_pairs_per_segment=cap)
        for i in range(4):
            core.add_segment(make_segment(f"s{i}"))
        served = 0
        while (offer := core.next_pair(PairRequest(labeller="ann", want_clips=False))).status == "ok":
            core.submit_label(label_for(offer, "ann"))
            served += 1
        assert served == expected_pairs
        counts = [r[0] for r in core.store.db.execute("SELECT times_paired FROM segments")]
        assert cap == 0 or max(counts) <= cap


def test_the_disk_bytes_bound_is_hard_even_when_labelled_segments_fill_most_of_it(tmp_path):
    """Only never-paired segments may go, and the newest 8 of them used to stay whatever the budget: with the
    labelled ones filling it, the clip files grew past max_disk_mb (11x in the audit). Now new ones are refused."""
    one = make_core(tmp_path / "probe")
    one.add_segment(make_segment("probe"))
    per_segment = one.store.segment_totals()[1]
    budget = 5.5 * per_segment
    clock = FakeClock()
    core = make_core(tmp_path / "run", clock=clock, max_disk_mb=budget / 2**20)
    for i in range(4):
        clock.t += 1
        core.add_segment(make_segment(f"old{i}"))
    for _ in range(2):                                              # old0..old3 paired and labelled
        core.submit_label(label_for(core.next_pair(PairRequest(labeller="ann")), "ann"))
    results = []
    for i in range(12):
        clock.t += 1
        results.append(core.add_segment(make_segment(f"new{i}")))
        assert core.store.segment_totals()[1] <= budget and core.clips.disk_bytes() <= budget
    kept = {r[0] for r in core.store.db.execute("SELECT segment_id FROM segments")}
    assert {"old0", "old1", "old2", "old3"} <= kept and len(kept) <= 6   # the labelled four + at most 2 new
    assert set(results) <= {"stored", "refused"} and core.counters["segments_evicted"] >= 10
    assert core.counters["segments_refused_disk_full"] == results.count("refused")
    assert len(core.prefs_since(0)) == 2


def test_only_label_commits_wait_for_the_disk(tmp_path):
    """A label's transaction commits under synchronous=FULL (fsync before the ack); leases and pairs under NORMAL,
    so pairs/next never waits for a disk flush."""
    core = make_core(tmp_path)
    statements: list[str] = []
    core.store.db.set_trace_callback(statements.append)
    core.add_segment(make_segment("s1"))
    core.add_segment(make_segment("s2", rewards=(0, 0, 0, 0)))

    def synchronous_when(sql_prefix: str) -> str:
        """The synchronous level last set before the transaction that ran ``sql_prefix``."""
        level = "FULL"                            # the store opens with FULL
        for sql in statements:
            if sql.startswith("PRAGMA synchronous="):
                level = sql.split("=")[1]
            if sql.lstrip().upper().startswith(sql_prefix):
                return level
        raise AssertionError(f"no {sql_prefix} in {statements}")

    offer = core.next_pair(PairRequest(labeller="ann"))
    assert offer.status == "ok"
    assert synchronous_when("INSERT INTO LEASES") == "NORMAL"
    statements.clear()
    ack, _ = core.submit_label(label_for(offer, "ann"))
    assert ack.status == "stored"
    assert synchronous_when("INSERT INTO LABELS") == "FULL"
    core.store.db.set_trace_callback(None)
    con = sqlite3.connect(str(core.store.path))   # and the label is in the file for another connection
    assert con.execute("SELECT COUNT(*) FROM labels").fetchone()[0] == 1
    con.close()
