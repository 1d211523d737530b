"""Run inside a network namespace by test_netns_secure: an attacker's and a watcher's part; one JSON line out.

``attack DIR ENDPOINT SECONDS``: as labeller ``mallory``, serve policy weights at version 10**15, publish on
``prefs`` and ``stats/learner/learner``, ask for a pair and label as ``alice``, for SECONDS.
``watch DIR ENDPOINT MIN:MAX``: as ``actor`` (weights, stats) and ``reward`` (``prefs``), report what arrived
(for MIN seconds, then until the learner published version 1, at most MAX).
``connect DIR ENDPOINT ROGUE_DIR``: whether a client without credentials, with a wrong password or trusting
another CA can open a session.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.config import Config  # noqa: E402
from common.transport import Node, WeightsPublisher  # noqa: E402
from common.wire import (LabelAck, LabelSubmit, PairOffer, PairRequest, Preference, Stats, WeightsPart,  # noqa: E402
                         WeightsPartRequest)

RUN = "netns"
FORGED_PAIR = "forged-pair"


def _cfg(secure: Path, endpoint: str, user: str | None, password_file: Path | None = None,
         zenoh_config: Path | None = None) -> Config:
    cfg = Config()
    cfg.run.name = RUN
    cfg.transport.connect = [endpoint]
    cfg.transport.stats_every_s = 0.5
    cfg.transport.zenoh_config = str(zenoh_config or secure / f"{user or 'observer'}.json5")
    if user:
        cfg.transport.user, cfg.transport.password_file = user, str(password_file or secure / f"{user}.password")
    return cfg


def attack(secure: Path, endpoint: str, seconds: float) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import wire_samples
    node = Node(_cfg(secure, endpoint, "mallory"), "label", "mallory", handle_signals=False)
    try:
        WeightsPublisher(node, "policy").publish(10 ** 15, b"\x00" * 64)
        prefs = node.publisher(node.keys.prefs(), reliable=True)
        stats = node.publisher(node.keys.stats("learner", "learner"), reliable=True)
        forged = wire_samples.preference(seq=1)
        forged.pair_id = FORGED_PAIR
        as_alice = node.query(node.keys.pairs_next("alice"), PairRequest(labeller="alice", want_clips=False),
                              PairOffer, timeout=3)
        label = LabelSubmit(label_id="forged-label", pair_id="p", lease_id="q", choice="left", labeller="alice")
        labelled_as_alice = node.query(node.keys.labels("alice"), label, LabelAck, timeout=3)
        own_key_alice_name = node.query(node.keys.labels("mallory"), label, LabelAck, timeout=3)
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            prefs.put(forged)
            stats.put(Stats(service="learner", node_id="learner", counters={"env_steps": 1e9},
                            text={"incarnation": "forged"}))
            time.sleep(0.2)
        return {"pair_as_alice": len(as_alice), "label_as_alice": len(labelled_as_alice),
                "label_naming_alice": [a.status for a in own_key_alice_name]}
    finally:
        node.close()


def watch(secure: Path, endpoint: str, min_seconds: float, max_seconds: float) -> dict:
    actor = Node(_cfg(secure, endpoint, "actor"), "actor", "watcher", handle_signals=False)
    reward = Node(_cfg(secure, endpoint, "reward"), "reward", "watcher", handle_signals=False)
    try:
        stats = actor.subscribe(actor.keys.stats_of("learner"), Stats, capacity=4096, when_full="drop_oldest")
        prefs = reward.subscribe(reward.keys.prefs(), Preference, capacity=4096, when_full="drop_oldest")
        versions: set[int] = set()
        learner_stats, seen_prefs = [], []
        started = time.monotonic()
        while time.monotonic() < started + max_seconds:   # until the learner trained once, after min_seconds
            request = WeightsPartRequest(kind="policy", version=0, offset=0)
            versions |= {p.version for p in actor.query(actor.keys.weights_latest("policy"), request, WeightsPart,
                                                        timeout=2, every_queryable=True)}
            learner_stats += [m for _k, m in stats.drain()]
            seen_prefs += [m for _k, m in prefs.drain()]
            trained = any(m.counters.get("env_steps", 0) > 0 and m.text.get("incarnation") != "forged"
                          for m in learner_stats)
            if time.monotonic() > started + min_seconds and max(versions, default=0) >= 1 and trained:
                break
            time.sleep(0.5)
        learner_stats += [m for _k, m in stats.drain()]
        seen_prefs += [m for _k, m in prefs.drain()]
        return {"policy_versions": sorted(versions),
                "learner_env_steps": sorted({m.counters.get("env_steps", 0) for m in learner_stats
                                             if m.text.get("incarnation") != "forged"}),
                "forged_stats": sum(m.text.get("incarnation") == "forged" for m in learner_stats),
                "prefs": len(seen_prefs), "forged_prefs": sum(p.pair_id == FORGED_PAIR for p in seen_prefs)}
    finally:
        reward.close()
        actor.close()


def connect(secure: Path, endpoint: str, rogue: Path) -> dict:
    wrong = secure.parent / "wrong.password"
    wrong.write_text("wrong\n")
    attempts = {"no_credentials": _cfg(secure, endpoint, None),
                "wrong_password": _cfg(secure, endpoint, "alice", password_file=wrong),
                "untrusted_ca": _cfg(secure, endpoint, "alice", zenoh_config=rogue / "alice.json5"),
                "alice": _cfg(secure, endpoint, "alice")}
    out = {}
    for name, cfg in attempts.items():
        try:
            Node(cfg, "label", "probe", handle_signals=False).close()
            out[name] = True
        except ConnectionError:
            out[name] = False
    return out


if __name__ == "__main__":
    mode, secure_dir, endpoint, arg = sys.argv[1:5]
    if mode == "connect":
        result = connect(Path(secure_dir), endpoint, Path(arg))
    elif mode == "watch":
        result = watch(Path(secure_dir), endpoint, *map(float, arg.split(":")))
    else:
        result = attack(Path(secure_dir), endpoint, float(arg))
    print(json.dumps(result), flush=True)
