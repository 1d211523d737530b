"""Zenoh trajectory-chunk throughput on this host ÷ a raw TCP socket moving the same bytes (target ≥ 1.0).

The payload is a real encoded TrajChunk (T=64, 64×64 frames, the default policy's state). Zenoh goes through a
router in this process, as in ``launch.py all``; both receivers are separate processes that materialise every
payload as Python bytes. Runs alternate (zenoh, tcp) and the median of each is compared.
"""
from __future__ import annotations

import argparse
import json
import socket
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

import _common
from _common import report

from common.config import TransportConfig
from common.transport import free_port, open_router, open_session
from common.wire import encode

HERE = Path(__file__).resolve().parent


def chunk_payload() -> bytes:
    import torch
    from actors.core import RolloutCore
    from common.config import Config
    from common.envs import make_env
    from common.models.factory import make_policy
    torch.set_num_threads(1)
    cfg = Config()
    env = make_env(cfg.env, seed=0)
    core = RolloutCore([env], make_policy(cfg.policy, env.action_space).eval(), "bench", 64, 25, 10_000)
    chunks, _ = core.collect_chunk()
    return encode(chunks[0])


def _sink(*argv) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, str(HERE / "_sink.py"), *map(str, argv)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def _result(proc) -> float:
    out = json.loads(proc.stdout.readline())
    proc.wait(timeout=60)
    return out["bytes"] / out["seconds"] / 1e6


def zenoh_run(payload: bytes, n: int, endpoint: str) -> float:
    import zenoh
    proc = _sink("zenoh", "bench/traj", endpoint, n)
    session = open_session(TransportConfig(connect=[endpoint]))
    pub = session.declare_publisher("bench/traj", congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.5)  # subscriber declaration reaches the router
    for _ in range(n):
        pub.put(payload)
    mbps = _result(proc)
    pub.undeclare()
    session.close()
    return mbps


def tcp_run(payload: bytes, n: int) -> float:
    port = free_port()
    proc = _sink("tcp", port, n)
    conn = socket.create_connection(("127.0.0.1", port))
    header = struct.pack("<Q", len(payload))
    for _ in range(n):
        conn.sendall(header)
        conn.sendall(payload)
    mbps = _result(proc)
    conn.close()
    return mbps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer messages and repeats")
    args = parser.parse_args()
    n, repeats = (200, 2) if args.quick else (1000, 3)
    payload = chunk_payload()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = open_router(TransportConfig(), [endpoint])
    zenoh_mbps, tcp_mbps = [], []
    for _ in range(repeats):
        zenoh_mbps.append(zenoh_run(payload, n, endpoint))
        tcp_mbps.append(tcp_run(payload, n))
    router.close()
    z, t = statistics.median(zenoh_mbps), statistics.median(tcp_mbps)
    report("transport", z / t, 1.0, payload_bytes=len(payload), messages=n, zenoh_mb_s=round(z, 1),
           tcp_mb_s=round(t, 1), runs=repeats)


if __name__ == "__main__":
    main()
