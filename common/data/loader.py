"""Demonstration episodes -> batches of sequences with first flags, decoded by background workers.

- :func:`find_episodes` pairs every ``*.mp4`` under a folder with its ``.jsonl`` and groups recordings into
  episodes: VPT/BASALT names ``<alias>-<12 hex session>-<YYYYMMDD>-<HHMMSS>`` of one session form one episode
  (in time order), any other name is an episode of its own. Grouping matters for the split: no session is
  on both sides of it.
- :func:`split_episodes` is the seeded 80/20 (``val_fraction``) split by episode.
- :class:`SequenceLoader` runs ``batch_size`` lanes. Each lane plays its episodes back to back, cut into
  ``seq_len``-step sequences, so batch row b at batch k+1 continues batch row b at batch k (the trainer carries
  the recurrent state across; ``first_bt`` marks where a recording starts, possibly mid-sequence). Episodes are
  dealt to lanes ahead of time (longest-first onto the shortest lane, from the seeded order), so batches are
  reproducible whatever the number of workers. A lane that has run dry is padded with ``mask_bt = False``.
- A bad recording (corrupt/short jsonl line, frame count != line count, unreadable video) is reported by name
  and line, skipped and counted; a video that ends early while streaming drops the rest of its episode.

No torch here (workers import this module).
"""
from __future__ import annotations

import functools
import json
import logging
import multiprocessing as mp
import queue
import re
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from common.data.basalt import BadEpisode, BasaltEpisodeReader, load_cursor
from common.data.crafter_demos import DiscreteEpisodeReader, is_crafter_line

log = logging.getLogger(__name__)

VPT_NAME = re.compile(r"^(?P<session>.+-[0-9a-f]{12})-(?P<stamp>\d{8}-\d{6})$")


@dataclass(frozen=True)
class EpisodeFiles:
    episode_id: str
    recordings: tuple[tuple[Path, Path], ...]   # (mp4, jsonl) in time order


def find_episodes(data_dir: str | Path) -> tuple[list[EpisodeFiles], list[str]]:
    """All episodes under data_dir (sorted by id) and warnings for videos without a jsonl (and vice versa)."""
    root = Path(data_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"demonstrations folder {root} does not exist")
    warnings: list[str] = []
    groups: dict[str, list[tuple[str, Path, Path]]] = defaultdict(list)
    for video in sorted(root.rglob("*.mp4")):
        jsonl = video.with_suffix(".jsonl")
        if not jsonl.is_file():
            warnings.append(f"{video}: no matching {jsonl.name}; skipped")
            continue
        rel = video.relative_to(root).with_suffix("")
        match = VPT_NAME.match(rel.name)
        key = str(rel.parent / match["session"]) if match else str(rel)
        groups[key].append((match["stamp"] if match else "", video, jsonl))
    for jsonl in sorted(root.rglob("*.jsonl")):
        if not jsonl.with_suffix(".mp4").is_file():
            warnings.append(f"{jsonl}: no matching {jsonl.with_suffix('.mp4').name}; skipped")
    episodes = [EpisodeFiles(key, tuple((v, j) for _, v, j in sorted(items)))
                for key, items in sorted(groups.items())]
    return episodes, warnings


def split_episodes(episodes: list[EpisodeFiles], val_fraction: float, seed: int
                   ) -> tuple[list[EpisodeFiles], list[EpisodeFiles]]:
    """Seeded split by episode -> (train, val). At least one of each when there are >= 2 episodes."""
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = int(round(val_fraction * len(episodes)))
    if val_fraction > 0 and len(episodes) >= 2:
        n_val = min(max(n_val, 1), len(episodes) - 1)
    val = sorted((episodes[i] for i in order[:n_val]), key=lambda e: e.episode_id)
    train = sorted((episodes[i] for i in order[n_val:]), key=lambda e: e.episode_id)
    return train, val


def detect_format(episodes: list[EpisodeFiles]) -> str:
    """'crafter' if the first readable jsonl line has an "action" key, else 'basalt'."""
    for ep in episodes:
        for _, jsonl in ep.recordings:
            try:
                with open(jsonl, encoding="utf-8") as fh:
                    first = json.loads(fh.readline())
            except (OSError, ValueError):
                continue
            return "crafter" if is_crafter_line(first) else "basalt"
    raise ValueError("no readable jsonl file to detect the demonstration format from")


@functools.lru_cache(maxsize=None)
def count_lines(path: Path) -> int:
    """Non-blank lines of a jsonl file (0 if unreadable); cached: lane dealing asks every epoch."""
    try:
        with open(path, "rb") as fh:
            return sum(1 for line in fh if line.strip())
    except OSError:
        return 0


@dataclass(frozen=True)
class ReaderSpec:
    """Everything a worker needs to build episode readers (picklable)."""
    format: str                 # basalt | crafter
    size: int                   # model-input side
    n_actions: int = 17         # crafter: Discrete(n)
    skip_null: bool = True
    skip_agent_null: bool = True
    cursor_png: str = ""

    @property
    def heads(self) -> tuple[str, ...]:
        return ("buttons", "camera") if self.format == "basalt" else ("action",)

    def open(self, video: Path, jsonl: Path):
        if self.format == "crafter":
            return DiscreteEpisodeReader(video, jsonl, self.size, self.n_actions)
        from common.envs.minerl_actions import CAMERA_NULL_INDEX, env_to_agent  # the one MineRL mapping
        return BasaltEpisodeReader(video, jsonl, self.size, to_agent=env_to_agent,
                                   camera_null_index=CAMERA_NULL_INDEX,
                                   skip_null=self.skip_null, skip_agent_null=self.skip_agent_null,
                                   cursor=_cursor_cache(self.cursor_png))


_CURSORS: dict[str, tuple] = {}


def _cursor_cache(png: str):
    if png not in _CURSORS:
        _CURSORS[png] = load_cursor(png)
    return _CURSORS[png]


@dataclass
class Chunk:
    """seq_len steps of one lane."""
    frames_thwc: np.ndarray
    actions: dict[str, np.ndarray]     # head -> int64 [T]
    first_t: np.ndarray                # bool [T]: a recording starts here
    mask_t: np.ndarray                 # bool [T]: real step (False = padding after the lane ran dry)
    finished: list[str] = field(default_factory=list)   # episodes whose last step is in this chunk
    events: list[tuple[str, str]] = field(default_factory=list)  # (kind, message): skipped | cut_short


def lane_chunks(episodes: list[EpisodeFiles], spec: ReaderSpec, seq_len: int) -> Iterator[Chunk]:
    """One lane: its episodes back to back, cut into seq_len-step chunks; the last one padded."""
    heads = spec.heads
    buf_frames = np.zeros((seq_len, spec.size, spec.size, 3), np.uint8)
    buf_actions = {h: np.zeros(seq_len, np.int64) for h in heads}
    buf_first = np.zeros(seq_len, bool)
    n = 0
    finished: list[str] = []
    events: list[tuple[str, str]] = []

    def emit(n_valid: int) -> Chunk:
        mask = np.zeros(seq_len, bool)
        mask[:n_valid] = True
        buf_frames[n_valid:] = 0          # padding is zeros
        for a in buf_actions.values():
            a[n_valid:] = 0
        buf_first[n_valid:] = False
        chunk = Chunk(buf_frames.copy(), {h: a.copy() for h, a in buf_actions.items()}, buf_first.copy(), mask,
                      list(finished), list(events))
        buf_first[:] = False
        finished.clear()
        events.clear()
        return chunk

    for ep in episodes:
        try:
            readers = [spec.open(video, jsonl) for video, jsonl in ep.recordings]
        except BadEpisode as exc:
            events.append(("skipped", f"episode {ep.episode_id} skipped: {exc}"))
            continue
        try:
            for reader in readers:
                start = True
                for frame, action in reader:
                    buf_frames[n] = frame
                    for h in heads:
                        buf_actions[h][n] = action[h]
                    buf_first[n] = start
                    start = False
                    n += 1
                    if n == seq_len:
                        yield emit(seq_len)
                        n = 0
        except BadEpisode as exc:
            events.append(("cut_short", f"episode {ep.episode_id} cut short: {exc}"))
            continue
        finished.append(ep.episode_id)
    if n or finished or events:
        yield emit(n)


def assign_lanes(episodes: list[EpisodeFiles], n_lanes: int, seed: int) -> list[list[EpisodeFiles]]:
    """Seeded order, then each episode (longest first by jsonl lines) onto the lane with fewest steps so far;
    each lane then plays its episodes in the seeded order."""
    order = [episodes[i] for i in np.random.default_rng(seed).permutation(len(episodes))]
    lengths = {ep.episode_id: sum(count_lines(j) for _, j in ep.recordings) for ep in order}
    rank = {ep.episode_id: i for i, ep in enumerate(order)}
    lanes: list[list[EpisodeFiles]] = [[] for _ in range(n_lanes)]
    totals = [0] * n_lanes
    for ep in sorted(order, key=lambda e: -lengths[e.episode_id]):
        b = int(np.argmin(totals))
        lanes[b].append(ep)
        totals[b] += lengths[ep.episode_id]
    return [sorted(lane, key=lambda e: rank[e.episode_id]) for lane in lanes]


def _worker(lane_ids: list[int], lanes: list[list[EpisodeFiles]], spec: ReaderSpec, seq_len: int,
            out_queues: dict, stop) -> None:
    """Round-robin over this worker's lanes, one chunk each, in the order the consumer asks for them."""
    gens = {b: lane_chunks(lanes[b], spec, seq_len) for b in lane_ids}
    while gens and not stop.is_set():
        for b in list(gens):
            try:
                item = next(gens[b])
            except StopIteration:
                item = None
                del gens[b]
            except Exception as exc:  # noqa: BLE001 - a worker must report, not die silently
                item = RuntimeError(f"decoding worker failed on lane {b}: {exc!r}")
                del gens[b]
            while not stop.is_set():
                try:
                    out_queues[b].put(item, timeout=0.2)
                    break
                except queue.Full:
                    continue
    if stop.is_set():   # the consumer stopped early: exit without flushing what it will never read
        for q in out_queues.values():
            getattr(q, "cancel_join_thread", lambda: None)()


@dataclass
class Batch:
    frames_bthwc: np.ndarray             # uint8 [B,T,H,W,3] RGB
    actions: dict[str, np.ndarray]       # head -> int64 [B,T]
    first_bt: np.ndarray                 # bool [B,T]
    mask_bt: np.ndarray                  # bool [B,T]
    finished: list[str]                  # episodes completed in this batch


class SequenceLoader:
    """Iterate batches of ``batch_size`` lanes × ``seq_len`` steps. Use as a context manager (stops workers).

    ``stats``: episodes_finished, episodes_skipped, episodes_cut_short, steps, batches, wait_s (time the consumer
    spent blocked on decoding), first_batch_wait_s (of it, until the first batch), and ``messages`` (every skip/cut message, also logged as a warning).
    """

    def __init__(self, episodes: list[EpisodeFiles], spec: ReaderSpec, batch_size: int, seq_len: int, *,
                 num_workers: int = 2, worker_kind: str = "process", prefetch: int = 4, seed: int = 0,
                 exclude: set[str] | frozenset = frozenset()):
        self.spec, self.seq_len = spec, seq_len
        self.lanes = assign_lanes([e for e in episodes if e.episode_id not in exclude], batch_size, seed)
        self.batch_size = batch_size
        self.num_workers = min(num_workers, batch_size)
        self.worker_kind, self.prefetch = worker_kind, prefetch
        self.stats = dict(episodes_finished=0, episodes_skipped=0, episodes_cut_short=0, steps=0, batches=0,
                          wait_s=0.0, first_batch_wait_s=0.0)
        self.messages: list[str] = []
        self._workers: list = []
        self._stop = None

    # ------------------------------------------------------------------ workers
    def _start(self):
        lane_ids = list(range(self.batch_size))
        if self.num_workers == 0:
            gens = {b: lane_chunks(self.lanes[b], self.spec, self.seq_len) for b in lane_ids}
            return lambda b: next(gens[b], None)
        if self.worker_kind == "thread":
            self._stop = threading.Event()
            queues = {b: queue.Queue(self.prefetch) for b in lane_ids}
            make = lambda **kw: threading.Thread(**kw, daemon=True)  # noqa: E731
        else:
            ctx = mp.get_context("spawn")   # never fork (torch/zenoh state in the parent)
            self._stop = ctx.Event()
            queues = {b: ctx.Queue(self.prefetch) for b in lane_ids}
            make = lambda **kw: ctx.Process(**kw, daemon=True)  # noqa: E731
        for w in range(self.num_workers):
            mine = lane_ids[w::self.num_workers]
            worker = make(target=_worker, args=(mine, self.lanes, self.spec, self.seq_len,
                                               {b: queues[b] for b in mine}, self._stop),
                          name=f"bc-decode-{w}")
            worker.start()
            self._workers.append(worker)

        def get(b):
            while True:
                try:
                    return queues[b].get(timeout=1.0)
                except queue.Empty:
                    if not any(w.is_alive() for w in self._workers):
                        raise RuntimeError("all decoding workers died") from None
        return get

    def close(self) -> None:
        if self._stop is not None:
            self._stop.set()
        for worker in self._workers:
            worker.join(timeout=5)
            if getattr(worker, "exitcode", 0) is None and hasattr(worker, "terminate"):
                worker.terminate()
        self._workers = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ batches
    def _note(self, chunk: Chunk) -> None:
        for kind, message in chunk.events:
            self.stats[f"episodes_{kind}"] += 1
            self.messages.append(message)
            log.warning(message)
        self.stats["episodes_finished"] += len(chunk.finished)

    def __iter__(self) -> Iterator[Batch]:
        get = self._start()
        alive = [True] * self.batch_size
        spec, T, B = self.spec, self.seq_len, self.batch_size
        try:
            while True:
                frames = np.zeros((B, T, spec.size, spec.size, 3), np.uint8)
                actions = {h: np.zeros((B, T), np.int64) for h in spec.heads}
                first = np.zeros((B, T), bool)
                mask = np.zeros((B, T), bool)
                finished: list[str] = []
                for b in range(B):
                    if not alive[b]:
                        continue
                    t0 = time.perf_counter()
                    chunk = get(b)
                    self.stats["wait_s"] += time.perf_counter() - t0
                    if isinstance(chunk, Exception):
                        raise chunk
                    if chunk is None:
                        alive[b] = False
                        continue
                    self._note(chunk)
                    frames[b], first[b], mask[b] = chunk.frames_thwc, chunk.first_t, chunk.mask_t
                    for h in spec.heads:
                        actions[h][b] = chunk.actions[h]
                    finished += chunk.finished
                if not mask.any() and not finished:
                    if not any(alive):
                        return
                    continue    # only bookkeeping chunks arrived (e.g. all remaining episodes were bad)
                self.stats["steps"] += int(mask.sum())
                self.stats["batches"] += 1
                if self.stats["batches"] == 1:
                    self.stats["first_batch_wait_s"] = self.stats["wait_s"]   # includes starting the workers
                yield Batch(frames, actions, first, mask, finished)
        finally:
            self.close()
