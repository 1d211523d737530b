"""Bytes on the wire per 1k env steps of ``launch.py all``, measured the observer's way.

A client session on the system's router subscribes to ``hppg/**`` and sums every payload per key kind
(``traj``, ``segments``, ``prefs``, ``weights`` announces, ``stats``, …) while ``launch.py all`` runs to
``--steps`` trained env steps. Query replies reach no subscriber, so the policy weights the actors fetch are
summed from their ``bytes_fetched/weights/policy`` stats, or, for a build without that counter, estimated as
each announced blob's size × the actors. The denominator is the env steps the actors collected (their stats).

``--repo PATH`` runs another checkout's ``launch.py`` (e.g. ``git archive <commit> | tar -x -C PATH``), so one
script measures before and after a change; ``--set`` passes settings (``learner.publish_dtype=bfloat16``).
Prints one JSON line; ``ratio`` = total MiB per 1k env steps (report only).
"""
from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import _common
from _common import report

from common.config import TransportConfig
from common.transport import free_port, open_session
from common.wire import Stats, WeightsAnnounce, WireError, decode


class Observer:
    """Sums payload bytes per key kind under ``hppg/<run>/``; keeps the newest stats per node."""

    def __init__(self, endpoint: str, run: str, timeout: float = 120.0):
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.session = open_session(TransportConfig(connect=[endpoint]))
                break
            except ConnectionError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        self.prefix = f"hppg/{run}/"
        self.bytes: collections.Counter[str] = collections.Counter()
        self.messages: collections.Counter[str] = collections.Counter()
        self.stats: dict[str, dict[str, float]] = {}
        self.announced_policy_bytes = 0
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber("hppg/**", self._on_sample)

    def _on_sample(self, sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if not key.startswith(self.prefix):
            return
        kind = key[len(self.prefix):].split("/")[0]
        with self._lock:
            self.bytes[kind] += len(payload)
            self.messages[kind] += 1
        try:
            if kind == "stats":
                msg = decode(Stats, payload)
                with self._lock:
                    self.stats[f"{msg.service}/{msg.node_id}"] = dict(msg.counters)
            elif key.endswith("/weights/policy"):
                with self._lock:
                    self.announced_policy_bytes += decode(WeightsAnnounce, payload).size
        except WireError:
            pass

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def measure(repo: Path, steps: int, sets: list[str], run_dir: Path) -> dict:
    port, run = free_port(), "wirebytes"
    argv = [sys.executable, str(repo / "launch.py"), "all", "--run-dir", str(run_dir), "--port", str(port),
            "--run-name", run, "--max-env-steps", str(steps), "--labeller", "synthetic"]
    for item in sets:
        argv += ["--set", item]
    log = open(run_dir.parent / f"{run_dir.name}.log", "wb")
    proc = subprocess.Popen(argv, cwd=repo, stdout=log, stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONPATH=str(repo)))
    observer = None
    try:
        observer = Observer(f"tcp/127.0.0.1:{port}", run)
        proc.wait(timeout=3600)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=60)
        if observer is not None:
            observer.close()
    actors = {k: v for k, v in observer.stats.items() if k.startswith("actor/")}
    env_steps = sum(v.get("env_steps", 0) for v in actors.values())
    fetched = sum(v.get("bytes_fetched/weights/policy", 0) for v in actors.values())
    weights_how = "actor stats"
    if not fetched:
        fetched, weights_how = observer.announced_policy_bytes * len(actors), "announced size x actors"
    per_1k = {kind: round(b / 2 ** 20 * 1000 / max(1, env_steps), 3) for kind, b in sorted(observer.bytes.items())}
    per_1k["weights_fetched"] = round(fetched / 2 ** 20 * 1000 / max(1, env_steps), 3)
    per_message = {kind: round(observer.bytes[kind] / observer.messages[kind] / 1024, 1) for kind in observer.bytes}
    return {"mib_per_1k_env_steps": per_1k, "total_mib_per_1k_env_steps": round(sum(per_1k.values()), 3),
            "kib_per_message": per_message, "messages": dict(observer.messages), "env_steps_collected": env_steps,
            "weights_counted_by": weights_how, "exit_code": proc.returncode}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="2k trained env steps instead of 10k")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--repo", type=Path, default=_common.ROOT, help="checkout whose launch.py runs")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = parser.parse_args()
    steps = args.steps or (2000 if args.quick else 10000)
    with tempfile.TemporaryDirectory() as tmp:
        result = measure(args.repo.resolve(), steps, args.overrides, Path(tmp) / "run")
    report("wire_bytes", result["total_mib_per_1k_env_steps"], None, repo=str(args.repo), steps=steps,
           overrides=args.overrides, **result)


if __name__ == "__main__":
    main()
