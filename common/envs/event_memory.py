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

Drinking and eating raise a digit that thirst and hunger lower all episode, so the pixel memory is lit there
before the first drink; and a health point gained or lost changes the same digit's pixels, so the nets charged
one gained as they charged one lost. With ``stats`` (a :class:`CrafterStats`, which reads the counts exactly)
the fall channel's bottom band row becomes a stat row: under the food and drink cells 255 from the first frame
whose count rose this episode (the first meal or drink, which Crafter pays once); under the health cell 255 in a
frame whose health count rose from the frame before, under the fourth cell (energy's) 255 where it fell, so a
point gained and a point lost are different marks.

With ``item_marks`` (the stats reader over every inventory cell) the bottom band row of both channels instead
holds a slot per inventory item: the rise channel's lit from the first frame whose count rose this episode (what
Crafter's collect, eat, drink and make achievements pay once), the fall channel's from the first whose count
fell (place plant, table, stone: an item's first use), beside the marks of a health point gained and lost (and
the wake mark in energy's slot). Each slot is half an item cell wide, under the cell's column: the net pools a
column's two halves together, and both are firsts, which Crafter pays alike.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

MEMORY_CHANNELS = 2   # rise, fall
RISE, FALL = 0, 1     # the memory channels' indices
INVENTORY_CELLS = 16  # len(crafter.constants.items): health .. iron_sword, the band's cells in the player's order
STAT_CELLS = 3        # the stat row reads health, food, drink
HEALTH_FELL_CELL = 3  # the stat row marks a health point lost under this cell (energy's), one gained under health's
FIRST_RISE_ITEMS = (1, 2) + tuple(range(4, INVENTORY_CELLS))   # item marks: all but health, energy (sleep fills it)
FIRST_FALL_ITEMS = tuple(range(4, 10))            # sapling .. diamond: placed or used (food, drink: hunger, thirst)
HEALTH_SLOT, WAKE_SLOT = 0, 3   # item marks: the slots health's and energy's own counts leave free; their column
                                # partners (diamond, iron pickaxe) are the rarest firsts
ASLEEP_GREY_SHARE = 0.9   # a view with R == G in this share of its pixels is sleep's (awake: at most 0.6 measured)


def crafter_band_rows(size: int) -> int:
    """Rows of Crafter's inventory band in a ``size`` frame: those below its 9 × 7-unit local view."""
    return size - 7 * (size // 9)


def crafter_cell(size: int, index: int) -> tuple[slice, slice]:
    """(rows, columns) within Crafter's inventory band of its ``index``-th item cell (0 health, 1 food, 2 drink):
    9 cells a row, one unit square each, offset by the border Crafter centres its 9-unit view with."""
    unit = size // 9
    border = (size - 9 * unit) // 2
    row, col = border + (index // 9) * unit, border + (index % 9) * unit
    return slice(row, row + unit), slice(col, col + unit)


def mark_slot(size: int, slot: int) -> slice:
    """Columns of item-mark ``slot`` (an inventory index, 0–17) in the band's bottom row: the left or right part
    (first or second grid row's item) of its cell's column, a pixel apart."""
    cols = crafter_cell(size, slot % 9)[1]
    width = (cols.stop - cols.start - 1) // 2
    return slice(cols.start, cols.start + width) if slot < 9 else slice(cols.stop - width, cols.stop)


# A mark: (inventory index, direction +1 rise / -1 fall, memory channel, band-row columns, sticky). A sticky mark
# lights at the first such change this episode and stays lit; the others show only the step into this frame.
Mark = tuple[int, int, int, slice, bool]


def count_marks(size: int, item_marks: bool) -> tuple[list[Mark], slice]:
    """The marks the band's bottom row holds, and the columns of the wake mark (rise channel): the stat row's
    (first meal and drink, health gained and lost, all in the fall channel; the wake mark across the row) or the
    item marks' (a slot per item, see :func:`mark_slot`)."""
    if not item_marks:
        cols = lambda index: crafter_cell(size, index)[1]
        return ([(k, +1, FALL, cols(k), True) for k in (1, 2)]
                + [(0, +1, FALL, cols(0), False), (0, -1, FALL, cols(HEALTH_FELL_CELL), False)], slice(None))
    health = mark_slot(size, HEALTH_SLOT)
    return ([(k, +1, RISE, mark_slot(size, k), True) for k in FIRST_RISE_ITEMS]
            + [(k, -1, FALL, mark_slot(size, k), True) for k in FIRST_FALL_ITEMS]
            + [(0, +1, RISE, health, False), (0, -1, FALL, health, False)], mark_slot(size, WAKE_SLOT))


class CrafterStats:
    """Inventory counts (health, food, drink, ... in the player's order) read from a Crafter frame's inventory
    band: each cell matched against the cells Crafter's own ItemView draws for the counts 0–9 (exact: the band is
    neither lit nor greyed)."""
    def __init__(self, size: int, cells: int = STAT_CELLS):
        """Reads the first ``cells`` inventory cells (STAT_CELLS: health, food, drink; INVENTORY_CELLS: all)."""
        from crafter import constants, engine   # the env's own textures and drawing
        unit = size // 9
        self.names = tuple(constants.items)[:cells]   # the player's inventory order: the band's cells
        draw = engine.ItemView(engine.Textures(constants.root / "assets"), [9, 2])
        self.cells = [crafter_cell(size, i) for i in range(len(self.names))]
        at = [(slice(i % 9 * unit, (i % 9 + 1) * unit), slice(i // 9 * unit, (i // 9 + 1) * unit))
              for i in range(len(self.names))]       # ItemView's canvas is [x, y, 3]
        self._templates_kcvhwc = np.stack([np.stack([
            draw({n: 0 for n in self.names[:i]} | {name: v}, [unit, unit])[at[i]].transpose(1, 0, 2)
            for v in range(10)]) for i, name in enumerate(self.names)]).astype(np.int16)

    def read(self, band_hwc: np.ndarray) -> np.ndarray:
        """The counts [cells] (in ``names``' order) the band shows: each cell's nearest drawn count."""
        cells_khwc = np.stack([band_hwc[rows, cols] for rows, cols in self.cells]).astype(np.int16, copy=False)
        distance_kv = np.abs(self._templates_kcvhwc - cells_khwc[:, None]).sum((2, 3, 4))
        return distance_kv.argmin(1)


class EventMemory(gym.Wrapper):
    """Frames [H,W,3] -> [H,W,5]: RGB, then the episode's running max rise and fall over the bottom ``rows``."""

    def __init__(self, env: gym.Env, rows: int, wake_row: bool = False, stats: CrafterStats | None = None,
                 item_marks: bool = False):
        super().__init__(env)
        h, w, c = env.observation_space.shape
        if c != 3 or not 0 < rows <= h:
            raise ValueError(f"event memory: needs RGB frames and 0 < rows <= {h}, got channels {c}, rows {rows}")
        cells = 0 if stats is None else len(stats.names)
        if item_marks and cells < INVENTORY_CELLS:
            raise ValueError(f"event memory: item marks need a stats reader over all {INVENTORY_CELLS} inventory cells")
        if 0 < cells < STAT_CELLS:
            raise ValueError(f"event memory: the stat row needs a stats reader over the first {STAT_CELLS} cells")
        self.rows, self.wake_row, self.stats = int(rows), bool(wake_row), stats
        self._marks, self._wake_cols = count_marks(w, item_marks)
        self._health_cell, self._counts_prev = crafter_cell(w, 0), None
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
            np.maximum(memory[..., RISE], delta_hwc.max(-1).clip(0, 255).astype(np.uint8), out=memory[..., RISE])
            np.maximum(memory[..., FALL], (-delta_hwc).max(-1).clip(0, 255).astype(np.uint8), out=memory[..., FALL])
            if self.wake_row:
                hurt = bool(delta_hwc[self._health_cell].any())
                if self._asleep_prev and not asleep and not (hurt or self._hurt_prev):
                    # woken up, not by harm: lit until the episode ends
                    memory[-1, self._wake_cols, RISE] = 255
                self._hurt_prev = hurt
        if self.stats is not None:
            self._mark_counts(self.stats.read(band_hwc))
        self._band_prev, self._asleep_prev = band_hwc, asleep
        return np.concatenate([frame_hwc, self._memory_hwk], -1)

    def _mark_counts(self, counts: np.ndarray) -> None:
        row_wk = self._memory_hwk[-1]
        prev = counts if self._counts_prev is None else self._counts_prev   # an episode's first frame: no change
        for item, direction, channel, cols, sticky in self._marks:
            moved = direction * (int(counts[item]) - int(prev[item])) > 0
            if moved or not sticky:
                row_wk[cols, channel] = 255 * moved
        self._counts_prev = counts

    def reset(self, **kwargs):
        frame_hwc, info = self.env.reset(**kwargs)
        self._band_prev, self._asleep_prev, self._hurt_prev, self._counts_prev = None, False, False, None
        self._memory_hwk[:] = 0
        return self._with_memory(frame_hwc), info

    def step(self, action):
        frame_hwc, reward, terminated, truncated, info = self.env.step(action)
        return self._with_memory(frame_hwc), reward, terminated, truncated, info

    def view(self) -> np.ndarray:
        return self.env.view()
