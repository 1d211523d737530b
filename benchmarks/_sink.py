"""A receiving process for the transport benchmarks: ``zenoh KEY ENDPOINT N`` or ``tcp PORT N``.

Counts N messages, then prints ``{"bytes": ..., "seconds": ...}`` measured from the first message.
"""
from __future__ import annotations

import json
import socket
import struct
import sys
import threading
import time

import _common  # noqa: F401  (puts the repo on sys.path)


def zenoh_sink(key: str, endpoint: str, n: int) -> None:
    from common.config import TransportConfig
    from common.transport import open_session
    session = open_session(TransportConfig(connect=[endpoint]))
    done, state = threading.Event(), {"count": 0, "bytes": 0, "t0": None}

    def on_sample(sample):
        payload = sample.payload.to_bytes()
        if state["t0"] is None:
            state["t0"] = time.perf_counter()
        state["count"] += 1
        state["bytes"] += len(payload)
        if state["count"] >= n:
            state["t1"] = time.perf_counter()
            done.set()
    sub = session.declare_subscriber(key, on_sample)
    print("ready", flush=True)
    done.wait(300)
    sub.undeclare()
    session.close()
    print(json.dumps({"bytes": state["bytes"], "seconds": state["t1"] - state["t0"]}), flush=True)


def tcp_sink(port: int, n: int) -> None:
    server = socket.create_server(("127.0.0.1", port))
    print("ready", flush=True)
    conn, _ = server.accept()
    total, t0 = 0, None
    for _ in range(n):
        header = _recv_exact(conn, 8)
        if t0 is None:
            t0 = time.perf_counter()
        (size,) = struct.unpack("<Q", header)
        buf = bytearray(size)
        view, got = memoryview(buf), 0
        while got < size:
            got += conn.recv_into(view[got:], size - got)
        total += size
    print(json.dumps({"bytes": total, "seconds": time.perf_counter() - t0}), flush=True)


def _recv_exact(conn, size: int) -> bytes:
    data = b""
    while len(data) < size:
        data += conn.recv(size - len(data))
    return data


if __name__ == "__main__":
    if sys.argv[1] == "zenoh":
        zenoh_sink(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    else:
        tcp_sink(int(sys.argv[2]), int(sys.argv[3]))
