"""``launch.py actor``: the rollout actor's Zenoh shell around :class:`actors.core.RolloutCore`.

Publishes trajectory chunks on ``traj/<actor>`` (BLOCK: never silently lost) and segments on
``segments/<actor>`` (may drop; their viewing clips are encoded to WebM on a thread of their own, off the rollout
loop: :class:`SegmentSender`), and picks up new policy weights between chunks (``weights/policy``;
a late joiner fetches the latest by query and waits for the first version before acting, so every
chunk it sends was produced by weights the learner knows). Flow control (``actors/flow.py``) waits for a new
version between batches, except while the learner's stats say it waits for its first reward model.
"""
from __future__ import annotations

import logging
import os
import queue
import sys
import threading
import time

import torch

from actors.core import RolloutCore, RolloutInterrupted, SegmentFrames
from common.config import build_arg_parser, first_segments_per_env, parse_config, save_resolved
from common.envs.pool import make_envs
from common.models.factory import make_policy
from actors.flow import ChunkCredit
from common.transport import Node, WeightsFollower, alive_nodes
from common.weights_blob import WeightsBlobError, unpack_state
from common.wire import Stats

log = logging.getLogger("hppg.actor")


def load_policy_blob(policy: torch.nn.Module, blob: bytes) -> None:
    """Load a policy weights blob (safetensors state dict) into ``policy``; raises WeightsBlobError (then
    ``policy`` is unchanged: NaN or infinite weights are refused before anything is copied)."""
    tensors, _meta = unpack_state(blob)
    bad = next((name for name, t in tensors.items() if t.is_floating_point() and not torch.isfinite(t).all()), None)
    if bad is not None:
        raise WeightsBlobError(f"policy weights: non-finite values in {bad!r}")
    try:
        policy.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise WeightsBlobError(f"policy weights do not fit this policy: {exc}") from None


class SegmentSender:
    """Encodes finished segments' viewing clips (VP8/WebM, ~0.15 CPU-s each; opencv releases the GIL) and
    publishes them, on one thread, so the rollout loop never waits for a video encoder. At most ``capacity``
    segments wait; beyond that the oldest is dropped and counted (``dropped/segments_encode``), as segments may be."""

    def __init__(self, node: Node, publisher, fps: float, capacity: int = 8):
        self.node, self.publisher, self.fps = node, publisher, fps
        self._queue: queue.Queue[SegmentFrames | None] = queue.Queue(maxsize=capacity)
        self._thread = threading.Thread(target=self._loop, name="segment-encode", daemon=True)
        self._thread.start()

    def send(self, frames: SegmentFrames) -> None:
        while True:
            try:
                self._queue.put_nowait(frames)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.node.counters.inc("dropped/segments_encode")
                except queue.Empty:
                    pass

    def _loop(self) -> None:
        while (frames := self._queue.get()) is not None:
            started = time.perf_counter()
            try:
                segment = frames.encode(self.fps)
            except Exception as exc:      # an encoder failure costs this clip, never the actor
                self.node.counters.inc("segments_encode_failed")
                log.warning("segment %s not sent: its clip did not encode: %s", frames.segment_id, exc)
                continue
            self.node.counters.inc("seconds/segment_encode", time.perf_counter() - started)
            self.publisher.put(segment)

    def close(self, timeout: float = 5.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout)


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py actor", __doc__)
    parser.add_argument("--id", default="actor-0", help="this actor's id (key traj/<id>)")
    args, cfg = parse_config(parser, argv)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.id} %(levelname)s %(message)s")
    save_resolved(cfg, cfg.run.run_dir, f"actor.{args.id}")
    torch.set_num_threads(1)
    if cfg.actor.nice:
        os.nice(cfg.actor.nice)   # before the env workers start: they inherit it
    seed = cfg.run.seed * 7919 + sum(map(ord, args.id))
    # env workers are spawned before the Zenoh session opens (a fork after it hangs; spawn is safe either way)
    envs = make_envs(cfg.env, [seed + i for i in range(cfg.actor.envs_per_actor)], cfg.actor.env_workers)
    policy = make_policy(cfg.policy, envs.action_space).eval()
    core = RolloutCore(envs, policy, args.id, cfg.actor.chunk_len, cfg.actor.segment_len, cfg.actor.segment_every,
                       seed=seed, deterministic=cfg.actor.deterministic,
                       first_segments=first_segments_per_env(cfg),
                       first_segment_every=cfg.actor.first_segment_every)

    node = Node(cfg, "actor", args.id, extra_stats=lambda: {
        "env_steps": core.env_steps, "policy_version": core.policy_version, "chunks": core.chunks_made,
        "episodes": len(core.episodes.returns),
        "mean_return_last20": (sum(core.episodes.returns[-20:]) / len(core.episodes.returns[-20:])
                               if core.episodes.returns else 0.0),
        "seconds/env_workers_cpu": envs.worker_cpu_seconds(),   # their CPU is not in seconds/process_cpu
        **{f"seconds/{part}": s for part, s in core.seconds.items()}})
    segment_sender: SegmentSender | None = None
    try:
        traj_pub = node.publisher(node.keys.traj(args.id), reliable=True)
        seg_pub = node.publisher(node.keys.segments(args.id), reliable=False)
        segment_sender = SegmentSender(node, seg_pub, cfg.preference.clip_fps)
        follower = WeightsFollower(node, "policy")
        if not _wait_for_first_weights(node, follower, policy, core):
            return 0
        def share() -> int:
            return chunks_per_version(cfg, lambda: _count_actors(node))

        credit = ChunkCredit(share(), cfg.actor.chunks_ahead)
        learner = LearnerWatch(node)
        core.stop_requested = node.stop.is_set
        while not node.stop.is_set():
            core.record_segments = seg_pub.has_subscribers()   # no preference service: no viewing frames rendered
            try:
                chunks, segments = core.collect_chunk()
            except RolloutInterrupted:
                break
            started = time.perf_counter()
            for chunk in chunks:
                traj_pub.put(chunk)
            for segment in segments:
                segment_sender.send(segment)
            node.counters.inc("seconds/publish", time.perf_counter() - started)
            credit.spend()
            version = core.policy_version
            _follow(follower, policy, core, node)
            if core.policy_version == version and credit.exhausted() and not learner.waiting_for_reward():
                _wait_for_newer_weights(node, follower, policy, core, cfg.actor.max_wait_for_weights_s, learner)
            if core.policy_version != version or credit.exhausted():   # a new version, or waited long enough
                credit.on_new_version(core.policy_version - version, share())
            if cfg.actor.max_env_steps and core.env_steps >= cfg.actor.max_env_steps:
                break
    finally:
        if segment_sender is not None:
            segment_sender.close()
        node.close()
        envs.close()
    return 0


def chunks_per_version(cfg, count_actors) -> int:
    """An actor's share of one learner batch in chunk rounds (0 = no limit; see :mod:`actors.flow`).

    Auto (-1): the learner's batch shared among the actors alive now (liveliness, so actors started by hand
    are counted right).
    """
    if cfg.actor.max_chunks_per_version >= 0:
        return cfg.actor.max_chunks_per_version
    envs = max(1, count_actors()) * cfg.actor.envs_per_actor
    return -(-cfg.learner.batch_chunks // envs)


def _count_actors(node: Node) -> int:
    return sum(1 for key in alive_nodes(node.session, node.keys, timeout=0.5) if key.startswith("alive/actor/"))


class LearnerWatch:
    """The learner's stats: whether it is waiting for its first reward model (then it trains nothing and
    publishes no version, and actors keep collecting so that segments, labels and that model can come)."""

    def __init__(self, node: Node):
        self._inbox = node.subscribe(node.keys.stats_of("learner"), Stats, capacity=4, when_full="drop_oldest")
        self._waiting = False

    def waiting_for_reward(self) -> bool:
        for _key, stats in self._inbox.drain():
            self._waiting = stats.counters.get("waiting_for_reward", 0.0) > 0
        return self._waiting


def _wait_for_newer_weights(node: Node, follower: WeightsFollower, policy, core, max_wait_s: float,
                            learner: LearnerWatch | None = None) -> None:
    """Flow control: block until the learner publishes a newer version (or ``max_wait_s`` passes, or the learner
    says it waits for a reward model)."""
    started = time.monotonic()
    version = core.policy_version
    while not node.stop.is_set() and time.monotonic() - started < max_wait_s:
        if _follow(follower, policy, core, node) and core.policy_version != version:
            break
        if learner is not None and learner.waiting_for_reward():
            break
        time.sleep(0.05)
    node.counters.inc("waited_for_weights_s", time.monotonic() - started)


def _follow(follower: WeightsFollower, policy, core: RolloutCore, node: Node, force_query: bool = False,
            timeout: float = 5.0) -> bool:
    """Load newer policy weights if there are any; the follower records a version only after it loaded here."""
    def load(blob) -> bool:
        started = time.perf_counter()
        load_policy_blob(policy, blob.blob)      # WeightsBlobError: refused by the follower, counted
        node.counters.inc("seconds/load_weights", time.perf_counter() - started)
        core.set_policy_version(blob.version)
        return True
    return bool(follower.poll(force_query=force_query, timeout=timeout, load=load))


def _wait_for_first_weights(node: Node, follower: WeightsFollower, policy, core) -> bool:
    announced = False
    while not node.stop.is_set():
        if _follow(follower, policy, core, node, force_query=True, timeout=2.0):
            log.info("acting with policy version %d", core.policy_version)
            return True
        if not announced:
            log.info("waiting for the learner's first policy weights")
            announced = True
        time.sleep(0.5)
    return False


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
