"""label_load: 8 simulated labellers + 8 actors against a real preference service (DESIGN §7).

A Zenoh router runs in this process; the preference service and the 8 labellers (``launch.py label
--synthetic``) are real subprocesses; 8 actor nodes in this process publish Crafter-sized segments
(25 steps, 64×64 model frames, 256×256 viewing frames). At the end:

- double_leases: pairs whose leases were live for two labellers at the same time (target 0), from the database;
- lost_labels: labels the labellers saw acked that are not in the database (target 0);
- rss_growth: the preference service's resident memory at the end ÷ after warm-up (target < 1.10).

``--labellers N`` with N > 16 simulates the labellers as threads (``benchmarks/_labellers.py``, 25 per process,
each fetching clips, looking for ``--delay`` s, answering as the oracle) instead of one ``launch.py label`` process
each, and adds the ``pairs_next_p99_ms`` line: the 99th percentile of the ``pairs/next`` reply time over every
ask (target < 50 ms with 100 labellers).

Prints one JSON line per result and exits 0 whether or not the targets are met.
``--quick`` runs 40 s instead of 10 minutes, with a 60-segment store (300 in the full run) so that eviction
reaches its steady state before the warm-up RSS is taken.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MAX_LABELLER_PROCESSES = 16          # more labellers than this run as threads (benchmarks/_labellers.py)...
PER_PROCESS = 25                     # ...this many to a process
sys.path.insert(0, str(REPO))

from common.config import Config  # noqa: E402
from common.transport import Node, free_port, open_router, wait_for  # noqa: E402
from common.video import encode_webm  # noqa: E402
from common.wire import PairOffer, PairRequest, Segment  # noqa: E402


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def crafter_like_segment(rng: np.random.Generator, actor: str, index: int, length: int = 25) -> Segment:
    """Smooth frames with a moving square (compresses like a game screen, unlike noise)."""
    base = np.linspace(0, 255, 256, dtype=np.float32)
    view = np.empty((length, 256, 256, 3), np.uint8)
    x0, y0 = rng.integers(0, 200, 2)
    for t in range(length):
        frame = np.stack([np.add.outer(base, base) / 2, np.tile(base, (256, 1)), np.full((256, 256), 90.0)], -1)
        frame[y0:y0 + 40, (x0 + 4 * t) % 216:(x0 + 4 * t) % 216 + 40] = (250, 30, 30)
        view[t] = frame.astype(np.uint8)
    obs = view[:, ::4, ::4]
    rewards = (rng.random(length) < 0.05).astype(np.float32)
    return Segment(segment_id=f"{actor}-{index}", actor_id=actor, policy_version=1, start_step=index * 100,
                   obs_thwc=np.ascontiguousarray(obs), view_webm=encode_webm(view, 10.0), env_reward_t=rewards,
                   true_return=float(rewards.sum()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="40 s instead of 600 s")
    parser.add_argument("--seconds", type=float, default=None, help="override the duration")
    parser.add_argument("--labellers", type=int, default=8)
    parser.add_argument("--actors", type=int, default=8)
    parser.add_argument("--segments-per-s", type=float, default=4.0, help="total segment rate of all actors")
    parser.add_argument("--service-env", action="append", default=[], metavar="K=V",
                        help="environment of the service process (e.g. MALLOC_ARENA_MAX=2)")
    parser.add_argument("--keep", action="store_true", help="keep the run directory and process logs")
    parser.add_argument("--delay", type=float, default=0.5, help="each labeller's seconds per answer")
    args = parser.parse_args()
    duration = args.seconds or (40.0 if args.quick else 600.0)

    tmp = Path(tempfile.mkdtemp(prefix="label_load-"))
    cfg = Config()
    cfg.run.name = f"bench{uuid.uuid4().hex[:6]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg.transport.connect = [endpoint]
    router = open_router(cfg.transport, [endpoint])
    common = ["--connect", endpoint, "--run-name", cfg.run.name, "--run-dir", str(tmp / "run")]
    logs = open(tmp / "processes.log", "w")
    extra_env = dict(kv.split("=", 1) for kv in args.service_env)
    service = subprocess.Popen([sys.executable, "-m", "preference_service.service", *common,
                                "--set", f"preference.max_segments={60 if args.quick else 300}", "--set", "preference.lease_s=20",
                                "--set", "preference.double_label_fraction=0.2"],
                               cwd=REPO, stdout=logs, stderr=logs, env={**os.environ, **extra_env})
    actors = [Node(cfg, "actor", f"bench-actor-{i}", handle_signals=False) for i in range(args.actors)]
    probe = actors[0]
    wait_for(lambda: bool(probe.query(probe.keys.pairs_next("probe"), PairRequest(labeller="probe", want_clips=False),
                                      PairOffer, timeout=1.0)), 60.0, 0.3)
    stop = threading.Event()
    published = [0] * args.actors

    # clips made before the clock starts: encoding WebM in this process (which also runs the router) would
    # load the machine that the latencies are measured on
    pools = [[crafter_like_segment(np.random.default_rng(i), actors[i].node_id, k) for k in range(4)]
             for i in range(args.actors)]

    def actor_loop(i: int) -> None:
        pub = actors[i].publisher(actors[i].keys.segments(actors[i].node_id), reliable=False)
        period = args.actors / args.segments_per_s
        while not stop.is_set():
            template = pools[i][published[i] % len(pools[i])]
            pub.put(dataclasses.replace(template, segment_id=f"{actors[i].node_id}-{published[i]}",
                                        start_step=published[i] * 100))
            published[i] += 1
            stop.wait(period)

    threads = [threading.Thread(target=actor_loop, args=(i,), daemon=True) for i in range(args.actors)]
    for t in threads:
        t.start()
    many = args.labellers > MAX_LABELLER_PROCESSES
    if many:      # threads, PER_PROCESS to a process: 100 label clients would be 100 interpreters
        labellers = [subprocess.Popen([sys.executable, str(REPO / "benchmarks" / "_labellers.py"), "--connect",
                                       endpoint, "--run-name", cfg.run.name, "--first", str(first), "--count",
                                       str(min(PER_PROCESS, args.labellers - first)), "--delay", str(args.delay),
                                       "--seconds", str(duration)], cwd=REPO, stdout=subprocess.PIPE, stderr=logs,
                                      text=True) for first in range(0, args.labellers, PER_PROCESS)]
    else:
        labellers = [subprocess.Popen([sys.executable, "-m", "preference_service.label_client", *common,
                                       "--synthetic", "noisy", "--labeller", f"bench-lab{i}", "--delay",
                                       str(args.delay), "--set", "label.poll_s=0.3"], cwd=REPO,
                                      stdout=subprocess.PIPE, stderr=logs, text=True) for i in range(args.labellers)]
    started = time.monotonic()
    warm_up = duration * (0.5 if args.quick else 0.2)   # RSS settles once the segment store is full (evicting)
    time.sleep(warm_up)
    rss_warm = rss_mb(service.pid)
    time.sleep(duration - warm_up)
    rss_end = rss_mb(service.pid)
    stop.set()
    for t in threads:
        t.join()
    reports = []
    for proc in labellers:
        if not many:                 # the thread labellers stop by themselves after the duration
            proc.send_signal(signal.SIGTERM)
    for proc in labellers:
        out, _ = proc.communicate(timeout=120)
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        reports.append(json.loads(lines[-1]) if lines else {})
    acked = sum(r.get("acked" if many else "stored", 0) for r in reports)
    latencies = np.array([x for r in reports for x in r.get("latency_ms", [])])
    service.send_signal(signal.SIGTERM)
    service.wait(timeout=30)
    for node in actors:
        node.close()
    router.close()

    con = sqlite3.connect(str(tmp / "run" / "preference" / "preferences.sqlite"))
    stored = con.execute("SELECT COUNT(*) FROM labels").fetchone()[0]
    segments_kept = con.execute("SELECT COUNT(*) FROM segments").fetchone()[0]
    rows = con.execute(
        "SELECT l.pair_id, l.issued_at, COALESCE(b.stored_at, l.expires_at) FROM leases l "
        "LEFT JOIN labels b ON b.lease_id = l.lease_id WHERE l.labeller != 'probe' "
        "ORDER BY l.pair_id, l.issued_at").fetchall()
    con.close()
    double = 0
    last: dict[str, float] = {}
    for pair_id, issued, ended in rows:
        if pair_id in last and issued < last[pair_id]:
            double += 1
        last[pair_id] = max(last.get(pair_id, 0.0), ended)
    # every acked label must be stored; stored-but-unacked (client stopped mid-retry) is not a loss
    lost = max(acked - stored, 0)
    wall = time.monotonic() - started
    details = {"seconds": round(wall, 1), "labellers": args.labellers, "actors": args.actors,
               "segments_published": sum(published), "segments_kept": segments_kept, "labels_acked": acked,
               "labels_stored": stored, "leases": len(rows), "quick": args.quick}
    growth = rss_end / rss_warm if rss_warm else float("nan")
    lines = []
    if many:
        p99 = float(np.quantile(latencies, 0.99)) if latencies.size else float("nan")
        lines.append({"bench": "label_load", "result": "pairs_next_p99_ms", "value": round(p99, 1), "target": 50,
                      "met": p99 < 50, "p50_ms": round(float(np.median(latencies)), 1) if latencies.size else None,
                      "max_ms": round(float(latencies.max()), 1) if latencies.size else None,
                      "asks_with_pair": int(latencies.size),
                      "asks_without_pair": sum(r.get("no_pair", 0) for r in reports), "delay_s": args.delay,
                      "labeller_errors": [e for r in reports for e in r.get("errors", [])][:5],
                      **details})
    for line in (*lines, {"bench": "label_load", "result": "double_leases", "value": double, "target": 0,
                  "met": double == 0, **details},
                 {"bench": "label_load", "result": "lost_labels", "value": lost, "target": 0, "met": lost == 0,
                  **details},
                 {"bench": "label_load", "result": "rss_growth", "ratio": round(growth, 4), "target": 1.10,
                  "met": growth < 1.10, "rss_warm_mb": round(rss_warm, 1), "rss_end_mb": round(rss_end, 1),
                  **details}):
        print(json.dumps(line), flush=True)
    if args.keep:
        print(f"run directory and logs kept in {tmp}", file=sys.stderr)
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
