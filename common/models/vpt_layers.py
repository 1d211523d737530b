"""Image encoder of the VPT policy: the ImpalaCNN and its building block, state_dict-compatible with OpenAI's.

Module names follow OpenAI's ``lib/util.py`` / ``lib/impala_cnn.py`` / ``lib/policy.py`` so that their
``.weights`` load with ``strict=True``:

    img_process.cnn.stacks.{i}.firstconv.{norm,layer}   img_process.cnn.stacks.{i}.n
    img_process.cnn.stacks.{i}.blocks.{j}.conv{0,1}.{norm,layer}
    img_process.cnn.dense.{norm,layer}                  img_process.linear.{norm,layer}

Norms sit on each layer's *input* (pre-norm) and a layer has a bias only when it has no norm
(vpt-notes §1.2, §5 item 2).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from common.models.hud import hud_stream


class FanInInitReLULayer(nn.Module):
    """norm(x) -> conv/linear -> ReLU, with fan-in init (each output row scaled to norm ``init_scale``)."""

    def __init__(self, inchan: int, outchan: int, *, layer_type: str = "conv", init_scale: float = 1.0,
                 group_norm_groups: int | None = None, layer_norm: bool = False, batch_norm: bool = False,
                 use_activation: bool = True, **layer_kwargs):
        super().__init__()
        if batch_norm:
            self.norm = nn.BatchNorm2d(inchan)
        elif group_norm_groups is not None:
            self.norm = nn.GroupNorm(group_norm_groups, inchan)
        elif layer_norm:
            self.norm = nn.LayerNorm(inchan)
        else:
            self.norm = None
        layer_cls = {"conv": nn.Conv2d, "linear": nn.Linear}[layer_type]
        self.layer = layer_cls(inchan, outchan, bias=self.norm is None, **layer_kwargs)
        self.use_activation = use_activation
        with torch.no_grad():
            weight = self.layer.weight
            weight.mul_(init_scale / weight.norm(dim=tuple(range(1, weight.ndim)), p=2, keepdim=True))
            if self.layer.bias is not None:
                self.layer.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.norm is not None:
            x = self.norm(x)
        x = self.layer(x)
        return F.relu(x) if self.use_activation else x


def _conv_norm_kwargs(init_norm_kwargs: dict) -> dict:
    return {k: v for k, v in init_norm_kwargs.items() if k in ("group_norm_groups", "batch_norm", "layer_norm")}


class CnnBasicBlock(nn.Module):
    """Residual block: x + conv1(conv0(x)), each conv 3×3 pre-normed."""

    def __init__(self, chans: int, init_scale: float, init_norm_kwargs: dict):
        super().__init__()
        s = math.sqrt(init_scale)
        kw = _conv_norm_kwargs(init_norm_kwargs)
        self.conv0 = FanInInitReLULayer(chans, chans, kernel_size=3, padding=1, init_scale=s, **kw)
        self.conv1 = FanInInitReLULayer(chans, chans, kernel_size=3, padding=1, init_scale=s, **kw)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv1(self.conv0(x))


class CnnDownStack(nn.Module):
    """firstconv -> max-pool 3/2/1 -> GroupNorm (post_pool_groups) -> nblock residual blocks."""

    def __init__(self, inchan: int, outchan: int, nblock: int, init_scale: float, init_norm_kwargs: dict,
                 first_conv_norm: bool, post_pool_groups: int | None):
        super().__init__()
        first_kw = _conv_norm_kwargs(init_norm_kwargs)
        if not first_conv_norm:
            first_kw.update(group_norm_groups=None, batch_norm=False)
        self.firstconv = FanInInitReLULayer(inchan, outchan, kernel_size=3, padding=1, **first_kw)
        self.post_pool_groups = post_pool_groups
        if post_pool_groups is not None:
            self.n = nn.GroupNorm(post_pool_groups, outchan)
        self.blocks = nn.ModuleList(
            CnnBasicBlock(outchan, init_scale / math.sqrt(nblock), init_norm_kwargs) for _ in range(nblock))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.firstconv(x)
        x = F.max_pool2d(x, kernel_size=3, stride=2, padding=1)
        if self.post_pool_groups is not None:
            x = self.n(x)
        for block in self.blocks:
            x = block(x)
        return x


def frames_to_unit(x: torch.Tensor) -> torch.Tensor:
    """Frames in 0..255 (uint8, or float) -> float32 in [0, 1]; never in place on the input."""
    return x / 255.0 if x.is_floating_point() else x.to(torch.float32).div_(255.0)


class ImpalaCNN(nn.Module):
    """(B,T,H,W,C) frames in 0..255 -> (B,T,outsize); the conv output is flattened in C,H,W order."""

    def __init__(self, img_shape: tuple[int, int, int], chans: tuple[int, ...], outsize: int, nblock: int,
                 init_norm_kwargs: dict, dense_init_norm_kwargs: dict, first_conv_norm: bool = False,
                 post_pool_groups: int | None = None, space_to_depth: int = 1):
        super().__init__()
        h, w, c = img_shape
        # space_to_depth f > 1: each f×f pixel block becomes f²·C channels before the first conv (lossless, like
        # F.pixel_unshuffle), so the first stack runs at 1/f² of the pixels; OpenAI's VPT uses f = 1.
        self.space_to_depth = f = int(space_to_depth)
        if f < 1 or h % f or w % f:
            raise ValueError(f"space_to_depth={f} must be >= 1 and divide the frame size {h}x{w}")
        h, w, c = h // f, w // f, c * f * f
        self.stacks = nn.ModuleList()
        for i, outchan in enumerate(chans):
            self.stacks.append(CnnDownStack(c, outchan, nblock, math.sqrt(len(chans)), init_norm_kwargs,
                                            first_conv_norm=first_conv_norm if i == 0 else True,
                                            post_pool_groups=post_pool_groups))
            c, h, w = outchan, (h + 1) // 2, (w + 1) // 2
        self.dense = FanInInitReLULayer(c * h * w, outsize, layer_type="linear", init_scale=1.4,
                                        **_conv_norm_kwargs(dense_init_norm_kwargs))

    def forward(self, frames_bthwc: torch.Tensor) -> torch.Tensor:
        """Frames in 0..255 (uint8, or float) [B,T,H,W,C] -> [B,T,outsize]; the input is scaled to [0, 1] here."""
        b, t, h, w, c = frames_bthwc.shape
        f = self.space_to_depth
        # NCHW in channels-last memory (what the convs run fastest on); with f > 1 each f×f block's pixels become
        # channels c·f² + dy·f + dx (F.pixel_unshuffle's order). Rearranged while still uint8, then converted:
        # half the cost of pixel_unshuffle on floats (1024 Crafter frames, one thread).
        x = frames_bthwc.reshape(b * t, h // f, f, w // f, f, c).permute(0, 5, 2, 4, 1, 3)
        x = x.reshape(b * t, c * f * f, h // f, w // f).contiguous(memory_format=torch.channels_last)
        x = frames_to_unit(x)
        for stack in self.stacks:
            x = stack(x)
        return self.dense(x.reshape(b, t, -1))


class NatureCNN(nn.Module):
    """Mnih et al. (2015)'s encoder, SB3's CnnPolicy's: 8×8 stride 4 (padded), 4×4 stride 2, 3×3 stride 1
    convolutions (32, 64, 64 channels), ReLU, then a ReLU dense layer. [B,T,H,W,C] frames in 0..255 -> [B,T,outsize]. At
    64×64 it costs a CPU about what the Crafter ImpalaCNN (8,16,16 after a 2×2 space-to-depth) does per frame,
    with several times its weights and 1600 features before the dense layer instead of 256."""

    def __init__(self, img_shape: tuple[int, int, int], outsize: int):
        super().__init__()
        h, w, c = img_shape
        # padded by 2: unpadded (SB3), a 64×64 frame's last 4 rows and columns (half of Crafter's lower inventory
        # row) reach only the first convolution's last output, which the second one's stride drops
        self.convs = nn.Sequential(nn.Conv2d(c, 32, 8, stride=4, padding=2), nn.ReLU(), nn.Conv2d(32, 64, 4, stride=2),
                                   nn.ReLU(), nn.Conv2d(64, 64, 3, stride=1), nn.ReLU())
        with torch.no_grad():
            n_features = self.convs(torch.zeros(1, c, h, w)).numel()
        self.dense = nn.Linear(n_features, outsize)

    def forward(self, frames_bthwc: torch.Tensor) -> torch.Tensor:
        b, t, h, w, c = frames_bthwc.shape
        x = frames_bthwc.reshape(b * t, h, w, c).permute(0, 3, 1, 2)   # NCHW view of channels-last memory
        x = frames_to_unit(x)
        return F.relu(self.dense(self.convs(x).reshape(b * t, -1))).reshape(b, t, -1)


class ImgObsProcess(nn.Module):
    """The image encoder (ImpalaCNN, or ``encoder="nature"``: NatureCNN) followed by a pre-normed linear layer to
    the transformer width. With ``hud_rows`` > 0 the frame's bottom rows also go through the HUD stream
    (:mod:`common.models.hud`: Crafter's inventory at full resolution, one feature vector per item slot), whose
    features join the encoder's before that layer (OpenAI's VPT: none)."""

    def __init__(self, cnn_outsize: int, output_size: int, dense_init_norm_kwargs: dict, encoder: str = "impala",
                 hud_rows: int = 0, hud_channels: int = 4, hud_cells: tuple[int, int] | list[int] = (2, 9),
                 **cnn_kwargs):
        super().__init__()
        if encoder == "nature":
            self.cnn = NatureCNN(cnn_kwargs["img_shape"], cnn_outsize)
        elif encoder == "impala":
            self.cnn = ImpalaCNN(outsize=cnn_outsize, dense_init_norm_kwargs=dense_init_norm_kwargs, **cnn_kwargs)
        else:
            raise ValueError(f"image encoder: expected impala|nature, got {encoder!r}")
        h, _, c = cnn_kwargs["img_shape"]
        self.hud_rows = int(hud_rows)
        self.hud, hud_features = hud_stream(c, int(hud_channels), hud_cells, self.hud_rows, h)
        self.linear = FanInInitReLULayer(cnn_outsize + hud_features, output_size, layer_type="linear",
                                         **_conv_norm_kwargs(dense_init_norm_kwargs))

    def forward(self, x_bthwc: torch.Tensor) -> torch.Tensor:
        features = self.cnn(x_bthwc)
        if self.hud is not None:
            b, t, _, w, c = x_bthwc.shape
            band = x_bthwc[:, :, -self.hud_rows:].reshape(b * t, self.hud_rows, w, c).permute(0, 3, 1, 2)
            hud = self.hud(frames_to_unit(band)).reshape(b, t, -1)
            features = torch.cat([features, hud], -1)
        return self.linear(features)
