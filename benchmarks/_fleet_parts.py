"""The processes of ``benchmarks/fleet.py``: ``intake`` (the learner's intake without training) and ``actors``
(simulated actors replaying recorded payloads). Each prints one JSON line when its stdin closes.

``intake``: subscribes ``traj/*``; every chunk is decoded and validated (``common.wire.decode``), converted and
checked as the learner does (``learner.intake.ChunkIntake``) and queued (bounded: beyond ``--queue`` chunks the
oldest is dropped and counted, as the learner's pool drops its oldest); a thread empties the queue. The put time
travels in the sample's attachment, so put→intake latency is measured on one clock.

``actors``: ``--count`` actors, threads on one session, each putting the recorded chunk payloads (BLOCK, as
actors do) at ``--steps-per-s`` env steps per second, and a segment every ``--segment-every`` steps (DROP allowed,
fresh segment id each, so the preference service stores every one it receives).
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import struct
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import zenoh  # noqa: E402

from common.config import TransportConfig  # noqa: E402
from common.transport import open_session  # noqa: E402
from common.wire import Segment, TrajChunk, WireError, decode, encode  # noqa: E402


def cpu_seconds() -> float:
    usage = os.times()
    return usage.user + usage.system


def run_intake(args) -> dict:
    from common.config import Config
    from common.envs import make_env
    from common.models.factory import make_policy
    from learner.intake import ChunkIntake, ChunkRejected, policy_signature
    cfg = Config()
    env = make_env(cfg.env, seed=0)
    obs_shape = tuple(env.observation_space.shape)
    intake = ChunkIntake(*policy_signature(make_policy(cfg.policy, env.action_space), obs_shape), obs_shape,
                         cfg.actor.chunk_len)
    queue: collections.deque = collections.deque()
    ready = threading.Condition()
    counts = collections.Counter()
    latencies_ms: list[float] = []

    def on_sample(sample) -> None:
        received = time.time()
        try:
            chunk = intake.convert(decode(TrajChunk, sample.payload.to_bytes()))
        except (WireError, ChunkRejected):
            counts["rejected"] += 1
            return
        sent = struct.unpack("<d", sample.attachment.to_bytes())[0] if sample.attachment is not None else received
        with ready:
            queue.append(chunk)
            if len(queue) > args.queue:
                queue.popleft()
                counts["dropped"] += 1
            counts["chunks"] += 1
            counts["steps"] += chunk.length
            latencies_ms.append((received - sent) * 1000)
            ready.notify()

    def consume() -> None:
        while True:
            with ready:
                while not queue:
                    ready.wait()
                queue.popleft()

    threading.Thread(target=consume, daemon=True).start()
    session = open_session(TransportConfig(connect=[args.connect]))
    sub = session.declare_subscriber(f"hppg/{args.run}/traj/*", on_sample)
    print("ready", flush=True)
    marks = []
    for line in sys.stdin:            # "mark": a level starts or ends; report counters so far
        with ready:
            marks.append({"t": time.time(), "cpu_s": cpu_seconds(), **counts, "latencies": len(latencies_ms)})
    sub.undeclare()
    session.close()
    return {"marks": marks, "latencies_ms": latencies_ms}


def run_actors(args) -> dict:
    payloads = [p for p in Path(args.recorded).read_bytes().split(b"\n--chunk--\n") if p]
    chunks = [decode(TrajChunk, p) for p in payloads]
    steps_per_chunk = chunks[0].first_t.shape[0]
    segment = decode(Segment, Path(args.segment).read_bytes())
    session = open_session(TransportConfig(connect=[args.connect]))
    stop = threading.Event()
    sent, sent_lock = collections.Counter(), threading.Lock()
    rate = threading.Event()
    state = {"steps_per_s": 0.0}

    def actor(i: int) -> None:
        name = f"fleet-{args.first + i}"
        traj = session.declare_publisher(f"hppg/{args.run}/traj/{name}", congestion_control=zenoh.CongestionControl.BLOCK)
        segs = session.declare_publisher(f"hppg/{args.run}/segments/{name}")
        k, next_at, steps = 0, time.monotonic(), 0
        while not stop.is_set():
            if state["steps_per_s"] <= 0:
                rate.wait(0.2)
                next_at = time.monotonic()
                continue
            traj.put(payloads[k % len(payloads)], attachment=struct.pack("<d", time.time()))
            with sent_lock:
                sent["chunks"] += 1
                sent["steps"] += steps_per_chunk
            k += 1
            steps += steps_per_chunk
            if steps >= args.segment_every:
                steps -= args.segment_every
                segment.segment_id, segment.actor_id = f"{name}-{k}", name
                segs.put(encode(segment))
                with sent_lock:
                    sent["segments"] += 1
            next_at += steps_per_chunk / state["steps_per_s"]
            delay = next_at - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                next_at = time.monotonic()          # behind: no burst to catch up
        traj.undeclare()
        segs.undeclare()

    threads = [threading.Thread(target=actor, args=(i,), daemon=True) for i in range(args.count)]
    for t in threads:
        t.start()
    print("ready", flush=True)
    marks = []
    for line in sys.stdin:            # "<steps/s per actor>": change the rate and report counters so far
        with sent_lock:
            marks.append({"t": time.time(), "cpu_s": cpu_seconds(), **sent})
        state["steps_per_s"] = float(line.strip() or 0)
        rate.set()
    stop.set()
    for t in threads:
        t.join(timeout=10)
    session.close()
    return {"marks": marks}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("mode", choices=["intake", "actors"])
    parser.add_argument("--connect", required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--queue", type=int, default=256)
    parser.add_argument("--recorded", default="")
    parser.add_argument("--segment", default="")
    parser.add_argument("--first", type=int, default=0)
    parser.add_argument("--count", type=int, default=1)
    parser.add_argument("--segment-every", type=int, default=400)
    args = parser.parse_args()
    result = run_intake(args) if args.mode == "intake" else run_actors(args)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
