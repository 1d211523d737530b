"""Learner checkpoints: policy, critic, prior, the three optimisers, counters and version (DESIGN §4).

Files are ``<run_dir>/checkpoints/learner-<version>.pt`` written with ``common.fsutil.atomic_write`` (temp file,
fsync, rename, fsync dir), so a kill -9 or a power loss leaves either the old or the new checkpoint, never a torn one. They hold only
tensors and plain numbers and are read with ``torch.load(weights_only=True)`` (no arbitrary unpickling).
``--resume`` loads the newest readable one; the learner then publishes version + 1.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import torch

from common.fsutil import atomic_write

log = logging.getLogger(__name__)
_NAME = re.compile(r"^learner-(\d{8})\.pt$")


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def save_checkpoint(run_dir: str | Path, state: dict, version: int, keep: int = 3) -> Path:
    """Write ``state`` for ``version`` atomically; keep the newest ``keep`` files. Returns the path."""
    folder = checkpoint_dir(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"learner-{int(version):08d}.pt"
    atomic_write(path, lambda fh: torch.save(state, fh))
    for old in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
    return path


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Checkpoint files, oldest version first (temp files are ignored)."""
    folder = checkpoint_dir(run_dir)
    if not folder.is_dir():
        return []
    found = [p for p in folder.iterdir() if _NAME.match(p.name)]
    return sorted(found, key=lambda p: int(_NAME.match(p.name).group(1)))


def load_latest(run_dir: str | Path) -> tuple[dict, Path] | None:
    """The newest checkpoint that reads cleanly (older ones are tried if the newest is damaged), or None."""
    for path in reversed(list_checkpoints(run_dir)):
        try:
            return torch.load(path, map_location="cpu", weights_only=True), path
        except Exception as exc:  # a damaged file must not stop a resume while an older one is good
            log.warning("checkpoint %s unreadable (%s: %s); trying an older one", path, type(exc).__name__, exc)
    return None
