"""Separate hosts stood in for by network namespaces (`tests/netns.py`: `ip netns` + veth):
a router on host A, an actor on host B that only knows `--connect tcp/10.x.y.1:PORT`."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.bus import ROOT
from tests.netns import skip_unless_netns, star

PORT = 17447


@pytest.fixture
def two_hosts():
    skip_unless_netns()
    with star("routerA", ["actorB"]) as (host_a, hosts):
        host_b, _addr_b, addr_a = hosts["actorB"]
        yield host_a, host_b, addr_a


def test_actor_on_another_host_reaches_the_learner_through_the_router(two_hosts, tmp_path):
    host_a, host_b, addr_a = two_hosts
    endpoint = f"tcp/{addr_a}:{PORT}"
    launch = [sys.executable, str(ROOT / "launch.py")]
    router = subprocess.Popen(["ip", "netns", "exec", host_a, *launch, "router", "--listen", endpoint,
                               "--run-name", "netns"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    actor = None
    try:
        assert "router listening" in router.stdout.readline()
        actor = subprocess.Popen(["ip", "netns", "exec", host_b, *launch, "actor", "--id", "remote-1",
                                  "--connect", endpoint, "--run-name", "netns", "--run-dir", str(tmp_path),
                                  "--set", "actor.chunk_len=8"],
                                 stdout=open(tmp_path / "actor.log", "wb"), stderr=subprocess.STDOUT)
        probe = subprocess.run(["ip", "netns", "exec", host_a, sys.executable, str(ROOT / "tests/netns_probe.py"),
                                endpoint, "90"], capture_output=True, text=True, timeout=150)
        assert probe.returncode == 0, probe.stdout + probe.stderr + (tmp_path / "actor.log").read_text()
        result = json.loads(probe.stdout.strip().splitlines()[-1])
        assert result == {"ok": True, "key": "traj/remote-1", "policy_version": 5, "steps": 8}
    finally:
        for proc in (actor, router):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=15)
