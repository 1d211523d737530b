"""``launch.py learner``: the PPG learner's Zenoh shell around :class:`learner.ppg.PPGLearner`.

Consumes trajectory chunks on ``traj/*`` (BLOCK: nothing is lost on the way; a thread drains them all
the time into a pool, so they never queue unseen in Zenoh's buffers). Drops chunks more than
``learner.max_policy_lag`` versions old, and the oldest beyond ``learner.max_pending_chunks`` (both counted;
lag histograms logged), and trains on the freshest. Scores each batch with the newest reward-model weights
it holds (``weights/reward``; chunks are scored as they arrive, see ``learner/rewards.py``; ``learner.reward=env``
uses the true env reward, for baselines only), trains
one PPG iteration per ``learner.batch_chunks`` chunks and publishes each new policy version
(``weights/policy`` + the ``weights/policy/latest`` queryable for late joiners).

Seed mode (``learner.wait_for_labels=K``): before every auxiliary phase the learner blocks until K new
labels were stored (counted from the ``prefs`` key), the thesis' blocking loop, kept for comparison.

Checkpoints every ``learner.checkpoint_every`` iterations, at the first iteration ``learner.checkpoint_every_s``
seconds after the last checkpoint (a kill -9 loses minutes at most), and on SIGTERM/Ctrl-C. ``--resume`` loads the
newest checkpoint and publishes the next version number (above anything published before the stop).
Metrics: ``<run_dir>/metrics/learner.jsonl`` and TensorBoard under ``<run_dir>/tensorboard/learner``.
"""
from __future__ import annotations

import copy
import logging
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from common.config import build_arg_parser, parse_config, save_resolved
from common.envs import make_env
from common.fsutil import atomic_write
from common.models.factory import make_policy
from common.transport import Node, WeightsPublisher
from common.weights_blob import pack_state
from common.wire import PREFERENCE_TYPES, TrajChunk
from learner import checkpoint
from learner.chunk_order import ChunkOrder
from learner.intake import ChunkIntake, ChunkRejected, policy_signature, stream_id
from common.metrics import MetricsLog
from learner.ppg import IterationInterrupted, PPGLearner
from learner.rewards import ChunkRewards, RewardSource

log = logging.getLogger("hppg.learner")
PUBLISHED_FILE = "learner_published_version"


class LabelWaiter:
    """Seed mode: count labels from the ``prefs`` key; block until K new ones since the last aux phase."""

    def __init__(self, node: Node, k: int):
        self.node, self.k = node, k
        self.latest_seq = 0
        self._mark = 0
        self._inbox = node.subscribe(node.keys.prefs(), PREFERENCE_TYPES, capacity=64, when_full="drop_oldest")

    def _drain(self) -> None:
        for _key, pref in self._inbox.drain():
            self.latest_seq = max(self.latest_seq, pref.seq)

    def wait(self) -> float:
        """Block until K labels newer than the mark exist; returns seconds waited."""
        start = time.monotonic()
        self._drain()
        logged = False
        while self.latest_seq - self._mark < self.k and not self.node.stop.is_set():
            if not logged:
                log.info("seed mode: waiting for %d new labels before the aux phase", self.k)
                logged = True
            got = self._inbox.get(timeout=0.5)
            if got is not None:
                self.latest_seq = max(self.latest_seq, got[1].seq)
        self._mark = self.latest_seq
        waited = time.monotonic() - start
        self.node.counters.inc("label_wait_seconds", waited)
        return waited


class ChunkPool:
    """Chunks waiting to be trained, filled by a thread that drains ``traj/*`` all the time.

    Draining continuously (also while an iteration trains) keeps chunks from queueing in Zenoh's buffers,
    where the learner could not see how old they are; the learner itself decides what to drop (stale
    chunks, then the oldest beyond ``max_pending``, all counted) and trains on the freshest.
    """

    def __init__(self, node: Node, inbox, intake: ChunkIntake, learner: PPGLearner, max_pending: int,
                 rewards: ChunkRewards):
        self.node, self.inbox, self.intake, self.learner, self.max_pending = node, inbox, intake, learner, max_pending
        self.rewards = rewards        # scores accepted chunks on arrival (see learner/rewards.py)
        self._lock = threading.Condition()
        self.lock = self._lock        # hold it to read the learner's drop counters/histograms consistently
        self._pending: list = []
        self._episode_returns: list[float] = []
        self.order = ChunkOrder()
        self._thread = threading.Thread(target=self._drain_loop, name="traj-drain", daemon=True)
        self._thread.start()

    def _drain_loop(self) -> None:
        while not self.node.stop.is_set():
            got = self.inbox.get(timeout=0.5)
            if got is None:
                continue
            accepted, returns = [], []
            for key, msg in [got] + self.inbox.drain():
                order = self.order.check(stream_id(msg), msg.chunk_index)
                if order == "repeat":
                    self.node.reject(key, "chunk_repeat", f"chunk {msg.chunk_index} of {stream_id(msg)} again")
                    continue
                if order in ("gap", "rewound"):
                    self.node.counters.inc(f"chunks_{order}/{key}")
                try:
                    accepted.append(self.intake.convert(msg))
                except ChunkRejected as exc:
                    self.node.reject(key, "chunk_unfit", f"rejected chunk from {key}: {exc}")
                    continue
                returns += list(msg.episode_returns)
            self.rewards.score_on_arrival(accepted)
            with self._lock:
                self._pending = self.learner.trim_pending(self._pending + accepted, self.max_pending)
                self._episode_returns += returns
                self._lock.notify_all()

    def take(self, n: int, timeout: float = 0.5):
        """(n freshest chunks or None, true episode returns reported since the last take)."""
        with self._lock:
            batch, self._pending = self.learner.select_batch(self._pending, n, self.max_pending)
            if batch is None:
                self._lock.wait(timeout)
                batch, self._pending = self.learner.select_batch(self._pending, n, self.max_pending)
            if batch is None:
                return None, []
            returns, self._episode_returns = self._episode_returns, []
            return batch, returns


def policy_blob(policy: torch.nn.Module, version: int) -> bytes:
    return pack_state(policy.state_dict(), {"version": str(version), "kind": "policy"})


def _read_published(run_dir: Path) -> int:
    try:
        return int((run_dir / PUBLISHED_FILE).read_text().strip())
    except (FileNotFoundError, ValueError):
        return -1


def _write_published(run_dir: Path, version: int) -> None:
    atomic_write(run_dir / PUBLISHED_FILE, str(version))


def build_learner(cfg, seed: int) -> tuple[PPGLearner, tuple[int, ...]]:
    env = make_env(cfg.env, seed=seed)
    action_space, obs_shape = env.action_space, tuple(env.observation_space.shape)
    env.close()
    torch.manual_seed(seed)
    policy = make_policy(cfg.policy, action_space)
    critic = make_policy(cfg.policy, action_space)     # the disjoint critic: a second instance of the model
    prior = copy.deepcopy(policy)                      # π_prior: the policy training starts from
    return PPGLearner(policy, critic, cfg.learner, prior=prior, device=cfg.learner.device, seed=seed), obs_shape


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py learner", __doc__)
    parser.add_argument("--id", default="learner", help="node id (stats/learner/<id>)")
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in the run dir")
    parser.add_argument("--max-env-steps", type=int, default=None,
                        help="stop after training on N env steps (learner.max_env_steps)")
    args, cfg = parse_config(parser, argv, {"max_env_steps": "learner.max_env_steps"})
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.id} %(levelname)s %(message)s")
    torch.set_num_threads(cfg.learner.threads or max(1, (os.cpu_count() or 2) // 2))
    run_dir = Path(cfg.run.run_dir)
    save_resolved(cfg, run_dir, "learner")
    lc = cfg.learner
    learner, obs_shape = build_learner(cfg, seed=cfg.run.seed * 7919 + 17)
    head_sizes, state_template = policy_signature(learner.policy, obs_shape)
    intake = ChunkIntake(head_sizes, state_template, obs_shape, cfg.actor.chunk_len)

    found = checkpoint.load_latest(run_dir) if args.resume else None
    published = _read_published(run_dir)   # versions only grow within a run dir: actors ignore older ones
    if found is not None:
        state, path = found
        learner.load_state_dict(state["learner"])
        learner.counters.policy_version = max(learner.counters.policy_version, published) + 1
        log.info("resumed from %s: %d env steps, %d updates; publishing version %d", path,
                 learner.counters.env_steps, learner.counters.iterations, learner.counters.policy_version)
    else:
        if args.resume:
            log.info("--resume: no checkpoint in %s; starting fresh", checkpoint.checkpoint_dir(run_dir))
        if published >= 0:
            learner.counters.policy_version = published + 1
            log.warning("starting a fresh policy in a run dir whose learner published version %d: it is version "
                        "%d (--resume continues the old one)", published, learner.counters.policy_version)

    rewards: RewardSource | None = None
    node = Node(cfg, "learner", args.id, extra_stats=lambda: {
        "env_steps": learner.counters.env_steps, "learner_updates": learner.counters.iterations,
        "policy_version": learner.counters.policy_version,
        "reward_version": rewards.version if rewards is not None else 0,
        "aux_phases": learner.counters.aux_phases, "chunks_stale_dropped": learner.counters.chunks_dropped})
    metrics = MetricsLog(run_dir, "learner")
    learner.stop_requested = node.stop.is_set      # SIGTERM mid-iteration: stop at the next optimiser step
    try:
        inbox = node.subscribe(node.keys.traj_all(), TrajChunk, capacity=max(8, 2 * lc.batch_chunks),
                               when_full="block")           # BLOCK: nothing lost before the learner sees it
        weights = WeightsPublisher(node, "policy")
        rewards = RewardSource(node, lc.reward, lc.device)
        waiter = LabelWaiter(node, lc.wait_for_labels) if lc.wait_for_labels > 0 else None

        def publish() -> None:
            version = learner.counters.policy_version
            weights.publish(version, policy_blob(learner.policy, version))
            _write_published(run_dir, version)

        def save() -> None:
            with pool.lock:
                state = {"learner": learner.state_dict()}
            path = checkpoint.save_checkpoint(run_dir, state, learner.counters.policy_version, lc.keep_checkpoints)
            last_save[0] = time.monotonic()
            log.info("checkpoint %s", path)

        last_save = [time.monotonic()]

        publish()
        rewards.refresh(force=True)
        log.info("learner up: version %d, reward=%s, batch %d chunks × %d steps", learner.counters.policy_version,
                 lc.reward, lc.batch_chunks, cfg.actor.chunk_len)
        pool = ChunkPool(node, inbox, intake, learner, lc.max_pending_chunks or 4 * lc.batch_chunks, rewards)
        last_iteration_end = time.monotonic()
        while not node.stop.is_set():
            rewards.refresh()                  # before take: chunks arriving from now on are scored by it
            chunks, episode_returns = pool.take(lc.batch_chunks)
            if chunks is None:
                continue
            lags = [learner.counters.policy_version - c.policy_version for c in chunks]
            t0, cpu0 = time.monotonic(), time.thread_time()
            label_wait = []

            def before_aux():
                if waiter is not None:
                    label_wait.append(waiter.wait())
                    rewards.refresh()

            try:
                result = learner.iteration(chunks, rewards.rewards(chunks), before_aux=before_aux)
            except IterationInterrupted:
                log.info("stop requested: iteration abandoned after %d optimiser steps",
                         learner.counters.optimizer_steps)
                break
            publish()
            now = time.monotonic()
            with pool.lock:
                lag_hist = {str(k): v for k, v in sorted(learner.lag_histogram.items())}
                dropped_hist = {str(k): v for k, v in sorted(learner.dropped_lag_histogram.items())}
            record = {**result, "env_steps": learner.counters.env_steps, "learner_updates": learner.counters.iterations,
                      "reward_version": rewards.version, "reward_mode": lc.reward,
                      "lags": lags, "lag_mean": float(np.mean(lags)), "lag_max": int(max(lags)),
                      "lag_histogram": lag_hist, "dropped_lag_histogram": dropped_hist,
                      "chunks_stale_dropped": learner.counters.chunks_dropped,
                      "train_seconds": now - t0, "iteration_seconds": now - last_iteration_end,
                      "train_cpu_seconds": time.thread_time() - cpu0,   # this thread's CPU: < train_seconds = contention
                      "label_wait_seconds": float(sum(label_wait)),
                      "env_reward_mean": float(np.mean([c.env_reward_t.mean() for c in chunks]))}
            if episode_returns:
                record["episode_return_mean"] = float(np.mean(episode_returns))
                record["episodes"] = len(episode_returns)
            last_iteration_end = now
            if learner.counters.iterations % lc.log_every == 0:
                metrics.write(learner.counters.env_steps, record)
            if learner.counters.iterations % lc.checkpoint_every == 0 or \
                    (lc.checkpoint_every_s and now - last_save[0] >= lc.checkpoint_every_s):
                save()
            if lc.max_env_steps and learner.counters.env_steps >= lc.max_env_steps:
                log.info("trained on %d env steps (max %d): stopping", learner.counters.env_steps, lc.max_env_steps)
                break
        save()                                   # on SIGTERM / Ctrl-C / max steps
    finally:
        metrics.close()
        node.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
