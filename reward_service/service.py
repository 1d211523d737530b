"""``launch.py reward``: the reward service — a Zenoh shell around :class:`reward_service.trainer.RewardTrainer`.

- ``prefs`` (subscriber): new preferences.  They carry contiguous sequence numbers; the service applies them
  strictly in order and fills every gap (and, every few seconds, the tail) by querying ``prefs/since/<n>`` on
  the preference service, page by page.  The inbox may drop under load: whatever it drops is fetched again.
- ``weights/reward`` + ``weights/reward/latest``: versioned weights (safetensors with the normalisation stats),
  published when they beat the published weights on the newest held-out pairs, or every ``reward.publish_every`` steps.
- ``stats/reward/<id>``: ``reward_version``, ``prefs_trained``, ``last_seq``, validation accuracy and loss, ...
- ``<run_dir>/reward/checkpoint.pt``: ensemble + optimiser + L2 strengths + normaliser + last sequence number.
  After a restart (kill -9 included) it resumes from it and replays ``prefs/since/<last_seq − buffer_size>`` to
  refill its buffer, so no preference is lost and none is counted twice.
- ``--pretrain`` (or ``reward.pretrain = true``): first wait for ``reward.pretrain_labels`` preferences (at most ``reward.pretrain_wait_s``),
  train ``reward.pretrain_epochs`` epochs on them (the thesis: 200 epochs on ~1000 labels) — plus, with
  ``reward.demo_dir`` and ``reward.demo_pairs``, demonstration-vs-agent pairs (demonstration preferred) — then
  continue training continuously.
- ``<run_dir>/reward/fig4_2.png``: the thesis' figure 4.2, predicted reward over an agent episode and a
  demonstration (when ``reward.demo_dir`` is set).
- Metrics: ``<run_dir>/metrics/reward.jsonl`` and TensorBoard ``<run_dir>/tensorboard/reward``.
"""
from __future__ import annotations

import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from common.config import build_arg_parser, parse_config, save_resolved
from common.fsutil import atomic_write
from common.metrics import MetricsLog
from common.transport import Node, WeightsPublisher
from common.wire import PREFERENCE_TYPES, PREFS_PAGE, Preference, PreferenceSkip
from reward_service.buffer import PreferenceSample, PreferenceSequencer, SkippedSeq
from reward_service.trainer import CheckpointMismatch, RewardTrainer, net_kwargs

log = logging.getLogger("hppg.reward")

FILL_EVERY_S = 2.0        # query prefs/since/<last> this often even without a visible gap (a lost tail)
GAP_RETRY_S = 0.3         # retry a gap fill no faster than this
GAP_WARN_S = 30.0         # warn when a gap in the sequence numbers stays open this long
PUBLISHED_FILE = "reward/published_version"   # survives a lost checkpoint, so versions only grow
CHECKPOINT_FILE = "reward/checkpoint.pt"
STEPS_PER_TICK = 1        # training steps between checks of the bus and of stop (a step can take seconds)


def read_published(run_dir: Path) -> int:
    """The highest reward version this run dir published (0 if none)."""
    try:
        return int((run_dir / PUBLISHED_FILE).read_text().strip())
    except (FileNotFoundError, ValueError):
        return 0


def to_sample(pref: Preference | PreferenceSkip) -> PreferenceSample | SkippedSeq:
    if isinstance(pref, PreferenceSkip):
        return SkippedSeq(seq=pref.seq, label_id=pref.label_id, reason=pref.reason)
    return PreferenceSample(seq=pref.seq, label_id=pref.label_id, obs_a_thwc=pref.obs_a_thwc,
                            obs_b_thwc=pref.obs_b_thwc, mu=float(pref.mu), segment_a=pref.segment_a_id,
                            segment_b=pref.segment_b_id, pair_id=pref.pair_id,
                            labeller=pref.labeller, true_return_a=float(pref.true_return_a),
                            true_return_b=float(pref.true_return_b))


class RewardShell:
    """Wires a trainer to a node; separate from :func:`main` so the loop is readable on its own."""

    def __init__(self, cfg, trainer: RewardTrainer, node: Node, run_dir: Path, metrics: MetricsLog):
        self.cfg, self.rc, self.trainer, self.node = cfg, cfg.reward, trainer, node
        self.run_dir, self.metrics = run_dir, metrics
        self.ckpt_path = run_dir / CHECKPOINT_FILE
        self.figure_path = run_dir / "reward" / "fig4_2.png"
        replay_from = max(0, trainer.last_seq - self.rc.buffer_size)   # refill the buffer window after a restart
        self.sequencer = PreferenceSequencer(last_seq=replay_from)
        self.inbox = node.subscribe(node.keys.prefs(), PREFERENCE_TYPES, capacity=256, when_full="drop_oldest")
        self.weights = WeightsPublisher(node, "reward")
        self._last_fill = 0.0
        self._gap_since: tuple[int, float] | None = None   # (gap position, when first seen)
        self._last_ckpt = time.monotonic()
        self._demo_episodes: list[np.ndarray] | None = None
        if trainer.version > 0:   # serve the checkpointed version at once; learners keep scoring across restarts
            self.weights.publish(trainer.version, trainer.export_weights(new_version=False))

    # ---- stats
    def stats(self) -> dict:
        ev = self.trainer.last_eval
        out = {"reward_version": self.trainer.version, "prefs_trained": self.trainer.prefs_trained,
               "last_seq": self.trainer.last_seq, "buffer_prefs": len(self.trainer.buffer),
               "train_steps": self.trainer.step, "pending_prefs": self.sequencer.n_pending,
               "budget_steps": self.trainer.budget}
        for key in ("val_acc", "val_loss", "oracle_agreement"):
            if isinstance(ev.get(key), float) and math.isfinite(ev[key]):
                out[key] = ev[key]
        return out

    # ---- preferences in
    def ingest(self, prefs: list[Preference | PreferenceSkip], authoritative: bool = False) -> int:
        """Offer preferences to the sequencer (pushes are hints, ``prefs/since`` replies authoritative) and
        train on those released in order; every one refused is counted by cause."""
        added = 0
        for pref in prefs:
            outcome, ready = self.sequencer.offer(to_sample(pref), authoritative)
            if outcome == "duplicate":
                self.node.counters.inc("prefs_duplicate")
            elif outcome == "conflict":
                self.node.reject("prefs", "seq_conflict", f"preference {pref.seq} claimed by label {pref.label_id}, "
                                 "which is not the one this seq holds")
            elif outcome == "replace":   # a forged claim was released first; the store's preference replaces it
                self.node.counters.inc("prefs_replaced")
                log.warning("preference %d: the stored label %s replaces another claim on its seq", pref.seq,
                            pref.label_id)
                self.trainer.buffer.discard([pref.seq])
            elif outcome == "ahead":
                self.node.reject("prefs", "seq_ahead", f"preference {pref.seq} is more than "
                                 f"{self.sequencer.max_ahead} ahead of {self.sequencer.last_seq}")
            for item in ready:
                if isinstance(item, SkippedSeq):   # the store cannot rebuild it: move past, never wait on it
                    self.node.counters.inc("prefs_skipped")
                    log.warning("preference %d skipped by the preference service: %s", item.seq, item.reason)
                    continue
                try:
                    self.trainer.add(item)
                    added += 1
                except ValueError as exc:   # e.g. frames of another size: counted, skipped, the service goes on
                    self.node.reject("prefs", "unusable", f"preference {item.seq} skipped: {exc}")
        return added

    def fill(self) -> int:
        """Fetch every preference after the sequencer's position from ``prefs/since/<n>``, page by page.
        Reaching the store's tail prunes held pushes it did not confirm (a forged or far-ahead seq)."""
        self._last_fill = time.monotonic()
        added = 0
        while not self.node.stop.is_set():
            after, asked_at = self.sequencer.last_seq, self.sequencer.clock()
            replies = self.node.query(self.node.keys.prefs_since(after), None, PREFERENCE_TYPES, timeout=10.0)
            added += self.ingest(replies, authoritative=True)
            if len(replies) < PREFS_PAGE:
                pruned = self.sequencer.prune_unconfirmed(asked_at)
                if pruned:
                    self.node.counters.inc("prefs_unconfirmed_dropped", pruned)
                break
            if self.sequencer.last_seq == after:
                break
        if added:
            self.node.counters.inc("prefs_filled", added)
        return added

    def recheck(self) -> None:
        """Ask the store for released seqs another claim disputes (one page from the oldest)."""
        first = min(self.sequencer.recheck)
        replies = self.node.query(self.node.keys.prefs_since(first - 1), None, PREFERENCE_TYPES, timeout=10.0)
        self.ingest([r for r in replies if r.seq <= self.sequencer.last_seq], authoritative=True)
        self.sequencer.recheck.discard(first)   # answered, or the store is away: the next claim asks again

    def poll(self, timeout: float) -> int:
        item = self.inbox.get(timeout=timeout)
        batch = [item[1]] if item is not None else []
        batch += [msg for _, msg in self.inbox.drain()]
        added = self.ingest(batch)
        now = time.monotonic()
        gap = self.sequencer.gap_after is not None and now - self._last_fill > GAP_RETRY_S
        if gap or now - self._last_fill > FILL_EVERY_S:
            added += self.fill()
        if self.sequencer.recheck:
            self.recheck()
        self._watch_gap(now)
        return added

    def _watch_gap(self, now: float) -> None:
        position = self.sequencer.gap_after
        if position is None:
            self._gap_since = None
        elif self._gap_since is None or self._gap_since[0] != position:
            self._gap_since = (position, now)
        elif now - self._gap_since[1] > GAP_WARN_S:
            log.warning("preference %d still missing after %.0f s (%d later ones wait); is the preference "
                        "service answering prefs/since/%d?", position + 1, now - self._gap_since[1],
                        self.sequencer.n_pending, position)
            self.node.counters.inc("gap_stalls")
            self._gap_since = (position, now)

    # ---- weights, checkpoints, figures out
    def publish(self) -> None:
        blob = self.trainer.export_weights()
        self.weights.publish(self.trainer.version, blob)
        atomic_write(self.run_dir / PUBLISHED_FILE, str(self.trainer.version))
        ev = self.trainer.last_eval
        self.metrics.write(self.trainer.step, kind="publish", values={"version": self.trainer.version, "bytes": len(blob),
                                                          "pref_seq": self.trainer.last_seq,
                                                          "val_loss": ev.get("val_loss", math.nan)})
        log.info("published reward weights v%d (step %d, %d preferences, val acc %s)", self.trainer.version,
                 self.trainer.step, self.trainer.prefs_trained, _fmt(ev.get("val_acc")))
        self.checkpoint()
        if self.rc.figure_every > 0 and (self.trainer.version == 1 or self.trainer.version % self.rc.figure_every == 0):
            self.figure()

    def checkpoint(self) -> None:
        state = self.trainer.checkpoint_state()   # durable: a kill -9 or power loss leaves the old or the new one
        atomic_write(self.ckpt_path, lambda fh: torch.save(state, fh))
        self._last_ckpt = time.monotonic()

    def figure(self) -> None:
        from reward_service.figures import plot_reward_over_episode
        try:
            agent = self.trainer.buffer.recent_segments(20)
            if not agent:
                return
            demo = self._demo()
            plot_reward_over_episode(self.trainer.scorer(), np.concatenate(agent[::-1]), self.figure_path,
                                     demo[0][:1000] if demo else None,
                                     agent_label=f"agent (last {len(agent)} labelled segments)")
        except Exception as exc:  # a figure must never stop training
            log.warning("figure 4.2 not drawn: %s", exc)

    def _demo(self) -> list[np.ndarray]:
        if self._demo_episodes is None:
            self._demo_episodes = []
            if self.rc.demo_dir and self.trainer.buffer.frame_shape is not None:
                from reward_service.pretrain import load_demo_episodes
                self._demo_episodes = load_demo_episodes(self.rc.demo_dir, self.trainer.buffer.frame_shape[0])
        return self._demo_episodes

    # ---- modes
    def pretrain(self) -> None:
        from reward_service.pretrain import demo_preferences, pretrain
        deadline = time.monotonic() + self.rc.pretrain_wait_s
        log.info("pretraining: waiting for %d preferences (at most %.0f s)", self.rc.pretrain_labels,
                 self.rc.pretrain_wait_s)
        while len(self.trainer.buffer) < self.rc.pretrain_labels and time.monotonic() < deadline \
                and not self.node.stop.is_set():
            self.poll(timeout=0.5)
        if self.node.stop.is_set() or not self.trainer.ready:
            log.warning("pretraining skipped: %d preferences", len(self.trainer.buffer))
            return
        demo_prefs = []
        if self.rc.demo_dir and self.rc.demo_pairs > 0:
            demo_prefs = demo_preferences(self._demo(), self.trainer.buffer.recent_segments(self.rc.buffer_size),
                                          self.rc.demo_pairs, np.random.default_rng(self.cfg.run.seed))
        log.info("pretraining on %d preferences (+%d demonstration pairs) for up to %d epochs",
                 len(self.trainer.buffer), len(demo_prefs), self.rc.pretrain_epochs)
        logs = pretrain(self.trainer, self.rc.pretrain_epochs, self.rc.pretrain_patience, demo_prefs,
                        should_stop=self.node.stop.is_set)
        for entry in logs:
            if "epoch" in entry:
                self.metrics.write(entry["step"], kind="pretrain", values=entry)
        self.trainer.pretrained, self.trainer.budget = 1, 0
        if not self.node.stop.is_set():
            self.publish()

    def run(self, pretrain: bool) -> None:
        self.fill()
        if pretrain and not self.trainer.pretrained:
            self.pretrain()
        while not self.node.stop.is_set():
            busy = self.trainer.budget > 0 and self.trainer.ready
            self.poll(timeout=0.0 if busy else 0.2)
            for entry in self.trainer.train_some(STEPS_PER_TICK):
                if "val_loss" in entry or "train_eval_loss" in entry:
                    self.metrics.write(entry["step"], kind="eval", values=entry)
                    log.info("step %d: val acc %s, val loss %s, oracle agreement %s", entry["step"],
                             _fmt(entry.get("val_acc")), _fmt(entry.get("val_loss")),
                             _fmt(entry.get("oracle_agreement")))
                elif entry["step"] % 10 == 0:
                    self.metrics.write(entry["step"], kind="train", values=entry)
            if self.trainer.should_publish():
                self.publish()
            elif time.monotonic() - self._last_ckpt > self.rc.checkpoint_every_s:
                self.checkpoint()
        self.checkpoint()


def _fmt(value) -> str:
    return f"{value:.3f}" if isinstance(value, float) and math.isfinite(value) else "n/a"


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py reward", __doc__)
    parser.add_argument("--pretrain", action="store_true",
                        help="first pretrain on reward.pretrain_labels preferences for reward.pretrain_epochs epochs "
                             "(+ demonstration pairs with reward.demo_dir), then train continuously "
                             "(= --set reward.pretrain=true)")
    parser.add_argument("--id", default="reward-0", help="node id on the bus (stats/reward/<id>)")
    parser.add_argument("--fresh", action="store_true",
                        help="ignore <run_dir>/reward/checkpoint.pt and start from scratch (it is overwritten)")
    args, cfg = parse_config(parser, argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s reward %(levelname)s %(message)s")
    torch.set_num_threads(max(1, cfg.reward.threads))
    run_dir = Path(cfg.run.run_dir)
    save_resolved(cfg, run_dir, "reward")

    def new_trainer() -> RewardTrainer:
        trainer = RewardTrainer(cfg.reward, net_kwargs(cfg.reward, cfg.env.size, cfg.env.obs_channels),
                                seed=cfg.run.seed)
        if cfg.reward.publish_at_warmup and cfg.learner.reward == "model":
            trainer.publish_at_seq = cfg.learner.reward_warmup_labels
        return trainer

    try:
        trainer = new_trainer()
    except ValueError as exc:
        parser.error(str(exc))
    ckpt = run_dir / CHECKPOINT_FILE
    if ckpt.is_file() and not args.fresh:
        try:
            trainer.load_state_dict(torch.load(ckpt, weights_only=True, map_location=cfg.reward.device))
            log.info("resumed from %s: version %d, step %d, last preference %d", ckpt, trainer.version, trainer.step,
                     trainer.last_seq)
        except CheckpointMismatch as exc:   # a checkpoint of another reward net than the config asks for: the user decides
            print(f"launch.py reward: {exc}; use --fresh to start over", file=sys.stderr)
            return 2
        except Exception as exc:   # torn or damaged (pickle's, zip's, torch's, a missing key): never a crash loop
            aside = ckpt.with_name(f"checkpoint.corrupt-{int(time.time())}.pt")
            os.replace(ckpt, aside)
            log.error("checkpoint %s unreadable (%s: %s); moved to %s, starting fresh (every preference is "
                      "replayed from the preference service)", ckpt, type(exc).__name__, exc, aside.name)
            trainer = new_trainer()
    trainer.version = max(trainer.version, read_published(run_dir))   # followers ignore versions they passed
    metrics = MetricsLog(run_dir, "reward")
    node = Node(cfg, "reward", args.id)
    try:
        shell = RewardShell(cfg, trainer, node, run_dir, metrics)
        node.extra_stats = shell.stats
        log.info("reward service up: %s ×%d, run %s", cfg.reward.arch, cfg.reward.ensemble_size, cfg.run.name)
        shell.run(pretrain=args.pretrain or cfg.reward.pretrain)
    finally:
        node.close()
        metrics.close()
    log.info("reward service stopped at version %d, %d preferences", trainer.version, trainer.prefs_trained)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
