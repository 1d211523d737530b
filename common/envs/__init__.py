"""``make_env(spec)``: every environment HPPG runs, as a gymnasium env with pixel observations.

- ``crafter``: the embedded default (64×64 observations, clips rendered larger for people; ``env.event_memory``
  appends the inventory band's changes so far this episode as two channels, ``event_memory.py``).
- ``minerl:<BASALT id>``: needs minerl 1.x and a JDK (``pip install 'hppg[minerl]'``).
- any other gymnasium id with image observations, resized to ``env.size``.

Every env returned offers ``view()`` (a frame for people) and ``task_text`` (labelling instructions).
"""
from __future__ import annotations

import cv2
import gymnasium as gym
import numpy as np

from common.config import ConfigError, EnvConfig


class PixelEnv(gym.Wrapper):
    """A gymnasium env with image observations, resized to ``size``×``size`` RGB uint8."""

    def __init__(self, env: gym.Env, size: int, view_size: int):
        super().__init__(env)
        self.size, self.view_size = size, view_size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.task_text = f"{env.spec.id if env.spec else 'env'}: prefer the clip that shows the better behaviour."
        self._last = None

    def _frame(self, obs) -> np.ndarray:
        img = obs["pov"] if isinstance(obs, dict) else obs
        img = np.asarray(img)
        if img.ndim != 3 or img.shape[-1] != 3:
            raise ValueError(f"env {self.env.spec.id if self.env.spec else ''}: observations must be HxWx3 images")
        self._last = img
        return cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA).astype(np.uint8)

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return self._frame(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._frame(obs), reward, terminated, truncated, info

    def view(self) -> np.ndarray:
        return cv2.resize(self._last, (self.view_size, self.view_size), interpolation=cv2.INTER_NEAREST)


def make_env(spec: str | EnvConfig, seed: int | None = None) -> gym.Env:
    cfg = spec if isinstance(spec, EnvConfig) else EnvConfig(spec=spec)
    if cfg.spec == "crafter":
        from common.envs.crafter_env import CrafterEnv
        from common.envs.event_memory import (INVENTORY_CELLS, STAT_CELLS, CrafterStats, EventMemory,
                                              crafter_band_rows)
        env = CrafterEnv(size=cfg.size, view_size=cfg.view_size, max_episode_steps=cfg.max_episode_steps, seed=seed)
        if not cfg.remembers_events:
            return env
        cells = INVENTORY_CELLS if cfg.item_memory else STAT_CELLS
        stats = CrafterStats(cfg.size, cells) if cfg.stat_memory or cfg.item_memory else None
        return EventMemory(env, crafter_band_rows(cfg.size), cfg.wake_memory, stats, item_marks=cfg.item_memory)
    if cfg.spec.startswith("minerl:"):
        from common.envs.minerl_env import make_minerl_env
        return make_minerl_env(cfg.spec.split(":", 1)[1], cfg)
    try:
        env = gym.make(cfg.spec, render_mode="rgb_array", max_episode_steps=cfg.max_episode_steps)
    except gym.error.Error as exc:
        raise ConfigError(f"env.spec: cannot make {cfg.spec!r}: {exc}") from None
    return PixelEnv(env, cfg.size, cfg.view_size)
