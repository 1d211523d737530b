"""``launch.py compare``: matching clips, evaluation pairs that never become preferences, and a real run —
three agents on real Crafter, served over a real Zenoh router to a real simulated-teacher subprocess
(``launch.py label --synthetic oracle``): the agent that collects a sapling at once beats the two that do
nothing, in win rate and in TrueSkill."""
from __future__ import annotations

import json
import sqlite3
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from common.config import Config, PreferenceConfig, save_resolved
from common.models.factory import make_policy
from common.models.vpt_files import save_weights
from common.wire import PairRequest
from learner.checkpoint import save_checkpoint
from preference_service.compare import ClipPlan, plan_pairs
from preference_service.core import PreferenceCore
from tests.bus import ROOT
from tests.test_preference_core import label_for, make_segment

pytestmark = pytest.mark.timeout(480)   # ~20 s on an idle 2-core machine; generous for a loaded one


def test_clip_plan_positions_and_kept_steps():
    plan = ClipPlan(clip_len=10, clips_per_episode=3, max_steps=100)
    assert plan.stride == 33 and plan.starts() == [0, 33, 66]
    kept = [t for t in range(100) if plan.in_clip(t)]
    assert kept == list(range(0, 10)) + list(range(33, 43)) + list(range(66, 76))
    with pytest.raises(ValueError, match="do not fit"):
        ClipPlan(clip_len=50, clips_per_episode=3, max_steps=100)


def test_pairs_match_positions_and_draw_sides_at_random():
    pairs = plan_pairs(["A", "B", "C"], 2, {0: [0, 50], 1: [0]}, np.random.default_rng(0))
    assert len(pairs) == 3 * 3                                       # 3 positions × 3 agent pairs
    for left, right in pairs:
        assert left.split("-", 1)[1] == right.split("-", 1)[1]       # same episode, same steps
        assert left[0] != right[0]
    lefts = [left[0] for left, _ in pairs]
    assert len(set(lefts)) > 1                                       # not always the first agent on the left


def test_evaluation_core_serves_only_its_pairs_and_never_makes_preferences(tmp_path):
    core = PreferenceCore(tmp_path, PreferenceConfig(), "judge", rng=np.random.default_rng(0), evaluation=True)
    for sid in ("A-e000-t000000", "B-e000-t000000", "x1", "x2"):
        core.add_segment(make_segment(sid))
    assert core.next_pair(PairRequest(labeller="ann")).status == "none"   # no random pairs of spare clips
    core.add_pair("A-e000-t000000", "B-e000-t000000")
    offer = core.next_pair(PairRequest(labeller="ann"))
    assert offer.status == "ok" and offer.evaluation
    ack, pref = core.submit_label(label_for(offer, "ann", "left"))
    assert ack.status == "stored" and pref is None and core.prefs_since(0) == []
    assert core.open_pairs() == 0 and core.games() == [("actor-0", "actor-0", "left")]
    none = core.next_pair(PairRequest(labeller="ann"))
    assert none.status == "none" and none.evaluation
    con = sqlite3.connect(str(core.store.path))
    assert con.execute("SELECT COUNT(*) FROM prefs").fetchone()[0] == 0
    con.close()
    core.close()


def _biased_policy_checkpoint(folder, action: int) -> None:
    """A tiny policy that (almost) always takes ``action``, saved as a learner checkpoint with its config."""
    cfg = Config()
    cfg.policy.hidsize, cfg.policy.n_blocks, cfg.policy.heads, cfg.policy.memory_len = 32, 1, 2, 8
    cfg.policy.impala_chans, cfg.policy.cnn_outsize = [4, 8, 8], 32
    save_resolved(cfg, folder, "learner")
    torch.manual_seed(0)
    policy = make_policy(cfg.policy, gym.spaces.Discrete(17))
    state = policy.state_dict()
    state["pi_head.action.linear_layer.weight"].zero_()
    state["pi_head.action.linear_layer.bias"].fill_(-30.0)
    state["pi_head.action.linear_layer.bias"][action] = 30.0
    save_checkpoint(folder, {"learner": {"policy": state}}, version=1)
    policy.load_state_dict(state)
    save_weights(policy, folder / "policy.safetensors")


def test_compare_with_a_simulated_teacher_ranks_the_better_checkpoint_first(tmp_path):
    _biased_policy_checkpoint(tmp_path / "doer", 5)      # "do" on grass: a sapling (+1) within a few steps
    _biased_policy_checkpoint(tmp_path / "idler", 0)     # noop: nothing happens
    idler_pt = next((tmp_path / "idler" / "checkpoints").glob("*.pt"))
    run = tmp_path / "run"
    done = subprocess.run(            # agents as a run dir, a learner .pt and a .safetensors policy file
        [sys.executable, str(ROOT / "launch.py"), "compare", "--a", str(tmp_path / "doer"), "--b", str(idler_pt),
         "--c", str(tmp_path / "idler" / "policy.safetensors"), "--episodes", "2", "--clip-len", "20",
         "--clips-per-episode", "2", "--name", "t", "--labeller", "synthetic", "--max-wait-s", "150",
         "--run-dir", str(run), "--set", "env.max_episode_steps=40", "--set", "env.view_size=64"],
        capture_output=True, text=True, timeout=420, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    line = json.loads(done.stdout.strip().splitlines()[-1])
    report = json.loads((run / "compare" / "t" / "compare.json").read_text())
    assert line["open_pairs"] == 0 and report["games"] == 2 * 2 * 3        # 2 episodes × 2 clips × 3 agent pairs
    by_pair = {(h["a"], h["b"]): h for h in report["head_to_head"]}
    # Crafter is not step-reproducible across processes (creatures), so a zombie may still hurt any of them
    for rival in ("B", "C"):
        a_vs = by_pair[("A", rival)]
        assert a_vs["wins"] > a_vs["losses"] and a_vs["win_rate"] > 0.5
        assert a_vs["wins"] + a_vs["losses"] + a_vs["ties"] == 4 and a_vs["incomparable"] == 0
        low, high = a_vs["win_rate_ci95"]
        assert 0.0 < low < a_vs["win_rate"] <= high <= 1.0
    ts = report["trueskill"]
    assert list(ts)[0] == "A" and ts["A"]["mu"] > max(ts["B"]["mu"], ts["C"]["mu"])
    assert report["table_4_1"]["total"]["count"] == 12
    db = run / "compare" / "t" / "preference" / "preferences.sqlite"
    con = sqlite3.connect(str(db))
    assert con.execute("SELECT COUNT(*) FROM prefs").fetchone()[0] == 0     # nothing for a reward model
    labellers = {r[0] for r in con.execute("SELECT labeller FROM labels")}
    con.close()
    assert labellers == {"compare-oracle"}
