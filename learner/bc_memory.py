"""How much of a BC batch goes through the network at once, so that ``launch.py bc`` fits in memory.

A BC batch is ``bc.batch_size`` lanes × ``bc.seq_len`` frames. Backpropagating through all of it at once keeps
every layer's activations for the whole batch: with VPT at 128×128 that is ~0.5 GB per lane of 64 frames even
for a small model, so table 3.1's 32 lanes needed ~19 GB. The trainer therefore runs the batch in
*micro-batches* of lanes and sums their gradients, each weighted by its share of the batch's valid steps —
lanes are independent sequences (own recurrent state, per-sample GroupNorm), so the optimiser step is the one
of the whole batch.

:func:`activation_bytes_per_lane` measures what one lane keeps for backward (every tensor autograd saves,
counted once, parameters excluded) with one forward of zeros; :func:`plan_micro_batch` picks the most lanes
that fit ``bc.micro_batch``/``bc.memory_budget_gb`` and fails at start, naming the setting, when even one lane
cannot fit in the memory this machine has available.
"""
from __future__ import annotations

import math

import torch

from common.config import ConfigError

HEADROOM = 1.5          # backward's transient gradients of activations, the reference's forward, allocator slack
AUTO_BUDGET_GB = 4.0    # bc.memory_budget_gb = 0: at most this, and at most half of what is available
GB = 1024 ** 3


def memory_available_bytes() -> int:
    """MemAvailable from /proc/meminfo (what can be allocated without swapping); a large number elsewhere."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 1 << 50


def fixed_bytes(policy: torch.nn.Module, n_trainable: int) -> int:
    """Weights of policy + frozen reference, plus gradients and Adam's two moments of the trainable ones."""
    param_bytes = sum(p.numel() * p.element_size() for p in policy.parameters())
    return 2 * param_bytes + 3 * n_trainable * 4


def activation_bytes_per_lane(policy: torch.nn.Module, seq_len: int, frame_hwc: tuple[int, int, int],
                              device: str | torch.device = "cpu") -> int:
    """Bytes autograd keeps for backward of one lane × ``seq_len`` frames (each storage counted once)."""
    params = {p.data_ptr() for p in policy.parameters()}
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor):
        storage = t.untyped_storage()
        ptr = storage.data_ptr()
        if ptr not in params:
            seen[ptr] = max(seen.get(ptr, 0), storage.nbytes())
        return t

    frames = torch.zeros((1, seq_len, *frame_hwc), dtype=torch.uint8, device=device)
    first = torch.zeros((1, seq_len), dtype=torch.bool, device=device)
    first[:, 0] = True
    was_training = policy.training
    policy.train()
    with torch.enable_grad(), torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out, _ = policy(frames, first, policy.initial_state(1))
        del out
    policy.train(was_training)
    return int(sum(seen.values()))


def plan_micro_batch(cfg, per_lane_bytes: int, fixed: int, available: int | None = None) -> int:
    """Lanes per forward/backward for ``cfg`` (a :class:`common.config.BCConfig`); raises ConfigError naming
    the setting when the batch cannot be made to fit."""
    available = memory_available_bytes() if available is None else available
    lane_need = per_lane_bytes * HEADROOM
    if fixed + lane_need > available:
        raise ConfigError(
            f"bc: one lane of bc.seq_len={cfg.seq_len} frames needs ~{lane_need / GB:.1f} GB of activations on top of "
            f"~{fixed / GB:.1f} GB for the weights, gradients, Adam state and reference policy, but only "
            f"{available / GB:.1f} GB are available: lower bc.seq_len (or use bc.freeze=true / a smaller model)")
    if cfg.micro_batch:
        lanes = min(cfg.micro_batch, cfg.batch_size)
        if fixed + lanes * lane_need > available:
            raise ConfigError(
                f"bc.micro_batch={cfg.micro_batch} lanes × bc.seq_len={cfg.seq_len} frames need "
                f"~{lanes * lane_need / GB:.1f} GB of activations, only {(available - fixed) / GB:.1f} GB are free: "
                f"lower bc.micro_batch (0 = chosen from bc.memory_budget_gb)")
        return lanes
    budget = cfg.memory_budget_gb * GB if cfg.memory_budget_gb else min(AUTO_BUDGET_GB * GB,
                                                                        (available - fixed) / 2)
    budget = min(budget, available - fixed)
    if lane_need > budget:
        raise ConfigError(
            f"bc.memory_budget_gb={cfg.memory_budget_gb:g}: one lane of bc.seq_len={cfg.seq_len} frames needs "
            f"~{lane_need / GB:.2f} GB of activations, over the budget of {budget / GB:.2f} GB: raise "
            f"bc.memory_budget_gb or lower bc.seq_len")
    return max(1, min(cfg.batch_size, math.floor(budget / lane_need)))
