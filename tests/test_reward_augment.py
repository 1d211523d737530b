"""Random-shift augmentation: one offset per clip, within the pad, edges replicated; off at pad 0."""
import numpy as np
import pytest
import torch

from reward_service.augment import shift_segments


def test_each_clip_moves_by_one_offset_within_the_pad_and_its_border_repeats_the_edge():
    frames = torch.zeros(7, 12, 12, 3, dtype=torch.uint8)
    frames[:, 6, 5] = 200                       # one marker pixel, the same place in every frame
    frames[:, :, 0] = 50                        # a left edge column, to see the replicated border
    lengths = [3, 4]
    offsets = set()
    rng = np.random.default_rng(0)
    for _ in range(20):
        out = shift_segments(frames, lengths, 2, rng)
        assert out.dtype == torch.uint8 and out.shape == frames.shape
        start = 0
        for length in lengths:
            where = [tuple(np.argwhere(out[t, :, :, 0].numpy() == 200)[0]) for t in range(start, start + length)]
            assert len(set(where)) == 1                              # the whole clip moved together
            dy, dx = where[0][0] - 6, where[0][1] - 5
            assert abs(dy) <= 2 and abs(dx) <= 2
            offsets.add((dy, dx))
            if dx > 0:                                               # moved right: the edge column fills in
                assert (out[start:start + length, :, :dx + 1, 0] == 50).all()
            start += length
    assert len(offsets) > 5                                          # and clips get different offsets


def test_pad_zero_leaves_the_frames_and_bad_lengths_are_refused():
    frames = torch.randint(0, 255, (4, 8, 8, 3), dtype=torch.uint8)
    assert shift_segments(frames, [4], 0, np.random.default_rng(0)) is frames
    with pytest.raises(ValueError, match="do not pack"):
        shift_segments(frames, [3], 2, np.random.default_rng(0))
