"""Preferences held by the reward service: the sample type, the in-order sequencer, and the training buffer.

* :class:`PreferenceSample` — one labelled pair as the core sees it (the shell converts wire messages to it).
* :class:`PreferenceSequencer` — preferences carry contiguous sequence numbers; it releases them strictly in
  order, drops duplicates, holds early arrivals and says from which sequence number a gap must be filled
  (the shell asks ``prefs/since/<n>``).
* :class:`PreferenceBuffer` — the most recent ``capacity`` preferences (Christiano et al. keep the last 3000),
  split into train / validation by sequence number, each with its per-member bootstrap counts; segment frames
  are stored once per segment id even when a segment appears in several pairs. Pairs added as ``extra``
  (demonstration-vs-agent pairs while pretraining) sit beside the labels, outside the capacity: they never
  push a real label out.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from reward_service.ensemble import bootstrap_counts, is_validation
from reward_service.reward_form import FRAME_CHANNELS


@dataclass
class PreferenceSample:
    seq: int                    # contiguous sequence number assigned by the preference service (1, 2, ...)
    obs_a_thwc: np.ndarray      # uint8 [L,H,W,3] model-input frames of segment a
    obs_b_thwc: np.ndarray      # uint8 [L,H,W,3] of segment b
    mu: float                   # μ(1): 1.0 = a preferred, 0.0 = b preferred, 0.5 = equal
    segment_a: str = ""         # segment ids (frames are shared between pairs with the same id)
    segment_b: str = ""
    pair_id: str = ""
    labeller: str = ""
    true_return_a: float = float("nan")  # oracle only (metrics): NaN where unknown
    true_return_b: float = float("nan")
    label_id: str = ""          # the label this preference came from (tells two claims on one seq apart)

    def validate(self) -> None:
        for name in ("obs_a_thwc", "obs_b_thwc"):
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] not in FRAME_CHANNELS \
                    or arr.shape[0] < 1:
                raise ValueError(f"preference {self.seq}: {name} must be uint8 [L,H,W,3 or 5], got "
                                 f"{getattr(arr, 'dtype', type(arr))} {getattr(arr, 'shape', '')}")
        if self.obs_a_thwc.shape[1:] != self.obs_b_thwc.shape[1:]:
            raise ValueError(f"preference {self.seq}: frame sizes differ {self.obs_a_thwc.shape} vs "
                             f"{self.obs_b_thwc.shape}")
        if not 0.0 <= float(self.mu) <= 1.0:
            raise ValueError(f"preference {self.seq}: mu must be in [0, 1], got {self.mu}")
        if self.seq < 1:
            raise ValueError(f"preference seq must be >= 1, got {self.seq}")


@dataclass
class SkippedSeq:
    """A sequence number the preference service says holds no usable preference (its frames are gone)."""
    seq: int
    label_id: str = ""
    reason: str = ""


class PreferenceSequencer:
    """Releases preferences in contiguous sequence order starting after ``last_seq``.

    Pushed preferences (``prefs``) are hints; replies of ``prefs/since/<n>`` are authoritative. :meth:`offer`
    says what became of each one: "queued" (held or released), "duplicate" (seen before, same label),
    "conflict" (another label claims a seq: while it is still held both are dropped and the seq is fetched
    from the store; once released the seq goes to ``recheck`` for the shell to ask the store), "replace"
    (the store's answer for a released seq names another label: the caller swaps it in), "ahead" (beyond
    ``max_ahead`` of the position: a real one is fetched in order later). Held hints that an authoritative fill did not confirm
    are pruned by :meth:`prune_unconfirmed`, so nothing waits forever on a seq the store does not have.
    """

    def __init__(self, last_seq: int = 0, max_pending: int = 100_000, max_ahead: int = 100_000,
                 clock=time.monotonic):
        self.last_seq = last_seq
        self.max_pending, self.max_ahead, self.clock = max_pending, max_ahead, clock
        self._pending: dict[int, tuple[PreferenceSample | SkippedSeq, float, bool]] = {}  # (item, arrived, authoritative)
        self._released: OrderedDict[int, str] = OrderedDict()   # seq -> label id of recent releases
        self._disputed: set[int] = set()
        self.recheck: set[int] = set()   # released seqs another claim disputes: the shell asks the store
        self.duplicates = 0

    def offer(self, item: PreferenceSample | SkippedSeq, authoritative: bool = False
              ) -> tuple[str, list[PreferenceSample | SkippedSeq]]:
        """Add one preference (or skip); returns (what became of it, those now releasable in order)."""
        seq = item.seq
        if seq <= self.last_seq:
            known = self._released.get(seq)
            if known is not None and known != item.label_id:
                if authoritative:   # the store says another label holds this seq: it replaces the released one
                    self._released[seq] = item.label_id
                    self.recheck.discard(seq)
                    return "replace", [item]
                self.recheck.add(seq)   # ask the store which claim is real
                return "conflict", []
            self.recheck.discard(seq)
            self.duplicates += 1
            return "duplicate", []
        if seq > self.last_seq + self.max_ahead:
            return "ahead", []
        held = self._pending.get(seq)
        if held is not None and not (authoritative and not held[2]):
            if held[0].label_id == item.label_id:
                self.duplicates += 1
                return "duplicate", []
            if not authoritative:   # two hints disagree: trust neither, ask the preference service
                del self._pending[seq]
                self._disputed.add(seq)
                return "conflict", []
        if seq in self._disputed and not authoritative:
            return "conflict", []
        self._disputed.discard(seq)
        if len(self._pending) < self.max_pending or seq in self._pending:
            self._pending[seq] = (item, self.clock(), authoritative)
        ready = []
        while self.last_seq + 1 in self._pending:
            self.last_seq += 1
            released = self._pending.pop(self.last_seq)[0]
            self._released[self.last_seq] = released.label_id
            if len(self._released) > 4096:
                self._released.popitem(last=False)
            ready.append(released)
        replaced_other = held is not None and held[0].label_id != item.label_id
        return ("conflict" if replaced_other else "queued"), ready

    def prune_unconfirmed(self, asked_at: float) -> int:
        """After an authoritative fill that reached the store's tail (asked at ``asked_at``): drop held hints
        that arrived before it; the store would have returned them had they been real. Returns how many."""
        stale = [seq for seq, (_, arrived, auth) in self._pending.items() if arrived < asked_at and not auth]
        for seq in stale:
            del self._pending[seq]
        return len(stale)

    @property
    def gap_after(self) -> int | None:
        """``n`` such that ``prefs/since/<n>`` fills the gap; None when nothing is waiting on a gap."""
        return self.last_seq if self._pending or self._disputed else None

    @property
    def n_pending(self) -> int:
        return len(self._pending)


@dataclass
class PairBatch:
    """Pairs packed for one forward pass: frames of a_0, b_0, a_1, b_1, ... back to back."""
    frames_nhwc: np.ndarray     # uint8 [N,H,W,3]
    segment_index_n: np.ndarray  # int64 [N]: 2i for a frame of pair i's a, 2i+1 for its b
    mu_b: np.ndarray            # float32 [B]
    counts_mb: np.ndarray       # float32 [M,B] bootstrap counts (ones for validation batches)
    true_diff_b: np.ndarray     # float32 [B] true_return_a - true_return_b (NaN where unknown)

    @property
    def n_pairs(self) -> int:
        return len(self.mu_b)


@dataclass
class _Entry:
    """A buffered preference without its frames (those live once per segment id in the buffer)."""
    mu: float
    true_diff: float            # true_return_a - true_return_b (NaN where unknown)
    key_a: str
    key_b: str
    counts_m: np.ndarray        # bootstrap counts per member


class PreferenceBuffer:
    """The last ``capacity`` preferences, split into train / validation, segment frames deduplicated."""

    def __init__(self, capacity: int, n_members: int, val_fraction: float, seed: int = 0):
        if capacity < 2:
            raise ValueError(f"reward.buffer_size must be >= 2, got {capacity}")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"reward.val_fraction must be in [0, 1), got {val_fraction}")
        self.capacity, self.n_members, self.val_fraction, self.seed = capacity, n_members, val_fraction, seed
        self._entries: OrderedDict[int, _Entry] = OrderedDict()
        self._train: list[int] = []
        self._val: list[int] = []
        self._frames: dict[str, np.ndarray] = {}
        self._refs: dict[str, int] = {}
        self._extra: set[int] = set()       # seqs outside the capacity (demonstration pairs)
        self.frame_shape: tuple[int, ...] | None = None

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def n_train(self) -> int:
        return len(self._train)

    @property
    def n_val(self) -> int:
        return len(self._val)

    def add(self, sample: PreferenceSample, extra: bool = False) -> None:
        """Buffer one preference; beyond ``capacity`` labels the oldest label goes. ``extra`` pairs (not labels:
        demonstration pairs) are kept outside the capacity until :meth:`discard` is called."""
        sample.validate()
        if self.frame_shape is None:
            self.frame_shape = sample.obs_a_thwc.shape[1:]
        elif sample.obs_a_thwc.shape[1:] != self.frame_shape:
            raise ValueError(f"preference {sample.seq}: frames {sample.obs_a_thwc.shape[1:]} differ from the "
                             f"buffer's {self.frame_shape}")
        if sample.seq in self._entries:
            return
        key_a = sample.segment_a or f"{sample.seq}/a"
        key_b = sample.segment_b or f"{sample.seq}/b"
        for key, frames in ((key_a, sample.obs_a_thwc), (key_b, sample.obs_b_thwc)):
            self._frames.setdefault(key, frames)
            self._refs[key] = self._refs.get(key, 0) + 1
        entry = _Entry(float(sample.mu), float(sample.true_return_a) - float(sample.true_return_b), key_a, key_b,
                       bootstrap_counts(self.seed, sample.seq, self.n_members))
        self._entries[sample.seq] = entry
        (self._val if is_validation(self.seed, sample.seq, self.val_fraction) else self._train).append(sample.seq)
        if extra:
            self._extra.add(sample.seq)
        while len(self._entries) - len(self._extra) > self.capacity:
            self._evict_oldest_label()

    def _evict_oldest_label(self) -> None:
        self._remove(next(seq for seq in self._entries if seq not in self._extra))

    def discard(self, seqs: list[int]) -> None:
        """Remove these preferences (e.g. demonstration pairs after pretraining)."""
        for seq in seqs:
            if seq in self._entries:
                self._remove(seq)

    def _remove(self, seq: int) -> None:
        entry = self._entries.pop(seq)
        self._extra.discard(seq)
        for split in (self._train, self._val):
            if split and split[0] == seq:   # the usual case: preferences arrive in seq order
                split.pop(0)
            elif seq in split:
                split.remove(seq)
        for key in (entry.key_a, entry.key_b):
            self._refs[key] -= 1
            if self._refs[key] == 0:
                del self._refs[key], self._frames[key]

    def seqs(self, split: str) -> list[int]:
        return list(self._train if split == "train" else self._val)

    def batch(self, seqs: list[int], bootstrap: bool) -> PairBatch:
        """Pack the preferences ``seqs`` into one :class:`PairBatch`."""
        frames, index, mu, counts, true_diff = [], [], [], [], []
        for i, seq in enumerate(seqs):
            entry = self._entries[seq]
            for j, key in enumerate((entry.key_a, entry.key_b)):
                seg = self._frames[key]
                frames.append(seg)
                index.append(np.full(len(seg), 2 * i + j, np.int64))
            mu.append(entry.mu)
            counts.append(entry.counts_m if bootstrap else np.ones(self.n_members, np.float32))
            true_diff.append(entry.true_diff)
        return PairBatch(np.concatenate(frames), np.concatenate(index), np.asarray(mu, np.float32),
                         np.stack(counts, axis=1), np.asarray(true_diff, np.float32))

    def sample_train(self, batch_size: int, rng: np.random.Generator) -> PairBatch:
        """A uniformly drawn training batch carrying each pair's bootstrap counts."""
        picks = rng.choice(len(self._train), size=min(batch_size, len(self._train)), replace=False)
        return self.batch([self._train[i] for i in picks], bootstrap=True)

    def recent_segments(self, n: int) -> list[np.ndarray]:
        """Frames of up to ``n`` distinct segments from the newest preferences (for normalisation, figures)."""
        out, seen = [], set()
        for entry in reversed(self._entries.values()):
            for key in (entry.key_a, entry.key_b):
                if key not in seen:
                    seen.add(key)
                    out.append(self._frames[key])
            if len(out) >= n:
                break
        return out[:n]

    def newest_seq(self) -> int:
        return next(reversed(self._entries)) if self._entries else 0
