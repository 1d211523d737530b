"""BASALT/contractor loader: jsonl -> MineRL env actions (VPT's rules, case by case), frames, bad files.

The tests write small BASALT-format episodes themselves: frames with OpenCV (lossless FFV1 so pixels can be
checked exactly), jsonl lines by hand.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.data.basalt import (CAMERA_SCALER, BadEpisode, BasaltEpisodeReader, composite_cursor, convert_steps,
                                default_cursor, json_action_to_env_action, prepare_frame)


def step(keys=(), dx=0.0, dy=0.0, buttons=(), new_buttons=(), hotbar=0, gui=False, x=0.0, y=0.0) -> dict:
    """One contractor jsonl line with the fields the loader reads (plus a few it ignores)."""
    return {"mouse": {"x": x, "y": y, "dx": dx, "dy": dy, "scaledX": x - 640, "scaledY": y - 360, "dwheel": 0,
                      "buttons": list(buttons), "newButtons": list(new_buttons)},
            "keyboard": {"keys": list(keys), "newKeys": [], "chars": ""},
            "isGuiOpen": gui, "isGuiInventory": gui, "hotbar": hotbar, "yaw": 0.0, "pitch": 0.0,
            "xpos": 0.0, "ypos": 64.0, "zpos": 0.0, "tick": 0, "milli": 0, "inventory": [], "serverTick": 0,
            "serverTickDurationMs": 50.0, "stats": {}}


def write_basalt(folder: Path, name: str, steps: list[dict], frames_bgr: list[np.ndarray] | None = None,
                 fourcc: str = "FFV1") -> tuple[Path, Path]:
    """Write <name>.mp4 (one 640×360 frame per step; a distinct colour per frame unless given) + <name>.jsonl."""
    folder.mkdir(parents=True, exist_ok=True)
    video, jsonl = folder / f"{name}.mp4", folder / f"{name}.jsonl"
    if frames_bgr is None:
        frames_bgr = [np.full((360, 640, 3), (10 * i % 250, 100, 200), np.uint8) for i in range(len(steps))]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*fourcc), 20, (640, 360))
    for frame in frames_bgr:
        writer.write(frame)
    writer.release()
    jsonl.write_text("".join(json.dumps(s) + "\n" for s in steps))
    return video, jsonl


# ---------------------------------------------------------------- json -> env action, case by case

@pytest.mark.parametrize("key,button", [
    ("key.keyboard.escape", "ESC"), ("key.keyboard.s", "back"), ("key.keyboard.q", "drop"),
    ("key.keyboard.w", "forward"), ("key.keyboard.1", "hotbar.1"), ("key.keyboard.5", "hotbar.5"),
    ("key.keyboard.9", "hotbar.9"), ("key.keyboard.e", "inventory"), ("key.keyboard.space", "jump"),
    ("key.keyboard.a", "left"), ("key.keyboard.d", "right"), ("key.keyboard.left.shift", "sneak"),
    ("key.keyboard.left.control", "sprint"), ("key.keyboard.f", "swapHands")])
def test_each_key_maps_to_its_button(key, button):
    action, is_null = json_action_to_env_action(step(keys=[key]))
    assert action[button] == 1 and not is_null
    assert sum(v for k, v in action.items() if k != "camera") == 1     # nothing else pressed
    assert np.all(action["camera"] == 0)


def test_unmapped_keys_are_null():
    action, is_null = json_action_to_env_action(step(keys=["key.keyboard.z", "key.keyboard.tab"]))
    assert is_null and sum(v for k, v in action.items() if k != "camera") == 0


@pytest.mark.parametrize("button,name", [(0, "attack"), (1, "use"), (2, "pickItem")])
def test_mouse_buttons(button, name):
    action, is_null = json_action_to_env_action(step(buttons=[button]))
    assert action[name] == 1 and not is_null


def test_camera_is_float_pitch_then_yaw_without_vpt_truncation():
    action, is_null = json_action_to_env_action(step(dx=1, dy=-3))
    # VPT's int64 camera array would give [0, 0] here (openai/Video-Pre-Training#54)
    assert action["camera"].dtype == np.float32
    np.testing.assert_allclose(action["camera"], [-3 * 0.15, 1 * 0.15], rtol=1e-6)
    assert not is_null
    action, _ = json_action_to_env_action(step(dx=-40, dy=7.5))
    np.testing.assert_allclose(action["camera"], [7.5 * CAMERA_SCALER, -40 * CAMERA_SCALER], rtol=1e-6)
    assert CAMERA_SCALER == pytest.approx(360 / 2400)


def test_all_zero_step_is_null():
    action, is_null = json_action_to_env_action(step())
    assert is_null


def test_attack_stuck_fix_strips_attack_until_pressed_again():
    steps = [step(buttons=[0], new_buttons=[0]),        # step 0: attack "newly" down -> stuck from the previous file
             step(buttons=[0]),                          # still held: stripped
             step(buttons=[0, 1], new_buttons=[1]),      # use pressed; attack still stripped
             step(buttons=[0], new_buttons=[0]),         # pressed anew: real attack from here on
             step(buttons=[0])]
    out = convert_steps(steps)
    assert [s.env_action["attack"] for s in out] == [0, 0, 0, 1, 1]
    assert [s.env_action["use"] for s in out] == [0, 0, 1, 0, 0]
    assert [s.json_null for s in out] == [True, True, False, False, False]


def test_attack_not_stuck_when_first_step_has_other_new_buttons():
    out = convert_steps([step(buttons=[0, 1], new_buttons=[0, 1]), step(buttons=[0])])
    assert [s.env_action["attack"] for s in out] == [1, 1]


def test_hotbar_change_sets_hotbar_key_but_does_not_unnull():
    out = convert_steps([step(hotbar=0), step(hotbar=2), step(hotbar=2, keys=["key.keyboard.w"]),
                         step(hotbar=8, keys=["key.keyboard.w"])])
    assert [s.env_action["hotbar.3"] for s in out] == [0, 1, 0, 0]
    assert out[3].env_action["hotbar.9"] == 1 and out[3].env_action["forward"] == 1
    # VPT computes is_null before the hotbar fix: a scroll-only step stays null (and is skipped)
    assert [s.json_null for s in out] == [True, True, False, False]


def test_gui_flag_and_mouse_position_are_kept():
    out = convert_steps([step(gui=True, x=100.0, y=50.0, keys=["key.keyboard.e"])])
    assert out[0].gui_open and out[0].mouse_xy == (100.0, 50.0)


# ---------------------------------------------------------------- frames

def test_cursor_composited_at_scaled_position_and_clipped():
    cursor, alpha = default_cursor()
    frame = np.zeros((360, 640, 3), np.uint8)
    composite_cursor(frame, cursor, alpha, 100, 50)
    region = frame[50:66, 100:116]
    expect = (cursor * alpha).astype(np.uint8)
    np.testing.assert_array_equal(region, expect)
    assert frame.sum() == region.sum()                       # nothing drawn outside the 16×16 box
    edge = np.zeros((360, 640, 3), np.uint8)
    composite_cursor(edge, cursor, alpha, 632, -4)            # clipped at the right and top borders
    np.testing.assert_array_equal(edge[0:12, 632:640], expect[4:16, 0:8])


def test_prepare_frame_bgr_to_rgb_and_resize():
    bgr = np.zeros((360, 640, 3), np.uint8)
    bgr[..., 0] = 255                                         # pure blue in BGR
    rgb = prepare_frame(bgr, 128)
    assert rgb.shape == (128, 128, 3) and rgb.dtype == np.uint8
    assert np.all(rgb[..., 2] == 255) and np.all(rgb[..., :2] == 0)
    expect = cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (128, 128), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(rgb, expect)


def _identity_to_agent(env_action):
    """A stand-in mapping used only where these tests check frames, not actions (actions: see below)."""
    return (1 if env_action["forward"] else 0), 60


def test_reader_streams_kept_steps_with_cursor_on_gui_frames(tmp_path):
    steps = [step(keys=["key.keyboard.w"]), step(), step(keys=["key.keyboard.e"], gui=True, x=200.0, y=100.0),
             step(keys=["key.keyboard.w"])]
    frames = [np.full((360, 640, 3), (0, 0, 40 * (i + 1)), np.uint8) for i in range(4)]
    video, jsonl = write_basalt(tmp_path, "ep", steps, frames)
    reader = BasaltEpisodeReader(video, jsonl, 128, to_agent=_identity_to_agent, skip_agent_null=False)
    out = list(reader)
    assert len(reader) == 3 and len(out) == 3                 # the null step 1 is skipped...
    reds = [int(f[120, 120, 0]) for f, _ in out]              # ...but its frame is read (video stays aligned)
    assert reds == [40, 120, 160]
    # cursor of step 2 at (200,100)*360/720 = (100,50) in 640×360 -> (20, 17.8) in 128×128
    gui = out[1][0]
    plain = prepare_frame(frames[2], 128)
    diff = np.abs(gui.astype(int) - plain.astype(int)).sum(-1)
    ys, xs = np.nonzero(diff)
    assert 17 <= ys.min() <= 19 and 19 <= xs.min() <= 21 and ys.max() <= 24 and xs.max() <= 24   # 16×16 -> ~6×3
    assert np.array_equal(out[0][0], prepare_frame(frames[0], 128))   # non-GUI frames get no cursor


# ---------------------------------------------------------------- bad data

def test_corrupt_json_line_names_file_and_line(tmp_path):
    video, jsonl = write_basalt(tmp_path, "bad", [step(), step(), step()])
    lines = jsonl.read_text().splitlines()
    lines[1] = lines[1][:40]
    jsonl.write_text("\n".join(lines) + "\n")
    with pytest.raises(BadEpisode, match=r"bad\.jsonl:2: corrupt JSON"):
        BasaltEpisodeReader(video, jsonl, 64, to_agent=_identity_to_agent)


def test_wrong_step_fields_name_file_and_line(tmp_path):
    bad = step()
    del bad["mouse"]["dx"]
    video, jsonl = write_basalt(tmp_path, "odd", [step(), step(), bad])
    with pytest.raises(BadEpisode, match=r"odd\.jsonl:3: not a BASALT step"):
        BasaltEpisodeReader(video, jsonl, 64, to_agent=_identity_to_agent)


def test_line_count_mismatch(tmp_path):
    steps = [step(keys=["key.keyboard.w"])] * 4
    video, jsonl = write_basalt(tmp_path, "short", steps, [np.zeros((360, 640, 3), np.uint8)] * 3)
    with pytest.raises(BadEpisode, match=r"4 lines but .*short\.mp4 has 3 frames"):
        BasaltEpisodeReader(video, jsonl, 64, to_agent=_identity_to_agent)


def test_truncated_video(tmp_path):
    video, jsonl = write_basalt(tmp_path, "trunc", [step(keys=["key.keyboard.w"])] * 5, fourcc="mp4v")
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    with pytest.raises(BadEpisode, match=r"trunc\.mp4: cannot open video"):
        BasaltEpisodeReader(video, jsonl, 64, to_agent=_identity_to_agent)


# ---------------------------------------------------------------- env action -> agent action (VPT mapping)

@pytest.fixture
def minerl_actions():
    return pytest.importorskip("common.envs.minerl_actions",
                               reason="common/envs/minerl_actions.py (VPT helper) not in the tree yet")


@pytest.mark.parametrize("kwargs,buttons,camera", [
    (dict(keys=["key.keyboard.w"]), 288, 60),                 # forward
    (dict(buttons=[0]), 4, 60),                               # attack
    (dict(keys=["key.keyboard.1"]), 864, 60),                 # hotbar.1
    (dict(keys=["key.keyboard.e"], dx=100), 8640, 60),        # inventory forces the null camera
    (dict(keys=["key.keyboard.w", "key.keyboard.s"]), 0, 60),  # forward+back cancel
    (dict(dx=1), 0, 60),                                      # 0.15° yaw: inside the centre bin -> agent-null
    (dict(dx=2), 1, 61),                                      # 0.3° yaw: bin 6 (edges ±0.271), camera meta on
    (dict(dy=-70), 1, 0 * 11 + 5),                            # -10.5° pitch clipped to bin 0
    (dict(dx=20, dy=20), 1, 8 * 11 + 8),                      # 3° both: bin 8 (edges 2.317..4.358)
])
def test_agent_indices(minerl_actions, kwargs, buttons, camera):
    env_action, _ = json_action_to_env_action(step(**kwargs))
    assert tuple(int(v) for v in minerl_actions.env_to_agent(env_action)) == (buttons, camera)


def test_agent_null_steps_are_skipped_by_default(minerl_actions, tmp_path):
    steps = [step(keys=["key.keyboard.w"]), step(dx=1), step(keys=["key.keyboard.escape"]), step(buttons=[0])]
    video, jsonl = write_basalt(tmp_path, "nulls", steps)
    strict = BasaltEpisodeReader(video, jsonl, 32, to_agent=minerl_actions.env_to_agent)
    assert [a for _, a in strict] == [{"buttons": 288, "camera": 60}, {"buttons": 4, "camera": 60}]
    loose = BasaltEpisodeReader(video, jsonl, 32, to_agent=minerl_actions.env_to_agent, skip_agent_null=False)
    assert len(loose) == 4      # dx=1 and ESC are not json-null
