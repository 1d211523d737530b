"""Weights on the wire: safetensors bytes with str -> str metadata (no pickle across processes, ever)."""
from __future__ import annotations

import json
import struct

import safetensors.torch
import torch

_MAX_HEADER = 16 * 1024 * 1024


class WeightsBlobError(ValueError):
    """A weights blob is not valid safetensors or lacks what the reader needs."""


def pack_state(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
    return safetensors.torch.save({k: v.detach().cpu().contiguous() for k, v in tensors.items()},
                                  metadata={k: str(v) for k, v in metadata.items()})


def read_metadata(blob: bytes) -> dict[str, str]:
    """The metadata of a safetensors blob (header parsed by hand: safe_open needs a file)."""
    if not isinstance(blob, (bytes, bytearray, memoryview)) or len(blob) < 8:
        raise WeightsBlobError("weights: blob too short to be safetensors")
    (header_len,) = struct.unpack("<Q", bytes(blob[:8]))
    if header_len > min(_MAX_HEADER, len(blob) - 8):
        raise WeightsBlobError(f"weights: bad safetensors header length {header_len}")
    try:
        header = json.loads(bytes(blob[8:8 + header_len]))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsBlobError(f"weights: unreadable safetensors header: {exc}") from None
    metadata = header.get("__metadata__", {}) if isinstance(header, dict) else None
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise WeightsBlobError("weights: safetensors metadata is not str -> str")
    return metadata


def unpack_state(blob: bytes) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    metadata = read_metadata(blob)
    try:
        tensors = safetensors.torch.load(bytes(blob))
    except Exception as exc:  # safetensors raises its own error types
        raise WeightsBlobError(f"weights: not loadable safetensors: {exc}") from None
    return tensors, metadata
