"""VP8/WebM clip encoding (decoded back with opencv's FFmpeg) and the clip store's files."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from preference_service.clips import ClipError, ClipStore, encode_webm


def decode_all(data: bytes, tmp_path) -> list[np.ndarray]:
    path = tmp_path / "clip.webm"
    path.write_bytes(data)
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[:, :, ::-1])   # BGR -> RGB
    cap.release()
    return frames


def test_webm_round_trip_keeps_frame_count_size_and_colour(tmp_path):
    frames = np.zeros((12, 48, 64, 3), np.uint8)
    frames[:, :, :32] = (220, 40, 40)        # left half red, right half blue
    frames[:, :, 32:] = (30, 30, 200)
    data = encode_webm(frames, fps=10)
    assert data[:4] == b"\x1a\x45\xdf\xa3" and b"V_VP8" in data    # Matroska/WebM with a VP8 track
    decoded = decode_all(data, tmp_path)
    assert len(decoded) == 12 and decoded[0].shape == (48, 64, 3)
    assert np.abs(decoded[5][:, :32].mean((0, 1)) - (220, 40, 40)).max() < 20
    assert np.abs(decoded[5][:, 32:].mean((0, 1)) - (30, 30, 200)).max() < 20


def test_odd_sides_and_grey_frames_are_padded_and_bad_frames_refused(tmp_path):
    decoded = decode_all(encode_webm(np.full((4, 33, 35, 1), 128, np.uint8), fps=5), tmp_path)
    assert len(decoded) == 4 and decoded[0].shape == (34, 36, 3)
    with pytest.raises(ClipError):
        encode_webm(np.zeros((4, 8, 8, 3), np.float32), fps=5)
    with pytest.raises(ClipError):
        encode_webm(np.zeros((8, 8, 3), np.uint8), fps=5)


def test_clip_store_files(tmp_path):
    store = ClipStore(tmp_path / "clips")
    obs = np.arange(4 * 8 * 8 * 3, dtype=np.uint8).reshape(4, 8, 8, 3)
    obs_name, clip_name, nbytes = store.write("seg1", obs, encode_webm(np.repeat(np.repeat(obs, 4, 1), 4, 2), 10.0))
    np.testing.assert_array_equal(store.read_obs(obs_name), obs)
    assert store.read_clip(clip_name)[:4] == b"\x1a\x45\xdf\xa3"
    assert nbytes == store.disk_bytes() and not list((tmp_path / "clips").glob("*.tmp*"))
    store.delete(obs_name, clip_name)
    assert store.disk_bytes() == 0
    with pytest.raises(ClipError):
        store.read_obs(obs_name)
