"""Small VPT-family models for the VPT tests (same modules as the foundation models, tiny sizes)."""
from __future__ import annotations

import torch

from common.models.vpt import VPTPolicy, foundation_kwargs

REFERENCE = "/work/shared/reference/vpt-models"


def reference_dir():
    """shared/reference/vpt-models, next to the repo (CI) or at /work/shared (sessions)."""
    from pathlib import Path
    here = Path(__file__).resolve().parents[1]
    for candidate in (here.parent / "shared" / "reference" / "vpt-models", Path(REFERENCE)):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError("shared/reference/vpt-models not found next to the repository")


def tiny_kwargs(memory_len: int = 16, hidsize: int = 32, heads: int = 4, blocks: int = 2, img: int = 16) -> dict:
    kw = foundation_kwargs("1x")
    kw.update(hidsize=hidsize, attention_heads=heads, impala_width=1, impala_chans=[4, 8, 8],
              img_shape=[img, img, 3], n_recurrence_layers=blocks,
              attention_memory_size=2 * memory_len, timesteps=memory_len, cnn_outsize=32)
    return kw


def tiny_policy(seed: int = 0, temperature: float = 1.0, action_heads: dict | None = None, **kw) -> VPTPolicy:
    """A random-init tiny policy with perturbed weights and non-trivial value-normaliser statistics."""
    torch.manual_seed(seed)
    policy = VPTPolicy(tiny_kwargs(**kw), action_heads or {"buttons": 30, "camera": 7}, temperature).eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
        norm = policy.value_head.normalizer
        norm.running_mean.fill_(0.3)
        norm.running_mean_sq.fill_(2.0)
        norm.debiasing_term.fill_(0.5)
    return policy


def random_frames(b: int, t: int, img: int = 16, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, t, img, img, 3), dtype=torch.uint8, generator=g)


def run_steps(policy, frames, first, state):
    """Step-by-step (T=1) run over a chunk -> (logp dict [B,T,n], value [B,T], state)."""
    logps, values = [], []
    for t in range(frames.shape[1]):
        out, state = policy(frames[:, t:t + 1], first[:, t:t + 1], state)
        logps.append(out.logp)
        values.append(out.value)
    logp = {k: torch.cat([lp[k] for lp in logps], 1) for k in logps[0]}
    return logp, torch.cat(values, 1), state


def max_diff(a: dict, b: dict) -> float:
    return max((a[k] - b[k]).abs().max().item() for k in a)
