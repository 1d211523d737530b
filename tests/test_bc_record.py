"""``launch.py record``: Crafter episodes written in the discrete demo format, by the scripted tree-chopper
and by a checkpoint; what is written reads back exactly (lossless video, one jsonl line per frame)."""
from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import torch

from actors import record
from common.config import PolicyConfig
from common.data.crafter_demos import DiscreteEpisodeReader
from common.envs import make_env
from common.models.factory import make_policy
from common.models.vpt_files import save_weights, write_model_file


def test_tree_chopper_collects_wood_and_files_read_back(tmp_path):
    env = make_env("crafter", seed=0)
    summary = record.record(env, record.TreeChopper(seed=0, epsilon=0.0), tmp_path, episodes=1, max_steps=120,
                            seed=3, prefix="trees", progress=False)
    assert summary["episodes"] == 1 and summary["mean_wood_collected"] >= 1 and summary["share_with_wood"] == 1.0
    rows = json.loads((tmp_path / "record_summary.json").read_text())["episodes"]
    assert rows[0]["collect_wood"] >= 1 and "collect_wood" in rows[0]["achievements"]
    reader = DiscreteEpisodeReader(tmp_path / "trees-3-0000.mp4", tmp_path / "trees-3-0000.jsonl", 64, 17)
    assert len(reader) == rows[0]["steps"]
    steps = list(reader)
    first_obs, _ = make_env("crafter", seed=0).reset(seed=3 * 100_000)
    assert np.array_equal(steps[0][0], first_obs[..., :3])   # lossless: the RGB pixels the policy saw
    actions = [a["action"] for _, a in steps]
    assert actions.count(record.DO) >= 1 and set(actions) <= {0, 1, 2, 3, 4, 5}


def test_record_from_checkpoint_cli(tmp_path, capsys):
    torch.manual_seed(0)
    cfg = PolicyConfig(hidsize=32, n_blocks=1, heads=2, memory_len=8, impala_chans=[4, 8, 8], cnn_outsize=32)
    policy = make_policy(cfg, gym.spaces.Discrete(17))
    write_model_file(tmp_path / "p.model", policy.spec())
    save_weights(policy, tmp_path / "p.weights")
    out = tmp_path / "eval"
    code = record.main(["--model", str(tmp_path / "p.model"), "--checkpoint", str(tmp_path / "p.weights"),
                        "--episodes", "2", "--max-steps", "15", "--out", str(out), "--seed", "5", "--no-progress"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and summary["policy"].endswith("p.weights")
    for i in range(2):
        lines = (out / f"checkpoint-5-{i:04d}.jsonl").read_text().splitlines()
        assert len(lines) == 15 and all(0 <= json.loads(line)["action"] < 17 for line in lines)
    assert record.main(["--out", str(out), "--policy", "checkpoint"]) == 2
