"""Config: TOML + --set overrides, types coerced, unknown or bad settings fail naming the setting."""
from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from common.config import ConfigError, build_arg_parser, load_config, save_resolved

ROOT = Path(__file__).resolve().parent.parent


def _load(*argv):
    return load_config(build_arg_parser("t", "t").parse_args(list(argv)))


def test_file_then_overrides_then_flags(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[actor]\nchunk_len = 32\nnum_actors = 3\n[transport]\nconnect = ["tcp/1.2.3.4:7447"]\n')
    cfg = _load("--config", str(path), "--set", "actor.chunk_len=16", "--set", "actor.deterministic=true",
                "--run-dir", str(tmp_path / "run"))
    assert (cfg.actor.chunk_len, cfg.actor.num_actors, cfg.actor.deterministic) == (16, 3, True)
    assert cfg.transport.connect == ["tcp/1.2.3.4:7447"]
    cfg2 = _load("--config", str(path), "--connect", "tcp/127.0.0.1:9")
    assert cfg2.transport.connect == ["tcp/127.0.0.1:9"]


def test_resolved_config_saved_and_reloadable(tmp_path):
    cfg = _load("--set", "actor.chunk_len=16", "--set", "run.name=xyz")
    path = save_resolved(cfg, tmp_path, "actor")
    data = tomllib.loads(path.read_text())
    assert data["actor"]["chunk_len"] == 16 and data["run"]["name"] == "xyz"
    assert _load("--config", str(path)) == cfg


@pytest.mark.parametrize("argv, needle", [
    (["--set", "actor.chunk_lenn=3"], "actor.chunk_lenn"),
    (["--set", "nosuch.key=3"], "nosuch.key"),
    (["--set", "actor.chunk_len=abc"], "actor.chunk_len"),
    (["--set", "actor.chunk_len=0"], "actor.chunk_len"),
    (["--set", "actor.deterministic=maybe"], "actor.deterministic"),
    (["--set", "learner.reward=oracle"], "learner.reward"),
    (["--set", "transport.mode=satellite"], "transport.mode"),
    (["--set", "actor.chunks_ahead=-1"], "actor.chunks_ahead"),
    (["--set", "actor.nice=20"], "actor.nice"),
    (["--set", "actor.env_workers=-1"], "actor.env_workers"),
    (["--set", "actor.first_segments=-2"], "actor.first_segments"),
    (["--set", "actor.first_segment_every=0"], "actor.first_segment_every"),
    (["--set", "reward.publish_at_warmup=soon"], "reward.publish_at_warmup"),
    (["--set", "reward.pretrain=perhaps"], "reward.pretrain"),
    (["--set", "policy.impala_blocks=0"], "policy.impala_blocks"),
    (["--set", "policy.space_to_depth=3"], "policy.space_to_depth"),
    (["--set", "policy.space_to_depth=0"], "policy.space_to_depth"),
    (["--set", "learner.clip_centre=middle"], "learner.clip_centre"),
    (["--set", "learner.aux_fraction=0"], "learner.aux_fraction"),
    (["--set", "learner.aux_fraction=1.5"], "learner.aux_fraction"),
    (["--set", "learner.adam_eps=0"], "learner.adam_eps"),
    (["--set", "learner.reward_warmup_labels=-5"], "learner.reward_warmup_labels"),
    (["--set", "learner.reward_warmup_max_share=1.5"], "learner.reward_warmup_max_share"),
    (["--set", "policy.init=xavier"], "policy.init"),
    (["--set", "reward.form=delta"], "reward.form"),
    (["--set", "learner.reward_disagreement_coef=-0.5"], "learner.reward_disagreement_coef"),
    (["--set", "learner.policy_value_coef=-1"], "learner.policy_value_coef"),
    (["--set", "learner.critic_policy={\"hidsize\": 0}"], "learner.critic_policy"),
    (["--set", "learner.critic_policy={\"lr\": 1}"], "learner.critic_policy"),
    (["--set", "learner.critic_policy=[1]"], "learner.critic_policy"),
    (["--set", "actor.chunk_len"], "SECTION.KEY=VALUE"),
])
def test_bad_settings_name_the_setting(argv, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        _load(*argv)


def test_first_segments_auto_asks_for_the_reward_warm_ups_labels_only_where_a_warm_up_waits():
    from common.config import Config, first_segments_per_env
    cfg = Config()
    assert cfg.actor.first_segments == -1 and first_segments_per_env(cfg) == 11   # 250 labels: 167 of 16 envs
    cfg.learner.reward_warmup_labels = 0
    assert first_segments_per_env(cfg) == 0                  # no warm-up: the steady rate from the start
    cfg.learner.reward_warmup_labels, cfg.learner.reward = 250, "env"
    assert first_segments_per_env(cfg) == 0                  # the true reward: no labels wait
    cfg.actor.first_segments, cfg.actor.num_actors = 40, 1
    assert first_segments_per_env(cfg) == 5                  # 40 over 8 envs


def test_bad_file_value_names_the_setting(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[learner]\nmax_policy_lag = "two"\n')
    with pytest.raises(ConfigError, match=r"learner\.max_policy_lag"):
        _load("--config", str(path))


def test_cli_fails_at_start_naming_the_setting():
    out = subprocess.run([sys.executable, str(ROOT / "launch.py"), "router", "--set", "actor.bogus=1"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "actor.bogus" in out.stderr


def test_command_flags_set_their_settings_and_are_validated():
    parser = build_arg_parser("t", "t")
    parser.add_argument("--num-actors", type=int, default=None)
    flags = {"num_actors": "actor.num_actors"}
    assert load_config(parser.parse_args(["--set", "actor.num_actors=3"]), flags).actor.num_actors == 3  # flag unset
    assert load_config(parser.parse_args(["--num-actors", "5", "--set", "actor.num_actors=3"]), flags).actor.num_actors == 5
    with pytest.raises(ConfigError, match="actor.num_actors must be >= 1"):
        load_config(parser.parse_args(["--num-actors", "0"]), flags)


def test_launch_all_flag_with_a_bad_value_fails_at_start_naming_the_setting(tmp_path):
    done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "all", "--num-actors", "0", "--run-dir",
                           str(tmp_path)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2 and "actor.num_actors must be >= 1" in done.stderr


def test_critic_policy_sizes_the_disjoint_critic_only():
    from common.config import critic_policy_config
    cfg = _load("--set", 'learner.critic_policy={"hidsize": 64, "heads": 2, "impala_chans": [4, 8, 8]}')
    critic = critic_policy_config(cfg)
    assert (critic.hidsize, critic.heads, critic.impala_chans) == (64, 2, [4, 8, 8])
    assert critic.memory_len == cfg.policy.memory_len and cfg.policy.hidsize == 128   # the policy is untouched
    assert critic_policy_config(_load("--set", "learner.critic_policy={}")) == cfg.policy   # {}: the policy's own
