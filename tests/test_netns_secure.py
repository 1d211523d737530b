"""Issue 16's 'done when': five hosts (network namespaces), a short training over TLS with user/password and
per-role ACLs, and what a labeller's credentials, no credentials and an untrusted CA can not do."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.security import client_settings, make_secure_dir
from tests.bus import ROOT
from tests.netns import skip_unless_netns, star

pytestmark = pytest.mark.timeout(300)
PORT = 17557
RUN = "netns"
PROBE = str(ROOT / "tests" / "netns_secure_probe.py")
# a tiny run: small chunks and batches, a reward model after 2 preferences
FAST = ["--set", "actor.chunk_len=16", "--set", "actor.envs_per_actor=2", "--set", "actor.segment_every=16",
        "--set", "actor.segment_len=8", "--set", "learner.batch_chunks=4", "--set", "learner.minibatch_chunks=2",
        "--set", "reward.min_prefs=2", "--set", "reward.eval_every=5", "--set", "reward.publish_every=5",
        "--set", "transport.stats_every_s=0.5"]


def _in(ns: str, *argv: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


def _probe(ns: str, *args: str, timeout: float) -> dict:
    done = subprocess.run(_in(ns, sys.executable, PROBE, *args), capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stdout + done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_secure_run_across_hosts_trains_and_keeps_a_labeller_in_its_place(tmp_path):
    skip_unless_netns()
    launch = [sys.executable, str(ROOT / "launch.py")]
    with star("router", ["learner", "actor", "services", "labeller"]) as (router_ns, hosts):
        secure = tmp_path / "secure"
        endpoint = {host: f"tls/{hub}:{PORT}" for host, (_ns, _addr, hub) in hosts.items()}
        procs: list[subprocess.Popen] = []

        def start(host: str, name: str, *argv: str, user: str) -> None:
            ns = hosts[host][0]
            log = open(tmp_path / f"{name}.log", "wb")
            procs.append(subprocess.Popen(_in(ns, *launch, *argv, "--connect", endpoint[host], "--run-name", RUN,
                                              "--run-dir", str(tmp_path / host), *FAST,
                                              *client_settings(secure, user)),
                                          stdout=log, stderr=subprocess.STDOUT, cwd=ROOT))

        def logs() -> str:
            return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-2000:]}" for p in tmp_path.glob("*.log"))

        # a second CA's files, to play a client that trusts the wrong certificate authority
        make_secure_dir(tmp_path / "rogue", RUN, [], ["tls/127.0.0.1:1"], ["alice"])
        router = subprocess.Popen(_in(router_ns, *launch, "router", "--secure", str(secure), "--run-name", RUN,
                                      "--listen", f"tls/0.0.0.0:{PORT}", "--labeller", "alice",
                                      "--labeller", "mallory", *[a for h in endpoint.values()
                                                                for a in ("--host", h[4:].split(":")[0])]),
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        procs.append(router)
        try:
            lines = [router.stdout.readline() for _ in range(2)]
            assert any("router listening" in line for line in lines), lines + [router.stdout.read()]

            connects = _probe(hosts["labeller"][0], "connect", str(secure), endpoint["labeller"],
                              str(tmp_path / "rogue"), timeout=60)
            assert connects == {"no_credentials": False, "wrong_password": False, "untrusted_ca": False,
                                "alice": True}

            start("learner", "learner", "learner", "--id", "learner", user="learner")
            start("actor", "actor", "actor", "--id", "actor-0", user="actor")
            start("services", "reward", "reward", user="reward")
            start("services", "preference", "preference", user="preference")
            start("labeller", "alice", "label", "--synthetic", "oracle", "--user", "alice", user="alice")
            watcher = subprocess.Popen(_in(hosts["actor"][0], sys.executable, PROBE, "watch", str(secure),
                                           endpoint["actor"], "12:200"),
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
            procs.append(watcher)
            attacked = _probe(hosts["labeller"][0], "attack", str(secure), endpoint["labeller"], "8", timeout=60)
            out, _ = watcher.communicate(timeout=240)
            assert watcher.returncode == 0, out + logs()
            seen = json.loads(out.strip().splitlines()[-1])

            # training progresses: the learner trained and published a new version; alice's labels got through
            assert max(seen["policy_versions"]) >= 1 and seen["prefs"] >= 1, (seen, logs())
            assert max(seen["learner_env_steps"]) > 0
            # a labeller's credentials serve no weights and publish nothing on prefs or stats/learner
            assert max(seen["policy_versions"]) < 10 ** 15 and seen["forged_prefs"] == 0 and seen["forged_stats"] == 0
            # nor can it ask for a pair or label as alice (ACL), nor name alice on its own key (the service)
            assert attacked == {"pair_as_alice": 0, "label_as_alice": 0, "label_naming_alice": []}, attacked
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.terminate()
            for proc in procs:
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
