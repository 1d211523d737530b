"""Weights on the wire: safetensors bytes with str -> str metadata (no pickle across processes, ever)."""
from __future__ import annotations

import json
import math
import struct
import warnings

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


_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
           "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
           "BOOL": torch.bool}


def unpack_state(blob: bytes | bytearray | memoryview) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) of a safetensors blob. The tensors are views into ``blob`` (no copy: a 2 GB state
    dict costs 2 GB, not 4), so keep ``blob`` alive while they are used; ``load_state_dict`` copies them out."""
    metadata = read_metadata(blob)
    view = memoryview(blob)
    (header_len,) = struct.unpack("<Q", bytes(view[:8]))
    header = json.loads(bytes(view[8:8 + header_len]))
    data = view[8 + header_len:]
    tensors = {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype = _DTYPES[entry["dtype"]]
            shape = [int(d) for d in entry["shape"]]
            begin, end = (int(x) for x in entry["data_offsets"])
        except (KeyError, TypeError, ValueError) as exc:
            raise WeightsBlobError(f"weights: tensor {name!r} has a bad header entry: {exc!r}") from None
        numel = math.prod(shape)
        if min(shape, default=0) < 0 or not 0 <= begin <= end <= len(data) \
                or end - begin != numel * torch.empty(0, dtype=dtype).element_size():
            raise WeightsBlobError(f"weights: tensor {name!r} {entry.get('dtype')}{shape} does not fit its bytes "
                                   f"[{begin}, {end}) of {len(data)}")
        if numel == 0:
            tensors[name] = torch.empty(shape, dtype=dtype)
            continue
        with warnings.catch_warnings():   # a read-only bytes blob: the views are only read (and copied out)
            warnings.simplefilter("ignore", UserWarning)
            tensors[name] = torch.frombuffer(data, dtype=dtype, count=numel, offset=begin).reshape(shape)
    return tensors, metadata
