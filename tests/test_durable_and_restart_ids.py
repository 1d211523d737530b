"""Durable writes reach the disk (fsync of file and folder) for clips and published versions, and a restarted
actor's segment ids never repeat the previous process's (issue 15)."""
from __future__ import annotations

import os

import numpy as np

from common import fsutil
from common.config import Config
from common.envs import make_env
from common.models.factory import make_policy


def _count_fsyncs(monkeypatch) -> list[int]:
    calls: list[int] = []
    real = os.fsync
    monkeypatch.setattr(fsutil.os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    return calls


def test_clip_files_are_fsynced_with_their_folder(tmp_path, monkeypatch):
    from preference_service.clips import ClipStore, encode_webm
    calls = _count_fsyncs(monkeypatch)
    store = ClipStore(tmp_path / "clips")
    frames = np.zeros((3, 16, 16, 3), np.uint8)
    obs_name, clip_name, _ = store.write("s1", frames, encode_webm(frames, 10.0))
    assert len(calls) == 4                       # the .webm and the .obs.npz, each file then the folder
    assert np.array_equal(store.read_obs(obs_name), frames)
    assert sorted(p.name for p in (tmp_path / "clips").iterdir()) == sorted([obs_name, clip_name])


def test_learner_published_version_is_fsynced(tmp_path, monkeypatch):
    from learner.service import PUBLISHED_FILE, _read_published, _write_published
    calls = _count_fsyncs(monkeypatch)
    _write_published(tmp_path, 12)
    assert _read_published(tmp_path) == 12 and len(calls) == 2
    assert [p.name for p in tmp_path.iterdir()] == [PUBLISHED_FILE]


def test_a_restarted_actor_makes_new_segment_ids():
    from actors.core import RolloutCore
    cfg = Config()

    def first_segment_ids() -> list[str]:
        env = make_env(cfg.env, seed=1)
        policy = make_policy(cfg.policy, env.action_space).eval()
        core = RolloutCore([env], policy, "actor-0", chunk_len=8, segment_len=4, segment_every=4, seed=1)
        ids: list[str] = []
        while len(ids) < 2:
            ids += [s.segment_id for s in core.collect_chunk()[1]]
        env.close()
        return ids
    before, after = first_segment_ids(), first_segment_ids()   # the same actor id, seed and steps
    assert not set(before) & set(after)
