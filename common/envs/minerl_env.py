"""MineRL BASALT tasks as gymnasium envs in the VPT agent's spaces (``make_env("minerl:<id>")``).

* observation: ``obs["pov"]`` (360×640 RGB) resized to 128×128 with ``cv2.INTER_LINEAR`` — VPT's own resize
  (agent.py: "do not resize with any function than INTER_LINEAR"); ``env.size`` does not apply (VPT's input
  is fixed at 128×128).
* action: ``{"buttons": 0..8640, "camera": 0..120}`` (the policy's heads), mapped to MineRL by
  :func:`common.envs.minerl_actions.agent_to_env`; ESC, pickItem and swapHands are not in VPT's space and are
  sent as 0 ...
* ESC handling: ... except that at the step budget (``env.max_episode_steps``) the wrapper presses ESC, which
  ends a BASALT episode the way the task asks (a BASALT agent cannot press ESC itself); the step is reported
  as truncated.

Needs MineRL 1.0 (``minerl``, with a JDK 8); without it :func:`make_minerl_env` raises
:class:`MineRLUnavailable` saying what to install.
"""
from __future__ import annotations

import cv2
import gymnasium as gym
import numpy as np

from common.envs.minerl_actions import N_BUTTONS, N_CAMERA, agent_to_env

AGENT_RESOLUTION = 128
BASALT_TASKS = {
    "MineRLBasaltFindCave-v0":
        "Find a cave: look around for a natural cave; once inside one, end the episode. Prefer the clip that "
        "makes better progress towards being inside a cave.",
    "MineRLBasaltMakeWaterfall-v0":
        "Make a waterfall: in the mountains, build a waterfall with the water bucket, then move to take a "
        "scenic picture of it. Prefer the clip that gets closer to a nice waterfall shot.",
    "MineRLBasaltCreateVillageAnimalPen-v0":
        "Animal pen: in a village, build a fenced pen next to a house and lure at least two animals of one "
        "kind into it. Prefer the clip that makes better progress on the pen.",
    "MineRLBasaltBuildVillageHouse-v0":
        "Village house: build a house in the style of the village next to it without harming the village, "
        "then give a tour. Prefer the clip that makes better progress on a fitting house.",
}
EXTRA_MINERL_KEYS = ("ESC", "pickItem", "swapHands")


class MineRLUnavailable(RuntimeError):
    """MineRL (or its Java runtime) is not installed."""


def resize_pov(pov: np.ndarray, size: int = AGENT_RESOLUTION) -> np.ndarray:
    """VPT's resize of a MineRL frame: cv2.INTER_LINEAR to size×size (no crop)."""
    return cv2.resize(np.asarray(pov), (size, size), interpolation=cv2.INTER_LINEAR)


class MineRLAgentEnv(gym.Env):
    """Wraps a MineRL env (old gym API: reset() -> obs, step() -> obs, reward, done, info) in agent spaces."""

    metadata = {"render_modes": []}

    def __init__(self, inner, task_id: str, max_episode_steps: int = 0, view_size: int = 256):
        self.inner, self.task_id = inner, task_id
        self.max_episode_steps = int(max_episode_steps or 0)
        self.view_size = view_size
        self.observation_space = gym.spaces.Box(0, 255, (AGENT_RESOLUTION, AGENT_RESOLUTION, 3), np.uint8)
        self.action_space = gym.spaces.Dict({"buttons": gym.spaces.Discrete(N_BUTTONS),
                                             "camera": gym.spaces.Discrete(N_CAMERA)})
        self.task_text = BASALT_TASKS.get(task_id, f"{task_id}: prefer the clip that shows the better behaviour.")
        self._pov = None
        self._steps = 0

    def _obs(self, obs) -> np.ndarray:
        self._pov = np.asarray(obs["pov"])
        return resize_pov(self._pov)

    def reset(self, *, seed: int | None = None, options=None):
        if seed is not None and hasattr(self.inner, "seed"):
            self.inner.seed(seed)
        self._steps = 0
        out = self.inner.reset()
        obs = out[0] if isinstance(out, tuple) else out
        return self._obs(obs), {}

    def minerl_action(self, action) -> dict:
        """Agent action {buttons, camera} -> the MineRL action dict that is sent (ESC set at the budget)."""
        try:
            buttons, camera = int(np.asarray(action["buttons"]).reshape(())), int(np.asarray(action["camera"]).reshape(()))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"MineRL agent action must be {{'buttons': int, 'camera': int}}, got {action!r}") from exc
        env_action = agent_to_env(buttons, camera)
        env_action["camera"] = np.asarray(env_action["camera"], dtype=np.float32)
        for key in EXTRA_MINERL_KEYS:
            env_action[key] = 0
        if self.max_episode_steps and self._steps + 1 >= self.max_episode_steps:
            env_action["ESC"] = 1
        return env_action

    def step(self, action):
        env_action = self.minerl_action(action)
        self._steps += 1
        out = self.inner.step(env_action)
        if len(out) == 5:
            obs, reward, terminated, truncated, info = out
        else:
            obs, reward, done, info = out
            terminated, truncated = bool(done), False
        if env_action["ESC"] == 1:
            terminated, truncated = False, True
        return self._obs(obs), float(reward), bool(terminated), bool(truncated), dict(info or {})

    def view(self) -> np.ndarray:
        return cv2.resize(self._pov, (self.view_size, self.view_size), interpolation=cv2.INTER_AREA)

    def close(self):
        self.inner.close()


def make_minerl_env(task_id: str, env_cfg, seed: int | None = None) -> MineRLAgentEnv:
    """A BASALT task (e.g. ``MineRLBasaltFindCave-v0``) in VPT's agent spaces; needs minerl 1.x."""
    if task_id not in BASALT_TASKS:
        raise ValueError(f"unknown MineRL task {task_id!r}; the BASALT tasks are {', '.join(BASALT_TASKS)}")
    try:
        import gym as old_gym  # minerl 1.x registers its envs with the old gym package
        import minerl  # noqa: F401  (registers the BASALT envs)
    except ImportError as exc:
        raise MineRLUnavailable(
            f"env.spec minerl:{task_id} needs MineRL 1.0 (Python package `minerl`, installed from the "
            f"minerllabs/minerl repository at v1.0.x, which brings `gym==0.19`) and a Java 8 JDK "
            f"(e.g. `apt-get install openjdk-8-jdk`); import failed: {exc}") from exc
    inner = old_gym.make(task_id)
    env = MineRLAgentEnv(inner, task_id, getattr(env_cfg, "max_episode_steps", 0), getattr(env_cfg, "view_size", 256))
    if seed is not None and hasattr(inner, "seed"):
        inner.seed(seed)
    return env
