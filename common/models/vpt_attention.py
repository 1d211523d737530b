"""VPT's recurrent transformer: clipped-causal masked attention over a memory of projected keys/values.

Numerics follow OpenAI's ``lib/masked_attention.py`` + ``lib/xf.py`` (vpt-notes §1.2):

* logits = (~mask)·(-1e9) + relbias + (1/d)·Q·Kᵀ  (µP factor 1/d with d = head dim, not 1/√d), softmax in fp32;
* relbias[b,h,i,j] = Σ_n R[b,h,i,n] · b_nd[n, Δ], Δ = (maxlen + i) − j, R = r_layer(h) split per head;
* query i sees keys i+1 … i+maxlen of [memory (maxlen) ‖ chunk (t)], i.e. itself and maxlen−1 past frames;
* the memory holds the last ``maxlen`` *projected* K and V and a validity mask.

Beyond OpenAI (which reads only ``first[:, 0]``), a ``first`` flag anywhere in the chunk cuts the memory at
that step: key j is visible from query i only if no episode starts in (j, i].  When ``first`` is set only at
t = 0 the mask equals OpenAI's exactly.

State of one block: ``(valid_bm bool[B,maxlen], k_bhmq float[B,heads,maxlen,E/heads], v_bhmq)``: OpenAI's
(B,maxlen,E) caches stored head-split (channel c = head c // (E/heads)), so a step copies no memory;
OpenAI's ``state_mask=None`` is the all-False ``valid_bm`` (so the zero memory is never attended).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from common.models.vpt_layers import FanInInitReLULayer

# OpenAI's init scales (lib/xf.py)
Q_SCALE, K_SCALE, V_SCALE, PROJ_SCALE, R_SCALE, B_SCALE = 0.1, 0.2, 1.0, 1.0, 0.1, 0.2
N_BASIS = 10  # relative-position basis functions per head


def normed_linear(n_in: int, n_out: int, scale: float, bias: bool = True) -> nn.Linear:
    """nn.Linear with each output row scaled to L2 norm ``scale`` and zero bias (OpenAI's NormedLinear)."""
    layer = nn.Linear(n_in, n_out, bias=bias)
    with torch.no_grad():
        layer.weight.mul_(scale / layer.weight.norm(dim=1, p=2, keepdim=True))
        if bias:
            layer.bias.zero_()
    return layer


def split_heads(x_bte: torch.Tensor, heads: int) -> torch.Tensor:
    """(B,t,E) -> (B·heads, t, E/heads); channel c goes to head c // (E/heads), batch-major."""
    b, t, e = x_bte.shape
    return x_bte.reshape(b, t, heads, e // heads).transpose(1, 2).reshape(b * heads, t, e // heads)


def merge_heads(x_Btq: torch.Tensor, heads: int) -> torch.Tensor:
    bh, t, q = x_Btq.shape
    return x_Btq.reshape(bh // heads, heads, t, q).transpose(1, 2).reshape(bh // heads, t, heads * q)


class SelfAttentionLayer(nn.Module):
    """OpenAI's ``orc_block``: returns x + proj(attention(x)) and the updated K/V memory."""

    def __init__(self, hidsize: int, heads: int, maxlen: int, init_scale: float):
        super().__init__()
        s = math.sqrt(init_scale)
        self.q_layer = normed_linear(hidsize, hidsize, Q_SCALE)
        self.k_layer = normed_linear(hidsize, hidsize, K_SCALE, bias=False)
        self.v_layer = normed_linear(hidsize, hidsize, V_SCALE * s, bias=False)
        self.proj_layer = normed_linear(hidsize, hidsize, PROJ_SCALE * s)
        self.r_layer = normed_linear(hidsize, N_BASIS * heads, R_SCALE)
        self.b_nd = nn.Parameter(torch.randn(N_BASIS, maxlen) * B_SCALE)
        self.heads, self.maxlen, self.hidsize = heads, maxlen, hidsize
        self._lag_index: dict[tuple[int, str], torch.Tensor] = {}

    def lag_index(self, t: int, device: torch.device) -> torch.Tensor:
        """[t, maxlen+t] index into b_nd padded with one zero column: Δ = maxlen+i−j where 0 ≤ Δ < maxlen."""
        key = (t, str(device))
        if key not in self._lag_index:
            i = torch.arange(t).unsqueeze(1)
            j = torch.arange(self.maxlen + t).unsqueeze(0)
            lag = self.maxlen + i - j
            self._lag_index[key] = torch.where((lag >= 0) & (lag < self.maxlen), lag, self.maxlen).to(device)
        return self._lag_index[key]

    def relative_bias(self, x_bte: torch.Tensor) -> torch.Tensor:
        """relbias (B·heads, t, maxlen+t) from the query-side input."""
        t = x_bte.shape[1]
        r_Btn = split_heads(self.r_layer(x_bte).float(), self.heads)
        b_padded_nd = torch.cat([self.b_nd, self.b_nd.new_zeros(N_BASIS, 1)], dim=1)
        if t == 1:  # per-step inference: D[n, 0, j] = b_nd[n, maxlen−j] for j ≥ 1, 0 for j = 0
            d_nT = b_padded_nd.flip(1)
            return torch.matmul(r_Btn, d_nT.unsqueeze(0))
        d_ntT = b_padded_nd[:, self.lag_index(t, x_bte.device)]
        return torch.einsum("btn,ntp->btp", r_Btn, d_ntT)

    def forward(self, x_bte: torch.Tensor, mask_btT: torch.Tensor, k_mem: torch.Tensor, v_mem: torch.Tensor):
        """x (B,t,E), mask (B,t,maxlen+t), memory K/V (B,heads,maxlen,E/heads) -> out, new K/V memory."""
        h = self.heads
        b, t, T = mask_btT.shape
        q = split_heads(self.q_layer(x_bte), h)
        k_bhTq = torch.cat([k_mem, self.k_layer(x_bte).reshape(b, t, h, -1).transpose(1, 2)], dim=2)
        v_bhTq = torch.cat([v_mem, self.v_layer(x_bte).reshape(b, t, h, -1).transpose(1, 2)], dim=2)
        new_k, new_v = k_bhTq[:, :, -self.maxlen:], v_bhTq[:, :, -self.maxlen:]
        k, v = k_bhTq.reshape(b * h, T, -1), v_bhTq.reshape(b * h, T, -1)
        mask_BtT = mask_btT.unsqueeze(1).expand(b, h, t, T).reshape(b * h, t, T)
        bias = (~mask_BtT).float() * -1e9 + self.relative_bias(x_bte)
        logits = torch.baddbmm(bias, q.float(), k.float().transpose(-1, -2), alpha=1.0 / q.shape[-1])
        weights = torch.softmax(logits, dim=2).to(v.dtype)
        attended = merge_heads(torch.bmm(weights, v), h)
        return x_bte + self.proj_layer(attended), new_k, new_v


class MaskedAttention(nn.Module):
    """One transformer layer over [memory ‖ chunk] with the clipped-causal, episode-aware mask."""

    def __init__(self, hidsize: int, heads: int, memory_size: int, timesteps: int, init_scale: float):
        super().__init__()
        if hidsize % heads:
            raise ValueError(f"hidsize {hidsize} is not divisible by attention_heads {heads}")
        self.maxlen = memory_size - timesteps
        if self.maxlen < 1:
            raise ValueError(f"attention_memory_size - timesteps must be >= 1, got {self.maxlen}")
        self.orc_block = SelfAttentionLayer(hidsize, heads, self.maxlen, init_scale)
        self._band: dict[tuple[int, str], torch.Tensor] = {}

    def initial_state(self, batch_size: int, device=None, dtype=torch.float32):
        h, q = self.orc_block.heads, self.orc_block.hidsize // self.orc_block.heads
        return (torch.zeros(batch_size, self.maxlen, dtype=torch.bool, device=device),
                torch.zeros(batch_size, h, self.maxlen, q, dtype=dtype, device=device),
                torch.zeros(batch_size, h, self.maxlen, q, dtype=dtype, device=device))

    def band(self, t: int, device) -> torch.Tensor:
        """[t, maxlen+t] clipped-causal band: query i sees keys i+1 … i+maxlen (cached per chunk length)."""
        key = (t, str(device))
        if key not in self._band:
            i = torch.arange(t).unsqueeze(1)
            j = torch.arange(self.maxlen + t).unsqueeze(0)
            self._band[key] = ((j >= i + 1) & (j <= i + self.maxlen)).to(device)
        return self._band[key]

    def build_mask(self, first_bt: torch.Tensor, valid_bm: torch.Tensor):
        """Attention mask (B,t,maxlen+t) and the memory validity after the chunk (B,maxlen)."""
        b, t = first_bt.shape
        band_tT = self.band(t, first_bt.device)
        if t == 1:  # fast path of per-step inference
            keep_b1 = ~first_bt
            mask = torch.cat([valid_bm & keep_b1, keep_b1.new_ones(b, 1)], dim=1).unsqueeze(1) & band_tT
            valid_full = torch.cat([valid_bm & keep_b1, keep_b1.new_ones(b, 1)], dim=1)
            return mask, valid_full[:, -self.maxlen:]
        episode_bt = torch.cumsum(first_bt.to(torch.int32), dim=1)       # episodes started so far in the chunk
        memory_ok_btm = valid_bm.unsqueeze(1) & (episode_bt == 0).unsqueeze(2)
        chunk_ok_btt = episode_bt.unsqueeze(2) == episode_bt.unsqueeze(1)   # no start in (j, i]
        mask = torch.cat([memory_ok_btm, chunk_ok_btt], dim=2) & band_tT
        last_b1 = episode_bt[:, -1:]
        valid_full = torch.cat([valid_bm & (last_b1 == 0), episode_bt == last_b1], dim=1)
        return mask, valid_full[:, -self.maxlen:]

    def forward(self, h_bte: torch.Tensor, first_bt: torch.Tensor, state):
        valid_bm, k_mem, v_mem = state
        mask_btT, new_valid = self.build_mask(first_bt.to(torch.bool), valid_bm)
        out, new_k, new_v = self.orc_block(h_bte, mask_btT, k_mem, v_mem)
        return out, (new_valid, new_k, new_v)


class ResidualRecurrentBlock(nn.Module):
    """h = LN(x); x = h + Attn(h) (residual on the *normalised* h, as OpenAI's); x = x + MLP(x)."""

    def __init__(self, hidsize: int, heads: int, memory_size: int, timesteps: int, init_scale: float,
                 pointwise_ratio: int = 4, pointwise_use_activation: bool = False):
        super().__init__()
        s = init_scale * 2 ** -0.5  # second residual
        self.mlp0 = FanInInitReLULayer(hidsize, hidsize * pointwise_ratio, layer_type="linear", layer_norm=True)
        self.mlp1 = FanInInitReLULayer(hidsize * pointwise_ratio, hidsize, layer_type="linear", init_scale=s,
                                       use_activation=pointwise_use_activation)
        self.pre_r_ln = nn.LayerNorm(hidsize)
        self.r = MaskedAttention(hidsize, heads, memory_size, timesteps, init_scale=s)

    def forward(self, x_bte, first_bt, state):
        x_bte, state = self.r(self.pre_r_ln(x_bte), first_bt, state)
        return x_bte + self.mlp1(self.mlp0(x_bte)), state


class ResidualRecurrentBlocks(nn.Module):
    def __init__(self, n_block: int, **block_kwargs):
        super().__init__()
        init_scale = n_block ** -0.5 if n_block else 1.0   # n_block = 0: no blocks, a feed-forward policy (state ())
        self.blocks = nn.ModuleList(ResidualRecurrentBlock(init_scale=init_scale, **block_kwargs)
                                    for _ in range(n_block))

    def initial_state(self, batch_size: int, device=None):
        return tuple(block.r.initial_state(batch_size, device) for block in self.blocks)

    def forward(self, x_bte, first_bt, state):
        if len(state) != len(self.blocks):
            raise ValueError(f"state has {len(state)} blocks, the model has {len(self.blocks)}")
        out_state = []
        for block, block_state in zip(self.blocks, state):
            x_bte, block_state = block(x_bte, first_bt, block_state)
            out_state.append(block_state)
        return x_bte, tuple(out_state)
