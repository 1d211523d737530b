"""env.event_memory: the inventory band's rises and falls so far this episode, as two frame channels, so a reward
net can tell an event's first time in an episode (what Crafter pays) from a repeat."""
import collections
import json

import crafter
import gymnasium as gym
import numpy as np
import pytest
import torch

from common.config import ConfigError, EnvConfig, PolicyConfig, RewardConfig
from common.envs import make_env
from common.envs.event_memory import (FIRST_FALL_ITEMS, FIRST_RISE_ITEMS, HEALTH_SLOT, INVENTORY_CELLS, WAKE_SLOT,
                                      EventMemory, crafter_band_rows, crafter_cell, mark_slot)
from common.models.factory import make_policy
from reward_service.buffer import PreferenceSample
from reward_service.reward_form import segment_returns
from reward_service.trainer import RewardTrainer, net_kwargs

SIDE, BAND = 16, 4
SLOTS = (0, 8)   # two item slots in the band, 4 columns each


class ScriptedFrames(gym.Env):
    """Plays a fixed list of frames, one per step (a real gymnasium env whose frames the test chooses)."""
    observation_space = gym.spaces.Box(0, 255, (SIDE, SIDE, 3), np.uint8)
    action_space = gym.spaces.Discrete(1)

    def __init__(self, frames_thwc: np.ndarray):
        self.frames_thwc, self.t = frames_thwc, 0

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return self.frames_thwc[0], {}

    def step(self, action):
        self.t += 1
        return self.frames_thwc[self.t], 0.0, False, self.t == len(self.frames_thwc) - 1, {}

    def view(self):
        return self.frames_thwc[self.t]


def _frames(held_t: list[set[int]], rng: np.random.Generator) -> np.ndarray:
    """Frames whose world (above the band) is noise and whose band shows an icon in each slot held at step t."""
    frames_thwc = np.zeros((len(held_t), SIDE, SIDE, 3), np.uint8)
    frames_thwc[:, :-BAND] = rng.integers(0, 256, (len(held_t), SIDE - BAND, SIDE, 3), dtype=np.uint8)
    for t, held in enumerate(held_t):
        for slot in held:
            frames_thwc[t, -3:-1, SLOTS[slot] + 1:SLOTS[slot] + 3] = (200, 120 + 60 * slot, 40)
    return frames_thwc


def _play(frames_thwc: np.ndarray, wake_row: bool = False) -> np.ndarray:
    env = EventMemory(ScriptedFrames(frames_thwc), BAND, wake_row)
    obs, _ = env.reset()
    out = [obs]
    for _ in range(len(frames_thwc) - 1):
        out.append(env.step(0)[0])
    return np.stack(out)


def test_memory_channels_hold_the_bands_largest_rise_and_fall_so_far_and_a_reset_clears_them():
    rng = np.random.default_rng(0)
    frames_thwc = _frames([set(), {0}, set(), set(), {1}], rng)
    obs_thwc = _play(frames_thwc)
    assert obs_thwc.shape == (5, SIDE, SIDE, 5) and np.array_equal(obs_thwc[..., :3], frames_thwc)
    assert not obs_thwc[:, :-BAND, :, 3:].any()                       # only the band is remembered
    assert not obs_thwc[0, ..., 3:].any()                              # nothing has changed yet
    icon0 = (slice(-3, -1), slice(1, 3))
    assert (obs_thwc[1][icon0][..., 3] == 200).all() and not obs_thwc[1, ..., 4].any()   # slot 0 rose by 200
    assert (obs_thwc[2][icon0][..., 4] == 200).all()                   # then fell: both are remembered
    assert np.array_equal(obs_thwc[3, ..., 3:], obs_thwc[2, ..., 3:])  # a still step adds nothing
    icon1 = (slice(-3, -1), slice(9, 11))
    assert (obs_thwc[4][icon1][..., 3] == 200).all() and (obs_thwc[4][icon0][..., 3] == 200).all()
    env = EventMemory(ScriptedFrames(frames_thwc), BAND)
    env.reset()
    env.step(0)
    assert not env.reset()[0][..., 3:].any()
    with pytest.raises(ValueError, match="rows"):
        EventMemory(ScriptedFrames(frames_thwc), SIDE + 1)
    with pytest.raises(ValueError, match="item marks need a stats reader over all 16 inventory cells"):
        EventMemory(ScriptedFrames(frames_thwc), BAND, item_marks=True)
    assert INVENTORY_CELLS == len(crafter.constants.items)   # the band's cells, as event_memory counts them


def test_crafter_with_event_memory_keeps_its_frames_and_the_policy_reads_only_them():
    plain, remembering = make_env(EnvConfig(event_memory="off"), seed=3), make_env(EnvConfig(), seed=3)
    assert remembering.observation_space.shape == (64, 64, 5) and crafter_band_rows(64) == 15
    a, _ = plain.reset(seed=3)
    b, _ = remembering.reset(seed=3)
    frames, obs = [a], [b]
    rng = np.random.default_rng(3)
    for action in rng.integers(0, 17, 120):
        frames.append(plain.step(int(action))[0])
        obs.append(remembering.step(int(action))[0])
    frames_thwc, obs_thwc = np.stack(frames), np.stack(obs)
    assert np.array_equal(obs_thwc[..., :3], frames_thwc)
    assert not obs_thwc[:, :-15, :, 3:].any() and obs_thwc[-1, -15:, :, 3:].any()   # food, drink ran down
    policy = make_policy(PolicyConfig(), plain.action_space).eval()
    first_bt = torch.zeros(1, 8, dtype=torch.bool)
    with torch.no_grad():
        out_rgb, _ = policy(torch.from_numpy(frames_thwc[None, -8:]), first_bt, policy.initial_state(1))
        out_mem, _ = policy(torch.from_numpy(obs_thwc[None, -8:]), first_bt, policy.initial_state(1))
    assert all(torch.equal(out_rgb.logp[k], out_mem.logp[k]) for k in out_rgb.logp)
    assert torch.equal(out_rgb.value, out_mem.value)
    with pytest.raises(ConfigError, match="env.event_memory: only crafter"):
        EnvConfig(spec="CartPole-v1", event_memory="on").validate()
    with pytest.raises(ConfigError, match="env.event_memory: expected on\\|off\\|auto"):
        EnvConfig(event_memory="yes").validate()
    EnvConfig(spec="CartPole-v1", event_memory="auto").validate()
    with pytest.raises(ConfigError, match="env.stat_memory and env.item_memory"):
        EnvConfig(stat_memory=True, item_memory=True).validate()
    for name in ("wake_memory", "stat_memory", "item_memory"):   # rows of channels that are not there
        with pytest.raises(ConfigError, match=f"env.{name}: marks rows of env.event_memory's channels"):
            EnvConfig(event_memory="off", **{name: True}).validate()
        with pytest.raises(ConfigError, match=f"env.{name}"):
            EnvConfig(spec="CartPole-v1", **{name: True}).validate()
        EnvConfig(**{name: True}).validate()
    assert EnvConfig(spec="CartPole-v1", event_memory="auto").obs_channels == 3
    assert EnvConfig(event_memory="on").obs_channels == EnvConfig(event_memory="auto").obs_channels == 5
    assert EnvConfig(event_memory="off").obs_channels == 3



def _wake_frames(asleep_t: list[bool], hurt_t: list[bool], rng: np.random.Generator) -> np.ndarray:
    """Frames whose view is colour noise, or sleep's grey (R == G, B a little above) where asleep, and whose band's
    health cell (its first, 1 × 1 at this side) changes in the steps into the frames marked hurt."""
    frames_thwc = np.zeros((len(asleep_t), SIDE, SIDE, 3), np.uint8)
    frames_thwc[:, :-BAND] = rng.integers(0, 256, (len(asleep_t), SIDE - BAND, SIDE, 3), dtype=np.uint8)
    for t, asleep in enumerate(asleep_t):
        if asleep:
            grey_hw = rng.integers(0, 120, (SIDE - BAND, SIDE), dtype=np.uint8)
            frames_thwc[t, :-BAND] = np.stack([grey_hw, grey_hw, grey_hw + 8], -1)
    rows, cols = crafter_cell(SIDE, 0)
    frames_thwc[:, SIDE - BAND + rows.start, cols.start] = (np.cumsum(hurt_t) % 2 * 150)[:, None]
    return frames_thwc


def _wake_row_lit(obs_thwc: np.ndarray) -> list[bool]:
    return [bool((obs[-1, :, 3] == 255).all()) for obs in obs_thwc]


def test_the_wake_row_lights_from_the_first_wake_up_not_by_harm_and_a_reset_clears_it():
    rng = np.random.default_rng(1)
    asleep_t = [False, True, True, False, False, True, False]
    obs_thwc = _play(_wake_frames(asleep_t, [False] * 7, rng), wake_row=True)
    assert _wake_row_lit(obs_thwc) == [False, False, False, True, True, True, True]   # the first wake-up, then held
    assert np.array_equal(obs_thwc[6, ..., 3:], obs_thwc[4, ..., 3:])                # sleep and a second wake add nothing
    # woken by harm: the health cell changed in the step into the wake or the one before; the later wake lights
    for hurt_at in (3, 2):
        hurt_t = [t == hurt_at for t in range(7)]
        assert _wake_row_lit(_play(_wake_frames(asleep_t, hurt_t, rng), wake_row=True)) == [False] * 6 + [True]
    frames_thwc = _wake_frames(asleep_t, [False] * 7, rng)
    env = EventMemory(ScriptedFrames(frames_thwc), BAND)   # off by default
    env.reset()
    assert not any((env.step(0)[0][-1, :, 3] == 255).all() for _ in range(6))
    env = EventMemory(ScriptedFrames(frames_thwc), BAND, wake_row=True)
    env.reset()
    assert [bool((env.step(0)[0][-1, :, 3] == 255).all()) for _ in range(4)] == [False, False, True, True]
    assert not env.reset()[0][..., 3:].any()


def test_in_crafter_the_wake_row_lights_at_the_step_that_earns_wake_up():
    env = make_env(EnvConfig(wake_memory=True), seed=4)
    env.reset(seed=4)
    lit_t, earned_t = [], []
    for t in range(120):
        # awake steps tire the player (energy 9 -> 8 after 30); then sleep until crafter wakes it with energy full
        obs, _, terminated, truncated, info = env.step(0 if t < 35 else 6)
        lit_t.append(bool((obs[-1, :, 3] == 255).all()))
        earned_t.append(info["achievements"]["wake_up"] > 0)
        assert not (terminated or truncated)
    assert any(earned_t) and earned_t.index(True) > 40   # slept a while first
    assert lit_t == earned_t          # dark until the achievement's step, lit from it on

def test_the_stat_row_marks_health_gained_and_lost_and_lights_at_the_first_meal_and_drink():
    env = make_env(EnvConfig(stat_memory=True), seed=5)
    assert not make_env(EnvConfig(), seed=5).reset(seed=5)[0][-1, :, 4].any()   # off by default
    env.reset(seed=5)
    info = {"inventory": {"health": 9}}   # Crafter's player starts at full health
    cols = [crafter_cell(64, i)[1] for i in range(4)]
    rng = np.random.default_rng(1)
    drank, seen = 0, collections.Counter()
    for _ in range(1500):
        health_before = info["inventory"]["health"]
        obs, _, terminated, truncated, info = env.step(int(rng.integers(0, 17)))
        stat_row, done, health = obs[-1, :, 4], info["achievements"], info["inventory"]["health"]
        assert (stat_row[cols[0]] == 255 * (health > health_before)).all()   # gained in the step into this frame
        assert (stat_row[cols[3]] == 255 * (health < health_before)).all()   # lost
        assert (stat_row[cols[1]] == 255).all() == (done["eat_cow"] + done["eat_plant"] > 0)
        assert (stat_row[cols[2]] == 255).all() == (done["collect_drink"] > 0)
        drank += done["collect_drink"] > 0
        seen[np.sign(health - health_before)] += 1
        if terminated or truncated:
            env.reset()
            info = {"inventory": {"health": 9}}
    assert drank > 0 and seen[1] > 0 and seen[-1] > 0   # every mark was seen lit as well as dark

def test_item_marks_light_at_each_items_first_rise_and_fall_and_health_marks_each_step():
    env = make_env(EnvConfig(item_memory=True, wake_memory=True), seed=2)
    names = env.stats.names
    rng = np.random.default_rng(4)
    slots = [mark_slot(64, k) for k in range(18)]
    lit_seen = collections.Counter()
    for episode in range(3):
        env.reset(seed=20 + episode)
        before = {n: 9 if n in ("health", "food", "drink", "energy") else 0 for n in names}   # crafter's start
        rose, fell = set(), set()
        for _ in range(600):
            obs, _, terminated, truncated, info = env.step(int(rng.integers(0, 17)))
            inv, done = info["inventory"], info["achievements"]
            rose |= {i for i, n in enumerate(names) if inv[n] > before[n]}
            fell |= {i for i, n in enumerate(names) if inv[n] < before[n]}
            rise_row, fall_row = obs[-1, :, 3], obs[-1, :, 4]
            for i in FIRST_RISE_ITEMS:
                assert (rise_row[slots[i]] == 255 * (i in rose)).all(), names[i]
            for i in FIRST_FALL_ITEMS:
                assert (fall_row[slots[i]] == 255 * (i in fell)).all(), names[i]
            assert (rise_row[slots[HEALTH_SLOT]] == 255 * (inv["health"] > before["health"])).all()
            assert (fall_row[slots[HEALTH_SLOT]] == 255 * (inv["health"] < before["health"])).all()
            assert (rise_row[slots[names.index("sapling")]] == 255).all() == (done["collect_sapling"] > 0)
            assert (fall_row[slots[names.index("sapling")]] == 255).all() == (done["place_plant"] > 0)
            assert (rise_row[slots[WAKE_SLOT]] == 255).all() <= (done["wake_up"] > 0)
            lit_seen.update({"sapling": done["collect_sapling"] > 0, "plant": done["place_plant"] > 0,
                             "gain": inv["health"] > before["health"], "loss": inv["health"] < before["health"]})
            before = dict(inv)
            if terminated or truncated:
                break
    assert all(lit_seen[k] > 0 for k in ("sapling", "plant", "gain", "loss"))   # each mark seen lit and dark


def _episode_clips(memory: bool, rng: np.random.Generator) -> dict[str, tuple[np.ndarray, float]]:
    """3-step clips of an episode where a slot's icon appears, goes, and appears again, with the teacher's return:
    an icon's first appearance in the episode pays 1, a repeat 0, a clip where nothing changes 0."""
    slot = int(rng.integers(2))
    held_t = [set(), set(), {slot}, {slot}, set(), set(), {slot}, {slot}, set(), set()]
    obs_thwc = _play(_frames(held_t, rng))
    if not memory:
        obs_thwc = obs_thwc[..., :3]
    return {"first": (obs_thwc[1:4], 1.0), "repeat": (obs_thwc[5:8], 0.0), "still": (obs_thwc[8:10], 0.0)}


def _return(trainer: RewardTrainer, obs_thwc: np.ndarray) -> float:
    with torch.no_grad():
        rewards_mn = trainer.ensemble.member_rewards(torch.from_numpy(obs_thwc), [len(obs_thwc)])
        return float(segment_returns(rewards_mn, [len(obs_thwc)], "transition"))


@pytest.mark.parametrize("memory", [True, False])
def test_a_reward_net_with_event_memory_tells_a_first_time_from_a_repeat_and_one_without_cannot(memory):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = RewardConfig(arch="inventory", form="transition", ensemble_size=1, batch_size=16, min_prefs=4,
                       random_response=0.0, arch_kwargs=json.dumps({"hud_rows": BAND, "hud_cells": [1, 2]}))
    kwargs = net_kwargs(cfg, SIDE, 5 if memory else 3)
    assert kwargs.get("in_channels") == (10 if memory else None)   # 6, the RGB pair, is the ensemble's default
    trainer = RewardTrainer(cfg, kwargs, seed=0)
    rng = np.random.default_rng(1)
    for seq in range(1, 201):
        clips = _episode_clips(memory, rng)
        a, b = rng.choice(list(clips), 2, replace=False)
        (obs_a, ret_a), (obs_b, ret_b) = clips[a], clips[b]
        trainer.add(PreferenceSample(seq=seq, obs_a_thwc=obs_a, obs_b_thwc=obs_b,
                                     mu=0.5 if ret_a == ret_b else float(ret_a > ret_b),
                                     true_return_a=ret_a, true_return_b=ret_b))
    for _ in range(300):
        trainer.train_step()
    trainer.ensemble.eval()
    rng = np.random.default_rng(2)
    first_minus_repeat = []
    for _ in range(40):
        clips = _episode_clips(memory, rng)
        first_minus_repeat.append(_return(trainer, clips["first"][0]) - _return(trainer, clips["repeat"][0]))
    if memory:   # the repeat's frames show the icon's earlier rise, so the net pays it less
        assert min(first_minus_repeat) > 0.5, first_minus_repeat
    else:        # the same icon appearing on the same band: the same return, whatever the net learned
        assert max(map(abs, first_minus_repeat)) < 1e-5, first_minus_repeat


def test_a_reward_trainer_refuses_frames_of_other_channels_than_its_nets_take():
    cfg = RewardConfig(arch="inventory", form="transition", ensemble_size=1,
                       arch_kwargs=json.dumps({"hud_rows": BAND, "hud_cells": [1, 2]}))
    remembering, plain = RewardTrainer(cfg, net_kwargs(cfg, SIDE, 5)), RewardTrainer(cfg, net_kwargs(cfg, SIDE))
    assert remembering.ensemble.frame_channels == 5 and plain.ensemble.frame_channels == 3
    clips = _episode_clips(True, np.random.default_rng(0))
    sample = PreferenceSample(seq=1, obs_a_thwc=clips["first"][0], obs_b_thwc=clips["repeat"][0], mu=1.0)
    with pytest.raises(ValueError, match="5 channels, the reward nets take 3"):
        plain.add(sample)
    remembering.add(sample)
    assert len(plain.buffer) == 0 and len(remembering.buffer) == 1
