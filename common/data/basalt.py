"""BASALT / OpenAI-contractor demonstrations (``.mp4`` + ``.jsonl``, one JSON object per frame) -> agent steps.

Follows VPT's ``data_loader.py`` / ``run_inverse_dynamics_model.py`` (vpt-notes §1.5), step by step:

- keyboard keys -> MineRL buttons with ``KEYBOARD_BUTTON_MAPPING``; mouse buttons 0/1/2 -> attack/use/pickItem;
- camera = (mouse.dy, mouse.dx) × 360/2400 degrees, as floats (VPT stores it in an int64 array and so truncates
  every |move| < 6.67 mouse units to 0 — openai/Video-Pre-Training#54; we do not);
- attack-stuck fix: if step 0's ``newButtons == [0]`` the attack button is stripped until a later step presses it anew;
- hotbar fix: a change of ``hotbar`` sets ``hotbar.<n+1>`` (after the null test, exactly as VPT);
- json-level null actions are skipped (their frame is still read so the video stays in step); optionally also
  steps that are null in agent space (the BASALT baseline's ``check_if_null``);
- on GUI frames the cursor is alpha-composited at (mouse.x, mouse.y) × frame_height/720;
- BGR -> RGB, resize with INTER_LINEAR to the model size (128×128 for VPT).

Bad files raise :class:`BadEpisode` naming the file and, where there is one, the line.
No torch here: this module runs in decoding worker processes.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

CAMERA_SCALER = 360.0 / 2400.0       # degrees per mouse unit (VPT)
MINEREC_ORIGINAL_HEIGHT_PX = 720     # recordings were made at 720p; mouse.x/y are in those pixels

KEYBOARD_BUTTON_MAPPING = {
    "key.keyboard.escape": "ESC",
    "key.keyboard.s": "back",
    "key.keyboard.q": "drop",
    "key.keyboard.w": "forward",
    **{f"key.keyboard.{i}": f"hotbar.{i}" for i in range(1, 10)},
    "key.keyboard.e": "inventory",
    "key.keyboard.space": "jump",
    "key.keyboard.a": "left",
    "key.keyboard.d": "right",
    "key.keyboard.left.shift": "sneak",
    "key.keyboard.left.control": "sprint",
    "key.keyboard.f": "swapHands",
}
MOUSE_BUTTON_MAPPING = {0: "attack", 1: "use", 2: "pickItem"}

# The 20 buttons of the agent's action space (VPT lib/actions.py Buttons.ALL); ESC/swapHands/pickItem are not in it.
AGENT_BUTTONS = ("attack", "back", "forward", "jump", "left", "right", "sneak", "sprint", "use", "drop",
                 "inventory", *(f"hotbar.{i}" for i in range(1, 10)))

ENV_BUTTONS = ("ESC", "back", "drop", "forward", *(f"hotbar.{i}" for i in range(1, 10)), "inventory", "jump",
               "left", "right", "sneak", "sprint", "swapHands", "attack", "use", "pickItem")


class BadEpisode(ValueError):
    """A demonstration file that cannot be used; the message names the file (and line)."""


def noop_action() -> dict:
    """MineRL env-format null action: every button 0, camera [pitch, yaw] = [0., 0.] (float, unlike VPT)."""
    action = {name: 0 for name in ENV_BUTTONS}
    action["camera"] = np.zeros(2, dtype=np.float32)
    return action


def json_action_to_env_action(step: dict) -> tuple[dict, bool]:
    """One jsonl step -> (MineRL env action, is_null), VPT's ``json_action_to_env_action`` without the int bug."""
    action = noop_action()
    is_null = True
    for key in step["keyboard"]["keys"]:
        if key in KEYBOARD_BUTTON_MAPPING:
            action[KEYBOARD_BUTTON_MAPPING[key]] = 1
            is_null = False
    mouse = step["mouse"]
    action["camera"][0] = mouse["dy"] * CAMERA_SCALER   # pitch
    action["camera"][1] = mouse["dx"] * CAMERA_SCALER   # yaw
    if mouse["dx"] != 0 or mouse["dy"] != 0:
        is_null = False
    for button, name in MOUSE_BUTTON_MAPPING.items():
        if button in mouse["buttons"]:
            action[name] = 1
            is_null = False
    return action, is_null


@dataclass
class StepAction:
    env_action: dict      # MineRL env-format action (after the attack-stuck and hotbar fixes)
    json_null: bool       # null at json level (VPT's filter)
    gui_open: bool
    mouse_xy: tuple[float, float]


def convert_steps(steps: list[dict]) -> list[StepAction]:
    """All of one episode's jsonl steps -> env actions with VPT's attack-stuck and hotbar fixes (in order)."""
    out = []
    attack_is_stuck = False
    last_hotbar = 0
    for i, step in enumerate(steps):
        mouse = step["mouse"]
        if i == 0:
            if mouse.get("newButtons") == [0]:
                attack_is_stuck = True
        elif attack_is_stuck and 0 in mouse.get("newButtons", []):
            attack_is_stuck = False
        if attack_is_stuck:
            mouse = dict(mouse, buttons=[b for b in mouse["buttons"] if b != 0])
            step = dict(step, mouse=mouse)
        action, is_null = json_action_to_env_action(step)
        current_hotbar = step.get("hotbar", last_hotbar)
        if current_hotbar != last_hotbar:
            action[f"hotbar.{current_hotbar + 1}"] = 1
        last_hotbar = current_hotbar
        out.append(StepAction(action, is_null, bool(step.get("isGuiOpen", False)),
                              (float(mouse.get("x", 0.0)), float(mouse.get("y", 0.0)))))
    return out


def _check_step(step, path: Path, line_no: int) -> None:
    """The fields the conversion reads must be there with the right types."""
    try:
        keys = step["keyboard"]["keys"]
        mouse = step["mouse"]
        ok = (isinstance(keys, list) and all(isinstance(k, str) for k in keys)
              and isinstance(mouse["buttons"], list)
              and all(isinstance(mouse[k], (int, float)) and not isinstance(mouse[k], bool) for k in ("dx", "dy"))
              and np.isfinite(mouse["dx"]) and np.isfinite(mouse["dy"])
              and isinstance(step.get("hotbar", 0), int) and 0 <= step.get("hotbar", 0) <= 8)
    except (KeyError, TypeError):
        ok = False
    if not ok:
        raise BadEpisode(f"{path}:{line_no}: not a BASALT step (needs keyboard.keys, mouse.dx/dy/buttons, "
                         f"hotbar 0-8)")


def read_jsonl(path: Path, check: Callable[[object, Path, int], None] | None = None) -> list:
    """Parse every line; a bad line raises BadEpisode('<file>:<line>: ...'). Blank trailing lines are ignored."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BadEpisode(f"{path}: cannot read ({exc})") from None
    lines = text.split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    out = []
    for i, line in enumerate(lines, start=1):
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise BadEpisode(f"{path}:{i}: corrupt JSON line ({exc.msg} at column {exc.colno})") from None
        if check is not None:
            check(obj, path, i)
        out.append(obj)
    if not out:
        raise BadEpisode(f"{path}: no steps")
    return out


def default_cursor() -> tuple[np.ndarray, np.ndarray]:
    """A 16×16 white arrow (BGR, alpha in [0,1] as [16,16,1]) standing in for VPT's mouse_cursor_white_16x16.png."""
    alpha = np.zeros((16, 16), np.float32)
    arrow = np.array([[0, 0], [0, 13], [3, 10], [6, 15], [8, 14], [5, 9], [10, 9]], np.int32)  # (x, y) tip at 0,0
    cv2.fillPoly(alpha, [arrow], 1.0)
    image = np.full((16, 16, 3), 255, np.uint8)
    edge = cv2.polylines(np.zeros((16, 16), np.uint8), [arrow], True, 1) > 0
    image[edge] = 40   # dark outline, as cursors have
    return image, alpha[:, :, None]


def load_cursor(png: str | Path | None) -> tuple[np.ndarray, np.ndarray]:
    """VPT's way: imread UNCHANGED, crop 16×16, alpha/255. ``None``/"" gives :func:`default_cursor`."""
    if not png:
        return default_cursor()
    image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 3 or image.shape[2] != 4:
        raise ValueError(f"cursor {png}: expected an RGBA PNG")
    image = image[:16, :16, :]
    return np.ascontiguousarray(image[:, :, :3]), image[:, :, 3:] / 255.0


def composite_cursor(frame_bgr: np.ndarray, cursor_bgr: np.ndarray, alpha: np.ndarray, x: int, y: int) -> None:
    """Alpha-blend the cursor with its top-left corner at (x, y), clipped at every border (in place)."""
    h, w = frame_bgr.shape[:2]
    ch, cw = cursor_bgr.shape[:2]
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + cw, w), min(y + ch, h)
    if x1 <= x0 or y1 <= y0:
        return
    cur = cursor_bgr[y0 - y:y1 - y, x0 - x:x1 - x]
    a = alpha[y0 - y:y1 - y, x0 - x:x1 - x]
    region = frame_bgr[y0:y1, x0:x1]
    frame_bgr[y0:y1, x0:x1] = (region * (1 - a) + cur * a).astype(np.uint8)


def prepare_frame(frame_bgr: np.ndarray, size: int, cursor_xy: tuple[float, float] | None = None,
                  cursor: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Cursor (GUI frames), BGR->RGB, INTER_LINEAR resize to size×size -> uint8 RGB [size,size,3]."""
    if cursor_xy is not None:
        scale = frame_bgr.shape[0] / MINEREC_ORIGINAL_HEIGHT_PX
        frame_bgr = frame_bgr.copy()
        composite_cursor(frame_bgr, *(cursor or default_cursor()), int(cursor_xy[0] * scale),
                         int(cursor_xy[1] * scale))
    rgb = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2RGB)
    if rgb.shape[:2] != (size, size):
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(rgb, dtype=np.uint8)


def open_video(path: Path) -> tuple[cv2.VideoCapture, int]:
    """Open an mp4; a file OpenCV cannot open (e.g. truncated, moov atom lost) raises BadEpisode."""
    if not Path(path).is_file():
        raise BadEpisode(f"{path}: video missing")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise BadEpisode(f"{path}: cannot open video (truncated or not an mp4?)")
    return cap, int(cap.get(cv2.CAP_PROP_FRAME_COUNT))


def iter_video_frames(cap: cv2.VideoCapture, path: Path, n_expected: int) -> Iterator[np.ndarray]:
    """Yield exactly n_expected BGR frames; a video that ends early raises BadEpisode naming the frame."""
    try:
        for i in range(n_expected):
            ok, frame = cap.read()
            if not ok:
                raise BadEpisode(f"{path}: video ends at frame {i}, but the jsonl has {n_expected} lines "
                                 f"(truncated video?)")
            yield frame
    finally:
        cap.release()


def agent_null(env_action: dict, camera_index: int, camera_null_index: int) -> bool:
    """Null in agent space (BASALT baseline's check_if_null): no agent button, camera in the centre bin."""
    return not any(env_action[b] for b in AGENT_BUTTONS) and camera_index == camera_null_index


class BasaltEpisodeReader:
    """Checks one episode up front (every jsonl line, the video opens, frame count == line count), then streams
    its kept steps as (frame uint8 RGB [S,S,3], {"buttons": idx, "camera": idx})."""

    heads = ("buttons", "camera")

    def __init__(self, video: Path, jsonl: Path, size: int = 128, *, to_agent: Callable[[dict], tuple[int, int]],
                 camera_null_index: int = 60, skip_null: bool = True, skip_agent_null: bool = True,
                 cursor: tuple[np.ndarray, np.ndarray] | None = None):
        self.video, self.jsonl, self.size = Path(video), Path(jsonl), size
        self.steps = convert_steps(read_jsonl(self.jsonl, _check_step))
        cap, n_frames = open_video(self.video)
        cap.release()
        if n_frames != len(self.steps):
            raise BadEpisode(f"{self.jsonl}: {len(self.steps)} lines but {self.video} has {n_frames} frames")
        self.to_agent, self.camera_null_index = to_agent, camera_null_index
        self.skip_null, self.skip_agent_null = skip_null, skip_agent_null
        self.cursor = cursor or default_cursor()
        self.agent_actions = [to_agent(s.env_action) for s in self.steps]
        self.keep = [not (skip_null and s.json_null)
                     and not (skip_agent_null and agent_null(s.env_action, cam, camera_null_index))
                     for s, (_, cam) in zip(self.steps, self.agent_actions)]

    def __len__(self) -> int:
        return sum(self.keep)

    def __iter__(self) -> Iterator[tuple[np.ndarray, dict[str, int]]]:
        cap, _ = open_video(self.video)
        for frame, step, (buttons, camera), keep in zip(iter_video_frames(cap, self.video, len(self.steps)),
                                                        self.steps, self.agent_actions, self.keep):
            if not keep:
                continue   # the frame was read anyway, so video and jsonl stay aligned
            yield (prepare_frame(frame, self.size, step.mouse_xy if step.gui_open else None, self.cursor),
                   {"buttons": int(buttons), "camera": int(camera)})
