"""The HUD stream: a frame's bottom rows (Crafter's inventory band, Minecraft's hotbar) read at full resolution.

Two stride-1 3×3 convolutions with ReLU, max-pooled to one feature vector per cell (an item slot), so an icon
or a digit of a few pixels is not averaged away by a strided trunk. The reward nets and the policy's encoder
(``policy.hud_rows``) both use it.
"""
from __future__ import annotations

from torch import nn


def hud_stream(in_channels: int, channels: int, cells: tuple[int, int] | list[int], rows: int,
               height: int) -> tuple[nn.Sequential | None, int]:
    """(the stream over a frame's bottom ``rows`` of ``height``, its number of features); (None, 0) when ``rows`` is
    0. The stream maps [N, in_channels, rows, W] in [0, 1] (or centred) to [N, channels, *cells]; flatten it for
    the features. ValueError names a bad size."""
    if not 0 <= rows <= height or len(cells) != 2 or min(cells) < 1 or channels < 1:
        raise ValueError(f"hud_rows {rows} (0..{height}), hud_cells {list(cells)} (rows, columns >= 1), "
                         f"hud_channels {channels} (>= 1)")
    if not rows:
        return None, 0
    stream = nn.Sequential(nn.Conv2d(in_channels, channels, 3, padding=1), nn.ReLU(),
                           nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
                           nn.AdaptiveMaxPool2d(tuple(int(c) for c in cells)))
    return stream, int(channels) * int(cells[0]) * int(cells[1])


def crafter_hud_rows(img_size: int) -> int:
    """Rows below Crafter's 9 × 7-unit local view in an ``img_size`` frame: its inventory band (15 of 64)."""
    return img_size - 7 * (img_size // 9)
