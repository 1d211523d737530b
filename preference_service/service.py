"""``launch.py preference``: the preference service's Zenoh shell around :class:`PreferenceCore`.

- ``segments/*`` (subscriber, may drop): clips from actors, stored durably (SQLite WAL + files).
- ``pairs/next`` (queryable): a leased pair for one labeller, or status "none".
- ``labels`` (queryable): the reply is the ack, sent only after the label is committed.
- ``prefs`` (BLOCK publisher): each new preference, sequence-numbered; ``prefs/since/<n>`` (queryable)
  replays every preference with sequence number > n, in pages of ``wire.PREFS_PAGE``.
- ``weights/reward`` (follower, ``preference.selection = disagreement``): the newest reward ensemble ranks
  candidate pairs by disagreement (reward_service.selection).

Offline: ``--export FILE`` / ``--import FILE`` write or read the labels as JSON Lines and exit.
"""
from __future__ import annotations

import json
import logging
import os
import queue
import signal
import sys
import threading
import time

from common.config import build_arg_parser, parse_config, save_resolved
from common.metrics import MetricsLog
from common.transport import Node, WeightsFollower
from common.wire import PREFS_PAGE, Keys, LabelSubmit, PairRequest, Segment
from preference_service.core import LabelImportError, PreferenceCore
from preference_service.tasks import task_text

log = logging.getLogger("hppg.preference")

# Fault injection for tests/test_label_retry.py: SIGKILL this process right after a label's commit,
# before its ack is sent (the worst moment for durability). Never set outside tests.
FAULT_KILL_AFTER_COMMIT = "HPPG_FAULT_KILL_AFTER_COMMIT"


class PreferenceShell:
    """Wires a core to a node; separate from main() so tests can drive it in-process too."""

    def __init__(self, cfg, core: PreferenceCore, node: Node):
        self.cfg, self.core, self.node = cfg, core, node
        keys = node.keys
        self._kill_after_commit = os.environ.get(FAULT_KILL_AFTER_COMMIT) == "1"
        self.max_segment_bytes = int(cfg.preference.max_segment_mb * 2**20)
        self._outbox: queue.Queue = queue.Queue(maxsize=256)   # committed preferences waiting for prefs
        # a payload over the cap is refused before it is decoded (1 MiB of room for the non-frame fields)
        self.segments = node.subscribe(keys.segments_all(), Segment, capacity=16, when_full="drop_oldest",
                                       max_bytes=self.max_segment_bytes + 2**20)
        self.prefs_pub = node.publisher(keys.prefs(), reliable=True)
        node.serve(keys.pairs_next_all(), PairRequest, self._on_pairs_next)
        node.serve(keys.labels_all(), LabelSubmit, self._on_label)
        node.serve(keys.prefs_since_all(), None, self._on_prefs_since)
        self.reward_weights = WeightsFollower(node, "reward") if cfg.preference.selection == "disagreement" else None
        self._pusher = threading.Thread(target=self._push_prefs, daemon=True, name="prefs-push")
        self._pusher.start()

    # ---- queryables (zenoh threads; the core serialises)
    def _on_pairs_next(self, request: PairRequest, key):
        Keys.check_labeller(key, request.labeller)
        return self.core.next_pair(request)

    def _on_label(self, msg: LabelSubmit, key):
        Keys.check_labeller(key, msg.labeller)
        ack, pref = self.core.submit_label(msg)
        if self._kill_after_commit and ack.status == "stored":
            os.kill(os.getpid(), signal.SIGKILL)
        if pref is not None:   # the ack does not wait for the reward service to take the preference
            try:
                self._outbox.put_nowait(pref)
            except queue.Full:   # durable in the database; the reward service fills the gap by prefs/since
                self.node.counters.inc("prefs_not_pushed")
        return ack

    def _push_prefs(self) -> None:
        """Publish committed preferences on ``prefs`` (BLOCK) off the queryable threads."""
        while not self.node.stop.is_set():
            try:
                pref = self._outbox.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self.prefs_pub.put(pref)
            except Exception as exc:   # e.g. the session closing at shutdown
                log.debug("prefs publish failed: %s", exc)

    def _on_prefs_since(self, _request, short_key: str):
        seq = Keys.seq_from_prefs_since(short_key)
        return self.core.prefs_since(seq, PREFS_PAGE)

    # ---- main loop
    def step(self, timeout: float = 0.5, max_segments: int = 8) -> None:
        """Store the segments that arrived (at most ``max_segments``, so the caller sees ``stop`` in time)."""
        item = self.segments.get(timeout=timeout)
        done = 0
        while item is not None:
            done += 1
            short, seg = item
            if seg.obs_thwc.nbytes + len(seg.view_webm) > self.max_segment_bytes:
                self.node.reject(short, "segment_too_big", f"segment {seg.segment_id} of "
                                 f"{(seg.obs_thwc.nbytes + len(seg.view_webm)) / 2**20:.1f} MiB exceeds "
                                 "preference.max_segment_mb; dropped")
            else:
                try:
                    self.core.add_segment(seg)
                except Exception as exc:   # a bad segment is counted and dropped, the service keeps going
                    self.node.reject(short, "segment_unusable", f"segment {seg.segment_id} dropped: {exc}")
            item = self.segments.get(timeout=0) if done < max_segments else None

    def poll_reward_weights(self, force: bool = False) -> None:
        if self.reward_weights is None:
            return
        from reward_service.scoring import RewardScorer
        from reward_service.selection import DisagreementRanker

        def load(blob) -> RewardScorer:   # RewardWeightsError: refused by the follower, counted
            scorer = RewardScorer.from_weights(blob.blob)
            scorer.version = blob.version
            return scorer
        scorer = self.reward_weights.poll(force_query=force, timeout=2.0, load=load)
        if scorer is None:
            return
        self.core.ranker = DisagreementRanker(scorer)   # scores each segment once for these weights
        self.node.counters.set("reward_version", scorer.version)
        log.info("ranking pairs by disagreement with reward weights v%d", scorer.version)


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py preference", __doc__)
    parser.add_argument("--id", default="preference-0", help="this node's id (stats/preference/<id>)")
    parser.add_argument("--export", metavar="FILE.jsonl", help="write every label as JSON Lines and exit")
    parser.add_argument("--import", dest="import_file", metavar="FILE.jsonl",
                        help="add labels from a JSON Lines export (idempotent) and exit")
    parser.add_argument("--metrics-every", type=float, default=10.0, help="seconds between metrics lines")
    args, cfg = parse_config(parser, argv)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.id} %(levelname)s %(message)s")
    core = PreferenceCore(cfg.run.run_dir, cfg.preference, task_text(cfg.env.spec, cfg.preference.task_text),
                          rng=None)
    if args.export or args.import_file:
        try:
            if args.import_file:
                print(json.dumps({"imported": core.import_jsonl(args.import_file)}))
            if args.export:
                print(json.dumps({"exported": core.export_jsonl(args.export), "file": args.export}))
        except (LabelImportError, OSError) as exc:
            print(f"launch.py preference: {exc}", file=sys.stderr)
            return 1
        finally:
            core.close()
        return 0
    save_resolved(cfg, cfg.run.run_dir, "preference")
    try:
        node = Node(cfg, "preference", args.id, extra_stats=core.stats)
    except ConnectionError as exc:
        print(f"launch.py preference: {exc}", file=sys.stderr)
        core.close()
        return 1
    metrics = MetricsLog(cfg.run.run_dir, "preference")
    try:
        shell = PreferenceShell(cfg, core, node)
        shell.poll_reward_weights(force=True)
        log.info("preference service up: %s in %s", core.store.path, cfg.run.run_dir)
        last_weights = last_metrics = time.monotonic()
        while not node.stop.is_set():
            shell.step(timeout=0.5)
            now = time.monotonic()
            if now - last_weights > 2.0:
                shell.poll_reward_weights()
                last_weights = now
            if now - last_metrics > args.metrics_every:
                metrics.write(None, {**core.stats(), **node.counters.snapshot()})
                last_metrics = now
    finally:
        stopping = time.monotonic()
        node.close()
        metrics.write(None, {**core.stats(), **node.counters.snapshot()})
        metrics.close()
        core.close()
        log.info("stopped in %.1f s", time.monotonic() - stopping)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
