"""Viewing clips as VP8/WebM bytes: written by actors (one clip per segment, off the rollout loop) and by
``launch.py eval``/``compare``; stored as they come by the preference service and played by the labelling page.

VP8/WebM plays in every Chromium build (Debian's included, which lacks the proprietary H.264 decoder), and needs
no extra dependency: opencv-python-headless' bundled FFmpeg writes it (``fourcc VP80``; opening a writer, opencv's
FFmpeg wrapper prints "tag 0x30385056/'VP80' is not supported with codec id 139" with a bare
``fprintf(stderr)`` that no log level silences in opencv 5, then writes VP8; :func:`_quiet_stderr` points file
descriptor 2 at /dev/null for that call only). ``tests/test_browser_label.py`` proves playback in a real
headless Chromium. A 25-frame 256×256 Crafter clip is ~130 KB against 4.9 MB of raw frames.
"""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
from pathlib import Path

import cv2
import numpy as np

WEBM_MAGIC = b"\x1a\x45\xdf\xa3"    # EBML header of a Matroska/WebM file
CLIP_MIME = 'video/webm; codecs="vp8"'
_FOURCC = cv2.VideoWriter_fourcc(*"VP80")
_STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def _quiet_stderr():
    """File descriptor 2 to /dev/null while opencv opens a writer (its one line per clip is noise)."""
    with _STDERR_LOCK:
        sys.stderr.flush()
        saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 2)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            os.close(null)


class ClipError(RuntimeError):
    """A clip could not be encoded or read."""


class WebmWriter:
    """Streams RGB frames ``[H, W, 3]`` uint8 into a VP8/WebM file at ``path`` (odd sides padded by one pixel),
    so a long episode's video never has to sit in memory. ``close()`` checks that a WebM was written."""

    def __init__(self, path: str | Path, fps: float, height: int, width: int):
        self.path = Path(path)
        self.pad_h, self.pad_w = height % 2, width % 2   # the encoder's 4:2:0 chroma wants even sides
        self.frames = 0
        with _quiet_stderr():
            self._writer = cv2.VideoWriter(str(self.path), _FOURCC, float(fps),
                                           (width + self.pad_w, height + self.pad_h))
        if not self._writer.isOpened():
            raise ClipError("opencv's FFmpeg cannot open a VP8/WebM writer")

    def write(self, frame_hwc: np.ndarray) -> None:
        if frame_hwc.shape[-1] == 1:
            frame_hwc = np.repeat(frame_hwc, 3, axis=-1)
        if self.pad_h or self.pad_w:
            frame_hwc = np.pad(frame_hwc, ((0, self.pad_h), (0, self.pad_w), (0, 0)), mode="edge")
        self._writer.write(np.ascontiguousarray(frame_hwc[:, :, ::-1]))   # RGB -> BGR
        self.frames += 1

    def close(self) -> Path:
        self._writer.release()
        with open(self.path, "rb") as f:
            head = f.read(32)
        if len(head) < 32 or head[:4] != WEBM_MAGIC:
            raise ClipError(f"encoder produced no WebM in {self.path} ({len(head)} bytes)")
        return self.path


def encode_webm(view_thwc: np.ndarray, fps: float) -> bytes:
    """VP8/WebM bytes of RGB frames ``[L, H, W, 3]`` uint8 (odd sides are padded by one pixel)."""
    if view_thwc.ndim != 4 or view_thwc.shape[-1] not in (1, 3) or view_thwc.dtype != np.uint8:
        raise ClipError(f"expected uint8 frames [L,H,W,3], got {view_thwc.dtype} {view_thwc.shape}")
    fd, tmp = tempfile.mkstemp(suffix=".webm")
    os.close(fd)
    try:
        writer = WebmWriter(tmp, fps, view_thwc.shape[1], view_thwc.shape[2])
        for frame in view_thwc:
            writer.write(frame)
        writer.close()
        data = Path(tmp).read_bytes()
    finally:
        Path(tmp).unlink(missing_ok=True)
    return data



def check_webm(data: bytes) -> None:
    """Raise :class:`ClipError` unless ``data`` starts like a WebM file (the labelling page plays it as such)."""
    if not isinstance(data, bytes) or len(data) < 32 or data[:4] != WEBM_MAGIC:
        raise ClipError(f"not a WebM clip ({len(data) if isinstance(data, bytes) else type(data).__name__} bytes)")


def decode_webm(data: bytes) -> np.ndarray:
    """The RGB frames ``[L, H, W, 3]`` of WebM bytes (for checks and tests; the labelling page plays clips)."""
    check_webm(data)
    fd, tmp = tempfile.mkstemp(suffix=".webm")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        capture, frames = cv2.VideoCapture(tmp), []
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(frame[:, :, ::-1])
        capture.release()
    finally:
        Path(tmp).unlink(missing_ok=True)
    if not frames:
        raise ClipError("the WebM clip holds no frame opencv can decode")
    return np.stack(frames)
