"""BC training: the loss against hand-computed values, the KL sign, freezing, sequence carry-over, and
``launch.py bc`` end to end (Crafter-format and OpenAI/BASALT-format files), including resume and bad data."""
from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from common.config import BCConfig, PolicyConfig
from common.data.crafter_demos import write_episode
from common.data.loader import ReaderSpec, SequenceLoader, find_episodes
from common.models.factory import make_policy
from learner import bc
from learner.bc_train import BCTrainer, bc_loss, trainable_parameters

SIZE = 16
TINY = dict(img_size=SIZE, impala_chans=[4, 8, 8], cnn_outsize=32, hidsize=32, n_blocks=1, heads=2, memory_len=8)
TINY_SET = [f"--set=policy.{k}={','.join(map(str, v)) if isinstance(v, list) else v}" for k, v in TINY.items()]


def tiny_policy(n_actions=17, seed=0):
    torch.manual_seed(seed)
    return make_policy(PolicyConfig(**TINY), gym.spaces.Discrete(n_actions))


def colour_demos(folder, n_episodes=6, length=20, seed=0):
    """Learnable demos: the frame's colour c (0..3) says the action (c + 1)."""
    rng = np.random.default_rng(seed)
    for e in range(n_episodes):
        colours = rng.integers(0, 4, length)
        frames = np.zeros((length, SIZE, SIZE, 3), np.uint8)
        frames[...] = (colours * 60)[:, None, None, None]
        write_episode(folder / f"ep{e:02d}", frames, colours + 1)


# ---------------------------------------------------------------- the loss

def test_bc_loss_equals_hand_computed_value():
    p = torch.tensor([[[0.7, 0.2, 0.1], [0.5, 0.25, 0.25]]])           # [B=1, T=2, 3]
    q = torch.tensor([[[0.4, 0.4, 0.2], [1 / 3, 1 / 3, 1 / 3]]])
    cam_p = torch.tensor([[[0.9, 0.1], [0.6, 0.4]]])
    cam_q = torch.tensor([[[0.5, 0.5], [0.5, 0.5]]])
    actions = {"buttons": torch.tensor([[0, 2]]), "camera": torch.tensor([[1, 0]])}
    mask = torch.tensor([[True, False]])                                # step 2 is padding
    loss, m = bc_loss({"buttons": p.log(), "camera": cam_p.log()}, {"buttons": q.log(), "camera": cam_q.log()},
                      actions, mask, kl_weight=0.5)
    nll = -(math.log(0.7) + math.log(0.1))
    kl = (0.7 * math.log(0.7 / 0.4) + 0.2 * math.log(0.2 / 0.4) + 0.1 * math.log(0.1 / 0.2)
          + 0.9 * math.log(0.9 / 0.5) + 0.1 * math.log(0.1 / 0.5))
    assert m["nll"] == pytest.approx(nll, rel=1e-5) and m["kl"] == pytest.approx(kl, rel=1e-5)
    assert float(loss) == pytest.approx(nll + 0.5 * kl, rel=1e-5) and m["steps"] == 1
    full, m2 = bc_loss({"buttons": p.log(), "camera": cam_p.log()}, {"buttons": q.log(), "camera": cam_q.log()},
                       actions, torch.ones(1, 2, dtype=torch.bool), kl_weight=0.0)
    nll2 = -(math.log(0.25) + math.log(0.6))
    assert float(full) == pytest.approx((nll + nll2) / 2, rel=1e-5)     # mean over valid steps


def test_kl_term_pulls_the_policy_towards_the_original():
    logits = torch.zeros(1, 1, 4, requires_grad=True)
    ref = torch.log_softmax(torch.tensor([[[2.0, 0.0, 0.0, -1.0]]]), -1)
    actions, mask = {"action": torch.tensor([[1]])}, torch.ones(1, 1, dtype=torch.bool)
    opt = torch.optim.SGD([logits], lr=0.5)
    kls = []
    for _ in range(20):
        with_kl, m = bc_loss({"action": torch.log_softmax(logits, -1)}, {"action": ref}, actions, mask, 1.0)
        nll_only, _ = bc_loss({"action": torch.log_softmax(logits, -1)}, {"action": ref}, actions, mask, 0.0)
        opt.zero_grad()
        (with_kl - nll_only).backward()                                 # the λ·KL part alone
        opt.step()
        kls.append(m["kl"])
    assert kls[-1] < 0.05 * kls[0]                                      # minimised, not maximised


# ---------------------------------------------------------------- freezing

def test_freeze_trains_only_pi_head_and_last_layer(tmp_path):
    policy, reference = tiny_policy(), tiny_policy()
    cfg = BCConfig(freeze=True, lr=1e-2, batch_size=2, seq_len=4, num_workers=0)
    names = {n for n, p in policy.named_parameters() if any(p is q for q in trainable_parameters(policy, cfg))}
    assert names and all(n.startswith(("pi_head.", "net.lastlayer.")) for n in names)
    assert any(n.startswith("net.lastlayer.") for n in names) and any(n.startswith("pi_head.") for n in names)
    colour_demos(tmp_path / "d", 2, 8)
    episodes, _ = find_episodes(tmp_path / "d")
    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    trainer = BCTrainer(policy, reference, cfg, tmp_path / "out", progress_bar=False)
    spec = ReaderSpec("crafter", SIZE, 17)
    with SequenceLoader(episodes, spec, 2, 4, num_workers=0) as loader:
        batch = next(iter(loader))
        trainer.train_step(batch, policy.initial_state(2), reference.initial_state(2))
    trainer.close()
    for n, p in policy.named_parameters():
        changed = not torch.equal(before[n], p.detach())
        assert changed == (n in names and not n.endswith("b_nd")), n


# ---------------------------------------------------------------- sequences

def test_memory_carried_across_sequences_equals_one_long_sequence(tmp_path):
    """NLL per step is the same whether an episode comes in 3-step or 12-step sequences (state is carried)."""
    colour_demos(tmp_path / "d", 3, 12)
    episodes, _ = find_episodes(tmp_path / "d")
    policy = tiny_policy()
    spec = ReaderSpec("crafter", SIZE, 17)
    per_len = {}
    for seq_len in (3, 12):
        trainer = BCTrainer(policy, tiny_policy(1), BCConfig(num_workers=0), tmp_path / f"o{seq_len}",
                            progress_bar=False)
        state = policy.initial_state(2)
        nll = []
        with SequenceLoader(episodes, spec, 2, seq_len, num_workers=0) as loader:
            for batch in loader:
                with torch.no_grad():
                    frames, first = torch.from_numpy(batch.frames_bthwc), torch.from_numpy(batch.first_bt)
                    out, state = policy(frames, first, state)
                lp = out.logp["action"].gather(-1, torch.from_numpy(batch.actions["action"])[..., None])[..., 0]
                nll.append(torch.where(torch.from_numpy(batch.mask_bt), -lp, torch.nan))
        trainer.close()
        steps = torch.cat(nll, dim=1)
        per_len[seq_len] = steps[~steps.isnan()]
    torch.testing.assert_close(per_len[3], per_len[12], atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------- launch.py bc end to end

def run_bc(tmp_path, data, out, *extra):
    argv = ["--data", str(data), "--out", str(out), "--no-progress", "--device", "cpu", *TINY_SET,
            "--set=bc.batch_size=2", "--set=bc.seq_len=8", "--set=bc.lr=3e-3", "--set=bc.kl_weight=0.1",
            "--set=bc.num_workers=1", "--set=bc.worker_kind=thread", "--set=bc.val_max_batches=0",
            "--set=bc.scheduler_every=5", "--set=bc.checkpoint_every=5", *extra]
    return bc.main(argv)


def read_metrics(out):
    return [json.loads(line) for line in (out / "metrics" / "bc.jsonl").read_text().splitlines()]


def test_bc_on_crafter_demos_lowers_val_nll_writes_vpt_weights_and_resumes(tmp_path, capsys):
    from common.models.vpt import load_vpt
    colour_demos(tmp_path / "d", 8, 24)
    (tmp_path / "d" / "broken.mp4").write_bytes(b"not a video")
    (tmp_path / "d" / "broken.jsonl").write_text('{"action": 1}\n')
    out = tmp_path / "out"
    assert run_bc(tmp_path, tmp_path / "d", out, "--set=bc.epochs=6", "--set=bc.max_batches=20") == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["val_nll_final"] < summary["val_nll_first"] - 0.3
    assert summary["batches"] == 20
    val_rows = [r for r in read_metrics(out) if r["kind"] == "val"]
    skipped = summary.get("train_episodes_skipped", 0) + max(r.get("episodes_skipped", 0) for r in val_rows)
    assert skipped >= 1                                                 # broken.mp4 named, skipped, counted
    initial = load_vpt(out / "bc.model", out / "initial.weights")
    trained = load_vpt(out / "bc.model", out / "bc.weights")
    from_st = load_vpt(out / "bc.model", out / "bc.safetensors")
    w = "pi_head.action.linear_layer.weight"
    assert not torch.equal(initial.state_dict()[w], trained.state_dict()[w])
    assert torch.equal(trained.state_dict()[w], from_st.state_dict()[w])
    raw = torch.load(out / "bc.weights", weights_only=True)             # OpenAI's format: a bare state_dict
    assert set(raw) == set(trained.state_dict())
    split = json.loads((out / "split.json").read_text())
    assert len(split["val"]) == 2 and not set(split["val"]) & set(split["train"])
    # resume: continues at batch 20 up to 25, optimiser state restored
    assert run_bc(tmp_path, tmp_path / "d", out, "--resume", "--set=bc.epochs=6", "--set=bc.max_batches=25") == 0
    resumed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert resumed["batches"] == 25
    train_rows = [r["batch"] for r in read_metrics(out) if r["kind"] == "train"]
    assert train_rows == sorted(train_rows) and train_rows[-1] == 25


def test_bc_on_openai_format_model_and_basalt_data(tmp_path, capsys):
    pytest.importorskip("common.envs.minerl_actions")
    from common.models.factory import small_policy_kwargs
    from common.models.vpt import VPTPolicy, load_vpt
    from common.models.vpt_files import ModelSpec, save_weights, write_model_file
    from tests.test_basalt_loader import step, write_basalt
    kwargs = small_policy_kwargs(PolicyConfig(**TINY))
    write_model_file(tmp_path / "m.model", ModelSpec(kwargs, {"temperature": 1.0}, {"buttons": 8641, "camera": 121}))
    torch.manual_seed(0)
    save_weights(VPTPolicy(kwargs, {"buttons": 8641, "camera": 121}), tmp_path / "m.weights")
    w, a = ["key.keyboard.w"], [0]
    for i in range(5):
        write_basalt(tmp_path / "data", f"player-0123456789a{i}-20220101-000000",
                     [step(keys=w), step(buttons=a, dx=20), step(keys=w, dy=-30), step(), step(keys=w)] * 3)
    out = tmp_path / "out"
    code = bc.main(["--model", str(tmp_path / "m.model"), "--weights", str(tmp_path / "m.weights"),
                    "--data", str(tmp_path / "data"), "--out", str(out), "--no-progress", "--device", "cpu",
                    "--set=bc.batch_size=2", "--set=bc.seq_len=6", "--set=bc.lr=1e-3", "--set=bc.num_workers=0"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["format"] == "basalt" and summary["val_episodes"] == 1 and summary["batches"] >= 2
    assert summary["val_nll_final"] < summary["val_nll_first"]
    loaded = load_vpt(tmp_path / "m.model", out / "bc.weights")          # the user's .model still describes it
    assert loaded.action_heads == {"buttons": 8641, "camera": 121}
    assert not (out / "initial.weights").exists()                        # the start was a file already


def test_bad_settings_and_missing_data_fail_clearly(tmp_path, capsys):
    assert bc.main(["--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert bc.main(["--data", str(tmp_path), "--set=bc.worker_kind=fork"]) == 2
    assert "bc.worker_kind" in capsys.readouterr().err


# ---------------------------------------------------------------- memory: micro-batches of lanes

def test_micro_batches_of_lanes_give_the_same_step_as_the_whole_batch(tmp_path):
    """Gradients summed over micro-batches (weighted by valid steps) = one pass over the batch, lanes with
    different numbers of valid steps included; the carried state is the same too."""
    from common.data.loader import Batch
    rng = np.random.default_rng(0)
    lanes, T = 4, 6
    mask = np.ones((lanes, T), bool)
    mask[1, 3:] = False                                             # a lane that ran dry mid-batch
    mask[3, :] = False                                              # and one with nothing left
    batch = Batch(rng.integers(0, 256, (lanes, T, SIZE, SIZE, 3), np.uint8),
                  {"action": rng.integers(0, 17, (lanes, T))}, rng.random((lanes, T)) < 0.2, mask, [])
    results = {}
    for micro in (lanes, 1, 3):
        policy = tiny_policy(seed=0)
        cfg = BCConfig(num_workers=0, micro_batch=micro, lr=1e-2, kl_weight=0.3)
        trainer = BCTrainer(policy, tiny_policy(seed=1), cfg, tmp_path / f"m{micro}", progress_bar=False)
        metrics, state, _ = trainer.train_step(batch, policy.initial_state(lanes),
                                               trainer.reference.initial_state(lanes))
        trainer.close()
        results[micro] = (metrics, {k: v.detach().clone() for k, v in policy.state_dict().items()}, state)
    whole_metrics, whole_params, whole_state = results[lanes]
    for micro in (1, 3):
        metrics, params, state = results[micro]
        assert metrics["steps"] == whole_metrics["steps"] == int(mask.sum())
        for key in ("loss", "nll", "kl", "grad_norm"):
            assert metrics[key] == pytest.approx(whole_metrics[key], rel=1e-4, abs=1e-6), key
        for name in whole_params:
            torch.testing.assert_close(params[name], whole_params[name], atol=2e-6, rtol=1e-4)
        from common.models.policy_api import flatten_state
        for a, b in zip(flatten_state(state), flatten_state(whole_state)):
            if a is not None:
                torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_micro_batch_is_planned_from_the_memory_budget_and_fails_early_naming_the_setting():
    from common.config import ConfigError
    from learner.bc_memory import GB, activation_bytes_per_lane, plan_micro_batch
    policy = tiny_policy()
    one = activation_bytes_per_lane(policy, 8, (SIZE, SIZE, 3))
    assert one > 8 * SIZE * SIZE * 3                                # at least the frames as floats are kept
    assert activation_bytes_per_lane(policy, 16, (SIZE, SIZE, 3)) == pytest.approx(2 * one, rel=0.15)
    cfg = BCConfig(batch_size=32, seq_len=64)
    lane = int(0.5 * GB)                                            # what one 64-frame lane of a small VPT keeps
    assert plan_micro_batch(cfg, lane, fixed=GB, available=24 * GB) == 5     # 4 GB budget / (0.5 GB × 1.5)
    cfg.memory_budget_gb = 100.0
    assert plan_micro_batch(cfg, lane, fixed=GB, available=24 * GB) == 30    # capped by what is available
    cfg.memory_budget_gb = 0.5
    with pytest.raises(ConfigError, match=r"bc\.memory_budget_gb"):
        plan_micro_batch(cfg, lane, fixed=GB, available=24 * GB)
    cfg.memory_budget_gb, cfg.micro_batch = 0.0, 40
    with pytest.raises(ConfigError, match=r"bc\.micro_batch"):
        plan_micro_batch(cfg, lane, fixed=GB, available=24 * GB)
    cfg.micro_batch = 0
    with pytest.raises(ConfigError, match=r"bc\.seq_len"):
        plan_micro_batch(cfg, 20 * GB, fixed=GB, available=24 * GB)
