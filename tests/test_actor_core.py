"""The actor's pure core on real Crafter: where labelling segments start."""
from __future__ import annotations

import numpy as np
import pytest

from actors.core import RolloutCore, RolloutInterrupted
from common.config import Config
from common.envs.pool import make_envs
from common.models.factory import make_policy


def _core(chunk_len: int, workers: int = 0, **segments) -> RolloutCore:
    """Two real Crafter envs (here, or in ``workers`` worker processes) and a tiny policy."""
    cfg = Config()
    cfg.policy.hidsize, cfg.policy.cnn_outsize, cfg.policy.heads, cfg.policy.memory_len = 32, 32, 2, 8
    cfg.policy.impala_chans, cfg.policy.space_to_depth = [4, 4, 4], 2
    envs = make_envs(cfg.env, [0, 1], workers)
    policy = make_policy(cfg.policy, envs.action_space).eval()
    return RolloutCore(envs, policy, "actor-0", chunk_len=chunk_len, segment_len=8, seed=3,
                       **({"segment_every": 32} | segments))


@pytest.mark.parametrize("workers", [0, 2], ids=["envs_here", "env_workers"])
def test_segments_start_anywhere_in_an_episode_at_the_configured_mean_rate(workers):
    """Segment starts are drawn at random gaps: over 512 steps of 2 envs with segment_every=32 they are not
    tied to multiples of 32 after a reset, and they come at about one per 32 steps per env. Envs stepped in
    worker processes give the same: their viewing frames come back with the steps."""
    core = _core(chunk_len=64, workers=workers)
    starts = []
    for _ in range(8):
        chunks, segments = core.collect_chunk()
        starts += [s.start_step for s in segments]
        assert all(s.obs_thwc.shape[0] == 8 and s.view_thwc.shape == (8, 256, 256, 3) for s in segments)
        assert [c.obs_thwc.shape for c in chunks] == [(64, 64, 64, 5)] * 2     # RGB + env.event_memory's 2
    assert core.episodes.returns and len(core.episodes.returns) == len(core.episodes.lengths)   # ends reset
    core.envs.close()
    steps_per_env = 8 * 64
    # about steps/segment_every segments per env, less those cut by an episode end
    assert 0.5 * 2 * steps_per_env / 32 <= len(starts) <= 1.2 * 2 * steps_per_env / 32, len(starts)
    offsets = {s % 32 for s in starts}
    assert len(offsets) > 10, sorted(offsets)            # old rule: every start a multiple of 32
    assert np.mean([s > 0 for s in starts]) > 0.8         # not only at episode starts


def test_each_envs_first_segments_come_at_their_own_rate_then_the_steady_one():
    """actor.first_segments: the labels a reward warm-up waits for, sooner. Each env's first 3 segments start
    back to back (a mean gap of one segment length), then the next waits for a steady gap of 10 000 steps."""
    core = _core(chunk_len=64, first_segments=3, first_segment_every=8, segment_every=10_000)
    _, segments = core.collect_chunk()
    by_env = sorted((s.segment_id, s.start_step) for s in segments)
    assert len(segments) == 6, by_env                                  # 3 per env, all within 32 steps
    assert max(s.start_step for s in segments) < 8 + 2 * 8, by_env
    _, later = core.collect_chunk()
    core.envs.close()
    assert not later                                                   # the steady rate: none in 64 more steps


def test_a_stop_request_ends_a_round_at_the_next_step_and_sends_nothing_half_filled():
    core = _core(chunk_len=16)
    chunks, _ = core.collect_chunk()
    assert len(chunks) == 2 and core.env_steps == 32
    asks = []
    core.stop_requested = lambda: asks.append(1) or len(asks) > 5     # asked once per batched step
    with pytest.raises(RolloutInterrupted, match="step 5 of 16"):
        core.collect_chunk()
    assert core.env_steps == 32 and core.chunks_made == 1              # the cut round counts and sends nothing
