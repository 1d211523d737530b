"""MineRL env wrapper: VPT resize, agent-space actions, ESC at the step budget; a clear error without minerl.

MineRL itself cannot run here (no minerl/JDK), so the wrapper is driven by a stand-in with MineRL 1.0's
old-gym API; the wrapper code under test is the real one.
"""
from __future__ import annotations

import importlib.util

import cv2
import numpy as np
import pytest

from common.config import EnvConfig
from common.envs.minerl_actions import agent_to_env
from common.envs.minerl_env import BASALT_TASKS, MineRLAgentEnv, MineRLUnavailable, make_minerl_env


class OldGymMineRL:
    """Stand-in for a MineRL 1.0 env: 360×640 pov frames, reset() -> obs, step() -> (obs, r, done, info)."""

    def __init__(self):
        self.actions, self.t = [], 0
        self.rng = np.random.default_rng(0)

    def _obs(self):
        return {"pov": self.rng.integers(0, 256, (360, 640, 3), dtype=np.uint8)}

    def reset(self):
        self.t = 0
        self.last = self._obs()
        return self.last

    def step(self, action):
        self.actions.append(action)
        self.t += 1
        self.last = self._obs()
        return self.last, 0.5, bool(action["ESC"]), {}

    def close(self):
        pass


def test_observations_are_resized_like_vpt_and_actions_mapped():
    inner = OldGymMineRL()
    env = MineRLAgentEnv(inner, "MineRLBasaltFindCave-v0", max_episode_steps=3, view_size=64)
    obs, _ = env.reset()
    assert obs.shape == (128, 128, 3) and obs.dtype == np.uint8
    assert np.array_equal(obs, cv2.resize(inner.last["pov"], (128, 128), interpolation=cv2.INTER_LINEAR))
    assert env.view().shape == (64, 64, 3) and "cave" in env.task_text
    assert env.action_space["buttons"].n == 8641 and env.action_space["camera"].n == 121

    obs, reward, terminated, truncated, _ = env.step({"buttons": 864 + 288 + 1, "camera": 0})
    sent = inner.actions[-1]
    expected = agent_to_env(864 + 288 + 1, 0)
    assert all(sent[k] == expected[k] for k in expected if k != "camera")
    assert np.allclose(sent["camera"], expected["camera"]) and sent["ESC"] == 0
    assert sent["pickItem"] == 0 and sent["swapHands"] == 0
    assert reward == 0.5 and not terminated and not truncated
    env.step({"buttons": np.int64(0), "camera": np.array(60)})
    _, _, terminated, truncated, _ = env.step({"buttons": 0, "camera": 60})  # the budget: ESC ends it
    assert inner.actions[-1]["ESC"] == 1 and truncated and not terminated
    with pytest.raises(ValueError, match="buttons"):
        env.step({"camera": 3})


@pytest.mark.skipif(importlib.util.find_spec("minerl") is not None, reason="minerl is installed here")
def test_without_minerl_the_error_names_what_to_install():
    with pytest.raises(MineRLUnavailable, match="minerl") as info:
        make_minerl_env("MineRLBasaltFindCave-v0", EnvConfig(spec="minerl:MineRLBasaltFindCave-v0"))
    assert "JDK" in str(info.value)


def test_unknown_task_is_refused():
    with pytest.raises(ValueError, match="BASALT"):
        make_minerl_env("MineRLTreechop-v0", EnvConfig())
    assert len(BASALT_TASKS) == 4


def test_eval_rollout_counts_blocks_placed_as_the_thesis_measures():
    from learner.eval_report import episode_entry, summarise
    from learner.eval_rollout import Agent, rollout
    use = next(b for b in range(8641) if agent_to_env(b, 60).get("use") == 1)
    idle = next(b for b in range(8641) if agent_to_env(b, 60).get("use") == 0)
    pattern = [use, idle, use, use, idle, idle, use]                  # 4 presses of `use` in 7 steps
    step = {"t": 0}

    def act(obs, first):
        button = pattern[step["t"] % len(pattern)]
        step["t"] += 1
        return {"buttons": button, "camera": 60}

    env = MineRLAgentEnv(OldGymMineRL(), "MineRLBasaltBuildVillageHouse-v0", max_episode_steps=7, view_size=32)
    record = rollout(env, Agent("scripted", "scripted", act, lambda: step.update(t=0)), seed=0, max_steps=50)
    assert record.length == 7 and record.blocks_placed == 4 and record.unlocked == []
    entry = episode_entry(0, record, None, None)
    assert entry["blocks_placed"] == 4
    assert summarise([record], [entry], crafter=False, predicted=None, reward_version=None)["mean_blocks_placed"] == 4
