"""Crafter (danijar/crafter, old Gym API) as a gymnasium env with a larger view for people."""
from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np

ACTION_NAMES = ("noop", "move_left", "move_right", "move_up", "move_down", "do", "sleep", "place_stone",
                "place_table", "place_furnace", "place_plant", "make_wood_pickaxe", "make_stone_pickaxe",
                "make_iron_pickaxe", "make_wood_sword", "make_stone_sword", "make_iron_sword")

TASK_TEXT = ("Crafter: prefer the clip where the player makes more progress towards survival and crafting — "
             "collecting wood, stone, coal or iron, placing a table, making tools, drinking, eating, sleeping "
             "when tired, fighting zombies — and loses less health. Doing nothing or walking into walls is worse "
             "than purposeful progress. Choose 'equal' when both show the same progress and 'incomparable' when "
             "you cannot judge.")


@functools.cache
def _ordered_crafter():
    """crafter.Env whose creature balancing sees each chunk's objects in the order they were added. crafter keeps
    a chunk's objects in a set, ordered by memory address, and despawns ``creatures[random.randint(...)]`` of it:
    the same seed and actions then gave another episode in every process (random actions, seed 0: 2.1, then 0.1)."""
    import crafter  # imported here: only this env needs it

    class OrderedCrafter(crafter.Env):
        def _balance_chunk(self, chunk, objs):
            index_of = self._world._obj_map   # object index per cell: the order objects entered the world
            super()._balance_chunk(chunk, sorted(objs, key=lambda obj: index_of[obj.pos[0], obj.pos[1]]))

    return OrderedCrafter


class CrafterEnv(gym.Env):
    """Observations uint8 [size,size,3]; 17 discrete actions; ``info["achievements"]`` as crafter gives it.

    The true reward is returned as gymnasium's reward; HPPG's learner never trains on it unless
    ``learner.reward=env`` (baselines).
    """
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, size: int = 64, view_size: int = 256, max_episode_steps: int = 10000, seed: int | None = None):
        self._env = _ordered_crafter()(size=(size, size), length=max_episode_steps, seed=seed)
        self.view_size = view_size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self.task_text = TASK_TEXT

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._env._seed = seed
        obs = self._env.reset()
        return obs, {}

    def step(self, action):
        obs, reward, done, info = self._env.step(int(action))
        # crafter's "discount" is 0 on death (terminal) and 1 when the length cap ends the episode
        terminated = bool(done and info.get("discount", 1.0) == 0.0)
        truncated = bool(done and not terminated)
        return obs, float(reward), terminated, truncated, info

    def view(self) -> np.ndarray:
        """The current frame rendered at ``view_size`` for labellers (sharper than upscaling obs)."""
        return self._env.render((self.view_size, self.view_size))

    def render(self):
        return self.view()
