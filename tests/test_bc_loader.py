"""The BC sequence loader: episodes from videos, seeded split, lanes of sequences with first flags, bad files.

Episodes are written with real OpenCV videos (lossless FFV1) whose pixels encode (episode, step), so the
tests can check that every step arrives exactly once, in order, in the right lane, with the right action.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.data.crafter_demos import write_episode
from common.data.loader import (EpisodeFiles, ReaderSpec, SequenceLoader, assign_lanes, detect_format,
                                find_episodes, split_episodes)

SIZE = 16


def coded_frames(episode: int, n: int) -> np.ndarray:
    """Frames whose pixels say which episode and step they are (R = episode, G = step % 256, B = step // 256)."""
    frames = np.zeros((n, SIZE, SIZE, 3), np.uint8)
    frames[..., 0] = episode * 10
    frames[..., 1] = (np.arange(n) % 256)[:, None, None]
    frames[..., 2] = (np.arange(n) // 256)[:, None, None]
    return frames


def make_crafter_demos(folder: Path, lengths: list[int]) -> dict[str, tuple[int, int]]:
    """Episodes ep00.. of the given lengths; action at step t = (episode + t) % 17. Returns id -> (index, length)."""
    out = {}
    for e, n in enumerate(lengths):
        write_episode(folder / f"ep{e:02d}", coded_frames(e, n), [(e + t) % 17 for t in range(n)])
        out[f"ep{e:02d}"] = (e, n)
    return out


def decode(frame) -> tuple[int, int]:
    return int(frame[0, 0, 0]) // 10, int(frame[0, 0, 1]) + 256 * int(frame[0, 0, 2])


def collect(loader) -> tuple[list[list[tuple]], list[str], int]:
    """Per lane: the list of (episode, step, action, first) of valid steps; all finished ids; batch count."""
    lanes = [[] for _ in range(loader.batch_size)]
    finished, batches = [], 0
    for batch in loader:
        batches += 1
        assert batch.frames_bthwc.shape[1:] == (loader.seq_len, SIZE, SIZE, 3)
        assert batch.frames_bthwc.dtype == np.uint8 and batch.first_bt.dtype == bool
        for b in range(loader.batch_size):
            for t in range(loader.seq_len):
                if batch.mask_bt[b, t]:
                    e, s = decode(batch.frames_bthwc[b, t])
                    lanes[b].append((e, s, int(batch.actions["action"][b, t]), bool(batch.first_bt[b, t])))
                else:
                    assert not batch.first_bt[b, t] and not batch.frames_bthwc[b, t].any()
        finished += batch.finished
    return lanes, finished, batches


SPEC = ReaderSpec(format="crafter", size=SIZE, n_actions=17)


def check_lanes(lanes, truth, loader):
    seen = set()
    for b, steps in enumerate(lanes):
        expected = []
        for ep in loader.lanes[b]:
            e, n = truth[ep.episode_id]
            expected += [(e, t, (e + t) % 17, t == 0) for t in range(n)]
            seen.add(ep.episode_id)
        assert steps == expected     # every step of the lane's episodes, once, in order, first flag at t=0
    assert seen == set(truth)


def test_find_episodes_groups_vpt_sessions_and_warns_on_orphans(tmp_path):
    for name in ["cheeky-cornflower-setter-02e496ce4abb-20220421-093000",
                 "cheeky-cornflower-setter-02e496ce4abb-20220421-092639",
                 "other-player-0123456789ab-20220421-100000", "plain"]:
        write_episode(tmp_path / "sub" / name, coded_frames(0, 2), [0, 1])
    (tmp_path / "sub" / "lonely.mp4").write_bytes(b"")
    (tmp_path / "sub" / "notes.jsonl").write_text("{}\n")
    episodes, warnings = find_episodes(tmp_path)
    ids = [e.episode_id for e in episodes]
    assert ids == ["sub/cheeky-cornflower-setter-02e496ce4abb", "sub/other-player-0123456789ab", "sub/plain"]
    first = episodes[0].recordings
    assert [v.stem[-6:] for v, _ in first] == ["092639", "093000"]      # in time order
    assert len(warnings) == 2 and any("lonely.mp4" in w for w in warnings) and any("notes" in w for w in warnings)


def test_split_is_seeded_disjoint_and_80_20():
    eps = [EpisodeFiles(f"e{i}", ()) for i in range(10)]
    train, val = split_episodes(eps, 0.2, seed=3)
    assert len(val) == 2 and len(train) == 8
    assert {e.episode_id for e in train} | {e.episode_id for e in val} == {e.episode_id for e in eps}
    assert not {e.episode_id for e in train} & {e.episode_id for e in val}
    assert split_episodes(eps, 0.2, seed=3) == (train, val)
    others = {tuple(e.episode_id for e in split_episodes(eps, 0.2, seed=s)[1]) for s in range(6)}
    assert len(others) > 1                                              # the seed matters
    assert len(split_episodes(eps[:2], 0.2, seed=0)[1]) == 1            # tiny sets still get a validation episode


def test_assign_lanes_balances_steps(tmp_path):
    truth = make_crafter_demos(tmp_path, [40, 5, 5, 5, 5, 30, 10])
    episodes, _ = find_episodes(tmp_path)
    lanes = assign_lanes(episodes, 3, seed=0)
    totals = sorted(sum(truth[e.episode_id][1] for e in lane) for lane in lanes)
    assert totals == [30, 30, 40]
    assert sorted(e.episode_id for lane in lanes for e in lane) == sorted(truth)


@pytest.mark.parametrize("workers,kind", [(0, "thread"), (2, "thread"), (2, "process")])
def test_lanes_deliver_every_step_in_order_with_first_flags(tmp_path, workers, kind):
    truth = make_crafter_demos(tmp_path, [23, 7, 15, 9, 30])
    episodes, _ = find_episodes(tmp_path)
    loader = SequenceLoader(episodes, SPEC, batch_size=3, seq_len=8, num_workers=workers, worker_kind=kind,
                            prefetch=2, seed=1)
    lanes, finished, batches = collect(loader)
    check_lanes(lanes, truth, loader)
    assert sorted(finished) == sorted(truth)
    assert loader.stats["steps"] == sum(n for _, n in truth.values())
    assert loader.stats["episodes_finished"] == 5 and loader.stats["episodes_skipped"] == 0
    longest_lane = max(sum(truth[e.episode_id][1] for e in lane) for lane in loader.lanes)
    assert batches == -(-longest_lane // 8)


def test_same_batches_whatever_the_workers(tmp_path):
    make_crafter_demos(tmp_path, [12, 19, 5, 8])
    episodes, _ = find_episodes(tmp_path)
    runs = []
    for workers, kind in [(0, "thread"), (2, "process")]:
        with SequenceLoader(episodes, SPEC, 2, 6, num_workers=workers, worker_kind=kind, seed=4) as loader:
            runs.append([(b.frames_bthwc.copy(), b.first_bt.copy(), b.actions["action"].copy()) for b in loader])
    assert len(runs[0]) == len(runs[1])
    for (f0, first0, a0), (f1, first1, a1) in zip(*runs):
        assert np.array_equal(f0, f1) and np.array_equal(first0, first1) and np.array_equal(a0, a1)


def test_exclude_skips_finished_episodes(tmp_path):
    make_crafter_demos(tmp_path, [5, 6, 7])
    episodes, _ = find_episodes(tmp_path)
    loader = SequenceLoader(episodes, SPEC, 2, 4, num_workers=0, exclude={"ep01"})
    lanes, finished, _ = collect(loader)
    assert sorted(finished) == ["ep00", "ep02"]
    assert {e for lane in lanes for e, *_ in lane} == {0, 2}


def test_bad_episodes_are_named_skipped_counted_and_the_rest_used(tmp_path, caplog):
    make_crafter_demos(tmp_path, [9, 11, 4, 6, 8, 5])
    # ep01: corrupt JSON on line 3; ep02: one line too many; ep03: truncated video; ep04: action out of range
    lines = (tmp_path / "ep01.jsonl").read_text().splitlines()
    lines[2] = '{"action": 3'
    (tmp_path / "ep01.jsonl").write_text("\n".join(lines) + "\n")
    with open(tmp_path / "ep02.jsonl", "a") as fh:
        fh.write(json.dumps({"action": 1}) + "\n")
    video = tmp_path / "ep03.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    lines = (tmp_path / "ep04.jsonl").read_text().splitlines()
    lines[4] = json.dumps({"action": 17})
    (tmp_path / "ep04.jsonl").write_text("\n".join(lines) + "\n")
    episodes, _ = find_episodes(tmp_path)
    loader = SequenceLoader(episodes, SPEC, 2, 4, num_workers=1, worker_kind="process")
    lanes, finished, _ = collect(loader)
    assert sorted(finished) == ["ep00", "ep05"]
    assert loader.stats["episodes_skipped"] == 4 and loader.stats["steps"] == 9 + 5
    text = "\n".join(loader.messages)
    assert "ep01.jsonl:3: corrupt JSON" in text
    assert "ep02.jsonl: 5 lines but" in text and "ep02.mp4 has 4 frames" in text
    assert "ep03.mp4: cannot open video" in text
    assert "ep04.jsonl:5: expected {\"action\": k}" in text
    assert "ep01.jsonl:3" in caplog.text                                   # also logged as a warning
    good = [(e, s) for lane in lanes for e, s, *_ in lane]
    assert sorted(good) == [(0, t) for t in range(9)] + [(5, t) for t in range(5)]


def test_detect_format(tmp_path):
    make_crafter_demos(tmp_path / "c", [3])
    assert detect_format(find_episodes(tmp_path / "c")[0]) == "crafter"
    from tests.test_basalt_loader import step, write_basalt
    write_basalt(tmp_path / "b", "x", [step(), step()])
    assert detect_format(find_episodes(tmp_path / "b")[0]) == "basalt"


def test_basalt_episodes_through_the_loader(tmp_path):
    pytest.importorskip("common.envs.minerl_actions")
    from tests.test_basalt_loader import step, write_basalt
    w, attack = ["key.keyboard.w"], [0]
    write_basalt(tmp_path, "a-0123456789ab-20220101-000000", [step(keys=w), step(), step(buttons=attack)])
    write_basalt(tmp_path, "b-0123456789ab-20220101-000000", [step(dx=40), step(keys=w, dy=-20)])
    episodes, _ = find_episodes(tmp_path)
    spec = ReaderSpec(format="basalt", size=32)
    with SequenceLoader(episodes, spec, 1, 8, num_workers=0) as loader:
        (batch,) = list(loader)
    # a: forward, (null: skipped), attack; b: 6° yaw, forward + -3° pitch (camera = pitch_bin * 11 + yaw_bin)
    expected = {"a": ([288, 4], [60, 60]), "b": ([1, 289], [5 * 11 + 9, 2 * 11 + 5])}
    order = [ep.episode_id[0] for ep in loader.lanes[0]]
    assert batch.frames_bthwc.shape == (1, 8, 32, 32, 3)
    assert batch.mask_bt[0].tolist() == [True] * 4 + [False] * 4        # the null step is skipped
    assert batch.first_bt[0, :4].tolist() == [True, False, True, False]
    assert batch.actions["buttons"][0, :4].tolist() == expected[order[0]][0] + expected[order[1]][0]
    assert batch.actions["camera"][0, :4].tolist() == expected[order[0]][1] + expected[order[1]][1]
