"""MineRL <-> VPT agent actions: OpenAI's ActionTransformer (mu-law camera) + CameraHierarchicalMapping.

    env_to_agent(minerl_action) -> (buttons_index, camera_index)    # camera = [pitch, yaw] degrees
    agent_to_env(buttons_index, camera_index) -> minerl_action      # 20 button keys + "camera"

Semantics exactly as VPT's ``lib/actions.py`` / ``lib/action_mapping.py`` (vpt-notes §1.4):

* camera: clip to ±10°, mu-law (mu 10), 11 bins of size 2 (``np.round``, i.e. half to even); camera index =
  pitch_bin·11 + yaw_bin; the null camera is 60;
* buttons: joint index over the groups hotbar(10) × fore_back(3) × left_right(3) × sprint_sneak(3) × use ×
  drop × attack × jump × camera-meta(2) = 8640, plus "inventory" = 8640.  Within a group the later button
  wins; forward+back (left+right) together mean neither; camera-meta is on iff the camera bin ≠ (5,5);
  inventory overrides everything and forces the null camera;
* back to the env: a joint index whose camera-meta is off yields the null camera (0°, 0°); "inventory"
  passes the camera bin through (as OpenAI's ``to_factored`` does).

Scalars in, scalars out (python ints, camera as a float64 array of 2); arrays of N indices (or an action dict
whose values carry a leading batch axis of N) give batched results.
"""
from __future__ import annotations

import itertools

import numpy as np

BUTTONS_ALL = ["attack", "back", "forward", "jump", "left", "right", "sneak", "sprint", "use", "drop",
               "inventory"] + [f"hotbar.{i}" for i in range(1, 10)]
BUTTON_GROUPS = {
    "hotbar": ["none"] + [f"hotbar.{i}" for i in range(1, 10)],
    "fore_back": ["none", "forward", "back"],
    "left_right": ["none", "left", "right"],
    "sprint_sneak": ["none", "sprint", "sneak"],
    "use": ["none", "use"],
    "drop": ["none", "drop"],
    "attack": ["none", "attack"],
    "jump": ["none", "jump"],
    "camera": ["none", "camera"],
}
N_CAMERA_BINS = 11
CAMERA_NULL_BIN = N_CAMERA_BINS // 2                     # 5
CAMERA_NULL_INDEX = CAMERA_NULL_BIN * N_CAMERA_BINS + CAMERA_NULL_BIN  # 60
CAMERA_MAXVAL, CAMERA_BINSIZE, CAMERA_MU = 10, 2, 10
COMBINATIONS = list(itertools.product(*BUTTON_GROUPS.values())) + ["inventory"]
N_BUTTONS = len(COMBINATIONS)                            # 8641
N_CAMERA = N_CAMERA_BINS * N_CAMERA_BINS                 # 121
INVENTORY_INDEX = N_BUTTONS - 1                          # 8640
COMBINATION_TO_INDEX = {comb: i for i, comb in enumerate(COMBINATIONS)}
_GROUP_SIZES = [len(v) for v in BUTTON_GROUPS.values()]


def _tables():
    factored = np.zeros((N_BUTTONS, len(BUTTONS_ALL)), dtype=np.int64)
    camera_off = np.zeros(N_BUTTONS, dtype=bool)
    for idx, comb in enumerate(COMBINATIONS):
        if comb == "inventory":
            factored[idx, BUTTONS_ALL.index("inventory")] = 1
            continue
        for choice in comb[:-1]:
            if choice != "none":
                factored[idx, BUTTONS_ALL.index(choice)] = 1
        camera_off[idx] = comb[-1] != "camera"
    return factored, camera_off


BUTTON_INDEX_TO_FACTORED, BUTTON_INDEX_CAMERA_OFF = _tables()


def discretize_camera(xy) -> np.ndarray:
    """Degrees -> bins 0..10 (mu-law), elementwise."""
    xy = np.clip(np.asarray(xy, dtype=np.float64), -CAMERA_MAXVAL, CAMERA_MAXVAL) / CAMERA_MAXVAL
    v = np.sign(xy) * (np.log(1.0 + CAMERA_MU * np.abs(xy)) / np.log(1.0 + CAMERA_MU)) * CAMERA_MAXVAL
    return np.round((v + CAMERA_MAXVAL) / CAMERA_BINSIZE).astype(np.int64)


def undiscretize_camera(bins) -> np.ndarray:
    """Bins 0..10 -> degrees (bin centres), elementwise."""
    xy = (np.asarray(bins) * CAMERA_BINSIZE - CAMERA_MAXVAL) / CAMERA_MAXVAL
    return np.sign(xy) * (1.0 / CAMERA_MU) * ((1.0 + CAMERA_MU) ** np.abs(xy) - 1.0) * CAMERA_MAXVAL


def _group_choice(buttons_nb: np.ndarray, group: list[str]) -> np.ndarray:
    """Index (0 = none) of the chosen option of a mutually exclusive group; the later button wins."""
    cols = [BUTTONS_ALL.index(b) for b in group[1:]]
    pressed = buttons_nb[:, cols] != 0
    if group[1:] in (["forward", "back"], ["left", "right"]):
        pressed[pressed.all(axis=1)] = False
    choice = np.zeros(len(buttons_nb), dtype=np.int64)
    for k in range(pressed.shape[1]):
        choice[pressed[:, k]] = k + 1
    return choice


def factored_to_indices(buttons_nb: np.ndarray, camera_bins_n2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,20) button vector + (N,2) camera bins -> (N,) joint button index, (N,) camera index."""
    buttons_nb = np.asarray(buttons_nb)
    camera_bins_n2 = np.asarray(camera_bins_n2, dtype=np.int64)
    groups = [g for name, g in BUTTON_GROUPS.items() if name != "camera"]
    choices = [_group_choice(buttons_nb, g) for g in groups]
    camera_on = ~np.all(camera_bins_n2 == CAMERA_NULL_BIN, axis=1)
    choices.append(camera_on.astype(np.int64))
    joint = np.zeros(len(buttons_nb), dtype=np.int64)
    for choice, size in zip(choices, _GROUP_SIZES):
        joint = joint * size + choice
    camera = camera_bins_n2[:, 0] * N_CAMERA_BINS + camera_bins_n2[:, 1]
    inventory = buttons_nb[:, BUTTONS_ALL.index("inventory")] == 1
    joint[inventory] = INVENTORY_INDEX
    camera[inventory] = CAMERA_NULL_INDEX
    return joint, camera


def indices_to_factored(buttons_n, camera_n) -> tuple[np.ndarray, np.ndarray]:
    """(N,) joint indices -> (N,20) button vector, (N,2) camera bins (null when the camera-meta is off)."""
    buttons_n = np.asarray(buttons_n, dtype=np.int64)
    camera_n = np.asarray(camera_n, dtype=np.int64)
    if buttons_n.min(initial=0) < 0 or buttons_n.max(initial=0) >= N_BUTTONS:
        raise ValueError(f"buttons index out of range 0..{N_BUTTONS - 1}: {buttons_n}")
    if camera_n.min(initial=0) < 0 or camera_n.max(initial=0) >= N_CAMERA:
        raise ValueError(f"camera index out of range 0..{N_CAMERA - 1}: {camera_n}")
    buttons = BUTTON_INDEX_TO_FACTORED[buttons_n]
    camera = np.stack([camera_n // N_CAMERA_BINS, camera_n % N_CAMERA_BINS], axis=-1)
    camera[BUTTON_INDEX_CAMERA_OFF[buttons_n]] = CAMERA_NULL_BIN
    return buttons, camera


def env_to_agent(action: dict):
    """MineRL action dict -> (buttons_index, camera_index); missing buttons count as not pressed."""
    if "camera" not in action:
        raise KeyError("MineRL action has no 'camera' entry ([pitch, yaw] degrees)")
    camera = np.asarray(action["camera"], dtype=np.float64)
    batched = camera.ndim == 2
    camera_n2 = camera if batched else camera.reshape(1, 2)
    n = camera_n2.shape[0]
    buttons = np.stack([np.broadcast_to(np.asarray(action.get(k, 0)), (n,)) if batched
                        else np.asarray(action.get(k, 0)).reshape(1) for k in BUTTONS_ALL], axis=-1)
    joint, cam = factored_to_indices(buttons, discretize_camera(camera_n2))
    if batched:
        return joint, cam
    return int(joint[0]), int(cam[0])


def agent_to_env(buttons_index, camera_index) -> dict:
    """(buttons_index, camera_index) -> MineRL action dict (20 buttons + camera [pitch, yaw] degrees)."""
    batched = np.ndim(buttons_index) > 0
    buttons, camera_bins = indices_to_factored(np.reshape(buttons_index, -1), np.reshape(camera_index, -1))
    degrees = undiscretize_camera(camera_bins)
    if batched:
        out = {name: buttons[:, i] for i, name in enumerate(BUTTONS_ALL)}
        out["camera"] = degrees
        return out
    out = {name: int(buttons[0, i]) for i, name in enumerate(BUTTONS_ALL)}
    out["camera"] = degrees[0]
    return out


def null_agent_action() -> tuple[int, int]:
    """The no-op in agent space: no buttons, null camera."""
    return 0, CAMERA_NULL_INDEX
