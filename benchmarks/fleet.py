"""fleet: N simulated actors (default 64) into one router, one learner intake and the preference service.

Recorded real payloads: a Crafter rollout of the default policy gives the trajectory chunks (T=64, the policy
state at each chunk's start) and one segment (25 model frames + its WebM clip), encoded as actors send them.
Processes, each its own interpreter: the router (``launch.py router``), the learner intake
(``_fleet_parts.py intake``: decode, validate, convert, queue; no training), the preference service
(``launch.py preference``: stores every segment it receives) and the simulated actors (``_fleet_parts.py
actors``, ``--actor-procs`` processes sharing the N actors as threads), which replay the chunks at a set rate (BLOCK)
and a fresh segment every ``actor.segment_every`` steps (DROP allowed, as actors do).

The offered rate steps up through ``--levels`` (total env steps/s); per level one JSON line: steps/s ingested,
chunks sent and received, the intake's bounded-queue drops, put→intake latency p50/p99, segments stored/s, CPU seconds per 1k ingested steps of each process, and the wire MB/s. The last
line names the saturation point (the highest level ingested at ≥ 95 % of what was offered) and the chunks
unaccounted over the whole run ``--drain-s`` after the last level (sent − received − rejected: lost, or still
queued when the intake is far behind; counted drops are the intake queue's own).
"""
from __future__ import annotations

import argparse
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _common
from _common import report
from _systems import stop_all

from common.transport import free_port
from common.wire import encode

ROOT, HERE = _common.ROOT, Path(__file__).resolve().parent
TICKS = os.sysconf("SC_CLK_TCK")


def proc_cpu(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS          # utime + stime (all threads)


def record(out: Path) -> tuple[Path, Path, int]:
    """Real chunks and one real segment of the default policy on Crafter, as encoded payloads."""
    import torch

    from actors.core import RolloutCore
    from common.config import Config
    from common.envs import make_env
    from common.models.factory import make_policy
    torch.set_num_threads(1)
    cfg = Config()
    envs = [make_env(cfg.env, seed=i) for i in range(cfg.actor.envs_per_actor)]
    policy = make_policy(cfg.policy, envs[0].action_space).eval()
    core = RolloutCore(envs, policy, "rec", cfg.actor.chunk_len, cfg.actor.segment_len, cfg.actor.segment_every)
    chunks, segments = [], []
    for _ in range(2):
        got, segs = core.collect_chunk()
        chunks += got
        segments += segs
    chunks_path, segment_path = out / "chunks.bin", out / "segment.bin"
    chunks_path.write_bytes(b"\n--chunk--\n".join(encode(c) for c in chunks))
    segment_path.write_bytes(encode(segments[0].encode(cfg.preference.clip_fps)))
    return chunks_path, segment_path, cfg.actor.segment_every


def start(argv: list[str], log, stdin=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *argv], cwd=ROOT, stdin=stdin, stdout=subprocess.PIPE, stderr=log,
                            text=True, env=dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1"))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="two levels of 10 s")
    parser.add_argument("--actors", type=int, default=64)
    parser.add_argument("--actor-procs", type=int, default=4)
    parser.add_argument("--levels", default="", help="offered env steps/s, comma-separated")
    parser.add_argument("--seconds", type=float, default=None, help="per level")
    parser.add_argument("--drain-s", type=float, default=15.0, help="wait after the last level before counting")
    args = parser.parse_args(argv)
    try:
        levels = [float(x) for x in args.levels.split(",")] if args.levels else \
            ([5000, 20000] if args.quick else [5000, 10000, 20000, 40000, 80000])
    except ValueError:
        parser.error(f"--levels must be comma-separated numbers, got {args.levels!r}")
    seconds = args.seconds or (10.0 if args.quick else 30.0)
    for name, value in (("--actors", args.actors), ("--actor-procs", args.actor_procs), ("--seconds", seconds),
                        ("--levels", min(levels))):
        if value <= 0:
            parser.error(f"{name} must be > 0, got {value}")
    tmp = Path(tempfile.mkdtemp(prefix="fleet-"))
    chunks_path, segment_path, segment_every = record(tmp)
    run, port = "fleet", free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = open(tmp / "processes.log", "w")
    router = start([str(ROOT / "launch.py"), "router", "--listen", endpoint], log)
    procs = [router]
    try:
        router.stdout.readline()                                  # "router listening on ..."
        preference = start([str(ROOT / "launch.py"), "preference", "--connect", endpoint, "--run-name", run,
                            "--run-dir", str(tmp / "run"), "--set", "preference.max_segments=100000",
                            "--set", "preference.max_disk_mb=100000"], log)
        intake = start([str(HERE / "_fleet_parts.py"), "intake", "--connect", endpoint, "--run", run], log,
                       stdin=subprocess.PIPE)
        procs += [preference, intake]
        assert intake.stdout.readline().strip() == "ready"
        per_proc = -(-args.actors // args.actor_procs)
        actor_procs = [start([str(HERE / "_fleet_parts.py"), "actors", "--connect", endpoint, "--run", run,
                              "--recorded", str(chunks_path), "--segment", str(segment_path), "--first", str(first),
                              "--count", str(min(per_proc, args.actors - first)), "--segment-every",
                              str(segment_every)], log, stdin=subprocess.PIPE)
                       for first in range(0, args.actors, per_proc)]
        procs += actor_procs
        for proc in actor_procs:
            assert proc.stdout.readline().strip() == "ready"
        time.sleep(3.0)                                           # the preference service subscribes
        db = tmp / "run" / "preference" / "preferences.sqlite"
        marks = []

        def mark(rate_per_actor: float) -> None:
            intake.stdin.write("mark\n")
            intake.stdin.flush()
            for proc in actor_procs:
                proc.stdin.write(f"{rate_per_actor}\n")
                proc.stdin.flush()
            stored = sqlite3.connect(db).execute("SELECT COUNT(*) FROM segments").fetchone()[0] if db.exists() else 0
            marks.append({"t": time.time(), "router_cpu": proc_cpu(router.pid), "pref_cpu": proc_cpu(preference.pid),
                          "segments_stored": stored})

        for level in levels:
            mark(level / args.actors)
            time.sleep(seconds)
        mark(0.0)
        time.sleep(args.drain_s)                                  # what is in flight (queued behind BLOCK) arrives
        mark(0.0)
        for proc in [intake, *actor_procs]:
            proc.stdin.close()
        got_intake = json.loads(intake.stdout.readline())
        got_actors = [json.loads(p.stdout.readline()) for p in actor_procs]
    finally:
        stop_all(*procs, timeout=30)
    chunk_bytes = len(chunks_path.read_bytes()) / max(1, chunks_path.read_bytes().count(b"\n--chunk--\n") + 1)
    lat = np.array(got_intake["latencies_ms"])
    saturated_at = None
    for k, level in enumerate(levels):
        a, b = got_intake["marks"][k], got_intake["marks"][k + 1]
        span = b["t"] - a["t"]
        steps = b.get("steps", 0) - a.get("steps", 0)
        sent = sum(p["marks"][k + 1].get("chunks", 0) - p["marks"][k].get("chunks", 0) for p in got_actors)
        sent_segments = sum(p["marks"][k + 1].get("segments", 0) - p["marks"][k].get("segments", 0)
                            for p in got_actors)
        received = b.get("chunks", 0) - a.get("chunks", 0)
        rejected = b.get("rejected", 0) - a.get("rejected", 0)
        window = lat[a["latencies"]:b["latencies"]]
        per_1k = 1000 / max(1, steps)
        m0, m1 = marks[k], marks[k + 1]
        actors_cpu = sum(p["marks"][k + 1]["cpu_s"] - p["marks"][k]["cpu_s"] for p in got_actors)
        ingested = steps / span
        if ingested >= 0.95 * level:
            saturated_at = level
        report("fleet", ingested / level, None, level=k, offered_steps_per_s=level, ingested_steps_per_s=round(ingested),
               actors=args.actors, seconds=round(span, 1), chunks_sent=sent, chunks_received=received,
               chunks_rejected=rejected,
               intake_queue_dropped=b.get("dropped", 0) - a.get("dropped", 0),
               put_to_intake_ms={"p50": round(float(np.median(window)), 2) if window.size else None,
                                 "p99": round(float(np.quantile(window, 0.99)), 2) if window.size else None},
               segments_offered_per_s=round(sent_segments / span, 1),
               segments_stored_per_s=round((m1["segments_stored"] - m0["segments_stored"]) / span, 1),
               cpu_s_per_1k_steps={"router": round((m1["router_cpu"] - m0["router_cpu"]) * per_1k, 3),
                                   "intake": round((b["cpu_s"] - a["cpu_s"]) * per_1k, 3),
                                   "preference": round((m1["pref_cpu"] - m0["pref_cpu"]) * per_1k, 3),
                                   "actors": round(actors_cpu * per_1k, 3)},
               traj_mb_per_s=round(received * chunk_bytes / span / 1e6, 1), cpus=os.cpu_count())
    first, last = got_intake["marks"][0], got_intake["marks"][-1]
    sent_total = sum(p["marks"][-1].get("chunks", 0) - p["marks"][0].get("chunks", 0) for p in got_actors)
    received_total = last.get("chunks", 0) - first.get("chunks", 0)
    rejected_total = last.get("rejected", 0) - first.get("rejected", 0)
    report("fleet", (saturated_at or 0) / 20000, 1.0, result="saturation",
           chunks_sent=sent_total, chunks_received=received_total, chunks_rejected=rejected_total,
           chunks_unaccounted=sent_total - received_total - rejected_total,   # lost, or still queued after --drain-s
           highest_level_ingested_at_95pct=saturated_at, target_steps_per_s=20000, levels=levels,
           chunk_kib=round(chunk_bytes / 1024, 1), cpus=os.cpu_count())


if __name__ == "__main__":
    main()
