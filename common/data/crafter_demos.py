"""Discrete-action demonstrations (Crafter): ``<name>.mp4`` + ``<name>.jsonl`` with one ``{"action": k}`` per frame.

Frame t is the observation the action on line t was taken from. Extra keys on a line (e.g. ``"reward"``) are
allowed and ignored by the reader. Videos are written losslessly (FFV1 in an .mp4 container) by default, so a
cloned policy sees the pixels the recording policy saw. No torch here: this module runs in decoding workers.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from common.data.basalt import BadEpisode, iter_video_frames, open_video, prepare_frame, read_jsonl
from common.fsutil import atomic_write

DEFAULT_FOURCC = "FFV1"   # lossless; "mp4v" gives smaller, lossy files


def is_crafter_line(obj) -> bool:
    return isinstance(obj, dict) and "action" in obj


class DiscreteEpisodeReader:
    """Checks one episode up front (every line, action range, frame count == line count), then streams
    (frame uint8 RGB [S,S,3], {"action": k})."""

    heads = ("action",)

    def __init__(self, video: Path, jsonl: Path, size: int, n_actions: int):
        self.video, self.jsonl, self.size, self.n_actions = Path(video), Path(jsonl), size, n_actions

        def check(obj, path, line_no):
            k = obj.get("action") if isinstance(obj, dict) else None
            if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k < n_actions:
                raise BadEpisode(f"{path}:{line_no}: expected {{\"action\": k}} with integer 0 <= k < {n_actions}, "
                                 f"got {json.dumps(obj)[:80]}")

        self.actions = [obj["action"] for obj in read_jsonl(self.jsonl, check)]
        cap, n_frames = open_video(self.video)
        cap.release()
        if n_frames != len(self.actions):
            raise BadEpisode(f"{self.jsonl}: {len(self.actions)} lines but {self.video} has {n_frames} frames")

    def __len__(self) -> int:
        return len(self.actions)

    def __iter__(self) -> Iterator[tuple[np.ndarray, dict[str, int]]]:
        cap, _ = open_video(self.video)
        for frame, k in zip(iter_video_frames(cap, self.video, len(self.actions)), self.actions):
            yield prepare_frame(frame, self.size), {"action": int(k)}


class DiscreteEpisodeWriter:
    """Write one episode: ``add(frame_rgb, action)`` per step, then ``close()``. Frames must share one size."""

    def __init__(self, stem: str | Path, fps: int = 20, fourcc: str = DEFAULT_FOURCC):
        self.stem = Path(stem)
        self.stem.parent.mkdir(parents=True, exist_ok=True)
        self.fps, self.fourcc = fps, fourcc
        self._video: cv2.VideoWriter | None = None
        self._lines: list[str] = []

    @property
    def video_path(self) -> Path:
        return self.stem.with_suffix(".mp4")

    @property
    def jsonl_path(self) -> Path:
        return self.stem.with_suffix(".jsonl")

    def add(self, frame_rgb: np.ndarray, action: int, **extra) -> None:
        if self._video is None:
            h, w = frame_rgb.shape[:2]
            self._video = cv2.VideoWriter(str(self.video_path), cv2.VideoWriter_fourcc(*self.fourcc), self.fps, (w, h))
            if not self._video.isOpened():
                raise RuntimeError(f"{self.video_path}: OpenCV cannot write fourcc {self.fourcc!r}")
        self._video.write(cv2.cvtColor(np.ascontiguousarray(frame_rgb, np.uint8), cv2.COLOR_RGB2BGR))
        self._lines.append(json.dumps({"action": int(action), **extra}))

    def __len__(self) -> int:
        return len(self._lines)

    def close(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None
        atomic_write(self.jsonl_path, "".join(line + "\n" for line in self._lines))


def write_episode(stem: str | Path, frames_thwc: np.ndarray, actions_t, fourcc: str = DEFAULT_FOURCC) -> None:
    """Convenience: write a whole episode at once."""
    writer = DiscreteEpisodeWriter(stem, fourcc=fourcc)
    for frame, action in zip(frames_thwc, actions_t):
        writer.add(frame, int(action))
    writer.close()
