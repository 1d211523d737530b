"""Reading and writing OpenAI's VPT files without trusting them.

* ``.model`` (a pickled dict of kwargs, vpt-notes §1.1) is read by :class:`RestrictedUnpickler`: it builds
  only plain containers, numbers and strings; the ``gym3.types`` objects it names become inert
  :class:`Gym3StandIn` records (gym3 need not be installed); any other global is refused.
* ``.weights`` (``torch.save(policy.state_dict())``) is read with ``torch.load(weights_only=True)``.
* Weights are written back in the same VPT format (and optionally as safetensors).
"""
from __future__ import annotations

import io
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from common.fsutil import atomic_write

GYM3_TYPES = ("DictType", "TensorType", "Discrete", "Real", "ValType")


class ModelFileError(ValueError):
    """A .model / .weights file is unreadable, malformed or not allowed."""


class Gym3StandIn:
    """Inert record of a pickled gym3.types object: remembers its class name and attributes, does nothing."""

    gym3_name = "?"

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs

    def __setstate__(self, state):
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self.__dict__["state"] = state

    def __repr__(self):
        fields = {k: v for k, v in self.__dict__.items() if k not in ("args", "kwargs")}
        return f"gym3.types.{self.gym3_name}({fields})"


_STAND_INS = {name: type(name, (Gym3StandIn,), {"gym3_name": name}) for name in GYM3_TYPES}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves no global except gym3.types names (to stand-ins)."""

    def find_class(self, module: str, name: str):
        if module == "gym3.types" and name in _STAND_INS:
            return _STAND_INS[name]
        raise ModelFileError(f"refusing to load global {module}.{name} from a .model file: only plain data "
                             f"and gym3.types {', '.join(GYM3_TYPES)} are allowed")

    def persistent_load(self, pid):
        raise ModelFileError("refusing persistent ids in a .model file")


def restricted_loads(data: bytes) -> Any:
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except ModelFileError:
        raise
    except Exception as exc:  # truncated or corrupt pickle
        raise ModelFileError(f"cannot unpickle .model data: {type(exc).__name__}: {exc}") from exc


@dataclass
class ModelSpec:
    """What a .model file says: MinecraftPolicy kwargs, pi-head options, action heads {name: n}."""
    policy_kwargs: dict
    pi_head_kwargs: dict = field(default_factory=dict)
    action_heads: dict[str, int] = field(default_factory=lambda: {"buttons": 8641, "camera": 121})
    version: int | None = None


def _heads_from_ac_space(ac_space) -> dict[str, int] | None:
    """{'buttons': 8641, 'camera': 121} from a DictType stand-in (``_n2t`` of TensorType(eltype=Discrete))."""
    n2t = getattr(ac_space, "_n2t", None)
    if not isinstance(n2t, dict):
        return None
    heads = {}
    for name, tensor_type in n2t.items():
        n = getattr(getattr(tensor_type, "eltype", None), "n", None)
        if not isinstance(n, int):
            return None
        heads[name] = n
    return heads or None


def read_model_file(path: str | Path) -> ModelSpec:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"cannot read .model file {path}: {exc}") from exc
    d = restricted_loads(data)
    try:
        args = d["model"]["args"]
        policy_kwargs = dict(args["net"]["args"])
    except (KeyError, TypeError) as exc:
        raise ModelFileError(f"{path}: not a VPT .model file (expected d['model']['args']['net']['args'])") from exc
    pi_head_kwargs = dict(args.get("pi_head_opts") or {})
    if "temperature" in pi_head_kwargs:
        pi_head_kwargs["temperature"] = float(pi_head_kwargs["temperature"])
    heads = None
    extra = d.get("extra_args")
    if isinstance(extra, dict) and "ac_space" in extra:
        heads = _heads_from_ac_space(extra["ac_space"])
    elif isinstance(extra, dict) and isinstance(extra.get("action_heads"), dict):  # written by write_model_file
        heads = {str(k): int(v) for k, v in extra["action_heads"].items()}
    spec = ModelSpec(policy_kwargs, pi_head_kwargs, version=d.get("version"))
    if heads:
        spec.action_heads = heads
    return spec


def write_model_file(path: str | Path, spec: ModelSpec) -> None:
    """Write a .model file our reader (and OpenAI's loaders) accept; plain data only (no gym3 objects)."""
    d = {"version": spec.version or 0,
         "model": {"function": "hppg:vpt", "args": {"pi_head_opts": dict(spec.pi_head_kwargs),
                                                  "net": {"function": "hppg:vpt", "args": dict(spec.policy_kwargs)}}},
         "extra_args": {"action_heads": dict(spec.action_heads)}}
    atomic_write(path, pickle.dumps(d, protocol=4))


def read_weights(path: str | Path) -> dict[str, torch.Tensor]:
    """State dict from a VPT ``.weights`` file (torch.load, weights_only) or a ``.safetensors`` file."""
    path = Path(path)
    if not path.exists():
        raise ModelFileError(f"weights file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        return load_file(str(path), device="cpu")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ModelFileError(f"cannot read weights {path} with torch.load(weights_only=True): {exc}") from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ModelFileError(f"{path}: expected a state_dict (dict of tensors)")
    return dict(state)


def save_weights(module: torch.nn.Module, path: str | Path) -> None:
    """VPT format: ``torch.save(state_dict)`` (or safetensors when ``path`` ends in .safetensors)."""
    path = Path(path)
    state = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    if path.suffix == ".safetensors":
        from safetensors.torch import save_file
        save_file(state, str(path))
    else:
        torch.save(state, path)
