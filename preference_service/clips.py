"""Clip files of the preference service: model-input frames (``.npz``) and viewing videos (``.webm``, as the
actors encoded them: :mod:`common.video`). Files are written with :func:`common.fsutil.atomic_write` (temporary
name, fsync, rename, fsync of the folder), so neither a crash nor a power loss leaves a half-written clip under
a name the database points to.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from common.fsutil import atomic_write
from common.video import CLIP_MIME, ClipError, WebmWriter, check_webm, encode_webm

__all__ = ["CLIP_MIME", "ClipError", "ClipStore", "WebmWriter", "encode_webm"]


class ClipStore:
    """Files of each segment under ``root``: ``<id>.obs.npz`` and ``<id>.webm``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def write(self, segment_id: str, obs_thwc: np.ndarray, clip: bytes) -> tuple[str, str, int]:
        """Write both files (``clip``: WebM bytes); returns (obs file name, clip file name, bytes used)."""
        check_webm(clip)
        obs_name, clip_name = f"{segment_id}.obs.npz", f"{segment_id}.webm"
        atomic_write(self.root / clip_name, clip)
        obs_path = atomic_write(self.root / obs_name, lambda fh: np.savez_compressed(fh, obs_thwc=obs_thwc))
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
