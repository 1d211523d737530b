"""The preference service's pure core: segments in, pairs out under leases, labels in, preferences out.

No Zenoh here: :mod:`preference_service.service` decodes messages, calls these methods and sends what
they return. All methods are thread-safe (one lock) because Zenoh calls queryables from its threads;
the slow parts — encoding a clip, ranking candidates by disagreement — run outside the lock.

Rules (issue 7):
- A pair is leased to at most one labeller at a time; a lease expires after ``lease_s`` and the pair is
  then re-issued to whoever asks next. A labeller who asks again while holding a live lease gets the
  same pair and lease back (a reloaded page resumes its pair).
- A label is accepted only under a live lease of a known pair, held by that labeller; it is committed
  before the ack is built (:meth:`submit_label` returns after the commit) and is idempotent by label id.
- Disk is bounded by evicting the oldest segments that were never paired (never shown to anyone).
- A fraction ``double_label_fraction`` of new pairs wants labels from two distinct labellers, for
  agreement statistics (the thesis' "inconsistency between labellers").
- ``incomparable`` labels are stored but never become a preference (thesis §3.3.2).
- An evaluation core (``evaluation=True``, ``launch.py compare``) serves only the pairs its caller added with
  :meth:`add_pair`, marks every offer as evaluation, never evicts, and no label of it ever becomes a
  preference: what people say about agents never trains the reward model.
"""
from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
import uuid
from collections import Counter
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from common.config import PreferenceConfig
from common.wire import (LABEL_CHOICES, PREFS_PAGE, LabelAck, LabelSubmit, PairOffer, PairRequest, Preference,
                         PreferenceSkip, Segment, WireError, check_id, validate)
from common.video import check_webm
from preference_service.clips import CLIP_MIME, ClipError, ClipStore
from preference_service.store import LabelRow, LeaseRow, PairRow, PrefRow, SegmentRow, Store
from preference_service.teachers import visible_rewards

log = logging.getLogger(__name__)


# μ = P(left ≻ right) (thesis §3.3.2, eq. 3.11): all mass on the chosen clip, uniform for "equal"
CHOICE_MU = {"left": 1.0, "right": 0.0, "equal": 0.5, "incomparable": None}

# ranker(candidates as (left_id, right_id), frames_of(segment_id) -> obs_thwc) -> candidate indices, most
# disagreement first (reward_service.selection.DisagreementRanker)
PairRanker = Callable[[Sequence[tuple[str, str]], Callable[[str], np.ndarray]], Sequence[int]]


def _by_length(rows: list[tuple[str, int]]) -> list[list[str]]:
    """Segment ids grouped by length, only groups that can make a pair."""
    groups: dict[int, list[str]] = {}
    for segment_id, length in rows:
        groups.setdefault(length, []).append(segment_id)
    return [ids for ids in groups.values() if len(ids) >= 2]


class LabelImportError(ValueError):
    """A JSON Lines import file has a bad line; nothing was imported."""


def new_id() -> str:
    return uuid.uuid4().hex


def visible_return(segment: SegmentRow) -> float:
    """The true return of the steps whose outcome the clip shows, as the simulated teacher judges it (the
    reward trainer's oracle-agreement metric compares with it)."""
    return float(visible_rewards(segment.rewards_t).sum())


class PreferenceCore:
    def __init__(self, run_dir: str | Path, cfg: PreferenceConfig, task_text: str = "",
                 clock: Callable[[], float] = time.time, rng: np.random.Generator | None = None,
                 evaluation: bool = False):
        self.cfg = cfg
        self.evaluation = evaluation
        self.task_text = task_text
        self.clock = clock
        self.rng = rng or np.random.default_rng()
        root = Path(run_dir) / "preference"
        self.store = Store(root / "preferences.sqlite")
        self.clips = ClipStore(root / "clips")
        self.ranker: PairRanker | None = None      # set by the shell when reward weights arrive
        self.counters: Counter = Counter()
        self._lock = threading.RLock()

    def close(self) -> None:
        with self._lock:
            self.store.close()

    # ------------------------------------------------------------ segments

    def add_segment(self, seg: Segment) -> str:
        """Store one segment (files, then row); returns "stored" or "duplicate". Evicts to stay in bounds."""
        length = seg.obs_thwc.shape[0]
        if length < 1 or seg.env_reward_t.shape[0] != length:
            self.counters["segments_rejected"] += 1
            raise WireError(f"segment {seg.segment_id}: obs and reward lengths differ or are 0")
        try:
            check_webm(seg.view_webm)
        except ClipError as exc:
            self.counters["segments_rejected"] += 1
            raise WireError(f"segment {seg.segment_id}: {exc}", cause="clip") from None
        with self._lock:
            if self.store.segment(seg.segment_id) is not None:
                self.counters["segments_duplicate"] += 1
                return "duplicate"
        # writing files (fsync): outside the lock, so pairs and labels are served meanwhile
        obs_name, clip_name, nbytes = self.clips.write(seg.segment_id, seg.obs_thwc, seg.view_webm)
        with self._lock:
            try:
                with self.store.transaction():
                    self.store.insert_segment(SegmentRow(
                        seg.segment_id, seg.actor_id, seg.policy_version, seg.start_step, length,
                        float(seg.true_return), seg.env_reward_t, self.clock(), obs_name, clip_name, CLIP_MIME,
                        nbytes))
            except sqlite3.IntegrityError:   # the same segment raced in from another thread: same files
                self.counters["segments_duplicate"] += 1
                return "duplicate"
            except Exception:
                self.clips.delete(obs_name, clip_name)
                raise
            self.counters["segments_received"] += 1
            if not self.evaluation:   # evaluation clips wait unpaired until add_pair; nothing is spare
                self._evict()
                if self.store.segment(seg.segment_id) is None:
                    self.counters["segments_refused_disk_full"] += 1
                    return "refused"
            return "stored"

    def _evict(self) -> None:
        """Delete the oldest never-paired segments while more than ``max_segments`` of them wait or the clip
        files exceed ``max_disk_mb``. The byte bound is hard: past it never-paired segments go, down to none,
        the one just stored included (``add_segment`` then returns "refused", ``segments_refused_disk_full``).
        Paired segments are kept (their labels are replayed with their frames); when they alone fill the
        budget, new segments are refused (``disk_over_budget``)."""
        max_bytes = int(self.cfg.max_disk_mb * 1024 * 1024)
        while True:
            unpaired = self.store.count_unpaired()
            _, nbytes = self.store.segment_totals()
            victims = self.store.evictable_segments(max(unpaired - self.cfg.max_segments, 0))
            over = nbytes - sum(v.bytes for v in victims) - max_bytes
            if over > 0:                          # then the oldest never-paired until the files fit
                for v in self.store.evictable_segments(16 + len(victims))[len(victims):]:
                    victims.append(v)
                    over -= v.bytes
                    if over <= 0:
                        break
                if not victims:
                    self.counters["disk_over_budget"] += 1   # labelled segments alone fill the budget
                    return
            if not victims:
                return
            with self.store.transaction():
                for v in victims:
                    self.store.delete_segment(v.segment_id)
            for v in victims:
                self.clips.delete(v.obs_file, v.clip_file)
            self.counters["segments_evicted"] += len(victims)

    # ------------------------------------------------------------ pairs

    def next_pair(self, req: PairRequest) -> PairOffer:
        """Lease a pair to ``req.labeller`` (or give back the one it holds); status "none" if nothing waits.

        Disagreement ranking (a forward pass over ~10x candidates) runs outside the lock, so labels and
        other labellers' requests are served meanwhile; leasing itself is always one locked transaction."""
        labeller = check_id(req.labeller)
        with self._lock:
            now = self.clock()
            ranker = self.ranker if self.cfg.selection == "disagreement" else None
            with self.store.transaction():
                pair, lease = self._lease_in_txn(labeller, now)
                if pair is None and ranker is None and not self.evaluation:
                    self._insert_pairs(self._draw_candidates(8)[:1], "random", now)
                    pair, lease = self._lease_in_txn(labeller, now)
            if pair is not None or ranker is None:
                return self._offer(req, pair, lease, now)
            candidates = self._draw_candidates(self.cfg.pairs_per_batch * self.cfg.oversample)
            files = {sid: self.store.segment(sid).obs_file for pair_ids in candidates for sid in pair_ids}
        ranked = self._rank(ranker, candidates, files) if candidates else []   # outside the lock
        with self._lock:
            now = self.clock()
            with self.store.transaction():
                pair, lease = self._lease_in_txn(labeller, now)   # someone may have made pairs meanwhile
                if pair is None and ranked:
                    for chosen, method in ranked:
                        self._insert_pairs(chosen, method, now)
                    pair, lease = self._lease_in_txn(labeller, now)
            return self._offer(req, pair, lease, now)

    def _lease_in_txn(self, labeller: str, now: float) -> tuple[PairRow | None, LeaseRow | None]:
        """The labeller's live lease (extended), else a new lease on the oldest available pair, else (None, None)."""
        lease = self.store.live_lease_of(labeller, now)
        if lease is not None:
            lease.expires_at = now + self.cfg.lease_s
            self.store.extend_lease(lease.lease_id, lease.expires_at)
            return self.store.pair(lease.pair_id), lease
        pair = self.store.available_pair(labeller, now)
        if pair is None:
            return None, None
        lease = LeaseRow(new_id(), pair.pair_id, labeller, now, now + self.cfg.lease_s, 0)
        self.store.insert_lease(lease)
        return pair, lease

    def _offer(self, req: PairRequest, pair: PairRow | None, lease: LeaseRow | None, now: float) -> PairOffer:
        labelled, waiting = self._progress(req.labeller, now)
        if pair is None:
            message = ("every evaluation pair is labelled or leased" if self.evaluation else
                       "no pair is waiting: the actors have not sent enough segments yet")
            return PairOffer(status="none", labelled=labelled, waiting=waiting, task_text=self.task_text,
                             message=message, evaluation=self.evaluation)
        self.counters["pairs_served"] += 1
        left, right = self.store.segment(pair.left_id), self.store.segment(pair.right_id)
        offer = PairOffer(status="ok", pair_id=pair.pair_id, lease_id=lease.lease_id,
                          lease_expires_s=max(lease.expires_at - now, 0.0),
                          left_segment_id=left.segment_id, right_segment_id=right.segment_id,
                          task_text=self.task_text, labelled=labelled, waiting=waiting,
                          evaluation=self.evaluation)
        if req.want_clips:
            offer.left_clip = self.clips.read_clip(left.clip_file)
            offer.right_clip = self.clips.read_clip(right.clip_file)
            offer.clip_mime = left.clip_mime
        else:   # synthetic teachers answer from the true rewards and need no video
            offer.left_env_reward_t = left.rewards_t.astype(np.float32)
            offer.right_env_reward_t = right.rewards_t.astype(np.float32)
        return offer

    def _draw_candidates(self, n: int) -> list[tuple[str, str]]:
        """Up to ``n`` distinct new pairs of segments of the same length (Bradley–Terry compares sums of
        rewards, eq. 3.9, which a longer segment would win by length alone): never-paired ones first, else
        the reusable ones."""
        groups = _by_length(self.store.unpaired_segment_ids())
        if not groups:
            groups = _by_length(self.store.reusable_segment_ids(self.cfg.max_pairs_per_segment,
                                                                max(self.cfg.max_segments, 2)))
        if not groups:
            return []
        sizes = np.array([len(g) for g in groups], np.float64)
        candidates: list[tuple[str, str]] = []
        seen = set()
        for _ in range(n * 4):
            if len(candidates) >= n:
                break
            pool = groups[self.rng.choice(len(groups), p=sizes / sizes.sum())]
            a, b = self.rng.choice(len(pool), size=2, replace=False)
            key = frozenset((pool[a], pool[b]))
            if key in seen or self.store.pair_exists(pool[a], pool[b]):
                continue
            seen.add(key)
            candidates.append((pool[a], pool[b]))
        return candidates

    def _rank(self, ranker: PairRanker, candidates: list[tuple[str, str]],
              files: dict[str, str]) -> list[tuple[list[tuple[str, str]], str]]:
        """[(pairs, method)]: of ``pairs_per_batch`` pairs, each at random with chance ``preference.random_share``
        (candidates are drawn at random) and the rest those the ranker puts first; all at random on failure."""
        want = self.cfg.pairs_per_batch
        n_random = int(self.rng.binomial(want, self.cfg.random_share)) if self.cfg.random_share else 0
        try:
            order = [int(i) for i in ranker(candidates, lambda segment_id: self.clips.read_obs(files[segment_id]))]
        except Exception as exc:   # a bad scorer (or an evicted file) must not stop labelling
            with self._lock:
                self.counters["ranker_errors"] += 1
            log.warning("disagreement ranking failed, pairing at random: %s", exc)
            return [(candidates[:want], "random")]
        top = order[:want - n_random]
        # the ensemble never disagrees about what it is sure of, right or wrong (a repeated event it pays as the
        # first): a share of random pairs keeps asking about the clips the policy makes most. Candidates come in
        # random order, so the first ones the ranking left are a random draw.
        ranked = set(top)
        unranked = [i for i in range(len(candidates)) if i not in ranked][:n_random]
        return [([candidates[i] for i in top], "disagreement"), ([candidates[i] for i in unranked], "random")]

    def _insert_pairs(self, chosen: list[tuple[str, str]], method: str, now: float) -> int:
        """Insert new pairs (inside the caller's transaction), skipping any whose segments went or that exist."""
        made = 0
        for a, b in chosen:
            if self.store.segment(a) is None or self.store.segment(b) is None or self.store.pair_exists(a, b):
                continue
            copies = 2 if self.rng.random() < self.cfg.double_label_fraction else 1
            self.store.insert_pair(PairRow(new_id(), a, b, now + made * 1e-6, method, copies, 0, 0))
            self.store.mark_paired(a)
            self.store.mark_paired(b)
            made += 1
        self.counters[f"pairs_made_{method}"] += made
        return made

    def add_pair(self, left_id: str, right_id: str, method: str = "evaluation") -> str:
        """Insert the pair (left, right) as given (``launch.py compare`` chooses its pairs); returns its id."""
        with self._lock, self.store.transaction():
            for segment_id in (left_id, right_id):
                if self.store.segment(segment_id) is None:
                    raise ValueError(f"add_pair: no segment {segment_id}")
            pair_id = new_id()
            self.store.insert_pair(PairRow(pair_id, left_id, right_id, self.clock(), method, 1, 0, 0))
            self.store.mark_paired(left_id)
            self.store.mark_paired(right_id)
            return pair_id

    def open_pairs(self) -> int:
        """Pairs still wanting a label."""
        with self._lock:
            return self.store.count_open_pairs()

    def games(self) -> list[tuple[str, str, str]]:
        """(left actor, right actor, choice) of every label: who played whom and who won."""
        with self._lock:
            return [tuple(row) for row in self.store.labelled_pairs_by_actor()]

    def _obs(self, segment_id: str) -> np.ndarray:
        return self.clips.read_obs(self.store.segment(segment_id).obs_file)

    def _progress(self, labeller: str, now: float) -> tuple[int, int]:
        """(labels this labeller gave, pairs waiting: open unleased + the unpaired segments' pairs)."""
        waiting = self.store.count_open_unleased(now) + self.store.count_unpaired() // 2
        return self.store.count_labels(labeller), waiting

    # ------------------------------------------------------------ labels

    def submit_label(self, msg: LabelSubmit) -> tuple[LabelAck, Preference | PreferenceSkip | None]:
        """Validate and commit one label. The ack is built after the commit; the preference (None for
        duplicates, errors and ``incomparable``) is for the shell to publish on ``prefs``."""
        with self._lock:
            ack = self._check_label(msg)
            if ack is not None:
                return ack, None
            now = self.clock()
            pair = self.store.pair(msg.pair_id)
            mu = CHOICE_MU[msg.choice]
            with self.store.transaction(durable=True):   # the ack below waits for the fsync
                self.store.insert_label(LabelRow(msg.label_id, msg.pair_id, msg.lease_id, msg.labeller,
                                                 msg.choice, mu, float(msg.time_taken_s), now))
                self.store.use_lease_and_count(msg.lease_id, msg.pair_id)
                seq = None if mu is None or self.evaluation else self.store.insert_pref(msg.label_id, msg.pair_id, pair.left_id,
                                                                     pair.right_id, mu)
            # committed: from here on the label survives kill -9
            self.counters["labels_stored"] += 1
            self.counters[f"labels_{msg.choice}"] += 1
            pref = None if seq is None else self._preference(self.store.pref(seq))
            return LabelAck(label_id=msg.label_id, status="stored", message=f"stored ({msg.choice})"), pref

    def _check_label(self, msg: LabelSubmit) -> LabelAck | None:
        def error(text: str) -> LabelAck:
            self.counters["labels_rejected"] += 1
            return LabelAck(label_id=msg.label_id, status="error", message=text)

        existing = self.store.label(msg.label_id)
        if existing is not None:
            if existing.pair_id != msg.pair_id:
                return error(f"label id {msg.label_id} was already used for another pair")
            self.counters["labels_duplicate"] += 1
            return LabelAck(label_id=msg.label_id, status="duplicate", message="already stored")
        if msg.choice not in LABEL_CHOICES:
            return error(f"choice {msg.choice!r} is not one of {LABEL_CHOICES}")
        if not (0.0 <= msg.time_taken_s < 1e7):
            return error(f"time_taken_s {msg.time_taken_s} is out of range")
        if self.store.pair(msg.pair_id) is None:
            return error(f"unknown pair {msg.pair_id}: nothing stored")
        lease = self.store.lease(msg.lease_id)
        if lease is None or lease.pair_id != msg.pair_id:
            return error(f"unknown lease {msg.lease_id} for pair {msg.pair_id}: nothing stored")
        if lease.labeller != msg.labeller:
            return error(f"lease {msg.lease_id} belongs to another labeller: nothing stored")
        if lease.used:
            return error(f"lease {msg.lease_id} was already used by another label: nothing stored")
        if lease.expires_at <= self.clock():
            return error(f"lease on pair {msg.pair_id} expired: nothing stored; ask for a new pair")
        return None

    # ------------------------------------------------------------ preferences

    def prefs_since(self, seq: int, limit: int = PREFS_PAGE) -> list[Preference | PreferenceSkip]:
        """Every sequence number > ``seq`` in order, at most ``limit`` (replay after gaps and restarts): a
        :class:`Preference`, or a :class:`PreferenceSkip` where it cannot be rebuilt, so no gap stays open."""
        with self._lock:
            rows = self.store.prefs_since(int(seq), limit)
            return [self._preference(r) for r in rows]

    def _preference(self, row: PrefRow) -> Preference | PreferenceSkip:
        left, right = self.store.segment(row.left_id), self.store.segment(row.right_id)
        label = self.store.label(row.label_id)
        try:
            if left is None or right is None or label is None:
                raise ClipError("its segment or label row is gone")
            pref = Preference(seq=row.seq, label_id=row.label_id, pair_id=row.pair_id, segment_a_id=row.left_id,
                              segment_b_id=row.right_id, mu=row.mu, labeller=label.labeller,
                              obs_a_thwc=self.clips.read_obs(left.obs_file),
                              obs_b_thwc=self.clips.read_obs(right.obs_file),
                              true_return_a=visible_return(left), true_return_b=visible_return(right))
            validate(pref)   # e.g. two frame sizes in one pair: sent as a skip, never as an encode error later
            return pref
        except (ClipError, WireError) as exc:
            self.counters["prefs_unreadable"] += 1
            log.error("preference %d cannot be rebuilt, sent as skipped: %s", row.seq, exc)
            return PreferenceSkip(seq=row.seq, label_id=row.label_id, reason=str(exc)[:200])

    # ------------------------------------------------------------ statistics, export, import

    def stats(self) -> dict[str, float]:
        with self._lock:
            segments, nbytes = self.store.segment_totals()
            out = {k: float(v) for k, v in self.counters.items()}
            out.update(segments_stored=float(segments), segment_disk_mb=nbytes / 2**20,
                       labels_stored_here=float(self.counters["labels_stored"]),
                       labels_stored=float(self.store.count_labels()))   # all labels in the database
            out.update({f"agreement_{k}": v for k, v in self.agreement().items()})
            by_choice = self.store.count_labels_by_choice()   # all labels in the database, for table 4.1
            out.update({f"labels_total_{c}": float(by_choice.get(c, 0)) for c in LABEL_CHOICES})
            return out

    def agreement(self) -> dict[str, float]:
        """Agreement of pairs labelled by two labellers (incomparable counts as its own answer)."""
        pairs = self.store.double_labelled()
        agree = sum(a == b for a, b in pairs)
        return {"pairs": float(len(pairs)), "rate": agree / len(pairs) if pairs else 0.0}

    def export_jsonl(self, path: str | Path) -> int:
        with self._lock:
            return self.store.export_jsonl(path)

    def import_jsonl(self, path: str | Path) -> dict[str, int]:
        """Import labels exported by :meth:`export_jsonl` (all or nothing; idempotent by label id).
        Labels whose segments are present here also become preferences."""
        records = []
        for number, line in enumerate(Path(path).read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                for key in ("label_id", "pair_id", "left_segment_id", "right_segment_id", "labeller"):
                    check_id(rec[key])
                if rec["choice"] not in LABEL_CHOICES:
                    raise ValueError(f"choice {rec['choice']!r}")
                rec["time_taken_s"] = float(rec.get("time_taken_s", 0.0))
                rec["stored_at"] = float(rec.get("stored_at", 0.0))
            except (ValueError, KeyError, TypeError, WireError) as exc:
                raise LabelImportError(f"{path}:{number}: bad label line: {exc}") from None
            records.append(rec)
        counts = Counter()
        with self._lock, self.store.transaction(durable=True):
            for rec in records:
                if self.store.label(rec["label_id"]) is not None:
                    counts["duplicate"] += 1
                    continue
                if self.store.pair(rec["pair_id"]) is None:
                    self.store.insert_pair(PairRow(rec["pair_id"], rec["left_segment_id"], rec["right_segment_id"],
                                                   rec["stored_at"], "import", 1, 0, 0))
                mu = CHOICE_MU[rec["choice"]]
                self.store.insert_label(LabelRow(rec["label_id"], rec["pair_id"], rec.get("lease_id") or "import",
                                                 rec["labeller"], rec["choice"], mu, rec["time_taken_s"],
                                                 rec["stored_at"]))
                self.store.use_lease_and_count(None, rec["pair_id"])
                counts["imported"] += 1
                have_frames = (self.store.segment(rec["left_segment_id"]) is not None
                               and self.store.segment(rec["right_segment_id"]) is not None)
                if mu is not None and have_frames:
                    self.store.insert_pref(rec["label_id"], rec["pair_id"], rec["left_segment_id"],
                                           rec["right_segment_id"], mu)
                    counts["prefs"] += 1
        return dict(counts)
