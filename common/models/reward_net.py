"""Reward networks: one scalar reward per frame, r̂(o), from uint8 RGB frames [N,H,W,C].

Three architectures, chosen by ``reward.arch``:

* ``thesis`` — the thesis' ``RewardPredictorCore`` (§3.3.3; exact layers in vpt-notes §3.4): four convolutions,
  each followed by BatchNorm2d, Dropout2d(0.5) and ReLU, on 256×256 input, then Linear(20736 → 64) → ReLU →
  Linear(64 → 1).  Frames of any size are resized to 256×256 inside the model.
* ``small`` — a network suited to 64×64 frames: four stride-2 3×3 convolutions (64 → 32 → 16 → 8 → 4; no
  BatchNorm, so a frame's reward never depends on the rest of its batch and train / eval behave alike), then an
  MLP head with dropout; optionally a HUD stream beside it (``hud_rows``), or that stream alone (``channels``
  []), and ``still_zero``.  Widen it with ``reward.arch_kwargs``.
* ``inventory`` (Crafter's default) — ``small`` with only the HUD stream, on Crafter's inventory band, and
  ``still_zero``: the reward reads what the inventory shows change, and a step that changes nothing pays 0.

All are ordinary ``nn.Module``s; callers must put them in ``eval()`` mode for inference (the thesis never did,
so its rewards were stochastic — vpt-notes §3.7 bug 5).  Every network is rebuilt from ``(arch, kwargs)``
alone: :func:`build_reward_net` is what the weights blob's metadata feeds.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from common.models.hud import crafter_hud_rows, hud_stream


def _frames_to_input(frames_nhwc: torch.Tensor, input_hw: int, channels: int = 3,
                     width: int | None = None) -> torch.Tensor:
    """uint8 [N,H,W,C] -> float [N,C,input_hw,width or input_hw] in [0, 1] (resized only when the size differs); C
    is 3, or 6 for two frames stacked (reward.form=transition); 5 and 10 with env.event_memory's channels."""
    if frames_nhwc.dim() != 4 or frames_nhwc.shape[-1] != channels:
        raise ValueError(f"reward net expects frames [N,H,W,{channels}], got shape {tuple(frames_nhwc.shape)}")
    x_nchw = frames_nhwc.permute(0, 3, 1, 2).float().div_(255.0)
    size = (input_hw, input_hw if width is None else width)
    if x_nchw.shape[-2:] != size:
        x_nchw = F.interpolate(x_nchw, size=size, mode="bilinear", align_corners=False,
                               antialias=x_nchw.shape[-1] > size[1])
    return x_nchw


def stacked_frames(in_channels: int) -> int:
    """Frames stacked in a net input of ``in_channels``: two (the transition form: 6, or 10 with env.event_memory's
    channels), else one; each frame's first 3 channels are RGB."""
    return 2 if in_channels >= 6 and in_channels % 2 == 0 else 1


class ThesisRewardNet(nn.Module):
    """The thesis' reward predictor (§3.3.3), layer for layer (vpt-notes §3.4)."""

    def __init__(self, input_hw: int = 256, batchnorm: bool = True, dropout: float = 0.5, in_channels: int = 3):
        super().__init__()
        self.input_hw, self.in_channels = input_hw, in_channels
        layers: list[nn.Module] = []
        in_ch = in_channels
        for kernel, stride in ((7, 3), (5, 2), (3, 1), (3, 1)):
            layers += [nn.Conv2d(in_ch, 16, kernel_size=kernel, stride=stride),
                       nn.BatchNorm2d(16) if batchnorm else nn.Identity(),
                       nn.Dropout2d(dropout), nn.ReLU()]
            in_ch = 16
        self.feature_extractor = nn.Sequential(*layers)
        with torch.no_grad():  # the thesis sizes the classifier by a dummy forward (256 -> 36: 16*36*36 = 20736)
            n_features = self.feature_extractor(torch.zeros(1, in_channels, input_hw, input_hw)).numel()
        self.classifier = nn.Sequential(nn.Linear(n_features, 64), nn.ReLU(), nn.Linear(64, 1))

    def forward(self, frames_nhwc: torch.Tensor) -> torch.Tensor:
        x = _frames_to_input(frames_nhwc, self.input_hw, self.in_channels)
        return self.classifier(self.feature_extractor(x).flatten(1)).view(-1)


class SmallRewardNet(nn.Module):
    """Default for low-resolution envs (Crafter 64×64): stride-2 convs -> MLP with dropout -> one reward."""

    def __init__(self, input_hw: int = 64, channels: tuple[int, ...] | list[int] = (16, 32, 32, 32),
                 hidden: int = 128, dropout: float = 0.2, in_channels: int = 3,
                 strides: tuple[int, ...] | list[int] | None = None, hud_rows: int = 0,
                 hud_cells: tuple[int, int] | list[int] = (2, 9), hud_channels: int = 16, still_zero: bool = False,
                 view_saturation: bool = False):
        super().__init__()
        self.input_hw, self.in_channels = input_hw, in_channels
        self.n_frames = stacked_frames(in_channels)
        if still_zero and self.n_frames != 2:
            raise ValueError("still_zero needs the two stacked frames of reward.form=transition (6 or 10 channels)")
        # still_zero: g(o_t, o_{t+1}) − g(o_t, o_t), so a step that changes nothing the net sees pays 0
        self.still_zero = bool(still_zero)
        # the HUD stream: the frame's bottom hud_rows rows (Crafter's inventory, Minecraft's hotbar) at full
        # resolution, max-pooled to one feature vector per cell (an item slot), so a few-pixel icon or digit that
        # changes is not averaged away by the stride-2 trunk
        self.hud_rows, self.hud_cells = int(hud_rows), tuple(int(c) for c in hud_cells)
        self.hud, hud_features = hud_stream(in_channels, hud_channels, self.hud_cells, self.hud_rows, input_hw)
        if not channels and not hud_rows:
            raise ValueError("channels [] (no trunk) needs hud_rows > 0: the net would see nothing")
        strides = [2] * len(channels) if strides is None else list(strides)
        if len(strides) != len(channels) or any(s not in (1, 2) for s in strides):
            raise ValueError(f"strides {strides}: one stride of 1 or 2 per conv layer {list(channels)}")
        layers: list[nn.Module] = []
        in_ch, side = in_channels, input_hw
        for out_ch, stride in zip(channels, strides):   # stride 1 first: a 64×64 frame's few-pixel icons intact
            layers += [nn.Conv2d(in_ch, out_ch, kernel_size=3, stride=stride, padding=1), nn.ReLU()]
            in_ch, side = out_ch, (side + stride - 1) // stride
        # channels [] leaves the HUD stream alone: the reward reads only what the inventory shows
        self.features = nn.Sequential(*layers) if channels else None
        trunk_features = in_ch * side * side if channels else 0
        # view_saturation: one number per frame beside them, the mean colour saturation of the rows above the HUD
        # band. Crafter greys its view while the player sleeps, so waking up (an achievement) is a jump in it
        self.view_saturation = bool(view_saturation)
        # the bottom rows alone are read (no trunk, no saturation): callers may pass just those rows; and with
        # still_zero a pair whose rows are equal pays exactly 0 and adds no gradient (RewardEnsemble skips it)
        self.rows_read = self.hud_rows if self.features is None and not self.view_saturation else 0
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(trunk_features + hud_features + self.view_saturation
                                                          * self.n_frames, hidden), nn.ReLU(),
                                  nn.Dropout(dropout), nn.Linear(hidden, 1))

    def _saturation(self, frames_nhwc: torch.Tensor) -> torch.Tensor:
        """Mean (max − min of RGB) over the view (every other row and column), per stacked frame -> [N, n_frames],
        ×4 to about [0, 2]."""
        view = frames_nhwc[:, :frames_nhwc.shape[1] - self.hud_rows:2, ::2]
        size = self.in_channels // self.n_frames
        spreads = []
        for k in range(self.n_frames):
            r, g, b = (view[..., k * size + c] for c in range(3))
            spread = torch.maximum(torch.maximum(r, g), b) - torch.minimum(torch.minimum(r, g), b)   # uint8, >= 0
            spreads.append(spread.sum((-2, -1), dtype=torch.float32))
        return torch.stack(spreads, 1).mul_(4.0 / (255.0 * view.shape[1] * view.shape[2]))

    def _hidden(self, x_nchw: torch.Tensor, saturation_nf: torch.Tensor | None = None) -> torch.Tensor:
        parts = [] if self.features is None else [self.features(x_nchw).flatten(1)]
        if self.hud is not None:
            parts.append(self.hud(x_nchw[:, :, -self.hud_rows:]).flatten(1))
        if saturation_nf is not None:
            parts.append(saturation_nf)
        return self.head[:3](torch.cat(parts, 1))   # Flatten, Linear, ReLU

    def forward(self, frames_nhwc: torch.Tensor) -> torch.Tensor:
        saturation_nf = None
        if self.view_saturation and frames_nhwc.dim() == 4 and frames_nhwc.shape[-1] == self.in_channels:
            saturation_nf = self._saturation(frames_nhwc)
        whole_or_band = ((self.input_hw, self.input_hw), (self.rows_read, self.input_hw))   # rows_read 0: whole only
        if self.features is None and frames_nhwc.dim() == 4 and tuple(frames_nhwc.shape[1:3]) in whole_or_band:
            frames_nhwc = frames_nhwc[:, -self.hud_rows:]   # no trunk: the rest of the frame is never read
            x = _frames_to_input(frames_nhwc, self.hud_rows, self.in_channels, width=self.input_hw) - 0.5
        else:
            x = _frames_to_input(frames_nhwc, self.input_hw, self.in_channels) - 0.5
        if not self.still_zero:
            return self.head[3:](self._hidden(x, saturation_nf)).view(-1)
        frame = x[:, :self.in_channels // 2]
        still = torch.cat([frame, frame], 1)               # o_t paired with itself: the step that changes nothing
        both_saturation = None if saturation_nf is None else torch.cat([saturation_nf, saturation_nf[:, :1].repeat(1, 2)])
        hidden_moved, hidden_still = self._hidden(torch.cat([x, still]), both_saturation).chunk(2)
        # one dropout mask on the difference and no output bias, so identical frames give 0 in training too
        return F.linear(self.head[3](hidden_moved - hidden_still), self.head[4].weight).view(-1)


class InventoryRewardNet(SmallRewardNet):
    """Crafter's default (``reward.arch=inventory``): the small net with no trunk, only the HUD stream on the
    inventory band (the bottom 2 of the 9 grid rows Crafter draws a frame in: 15 of 64 rows), and, in the forms
    that show it both frames of a step (transition), ``still_zero``. Every Crafter event the reward pays but
    waking up and defeating a creature shows there as an icon or a digit that changes, and a step that changes
    none pays 0, as a step in which nothing happens does in Crafter's reward. With env.event_memory's channels
    (10 in the transition form) it also sees where the band has changed before in the episode, so a first icon can
    pay and its repeat not, as Crafter's reward pays each achievement once, and the wake row a first wake-up. Seeing the world too, the nets
    explained a health point lost by the zombie or the night beside it and paid every wake-up (the whole frame
    brightening) most (docs/label-efficiency.md)."""

    def __init__(self, input_hw: int = 64, in_channels: int = 3, hud_rows: int | None = None,
                 hud_channels: int = 4, hidden: int = 64, still_zero: bool | None = None, **kwargs):
        if hud_rows is None:
            hud_rows = crafter_hud_rows(input_hw)
        if still_zero is None:                            # where the form shows the net both frames of a step
            still_zero = stacked_frames(in_channels) == 2
        super().__init__(input_hw=input_hw, channels=[], in_channels=in_channels, hud_rows=hud_rows,
                         hud_channels=hud_channels, hidden=hidden, still_zero=still_zero, **kwargs)


REWARD_NETS: dict[str, type[nn.Module]] = {"thesis": ThesisRewardNet, "small": SmallRewardNet,
                                           "inventory": InventoryRewardNet}


def build_reward_net(arch: str, **kwargs) -> nn.Module:
    """The reward network ``arch`` (``thesis`` | ``small`` | ``inventory``) built with ``kwargs``; ValueError names a
    bad arch."""
    if arch not in REWARD_NETS:
        raise ValueError(f"reward.arch: unknown reward network {arch!r}; choose one of {sorted(REWARD_NETS)}")
    try:
        return REWARD_NETS[arch](**kwargs)
    except TypeError as exc:
        raise ValueError(f"reward network {arch!r}: bad arguments {kwargs}: {exc}") from None
