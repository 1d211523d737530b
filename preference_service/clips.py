"""Clip files of the preference service: model-input frames (``.npz``) and viewing videos (``.webm``).

Viewing clips are VP8 in a WebM container, written with opencv-python-headless' bundled FFmpeg
(``fourcc VP80``). VP8/WebM plays in every Chromium build (Debian's included, which lacks the
proprietary H.264 decoder), and needs no extra dependency (opencv warns once per clip, "tag
0x30385056/'VP80' is not supported with codec id 139", then writes VP8; ``launch.py`` sets
``OPENCV_LOG_LEVEL=ERROR`` before cv2 is imported, which quiets it in a standalone script but not in
every ``launch.py all`` run yet); ``tests/test_browser_label.py``
proves it in a real headless Chromium. Files are written to a temporary name and renamed, so a crash never
leaves a half-written clip under a name the database points to.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

CLIP_MIME = 'video/webm; codecs="vp8"'
_FOURCC = cv2.VideoWriter_fourcc(*"VP80")

class ClipError(RuntimeError):
    """A clip could not be encoded or read."""


def encode_webm(view_thwc: np.ndarray, fps: float) -> bytes:
    """VP8/WebM bytes of RGB frames ``[L, H, W, 3]`` uint8 (odd sides are padded by one pixel)."""
    if view_thwc.ndim != 4 or view_thwc.shape[-1] not in (1, 3) or view_thwc.dtype != np.uint8:
        raise ClipError(f"expected uint8 frames [L,H,W,3], got {view_thwc.dtype} {view_thwc.shape}")
    frames = view_thwc if view_thwc.shape[-1] == 3 else np.repeat(view_thwc, 3, axis=-1)
    length, height, width, _ = frames.shape
    pad_h, pad_w = height % 2, width % 2   # the encoder's 4:2:0 chroma wants even sides
    fd, tmp = tempfile.mkstemp(suffix=".webm")
    os.close(fd)
    try:
        writer = cv2.VideoWriter(tmp, _FOURCC, float(fps), (width + pad_w, height + pad_h))
        if not writer.isOpened():
            raise ClipError("opencv's FFmpeg cannot open a VP8/WebM writer")
        for frame in frames:
            if pad_h or pad_w:
                frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
            writer.write(np.ascontiguousarray(frame[:, :, ::-1]))   # RGB -> BGR
        writer.release()
        data = Path(tmp).read_bytes()
    finally:
        Path(tmp).unlink(missing_ok=True)
    if len(data) < 32 or data[:4] != b"\x1a\x45\xdf\xa3":   # EBML magic of a Matroska/WebM file
        raise ClipError(f"encoder produced no WebM ({len(data)} bytes)")
    return data


class ClipStore:
    """Files of each segment under ``root``: ``<id>.obs.npz`` and ``<id>.webm``."""

    def __init__(self, root: str | Path, fps: float = 10.0):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.fps = fps

    def write(self, segment_id: str, obs_thwc: np.ndarray, view_thwc: np.ndarray) -> tuple[str, str, int]:
        """Write both files; returns (obs file name, clip file name, bytes used)."""
        clip = encode_webm(view_thwc, self.fps)
        obs_name, clip_name = f"{segment_id}.obs.npz", f"{segment_id}.webm"
        _atomic_write(self.root / clip_name, clip)
        obs_path = self.root / obs_name
        tmp = obs_path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, obs_thwc=obs_thwc)
        os.replace(tmp, obs_path)
        return obs_name, clip_name, len(clip) + obs_path.stat().st_size

    def read_obs(self, name: str) -> np.ndarray:
        try:
            with np.load(self.root / name, allow_pickle=False) as data:
                return data["obs_thwc"]
        except (OSError, KeyError, ValueError) as exc:
            raise ClipError(f"cannot read frames {name}: {exc}") from None

    def read_clip(self, name: str) -> bytes:
        try:
            return (self.root / name).read_bytes()
        except OSError as exc:
            raise ClipError(f"cannot read clip {name}: {exc}") from None

    def delete(self, *names: str) -> None:
        for name in names:
            (self.root / name).unlink(missing_ok=True)

    def disk_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.root.iterdir() if p.is_file())


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
