"""``launch.py learner``: the PPG learner's Zenoh shell around :class:`learner.ppg.PPGLearner`.

Consumes trajectory chunks on ``traj/*`` (BLOCK: nothing is lost on the way; a thread drains them all
the time into a pool, so they never queue unseen in Zenoh's buffers). Drops chunks more than
``learner.max_policy_lag`` versions old, and the oldest beyond ``learner.max_pending_chunks`` (both counted;
lag histograms logged), and trains on the freshest. Scores each batch with the newest reward-model weights
it holds (``weights/reward``; chunks are scored as they arrive, see ``learner/rewards.py``; ``learner.reward=env``
uses the true env reward, for baselines only), trains
one PPG iteration per ``learner.batch_chunks`` chunks and publishes each new policy version
(``weights/policy`` + the ``weights/policy/latest`` queryable for late joiners).

With ``learner.reward=model`` nothing is trained until the first reward-model version arrives (stats
``waiting_for_reward=1``; actors keep collecting). Seed mode (``learner.wait_for_labels=K``): before every
auxiliary phase the learner blocks until the reward model in use was trained on K labels newer than the one in
use at the previous aux phase (stats ``waiting_for_labels=1``), algorithm 3.1's blocking loop, kept for
comparison.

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
from typing import Callable

import numpy as np
import torch

from common.config import build_arg_parser, critic_policy_config, parse_config, save_resolved
from common.envs import make_env
from common.fsutil import atomic_write
from common.models.factory import make_policy
from common.transport import Node, WeightsPublisher
from common.weights_blob import pack_state
from common.wire import TrajChunk
from learner import checkpoint, ranks
from learner.chunk_order import ChunkOrder
from learner.intake import BatchSelector, ChunkIntake, ChunkRejected, policy_signature, stream_id
from common.metrics import MetricsLog
from learner.ppg import IterationInterrupted, PPGLearner
from learner.rewards import ChunkRewards, RewardSource, SeedGate

log = logging.getLogger("hppg.learner")
PUBLISHED_FILE = "learner_published_version"


class ChunkPool:
    """Chunks waiting to be trained, filled by a thread that drains ``traj/*`` all the time.

    Draining continuously (also while an iteration trains) keeps chunks from queueing in Zenoh's buffers,
    where the learner could not see how old they are; the learner itself decides what to drop (stale
    chunks, then the oldest beyond ``max_pending``, all counted) and trains on the freshest.
    """

    def __init__(self, node: Node, inbox, intake: ChunkIntake, selector: BatchSelector,
                 version: Callable[[], int], max_pending: int, rewards: ChunkRewards):
        self.node, self.inbox, self.intake, self.selector = node, inbox, intake, selector
        self.version, self.max_pending = version, max_pending   # version(): the learner's policy version now
        self.rewards = rewards        # scores accepted chunks on arrival (see learner/rewards.py)
        self._lock = threading.Condition()
        self.lock = self._lock        # hold it to read the selector's counters/histograms consistently
        self._pending: list = []
        self._episodes: list[tuple[float, int | None]] = []   # (true return, length) of episodes ended
        self.order = ChunkOrder()
        self._thread = threading.Thread(target=self._drain_loop, name="traj-drain", daemon=True)
        self._thread.start()

    def _drain_loop(self) -> None:
        while not self.node.stop.is_set():
            got = self.inbox.get(timeout=0.5)
            if got is None:
                continue
            accepted, ended = [], []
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
                returns = list(msg.episode_returns)   # lengths that do not pair up with the returns are not used
                paired = len(msg.episode_lengths) == len(returns)
                ended += list(zip(returns, msg.episode_lengths if paired else [None] * len(returns)))
            started = time.perf_counter()
            self.rewards.score_on_arrival(accepted)
            self.node.counters.inc("seconds/score_on_arrival", time.perf_counter() - started)
            with self._lock:
                self._pending = self.selector.trim(self._pending + accepted, self.version(), self.max_pending)
                self._episodes += ended
                self._lock.notify_all()

    def take(self, n: int, timeout: float = 0.5):
        """(n freshest chunks or None, [(true return, length)] of the episodes reported since the last take)."""
        with self._lock:
            batch, self._pending = self.selector.select(self._pending, n, self.version(), self.max_pending)
            if batch is None:
                waiting_since = time.monotonic()
                self._lock.wait(timeout)
                self.node.counters.inc("waited_for_chunks_s", time.monotonic() - waiting_since)  # for progress
                batch, self._pending = self.selector.select(self._pending, n, self.version(), self.max_pending)
            if batch is None:
                return None, []
            episodes, self._episodes = self._episodes, []
            return batch, episodes


def policy_blob(policy: torch.nn.Module, version: int, dtype: str = "float32") -> bytes:
    """The policy's state dict as a weights blob; ``dtype="bfloat16"`` rounds its float32 tensors (half the bytes)."""
    state = policy.state_dict()
    if dtype == "bfloat16":
        state = {k: v.to(torch.bfloat16) if v.dtype == torch.float32 else v for k, v in state.items()}
    return pack_state(state, {"version": str(version), "kind": "policy", "dtype": dtype})


def _read_published(run_dir: Path) -> int:
    try:
        return int((run_dir / PUBLISHED_FILE).read_text().strip())
    except (FileNotFoundError, ValueError):
        return -1


def _write_published(run_dir: Path, version: int) -> None:
    atomic_write(run_dir / PUBLISHED_FILE, str(version))


def build_learner(cfg, seed: int, make=PPGLearner, device: str | None = None,
                  **learner_kwargs) -> tuple[PPGLearner, tuple[int, ...]]:
    """The learner core (``make``: PPGLearner, or DataParallelPPG with its rank arguments) and the obs shape."""
    env = make_env(cfg.env, seed=seed)
    action_space, obs_shape = env.action_space, tuple(env.observation_space.shape)
    env.close()
    torch.manual_seed(seed)
    policy = make_policy(cfg.policy, action_space)
    critic = make_policy(critic_policy_config(cfg), action_space)   # the disjoint critic: its own network
    prior = copy.deepcopy(policy)                      # π_prior: the policy training starts from
    return make(policy, critic, cfg.learner, prior=prior, device=device or cfg.learner.device, seed=seed,
                **learner_kwargs), obs_shape


def restore(learner: PPGLearner, selector: BatchSelector, run_dir: Path, resume: bool) -> None:
    """``--resume``: load the newest checkpoint. Either way, publish above any version published in this run dir
    (actors ignore versions older than the one they hold)."""
    found = checkpoint.load_latest(run_dir) if resume else None
    published = _read_published(run_dir)
    if found is not None:
        state, path = found
        learner.load_state_dict(state["learner"])
        selector.load_state_dict(state.get("intake", state["learner"]))   # older checkpoints: inside "learner"
        learner.counters.policy_version = max(learner.counters.policy_version, published) + 1
        log.info("resumed from %s: %d env steps, %d updates; publishing version %d", path,
                 learner.counters.env_steps, learner.counters.iterations, learner.counters.policy_version)
        return
    if resume:
        log.info("--resume: no checkpoint in %s; starting fresh", checkpoint.checkpoint_dir(run_dir))
    if published >= 0:
        learner.counters.policy_version = published + 1
        log.warning("starting a fresh policy in a run dir whose learner published version %d: it is version "
                    "%d (--resume continues the old one)", published, learner.counters.policy_version)


def wait_for_rewards(node: Node, rewards: RewardSource, flag: str, done: Callable[[], bool], message: str) -> float:
    """Refresh the reward weights until ``done()`` (or stop); stats ``<flag>=1`` meanwhile; seconds waited."""
    start = time.monotonic()
    rewards.refresh()
    if done():
        return 0.0
    log.info("%s", message)
    node.counters.set(flag, 1)
    while not done() and not node.stop.wait(0.5):
        rewards.refresh()
    node.counters.set(flag, 0)
    return time.monotonic() - start


class LearnerShell:
    """Wires the core (:class:`PPGLearner`, :class:`BatchSelector`, :class:`ChunkRewards`) to the bus: one
    method per step of the loop, so :meth:`run` reads as the algorithm."""

    def __init__(self, cfg, learner: PPGLearner, selector: BatchSelector, intake: ChunkIntake, node: Node,
                 run_dir: Path, metrics: MetricsLog):
        self.cfg, self.lc, self.learner, self.selector, self.node = cfg, cfg.learner, learner, selector, node
        self.run_dir, self.metrics = run_dir, metrics
        lc = self.lc
        inbox = node.subscribe(node.keys.traj_all(), TrajChunk, capacity=max(8, 2 * lc.batch_chunks),
                               when_full="block")           # BLOCK: nothing lost before the learner sees it
        self.weights = WeightsPublisher(node, "policy")
        self.rewards = RewardSource(node, lc.reward, lc.device, lc.reward_disagreement_coef, cfg.env.obs_channels)
        self.seed_gate = SeedGate(lc.wait_for_labels) if lc.wait_for_labels > 0 else None
        self.publish()
        self.rewards.refresh(force=True)
        self.pool = ChunkPool(node, inbox, intake, selector, lambda: learner.counters.policy_version,
                              lc.max_pending_chunks or 4 * lc.batch_chunks, self.rewards)
        self._last_iteration_end = self._last_save = time.monotonic()
        self._label_wait: list[float] = []

    def stats(self) -> dict:
        c = self.learner.counters
        return {"env_steps": c.env_steps, "env_steps_passed_over": c.env_steps_passed_over,
                "learner_updates": c.iterations, "policy_version": c.policy_version,
                "reward_version": self.rewards.version, "reward_pref_seq": self.rewards.pref_seq,
                "aux_phases": c.aux_phases, "chunks_stale_dropped": self.selector.chunks_dropped,
                "chunks_future_rejected": self.selector.chunks_future_rejected}

    def publish(self) -> None:
        version = self.learner.counters.policy_version
        self.weights.publish(version, policy_blob(self.learner.policy, version, self.lc.publish_dtype))
        _write_published(self.run_dir, version)

    def save(self) -> None:
        with self.pool.lock:
            state = {"learner": self.learner.state_dict(), "intake": self.selector.state_dict()}
        path = checkpoint.save_checkpoint(self.run_dir, state, self.learner.counters.policy_version,
                                          self.lc.keep_checkpoints)
        self._last_save = time.monotonic()
        log.info("checkpoint %s", path)

    def wait_for_reward_model(self) -> None:
        """reward=model: train on nothing until the first reward-model weights are held."""
        wait_for_rewards(self.node, self.rewards, "waiting_for_reward", lambda: self.rewards.ready,
                   "waiting for the first reward model (nothing is trained on a zero reward)")

    def before_aux(self) -> None:
        """Seed mode: block until the reward model in use was trained on K labels newer than at the last pass."""
        if self.seed_gate is None:
            return
        target = self.seed_gate.target(self.rewards.pref_seq)
        waited = wait_for_rewards(self.node, self.rewards, "waiting_for_labels",
                                  lambda: self.seed_gate.passes(self.rewards.pref_seq),
                                  f"seed mode: waiting for a reward model trained on labels up to #{target}")
        self.node.counters.inc("label_wait_seconds", waited)
        self._label_wait.append(waited)

    def warming_up(self) -> bool:
        """``learner.reward_warmup_labels``: no reward model yet that has seen that many labels, and (with
        ``learner.max_env_steps``) less than ``reward_warmup_max_share`` of the run done."""
        lc = self.lc
        if lc.reward != "model" or self.rewards.pref_seq >= lc.reward_warmup_labels:
            return False
        return not lc.max_env_steps or self.learner.counters.env_steps < lc.reward_warmup_max_share * lc.max_env_steps

    def train_once(self) -> bool:
        """One PPG iteration on the freshest batch, published; False when the loop should end."""
        if not self.warming_up():
            self.wait_for_reward_model()
        if self.node.stop.is_set():
            return False
        self.rewards.refresh()                 # before take: chunks arriving from now on are scored by it
        chunks, episodes = self.pool.take(self.lc.batch_chunks)
        if chunks is None:
            return True
        if self.warming_up():
            return self.pass_over(chunks, episodes)
        lags = [self.learner.counters.policy_version - c.policy_version for c in chunks]
        t0, cpu0 = time.monotonic(), time.thread_time()
        self._label_wait = []
        try:
            scored = time.perf_counter()
            chunk_rewards = self.rewards.rewards(chunks)
            scored = time.perf_counter() - scored
            result = self.learner.iteration(chunks, chunk_rewards, before_aux=self.before_aux)
        except IterationInterrupted:
            log.info("stop requested: iteration abandoned after %d optimiser steps",
                     self.learner.counters.optimizer_steps)
            return False
        published = time.perf_counter()
        self.publish()
        result.update({"seconds/reward_scoring": scored, "seconds/publish": time.perf_counter() - published})
        for part in ("prepare", "policy_phase", "aux_phase", "reward_scoring", "publish"):
            self.node.counters.inc(f"seconds/{part}", result[f"seconds/{part}"])
        self.record(result, chunks, episodes, lags, t0, cpu0)
        c = self.learner.counters
        if c.iterations % self.lc.checkpoint_every == 0 or \
                (self.lc.checkpoint_every_s and time.monotonic() - self._last_save >= self.lc.checkpoint_every_s):
            self.save()                        # by iterations, or by time: a kill -9 loses minutes at most
        return not self.reached_max_env_steps()

    def pass_over(self, chunks, episodes: list[tuple[float, int | None]]) -> bool:
        """Warm-up: count the batch's env steps without training on them; the same weights go out as a new
        version, so actors that wait for one roll out on."""
        lags = [self.learner.counters.policy_version - c.policy_version for c in chunks]
        t0, cpu0 = time.monotonic(), time.thread_time()
        self.learner.pass_over(chunks)
        self.publish()
        self.record({"warmup": 1}, chunks, episodes, lags, t0, cpu0)
        return not self.reached_max_env_steps()

    def reached_max_env_steps(self) -> bool:
        c = self.learner.counters
        if self.lc.max_env_steps and c.env_steps >= self.lc.max_env_steps:
            log.info("trained on %d env steps (max %d): stopping", c.env_steps, self.lc.max_env_steps)
            return True
        return False

    def record(self, result: dict, chunks, episodes: list[tuple[float, int | None]], lags: list[int], t0: float,
               cpu0: float) -> None:
        now = time.monotonic()
        with self.pool.lock:
            lag_hist = {str(k): v for k, v in sorted(self.selector.lag_histogram.items())}
            dropped_hist = {str(k): v for k, v in sorted(self.selector.dropped_lag_histogram.items())}
        c = self.learner.counters
        record = {**result, "env_steps": c.env_steps, "learner_updates": c.iterations,
                  "reward_version": self.rewards.version, "reward_mode": self.lc.reward,
                  "lags": lags, "lag_mean": float(np.mean(lags)), "lag_max": int(max(lags)),
                  "lag_histogram": lag_hist, "dropped_lag_histogram": dropped_hist,
                  "chunks_stale_dropped": self.selector.chunks_dropped,
                  "chunks_future_rejected": self.selector.chunks_future_rejected,
                  "train_seconds": now - t0, "iteration_seconds": now - self._last_iteration_end,
                  "train_cpu_seconds": time.thread_time() - cpu0,   # this thread's CPU: < train_seconds = contention
                  "label_wait_seconds": float(sum(self._label_wait)),
                  "env_reward_mean": float(np.mean([ch.env_reward_t.mean() for ch in chunks]))}
        if episodes:
            record["episode_return_mean"] = float(np.mean([r for r, _ in episodes]))
            record["episodes"] = len(episodes)
            lengths = [n for _, n in episodes if n is not None]
            if lengths:
                record["episode_length_mean"] = float(np.mean(lengths))
        self._last_iteration_end = now
        if c.iterations % self.lc.log_every == 0:
            self.metrics.write(c.env_steps, record)

    def run(self) -> None:
        log.info("learner up: version %d, reward=%s, batch %d chunks × %d steps", self.learner.counters.policy_version,
                 self.lc.reward, self.lc.batch_chunks, self.cfg.actor.chunk_len)
        while not self.node.stop.is_set() and self.train_once():
            pass
        self.save()                                   # on SIGTERM / Ctrl-C / max steps


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py learner", __doc__)
    parser.add_argument("--id", default="learner", help="node id (stats/learner/<id>)")
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in the run dir")
    parser.add_argument("--max-env-steps", type=int, default=None,
                        help="stop after training on N env steps (learner.max_env_steps)")
    parser.add_argument("--world-size", type=int, default=None,
                        help="data-parallel ranks on torch.distributed (learner.world_size; see learner/ranks.py)")
    args, cfg = parse_config(parser, argv, {"max_env_steps": "learner.max_env_steps",
                                            "world_size": "learner.world_size"})
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.id} %(levelname)s %(message)s")
    torch.set_num_threads(cfg.learner.threads or max(1, (os.cpu_count() or 2) // 2))
    run_dir = Path(cfg.run.run_dir)
    config_path = save_resolved(cfg, run_dir, "learner")
    if cfg.learner.world_size > 1:
        return ranks.main_data_parallel(cfg, config_path, lambda learner, obs_shape: serve(cfg, args, learner,
                                                                                            obs_shape))
    serve(cfg, args, *build_learner(cfg, seed=learner_seed(cfg)))
    return 0


def learner_seed(cfg) -> int:
    return cfg.run.seed * 7919 + 17


def serve(cfg, args, learner: PPGLearner, obs_shape: tuple[int, ...]) -> None:
    """The learner service around ``learner`` (rank 0's, when data-parallel) until it stops."""
    run_dir = Path(cfg.run.run_dir)
    intake = ChunkIntake(*policy_signature(learner.policy, obs_shape), obs_shape, cfg.actor.chunk_len)
    selector = BatchSelector(cfg.learner.max_policy_lag)
    restore(learner, selector, run_dir, args.resume)
    parallel = getattr(learner, "sync_from_rank0", None)
    if parallel is not None:
        parallel()                                  # every rank starts from rank 0's (restored) state
    shell: LearnerShell | None = None
    node = Node(cfg, "learner", args.id, extra_stats=lambda: {**(shell.stats() if shell is not None else {}),
                                                               **ranks.rank_stats(learner)})
    metrics = MetricsLog(run_dir, "learner")
    if parallel is not None:
        learner.local_stop = node.stop.is_set      # the group agrees on a stop at each optimiser step
    else:
        learner.stop_requested = node.stop.is_set  # SIGTERM mid-iteration: stop at the next optimiser step
    try:
        shell = LearnerShell(cfg, learner, selector, intake, node, run_dir, metrics)
        shell.run()
    finally:
        metrics.close()
        node.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
