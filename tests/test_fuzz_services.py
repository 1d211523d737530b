"""Fuzz: 10,000+ malformed messages to every subscribed key and every queryable of the real preference, reward,
learner and actor services (subprocesses on a real router). No process dies, every rejection is counted by
cause, and no process's memory (RSS) grows by 10 % or more.
"""
from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import wire
from common.summary import StatsBoard
from common.transport import wait_for
from tests import wire_samples
from tests.fuzz_payloads import PayloadFactory

pytestmark = pytest.mark.timeout(400)
SERVICES = ("preference", "reward", "learner", "actor")


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def configure(bus) -> None:
    cfg = bus.cfg
    # about one segment per random-policy episode (~200 steps): the preference service's own work (clip encoding,
    # SQLite) stays small next to the fuzz, so its memory measures what the malformed messages do
    cfg.actor.chunk_len, cfg.actor.segment_len, cfg.actor.segment_every = 8, 4, 200
    pc = cfg.policy
    pc.impala_chans, pc.cnn_outsize, pc.hidsize, pc.n_blocks, pc.heads, pc.memory_len = [8, 8, 8], 32, 32, 1, 2, 16
    cfg.learner.batch_chunks, cfg.learner.minibatch_chunks, cfg.learner.aux_every = 2, 1, 2
    cfg.reward.arch, cfg.reward.arch_kwargs = "small", json.dumps({"input_hw": 64, "channels": [8, 16], "hidden": 32,
                                                                 "dropout": 0.0})
    cfg.preference.selection = "disagreement"          # the preference service also follows weights/reward


def plan(keys: wire.Keys) -> list[tuple[str, str, wire.Message, object, str]]:
    """(put|query, key, template, expected type, service that counts it) per target."""
    ann = wire.WeightsAnnounce(kind="policy", version=1, digest="ab", size=1)
    return [
        ("put", keys.traj("fuzz-actor"), wire_samples.traj_chunk(), wire.TrajChunk, "learner"),
        ("put", keys.segments("fuzz-actor"), wire_samples.segment(), wire.Segment, "preference"),
        ("put", keys.prefs(), wire_samples.preference(), wire.PREFERENCE_TYPES, "reward"),
        ("put", keys.weights("policy"), ann, wire.WeightsAnnounce, "actor"),
        ("put", keys.weights("reward"), ann, wire.WeightsAnnounce, "learner+preference"),
        ("query", keys.pairs_next("fuzz"), wire.PairRequest(labeller="fuzz"), wire.PairRequest, "preference"),
        ("query", keys.labels("u"), wire.LabelSubmit(label_id="l", pair_id="p", lease_id="q", labeller="u"),
         wire.LabelSubmit, "preference"),
    ]


BAD_SINCE = ["99999999999999999999999", "-1", "abc", "1e9", str(1 << 62), "0x10", "٣", "00000000000000000000001"]


def test_ten_thousand_malformed_messages_are_counted_and_harmless(bus):
    configure(bus)
    procs = {"preference": bus.spawn("preference", log_name="preference"),
             "reward": bus.spawn("reward", log_name="reward"),
             "learner": bus.spawn("learner", log_name="learner"),
             "actor": bus.spawn("actor", "--id", "actor-0", log_name="actor")}
    board = StatsBoard(bus.router, bus.cfg.run.name)
    session, keys = bus.router, wire.Keys(bus.cfg.run.name)
    try:
        def up() -> bool:   # ... and past their first real work (the first clip encode loads FFmpeg's libraries);
            # with no labeller the learner holds no reward model, so it is up once it waits for one
            return all(board.nodes(s) for s in SERVICES) and board.value("preference", "segments_received") > 0 \
                and board.value("learner", "waiting_for_reward") > 0
        assert wait_for(up, 240, interval=0.5), {s: bus.log(s)[-1500:] for s in SERVICES}
        factory = PayloadFactory(seed=15)
        targets = plan(keys)
        sent = {t[1]: 0 for t in targets}
        since_sent = 0

        def put(key: str, payload: bytes) -> None:
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            sent[key] += 1

        def query(key: str, payload: bytes | None) -> int:
            replies = list(session.get(key, payload=payload, timeout=10.0))
            assert replies and all(r.err is not None for r in replies), key   # answered, with an error
            return 1

        def round_of(n_per_target: int, huge: bool) -> None:
            nonlocal since_sent
            with ThreadPoolExecutor(max_workers=8) as pool:
                futures = []
                for how, key, template, expected, _ in targets:
                    for i in range(n_per_target):
                        payload = factory.make(template, expected, allow_huge=huge and i == 0)
                        if how == "put":
                            put(key, payload)
                        else:
                            futures.append(pool.submit(query, key, payload))
                            sent[key] += 1
                for i in range(n_per_target):
                    futures.append(pool.submit(query, keys.root + "/prefs/since/" + BAD_SINCE[i % len(BAD_SINCE)],
                                               factory.random_bytes()))
                    since_sent += 1
                assert sum(f.result() for f in futures) == len(futures)

        round_of(150, huge=True)                          # warm-up: every kind, 50 MB ones included
        time.sleep(3.0)
        rss_before = {name: rss_kib(p.pid) for name, p in procs.items()}
        round_of(1300, huge=False)
        total = sum(sent.values()) + since_sent
        assert total >= 10_000

        def counted(service: str, prefix: str) -> int:
            return int(sum(v for s in board.nodes(service) for k, v in s.counters.items() if k.startswith(prefix)))

        expected = {("learner", "rejected/traj/"): sent[keys.traj("fuzz-actor")],
                    ("preference", "rejected/segments/"): sent[keys.segments("fuzz-actor")],
                    ("reward", "rejected/prefs"): sent[keys.prefs()],
                    ("actor", "rejected/weights/policy"): sent[keys.weights("policy")],
                    ("learner", "rejected/weights/reward"): sent[keys.weights("reward")],
                    ("preference", "rejected/weights/reward"): sent[keys.weights("reward")],
                    ("preference", "rejected/pairs/next"): sent[keys.pairs_next("fuzz")],
                    ("preference", "rejected/labels"): sent[keys.labels("u")],
                    ("preference", "rejected/prefs/since/"): since_sent}

        def all_counted() -> bool:
            return all(counted(s, prefix) == n for (s, prefix), n in expected.items())
        ok = wait_for(all_counted, 120, interval=1.0)
        got = {f"{s} {prefix}": (counted(s, prefix), n) for (s, prefix), n in expected.items()}
        assert ok, got
        for service in SERVICES:                          # every rejection carries its cause
            assert counted(service, "rejected_cause/") == counted(service, "rejected/"), service
            assert procs[service].poll() is None, (service, bus.log(service)[-3000:])
            assert "Traceback" not in bus.log(service), (service, bus.log(service)[-3000:])
        rss_after = {name: rss_kib(p.pid) for name, p in procs.items()}
        growth = {name: rss_after[name] / rss_before[name] - 1.0 for name in procs}
        assert all(g < 0.10 for g in growth.values()), (growth, rss_before, rss_after)
        print(json.dumps({"fuzz_messages": total, "rss_growth": {k: round(v, 4) for k, v in growth.items()},
                          "causes": {s: sorted({k.split("/", 2)[2] for n in board.nodes(s) for k in n.counters
                                                if k.startswith("rejected_cause/")}) for s in SERVICES}}))
    finally:
        board.close()
