"""Hosts stood in for by network namespaces (``ip netns`` + veth pairs), for the multi-host tests.

:func:`star` makes a hub namespace (the router's host) with one veth link to each other host; host ``k`` is
``10.S.k.2`` and reaches the hub at ``10.S.k.1``. A test calls :func:`skip_unless_netns` first: where
namespaces cannot be made (not root, no ``ip``, a container without CAP_SYS_ADMIN) it is skipped, not failed.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import subprocess

import pytest


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


def skip_unless_netns() -> None:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command: network namespaces unavailable")
    probe = f"hppgprobe{os.getpid() % 100000}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"ip netns not permitted here: {made.stderr.strip()[:200]}")
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)


@contextlib.contextmanager
def star(hub: str, hosts: list[str]):
    """Yields {host: (namespace, its address, the hub's address on its link)} and the hub namespace."""
    tag = f"{os.getpid() % 10000}"
    subnet = f"10.{100 + os.getpid() % 100}"
    hub_ns = f"hppg{hub}{tag}"
    made = [hub_ns]
    try:
        _ip("netns", "add", hub_ns)
        _ip("-n", hub_ns, "link", "set", "lo", "up")
        out = {}
        for k, host in enumerate(hosts, start=1):
            ns, here, there = f"hppg{host}{tag}", f"h{tag}k{k}", f"g{tag}k{k}"
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("link", "add", here, "type", "veth", "peer", "name", there)
            _ip("link", "set", here, "netns", hub_ns)
            _ip("link", "set", there, "netns", ns)
            _ip("-n", hub_ns, "addr", "add", f"{subnet}.{k}.1/24", "dev", here)
            _ip("-n", ns, "addr", "add", f"{subnet}.{k}.2/24", "dev", there)
            for name, dev in ((hub_ns, here), (ns, there), (ns, "lo")):
                _ip("-n", name, "link", "set", dev, "up")
            out[host] = (ns, f"{subnet}.{k}.2", f"{subnet}.{k}.1")
        yield hub_ns, out
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
