"""Transport helpers on a real router: reliable delivery, malformed input counted, weights for late joiners."""
from __future__ import annotations

import msgpack
import numpy as np

from common.transport import WeightsFollower, WeightsPublisher, digest_of, wait_for
from common.wire import Stats, TrajChunk, WeightsBlob, encode
from tests import wire_samples
from tests.bus import wait_served, wait_subscribed


def test_block_publisher_delivers_everything_and_malformed_is_counted(bus):
    sender, receiver = bus.node("actor", "a0"), bus.node("learner", "l0")
    inbox = receiver.subscribe(receiver.keys.traj_all(), TrajChunk, capacity=4)   # small: forces backpressure
    assert wait_subscribed(sender, sender.keys.traj("a0"))
    pub = sender.publisher(sender.keys.traj("a0"))
    sender.session.put(sender.keys.traj("a0"), b"\x93garbage")
    got = []
    for i in range(60):
        chunk = wire_samples.traj_chunk()
        chunk.chunk_index = i
        pub.put(chunk)
        got += [m for _, m in inbox.drain()]
    while len(got) < 60:
        item = inbox.get(timeout=5)
        assert item is not None, f"only {len(got)} of 60 chunks arrived"
        got.append(item[1])
    assert [m.chunk_index for m in got] == list(range(60))
    assert receiver.counters.get("rejected/traj/a0") == 1


def test_weights_late_joiner_fetches_latest_and_ignores_corrupt(bus):
    learner = bus.node("learner", "l0")
    publisher = WeightsPublisher(learner, "policy")
    publisher.publish(1, b"one")
    publisher.publish(2, b"two" * 100)
    actor = bus.node("actor", "late")
    follower = WeightsFollower(actor, "policy")
    assert wait_served(actor, actor.keys.weights_latest("policy"))
    blob = follower.poll(force_query=True)
    assert isinstance(blob, WeightsBlob) and (blob.version, blob.blob) == (2, b"two" * 100)
    assert follower.poll() is None                       # nothing newer announced
    publisher.publish(3, b"three")
    assert wait_for(lambda: follower._inbox.qsize() > 0, 5)
    assert follower.poll().version == 3


def test_query_handler_errors_and_bad_requests_do_not_kill_the_queryable(bus):
    server, client = bus.node("preference", "p0"), bus.node("label", "u0")
    calls = []

    def handler(request, _key):
        calls.append(request)
        if request.node_id == "boom":
            raise RuntimeError("boom")
        return Stats(service="x", node_id="y", counters={"n": float(len(calls))})
    server.serve(server.keys.labels_all(), Stats, handler)
    assert wait_served(client, client.keys.labels("u0"))
    assert client.query(client.keys.labels("u0"), Stats(service="a", node_id="boom"), Stats) == []
    assert client.counters.get("error_replies/labels/u0") == 1
    for reply in client.session.get(client.keys.labels("u0"), payload=b"not msgpack", timeout=5):
        assert reply.err is not None
    assert server.counters.get("rejected/labels/u0") == 1
    (ok,) = client.query(client.keys.labels("u0"), Stats(service="a", node_id="fine"), Stats)
    assert ok.counters["n"] == 2.0


def test_stats_published_with_counters(bus):
    watcher, worker = bus.node("status", "s0"), bus.node("actor", "a1")
    inbox = watcher.subscribe(watcher.keys.stats("actor", "a1"), Stats, when_full="drop_oldest")
    worker.counters.inc("env_steps", 5)
    item = inbox.get(timeout=5)
    assert item is not None and item[1].counters["env_steps"] == 5.0
    assert np.isfinite(list(item[1].counters.values())).all()


def test_weights_follower_counts_a_reply_with_an_odd_dtype_and_keeps_going(bus, caplog):
    """A forged ``weights/policy/latest`` reply (dtype "V0" in an array field) used to raise ValueError out of
    WeightsFollower.poll and crash-loop the actor, learner and preference service (issue 15)."""
    forger, actor = bus.node("mallory", "m0"), bus.node("actor", "a0")
    body = msgpack.unpackb(encode(WeightsBlob(kind="policy", version=5, digest="", blob=b"")), raw=False)
    body["blob"] = {"__nd__": ["V0", [3], b""]}

    def reply_raw(query):
        with query:
            query.reply(query.key_expr, msgpack.packb(body, use_bin_type=True))
    raw_q = forger.session.declare_queryable(forger.keys.weights_latest("policy"), reply_raw)
    follower = WeightsFollower(actor, "policy")
    assert wait_served(actor, actor.keys.weights_latest("policy"))
    with caplog.at_level("WARNING", logger="hppg.transport"):
        assert follower.poll(force_query=True) is None and follower.poll(force_query=True) is None
    raw_q.undeclare()
    assert actor.counters.get("rejected/weights/policy/latest") == 2
    snapshot = actor.counters.snapshot()
    assert sum(v for k, v in snapshot.items() if k.startswith("rejected_cause/weights/")) == 2
    assert sum("rejected a message" in r.message for r in caplog.records) == 1   # one line per cause


def test_each_rejection_cause_is_logged_once_and_counted(bus, caplog):
    sender, receiver = bus.node("actor", "a0"), bus.node("learner", "l0")
    inbox = receiver.subscribe(receiver.keys.traj_all(), TrajChunk, capacity=16)
    assert wait_subscribed(sender, sender.keys.traj("a0"))
    with caplog.at_level("WARNING", logger="hppg.transport"):
        for raw in (b"\xc1", b"\xc1", b"\x91\x01", encode(wire_samples.segment())):
            sender.session.put(sender.keys.traj("a0"), raw)
        assert wait_for(lambda: receiver.counters.get("rejected/traj/a0") == 4, 5)
    c = receiver.counters.snapshot()
    assert (c["rejected_cause/traj/not_msgpack"], c["rejected_cause/traj/not_map"],
            c["rejected_cause/traj/wrong_type"]) == (2, 1, 1)
    logged = [r.message for r in caplog.records if "rejected a message" in r.message]
    assert len(logged) == 3 and all(any(cause in m for m in logged) for cause in ("not_msgpack", "not_map", "wrong_type"))
    assert inbox.qsize() == 0


def test_weights_over_the_part_size_arrive_whole_in_pieces_and_a_newer_version_restarts_the_fetch(bus):
    from common.wire import WEIGHTS_PART_BYTES
    learner, actor = bus.node("learner", "l0"), bus.node("actor", "a0")
    publisher, follower = WeightsPublisher(learner, "policy"), WeightsFollower(actor, "policy")
    big = np.random.default_rng(0).integers(0, 256, 2 * WEIGHTS_PART_BYTES + 12345, np.uint8).tobytes()
    publisher.publish(1, big)
    assert wait_served(actor, actor.keys.weights_latest("policy"))
    blob = follower.poll(force_query=True)
    assert blob.version == 1 and blob.blob == big and blob.digest == digest_of(big)

    newer = big[::-1]
    fetch_part = follower._part                              # the publisher moves on after the first piece

    def part_then_publish(version, offset, timeout):
        got = fetch_part(version, offset, timeout)
        if offset == 0 and got is not None and got.version == 2:
            publisher.publish(3, newer)
        return got
    follower._part = part_then_publish
    publisher.publish(2, big + b"x")
    blob = follower.poll(force_query=True)
    assert blob.version == 3 and blob.blob == newer           # version 2 went away mid-fetch: started over
    assert actor.counters.get("rejected/weights/policy/latest") == 0


def test_weights_whose_pieces_do_not_match_their_digest_are_counted_and_ignored(bus):
    learner, actor = bus.node("learner", "l0"), bus.node("actor", "a0")
    publisher, follower = WeightsPublisher(learner, "policy"), WeightsFollower(actor, "policy")
    publisher.publish(1, b"good" * 10)
    version, digest, blob = publisher._latest
    publisher._latest = (version, digest, b"evil" * 10)       # a blob that is not what its digest says
    assert wait_served(actor, actor.keys.weights_latest("policy"))
    assert follower.poll(force_query=True) is None
    assert actor.counters.get("rejected/weights/policy/latest") == 1 and follower.held_version == -1
