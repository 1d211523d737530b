"""Event memory: what an episode has already changed in a HUD band, as two more frame channels.

Crafter pays an achievement the first time in an episode only, and a step's frames cannot tell a first sapling
collected or planted from the fifth: the icon appears or goes the same way. This wrapper appends to every frame
two uint8 channels over the bottom ``rows`` rows (the inventory band; 0 above it): per pixel, the largest rise
and the largest fall of its brightest RGB channel between consecutive frames so far this episode, up to and
including the step into this frame. A reward net that sees o_t's memory beside the step o_t → o_{t+1} can read
whether this slot's icon has appeared (or gone) before. The policy reads only the RGB channels.

Waking up is the one Crafter achievement, bar defeating a creature, that nothing in the band shows: the view
goes from sleep's grey back to colour. With ``wake_row`` the rise channel's bottom band row (blank in Crafter's
64 × 64 frames) is 255 from the first frame in colour after a greyed one this episode, so the step into it is a
change in the band that only a first wake-up makes, as Crafter pays only the first. A player woken by harm
earns no achievement and lights nothing: the health cell (the band's first) changed in that step or the one
before (a creature's blow lands after the player's move, and wakes it the step after).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

MEMORY_CHANNELS = 2   # rise, fall
ASLEEP_GREY_SHARE = 0.9   # a view with R == G in this share of its pixels is sleep's (awake: at most 0.6 measured)


def crafter_band_rows(size: int) -> int:
    """Rows of Crafter's inventory band in a ``size`` frame: those below its 9 × 7-unit local view."""
    return size - 7 * (size // 9)


def crafter_health_cell(size: int) -> tuple[slice, slice]:
    """(rows, columns) of the health icon and count within Crafter's inventory band: its first unit cell."""
    return slice(0, size // 9), slice(0, size // 9)


class EventMemory(gym.Wrapper):
    """Frames [H,W,3] -> [H,W,5]: RGB, then the episode's running max rise and fall over the bottom ``rows``."""

    def __init__(self, env: gym.Env, rows: int, wake_row: bool = True):
        super().__init__(env)
        h, w, c = env.observation_space.shape
        if c != 3 or not 0 < rows <= h:
            raise ValueError(f"event memory: needs RGB frames and 0 < rows <= {h}, got channels {c}, rows {rows}")
        self.rows, self.wake_row = int(rows), bool(wake_row)
        self._health_cell = crafter_health_cell(w)
        self.observation_space = gym.spaces.Box(0, 255, (h, w, 3 + MEMORY_CHANNELS), np.uint8)
        self.task_text = getattr(env, "task_text", "")
        self._band_prev, self._asleep_prev, self._hurt_prev = None, False, False
        self._memory_hwk = np.zeros((h, w, MEMORY_CHANNELS), np.uint8)

    def _asleep(self, frame_hwc: np.ndarray) -> bool:
        """Crafter greys the view above the band (R == G, B a little above) while the player sleeps."""
        view_hwc = frame_hwc[:-self.rows]
        return bool(view_hwc.size) and np.mean(view_hwc[..., 0] == view_hwc[..., 1]) >= ASLEEP_GREY_SHARE

    def _with_memory(self, frame_hwc: np.ndarray) -> np.ndarray:
        band_hwc = frame_hwc[-self.rows:].astype(np.int16)
        asleep = self.wake_row and self._asleep(frame_hwc)
        if self._band_prev is not None:
            delta_hwc = band_hwc - self._band_prev
            memory = self._memory_hwk[-self.rows:]
            np.maximum(memory[..., 0], delta_hwc.max(-1).clip(0, 255).astype(np.uint8), out=memory[..., 0])
            np.maximum(memory[..., 1], (-delta_hwc).max(-1).clip(0, 255).astype(np.uint8), out=memory[..., 1])
            hurt = bool(delta_hwc[self._health_cell].any())
            if self._asleep_prev and not asleep and not (hurt or self._hurt_prev):
                memory[-1, :, 0] = 255   # woken up, not by harm: lit until the episode ends
            self._hurt_prev = hurt
        self._band_prev, self._asleep_prev = band_hwc, asleep
        return np.concatenate([frame_hwc, self._memory_hwk], -1)

    def reset(self, **kwargs):
        frame_hwc, info = self.env.reset(**kwargs)
        self._band_prev, self._asleep_prev, self._hurt_prev = None, False, False
        self._memory_hwk[:] = 0
        return self._with_memory(frame_hwc), info

    def step(self, action):
        frame_hwc, reward, terminated, truncated, info = self.env.step(action)
        return self._with_memory(frame_hwc), reward, terminated, truncated, info

    def view(self) -> np.ndarray:
        return self.env.view()
