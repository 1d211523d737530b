"""Test helpers: a real Zenoh router on a free loopback port, client nodes, service subprocesses."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from common.config import Config, save_resolved
from common.transport import Node, free_port, open_router, wait_for

ROOT = Path(__file__).resolve().parent.parent


class Bus:
    """A router + a Config whose transport connects to it (multicast scouting off, explicit endpoints)."""

    def __init__(self, run_dir: Path, run_name: str = "test"):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.cfg = Config()
        self.cfg.run.name = run_name
        self.cfg.run.run_dir = str(run_dir)
        self.cfg.transport.connect = [self.endpoint]
        self.cfg.transport.stats_every_s = 0.3
        # the learner trains from the first reward model, as the tests of waiting, scoring and faults expect; the
        # reward warm-up (default 250 labels, more than a test gathers) has tests of its own
        self.cfg.learner.reward_warmup_labels = 0
        self.router = open_router(self.cfg.transport, [self.endpoint])
        self.nodes: list[Node] = []
        self.procs: list[subprocess.Popen] = []

    def node(self, service: str = "test", node_id: str = "t0") -> Node:
        node = Node(self.cfg, service, node_id, handle_signals=False)
        self.nodes.append(node)
        return node

    def config_file(self, name: str = "config") -> Path:
        return save_resolved(self.cfg, self.cfg.run.run_dir, name)

    def spawn(self, *argv: str, log_name: str) -> subprocess.Popen:
        """``python launch.py <argv> --config <this bus's config>`` as a real subprocess."""
        log = open(Path(self.cfg.run.run_dir) / f"{log_name}.log", "wb")
        proc = subprocess.Popen([sys.executable, str(ROOT / "launch.py"), *argv, "--config", str(self.config_file())],
                                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.procs.append(proc)
        return proc

    def log(self, log_name: str) -> str:
        return (Path(self.cfg.run.run_dir) / f"{log_name}.log").read_text(errors="replace")

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for node in self.nodes:
            node.close()
        self.router.close()


# A node's liveliness token can reach a peer before its subscribers' and queryables' declarations do, so a test
# that sends right after seeing ``alive/...`` may send into nothing. Zenoh's matching status says when it won't.
def wait_subscribed(node: Node, key: str, timeout: float = 10.0) -> bool:
    """True once ``node``'s session knows a subscriber matching ``key``."""
    return _wait_matching(node.session.declare_publisher(key), timeout)


def wait_served(node: Node, key: str, timeout: float = 10.0) -> bool:
    """True once ``node``'s session knows a queryable matching ``key``."""
    return _wait_matching(node.session.declare_querier(key), timeout)


def _wait_matching(entity, timeout: float) -> bool:
    """Wait for a publisher's or querier's matching status, then undeclare it."""
    try:
        return wait_for(lambda: entity.matching_status.matching, timeout)
    finally:
        entity.undeclare()
