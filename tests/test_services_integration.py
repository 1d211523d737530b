"""Every service as its own process on a real router; garbage on every key is counted and dropped while the
loop keeps going (learner versions rise, the reward model trains, labels are stored)."""
from __future__ import annotations

import time

from common.summary import StatsBoard
from common.transport import alive_nodes, wait_for

SERVICES = [("preference", ("preference",)), ("reward", ("reward",)), ("learner", ("learner",)),
            ("actor", ("actor", "--id", "actor-0")),
            ("labeller", ("label", "--synthetic", "oracle", "--id", "synthetic-0"))]
GARBAGE = b"\x82\xa2_t\xaatraj_chunk\xa2_v\x01"   # a valid msgpack map that is not a valid message


def test_services_survive_malformed_messages_on_every_key(bus):
    bus.cfg.actor.chunk_len = 32
    bus.cfg.actor.segment_len = 10
    bus.cfg.actor.segment_every = 20
    probe = bus.node("test", "probe")
    board = StatsBoard(probe.session, bus.cfg.run.name)
    for name, argv in SERVICES:
        bus.spawn(*argv, log_name=name)
    logs = lambda: "\n".join(f"--- {n}\n{bus.log(n)[-2500:]}" for n, _ in SERVICES)  # noqa: E731
    wanted = {"preference", "reward", "learner", "actor"}
    services_up = lambda: {k.split("/")[1] for k in alive_nodes(probe.session, probe.keys)}  # noqa: E731
    assert wait_for(lambda: wanted <= services_up(), 90), f"{services_up()}\n{logs()}"
    keys = probe.keys
    expected = ("traj/evil", "weights/reward", "segments/evil", "pairs/next/probe", "labels/probe", "prefs",
                "prefs/since/x", "weights/policy")

    def inject_garbage() -> None:
        # services are alive a little before they subscribe, so garbage goes out until each one counted it
        for key in (keys.traj("evil"), keys.segments("evil"), keys.weights("policy"), keys.weights("reward"),
                    keys.prefs(), keys.stats("evil", "x")):
            probe.session.put(key, GARBAGE)
            probe.session.put(key, b"\xff\x00 truncated")
        for key in (keys.pairs_next("probe"), keys.labels("probe")):
            for reply in probe.session.get(key, payload=b"\xff\x00 junk", timeout=10):
                assert reply.err is not None, f"{key} answered junk with a success reply"
        for reply in probe.session.get(keys.prefs_since(0).replace("/0", "/x"), timeout=10):
            assert reply.err is not None, "prefs/since/x answered with a success reply"

    def all_rejected() -> bool:
        rejected = board.summary(0)["rejected"]
        if not all(rejected.get(key, 0) >= 1 for key in expected):
            inject_garbage()
            return False
        return True
    assert wait_for(all_rejected, 120, interval=2.0), f"{board.summary(0)['rejected']}\n{logs()}"

    def progressed() -> bool:
        return (board.value("learner", "policy_version") >= 3 and board.value("reward", "reward_version") >= 1
                and board.value("preference", "labels_stored") >= 5)
    assert wait_for(progressed, 240, interval=1.0), f"{board.summary(0)}\n{logs()}"
    assert all(proc.poll() is None for proc in bus.procs), logs()
    board.close()
    time.sleep(0.1)
