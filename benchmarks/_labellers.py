"""Many simulated labellers in one process (``label_load.py --labellers N`` with N > 16 starts a few of these).

Each labeller is a thread with its own labeller id on one shared Zenoh session: it asks ``pairs/next`` for a pair
with its clips (what a browser labeller fetches), times the reply, waits ``--delay`` s (the time a person looks),
answers as the oracle (the larger true return wins) on ``labels`` and waits for the ack. Prints one JSON line:
every ``pairs/next`` latency in ms, labels acked, offers without a pair.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.config import Config  # noqa: E402
from common.transport import Node  # noqa: E402
from common.wire import LabelAck, LabelSubmit, PairOffer, PairRequest  # noqa: E402


def labeller(node: Node, name: str, delay: float, stop: threading.Event, out: dict) -> None:
    try:
        ask_and_answer(node, name, delay, stop, out)
    except Exception as exc:          # reported in the JSON line: a labeller that died must not look idle
        out["errors"].append(f"{name}: {type(exc).__name__}: {exc}")


def ask_and_answer(node: Node, name: str, delay: float, stop: threading.Event, out: dict) -> None:
    while not stop.is_set():
        started = time.perf_counter()
        offers = node.query(node.keys.pairs_next(name), PairRequest(labeller=name, want_clips=True), PairOffer, 10.0)
        latency_ms = (time.perf_counter() - started) * 1000
        offer = offers[0] if offers else None
        if offer is None or offer.status != "ok":
            out["no_pair"] += 1
            stop.wait(delay)
            continue
        out["latency_ms"].append(round(latency_ms, 2))
        if stop.wait(delay):
            break
        left, right = float(offer.left_env_reward_t.sum()), float(offer.right_env_reward_t.sum())
        choice = "left" if left > right else "right" if right > left else "equal"
        label = LabelSubmit(label_id=uuid.uuid4().hex, pair_id=offer.pair_id, lease_id=offer.lease_id, choice=choice,
                            labeller=name, time_taken_s=delay)
        acks = node.query(node.keys.labels(name), label, LabelAck, 10.0)
        if acks and acks[0].status in ("stored", "duplicate"):
            out["acked"] += 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--run-name", required=True)
    parser.add_argument("--first", type=int, default=0, help="index of this process's first labeller")
    parser.add_argument("--count", type=int, required=True)
    parser.add_argument("--delay", type=float, default=2.0)
    parser.add_argument("--seconds", type=float, required=True)
    args = parser.parse_args()
    cfg = Config()
    cfg.transport.connect, cfg.run.name = [args.connect], args.run_name
    node = Node(cfg, "label", f"many-{args.first}", handle_signals=False)
    stop = threading.Event()
    results = [{"latency_ms": [], "acked": 0, "no_pair": 0, "errors": []} for _ in range(args.count)]
    threads = [threading.Thread(target=labeller, args=(node, f"many-lab{args.first + i}", args.delay, stop,
                                                        results[i]), daemon=True) for i in range(args.count)]
    for t in threads:
        t.start()
        time.sleep(args.delay / args.count)          # spread the first asks over one answer's time
    stop.wait(args.seconds)
    stop.set()
    for t in threads:
        t.join(timeout=15)
    node.close()
    print(json.dumps({"latency_ms": [x for r in results for x in r["latency_ms"]],
                      "acked": sum(r["acked"] for r in results), "no_pair": sum(r["no_pair"] for r in results),
                      "errors": [e for r in results for e in r["errors"]][:5]}),
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
