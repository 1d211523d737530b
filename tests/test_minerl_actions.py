"""MineRL <-> agent action mapping, checked against VPT's documented formulas (vpt-notes §1.4)."""
from __future__ import annotations

import random

import numpy as np
import pytest

from common.envs.minerl_actions import (BUTTONS_ALL, CAMERA_NULL_INDEX, INVENTORY_INDEX, N_BUTTONS, N_CAMERA,
                                        agent_to_env, discretize_camera, env_to_agent, undiscretize_camera)

BIN_CENTRES = [-10, -5.8095, -3.2154, -1.6095, -0.6154, 0, 0.6154, 1.6095, 3.2154, 5.8095, 10]
BIN_EDGES = [0.271, 1.053, 2.317, 4.358, 7.655]   # |deg| where the mu-law bin changes


def action(camera=(0.0, 0.0), **pressed):
    a = {k: 0 for k in BUTTONS_ALL + ["ESC", "pickItem", "swapHands"]}
    a.update({k.replace("_", "."): v for k, v in pressed.items()})
    a["camera"] = np.array(camera, dtype=np.float32)
    return a


def expected_bin(deg: float) -> int:
    mag = sum(abs(deg) > e for e in BIN_EDGES)
    return 5 + int(np.sign(deg)) * mag


def expected_indices(a: dict) -> tuple[int, int]:
    """The joint index formula hb·864 + fb·288 + lr·96 + ss·32 + use·16 + drop·8 + attack·4 + jump·2 + cam."""
    on = lambda k: bool(a.get(k, 0))
    if a.get("inventory", 0) == 1:
        return INVENTORY_INDEX, CAMERA_NULL_INDEX
    hb = max([i for i in range(1, 10) if on(f"hotbar.{i}")], default=0)
    fb = 0 if on("forward") and on("back") else (1 if on("forward") else 2 if on("back") else 0)
    lr = 0 if on("left") and on("right") else (1 if on("left") else 2 if on("right") else 0)
    ss = 2 if on("sneak") else 1 if on("sprint") else 0
    pitch, yaw = (expected_bin(float(x)) for x in a["camera"])
    cam = int((pitch, yaw) != (5, 5))
    joint = hb * 864 + fb * 288 + lr * 96 + ss * 32 + on("use") * 16 + on("drop") * 8 + on("attack") * 4 \
        + on("jump") * 2 + cam
    return joint, pitch * 11 + yaw


def test_known_indices():
    assert env_to_agent(action()) == (0, 60)
    assert env_to_agent(action(attack=1)) == (4, 60)
    assert env_to_agent(action(forward=1)) == (288, 60)
    assert env_to_agent(action(hotbar_1=1)) == (864, 60)
    assert env_to_agent(action(camera=(5.0, 0.0))) == (1, 9 * 11 + 5)   # pitch is the first camera axis
    assert env_to_agent(action(camera=(0.0, -5.0))) == (1, 5 * 11 + 1)
    assert N_BUTTONS == 8641 and N_CAMERA == 121


def test_edge_cases():
    assert env_to_agent(action(forward=1, back=1)) == (0, 60)              # together: neither
    assert env_to_agent(action(left=1, right=1, jump=1)) == (2, 60)
    assert env_to_agent(action(hotbar_1=1, hotbar_3=1)) == (3 * 864, 60)   # the later hotbar key wins
    assert env_to_agent(action(sprint=1, sneak=1)) == (2 * 32, 60)         # sneak beats sprint
    assert env_to_agent(action(camera=(4.0, 3.0), inventory=1, attack=1, forward=1)) == (8640, 60)
    assert env_to_agent(action(camera=(45.0, -180.0))) == (1, 10 * 11 + 0)  # beyond ±10° clips
    assert env_to_agent(action(camera=(0.2, -0.2))) == (0, 60)              # inside the zero bin: no camera
    missing = {"camera": np.zeros(2), "attack": 1}                         # missing keys are not pressed
    assert env_to_agent(missing) == (4, 60)


def test_camera_bins_round_trip_to_centres():
    centres = undiscretize_camera(np.arange(11))
    assert np.allclose(centres, BIN_CENTRES, atol=1e-4)
    assert np.array_equal(discretize_camera(centres), np.arange(11))
    assert np.array_equal(discretize_camera([-1e6, 1e6]), [0, 10])


def test_agent_to_env_known_and_meta_camera():
    env = agent_to_env(864 + 288 + 4 + 1, 0)      # hotbar.1, forward, attack, camera on, camera bin (0, 0)
    pressed = {k for k in BUTTONS_ALL if env[k]}
    assert pressed == {"hotbar.1", "forward", "attack"}
    assert np.allclose(env["camera"], [-10.0, -10.0])
    off = agent_to_env(4, 0)                       # camera meta off: the camera head's bin is ignored
    assert np.array_equal(off["camera"], [0.0, 0.0]) and off["attack"] == 1
    inv = agent_to_env(INVENTORY_INDEX, 7)         # inventory passes the camera bin through (as OpenAI's)
    assert inv["inventory"] == 1 and sum(inv[k] for k in BUTTONS_ALL) == 1
    assert np.allclose(inv["camera"], [BIN_CENTRES[0], BIN_CENTRES[7]], atol=1e-4)
    assert set(env) == set(BUTTONS_ALL) | {"camera"}
    with pytest.raises(ValueError, match="out of range"):
        agent_to_env(8641, 0)


def test_hundreds_of_random_actions_match_the_formula():
    rng = random.Random(0)
    batch = []
    for _ in range(600):
        pressed = {k: int(rng.random() < 0.2) for k in BUTTONS_ALL}
        pressed["inventory"] = int(rng.random() < 0.05)
        cam = [rng.choice([0.0, rng.uniform(-15, 15), rng.uniform(-0.25, 0.25), rng.uniform(-180, 180)])
               for _ in range(2)]
        if any(abs(abs(c) - e) < 1e-3 for c in cam for e in BIN_EDGES):
            continue
        a = action(cam, **{k.replace(".", "_"): v for k, v in pressed.items()})
        assert env_to_agent(a) == expected_indices(a), a
        batch.append(a)
    stacked = {k: np.stack([a[k] for a in batch]) for k in batch[0]}
    joint, cam = env_to_agent(stacked)
    assert [(int(j), int(c)) for j, c in zip(joint, cam)] == [env_to_agent(a) for a in batch]


def test_every_agent_action_round_trips():
    buttons = np.repeat(np.arange(N_BUTTONS), 3)
    cameras = np.tile([60, 0, 97], N_BUTTONS)
    env = agent_to_env(buttons, cameras)
    back_b, back_c = env_to_agent(env)
    camera_meta_on = (buttons % 2 == 1) & (buttons != INVENTORY_INDEX)
    expect_c = np.where(camera_meta_on, cameras, 60)
    expect_b = np.where(camera_meta_on & (cameras == 60), buttons - 1, buttons)  # a null camera turns meta off
    assert np.array_equal(back_b, expect_b) and np.array_equal(back_c, expect_c)
    single = agent_to_env(int(buttons[5]), int(cameras[5]))
    assert all(np.array_equal(single[k], env[k][5]) for k in single)
