"""The learner as a real subprocess on a real router: trains on chunks from a real Crafter rollout,
rejects bad chunks, publishes loadable versioned weights, survives kill -9 and resumes with the next
version."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from actors.core import RolloutCore
from actors.service import load_policy_blob
from common.envs import make_env
from common.models.factory import make_policy
from common.transport import WeightsFollower
from common.wire import Stats, TrajChunk
from learner import checkpoint
from learner.service import PUBLISHED_FILE


class InProcessActor:
    """A real RolloutCore on Crafter publishing on traj/<id> through a test node, following weights."""

    def __init__(self, bus, actor_id="actor-t"):
        self.node = bus.node("actor", actor_id)
        self.pub = self.node.publisher(self.node.keys.traj(actor_id), reliable=True)
        self.follower = WeightsFollower(self.node, "policy")
        env = make_env(bus.cfg.env, seed=3)
        self.policy = make_policy(bus.cfg.policy, env.action_space).eval()
        self.core = RolloutCore([env], self.policy, actor_id, bus.cfg.actor.chunk_len, 10, 1000, seed=3)
        self.versions = []

    def follow(self, force=False) -> None:
        blob = self.follower.poll(force_query=force, timeout=2.0)
        if blob is not None:
            load_policy_blob(self.policy, blob.blob)         # the learner's weights really load
            self.core.set_policy_version(blob.version)
            self.versions.append(blob.version)

    def send_chunk(self) -> None:
        chunks, _ = self.core.collect_chunk()
        for chunk in chunks:
            self.pub.put(chunk)
        self.follow()


def _stats_counter(inbox, name):
    value = None
    for _key, msg in inbox.drain():
        value = msg.counters.get(name, value)
    return value


def _wait(predicate, timeout, step):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        step()
    return predicate()


def small_learner_setup(bus):
    """Chunks of 8 steps and the real VPT-family policy sized down for a 2-core CI box: (run dir, learner config)."""
    bus.cfg.actor.chunk_len = 8
    pc = bus.cfg.policy
    pc.impala_chans, pc.cnn_outsize, pc.hidsize, pc.n_blocks, pc.heads, pc.memory_len = [8, 8, 8], 32, 32, 1, 2, 16
    return Path(bus.cfg.run.run_dir), bus.cfg.learner


def test_learner_trains_rejects_bad_chunks_and_resumes_after_kill9(bus):
    run_dir, lc = small_learner_setup(bus)
    lc.reward, lc.batch_chunks, lc.minibatch_chunks = "env", 2, 1
    lc.aux_every, lc.aux_epochs, lc.checkpoint_every, lc.max_policy_lag = 2, 1, 2, 100
    actor = InProcessActor(bus)
    stats = actor.node.subscribe(actor.node.keys.stats("learner", "learner"), Stats, when_full="drop_oldest")
    learner = bus.spawn("learner", log_name="learner1")

    assert _wait(lambda: actor.versions, 90, lambda: actor.follow(force=True)), bus.log("learner1")
    assert actor.versions == [0]
    bad = TrajChunk(actor_id="actor-bad", chunk_index=0, action_heads=["action"],
                    obs_thwc=np.zeros((3, 64, 64, 3), np.uint8), actions_ta=np.zeros((3, 1), np.int64),
                    behaviour_logp_t=np.zeros(3, np.float32), behaviour_value_t=np.zeros(3, np.float32),
                    first_t=np.ones(3, bool), env_reward_t=np.zeros(3, np.float32),
                    next_obs_hwc=np.zeros((64, 64, 3), np.uint8), state_arrays=[])
    actor.pub.put(bad)                                             # wrong chunk length: rejected, counted
    assert _wait(lambda: checkpoint.list_checkpoints(run_dir), 120, actor.send_chunk), bus.log("learner1")
    assert actor.versions[-1] >= 2 and actor.versions == sorted(actor.versions)
    assert _wait(lambda: (_stats_counter(stats, "rejected/traj/actor-t") or 0) >= 1, 10, lambda: time.sleep(0.3)), \
        bus.log("learner1")

    learner.kill()                                                 # kill -9: no chance to save
    learner.wait(timeout=10)
    saved_state, _ = checkpoint.load_latest(run_dir)
    saved = saved_state["learner"]["counters"]
    published_before = int((run_dir / PUBLISHED_FILE).read_text())
    assert saved["iterations"] >= 2 and saved["env_steps"] == saved["iterations"] * 2 * 8

    target = saved["env_steps"] + 4 * 8
    resumed = bus.spawn("learner", "--resume", "--max-env-steps", str(target), log_name="learner2")
    n_before = len(actor.versions)
    assert _wait(lambda: resumed.poll() is not None, 150, actor.send_chunk), bus.log("learner2")
    assert resumed.returncode == 0, bus.log("learner2")
    after = actor.versions[n_before:]
    assert after and min(after) == published_before + 1, (published_before, actor.versions)
    final_state, _ = checkpoint.load_latest(run_dir)
    final = final_state["learner"]["counters"]
    assert final["env_steps"] >= target and final["iterations"] >= saved["iterations"] + 2
    lines = [json.loads(l) for l in (run_dir / "metrics" / "learner.jsonl").read_text().splitlines()]
    resumed_lines = [l for l in lines if l["policy_version"] > published_before]
    assert resumed_lines and resumed_lines[0]["learner_updates"] == saved["iterations"] + 1
    assert all(l["reward_mode"] == "env" and "lag_histogram" in l for l in lines)
    assert (run_dir / "config.learner.toml").is_file()

    # SIGTERM while training: the iteration stops at an optimiser step, a checkpoint is written, exit 0
    third = bus.spawn("learner", "--resume", log_name="learner3")
    published_now = final["policy_version"]
    assert _wait(lambda: actor.versions[-1] > published_now + 1, 120, actor.send_chunk), bus.log("learner3")
    third.terminate()
    assert third.wait(timeout=30) == 0, bus.log("learner3")
    newest = checkpoint.list_checkpoints(run_dir)[-1]
    assert int(newest.stem.split("-")[1]) >= published_now + 1, (newest, bus.log("learner3"))


def test_reward_warmup_counts_batches_without_training_on_them_and_never_waits_for_a_reward_model(bus):
    """learner.reward_warmup_labels: with reward=model and no reward model at all, the learner takes batches,
    counts their env steps and publishes new versions of the unchanged initial weights, so actors roll on."""
    import torch

    run_dir, lc = small_learner_setup(bus)
    lc.reward, lc.reward_warmup_labels, lc.batch_chunks, lc.minibatch_chunks = "model", 3, 2, 1
    lc.max_policy_lag, lc.max_env_steps, lc.reward_warmup_max_share = 100, 3 * 2 * 8, 1.0
    actor = InProcessActor(bus)
    learner = bus.spawn("learner", log_name="warmup")
    assert _wait(lambda: actor.versions, 90, lambda: actor.follow(force=True)), bus.log("warmup")
    initial = {k: v.clone() for k, v in actor.policy.state_dict().items()}
    assert _wait(lambda: learner.poll() is not None, 120, actor.send_chunk), bus.log("warmup")
    assert learner.returncode == 0, bus.log("warmup")
    assert "waiting for the first reward model" not in bus.log("warmup")
    lines = [json.loads(l) for l in (run_dir / "metrics" / "learner.jsonl").read_text().splitlines()]
    assert [l["env_steps"] for l in lines] == [16, 32, 48] and all(l["warmup"] == 1 for l in lines)
    assert "policy_loss" not in lines[0]                   # nothing was trained
    actor.follow(force=True)
    assert actor.versions[-1] >= 2 and actor.versions == sorted(actor.versions)
    assert all(torch.equal(initial[k], v) for k, v in actor.policy.state_dict().items())   # the same weights


def test_reward_warmup_ends_at_its_share_of_the_run_even_without_the_labels(bus):
    """learner.reward_warmup_max_share: a short run (max_env_steps 48, share 0.5) passes over batches only until
    24 env steps are done; then it waits for a reward model to train on, as without a warm-up."""
    run_dir, lc = small_learner_setup(bus)
    lc.reward, lc.reward_warmup_labels, lc.batch_chunks, lc.minibatch_chunks = "model", 1000, 2, 1
    lc.max_policy_lag, lc.max_env_steps, lc.reward_warmup_max_share = 100, 3 * 2 * 8, 0.5
    actor = InProcessActor(bus)
    bus.spawn("learner", log_name="warmup-share")
    assert _wait(lambda: actor.versions, 90, lambda: actor.follow(force=True)), bus.log("warmup-share")
    assert _wait(lambda: "waiting for the first reward model" in bus.log("warmup-share"), 120,
                 actor.send_chunk), bus.log("warmup-share")
    lines = [json.loads(l) for l in (run_dir / "metrics" / "learner.jsonl").read_text().splitlines()]
    assert [l["env_steps"] for l in lines] == [16, 32] and all(l["warmup"] == 1 for l in lines)


def test_reward_source_scores_with_the_newest_reward_weights(bus):
    """reward=model: the learner's RewardSource fetches published reward weights and scores r̂(o_t) with them."""
    import torch

    from common.transport import WeightsPublisher
    from learner.replay import Chunk
    from learner.rewards import RewardSource
    from reward_service.ensemble import RewardEnsemble
    from reward_service.normalise import RewardNormaliser
    from reward_service.scoring import RewardScorer, export_weights

    reward_node, learner_node = bus.node("reward", "r0"), bus.node("learner", "l0")
    publisher = WeightsPublisher(reward_node, "reward")
    source = RewardSource(learner_node, "model", "cpu")
    rng = np.random.default_rng(0)
    chunks = [Chunk(actor_id="a.0", seq=i, policy_version=0, obs_thwc=rng.integers(0, 256, (4, 16, 16, 3), np.uint8),
                    first_t=np.zeros(4, bool), actions={"action": np.zeros(4, np.int64)},
                    behaviour_logp_t=np.zeros(4, np.float32), next_obs_hwc=np.zeros((16, 16, 3), np.uint8),
                    next_first=False, policy_state=[], env_reward_t=np.full(4, 7.0, np.float32)) for i in range(2)]
    source.refresh(force=True)
    assert source.version == 0 and not source.ready          # none yet: nothing to train on
    for version, seed in ((1, 0), (2, 1)):
        ensemble = RewardEnsemble("small", {"input_hw": 16, "channels": [8, 8], "hidden": 16}, 2, seed=seed)
        normaliser = RewardNormaliser(2)
        with torch.no_grad():
            normaliser.fit(ensemble.member_rewards(torch.from_numpy(chunks[0].obs_thwc)).numpy())
        blob = export_weights(ensemble, normaliser, version, pref_seq=version)
        publisher.publish(version, blob)
        assert _wait(lambda: source.version == version, 20, lambda: (time.sleep(0.2), source.refresh()))
        expected = RewardScorer.from_weights(blob).score(np.concatenate([c.obs_thwc for c in chunks]))
        got = np.concatenate(source.rewards(chunks))
        # float32 convolutions differ in the last bits with the batch they run in (the learner scores o_0 … o_T)
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
        assert not np.allclose(got, 7.0)                          # the env reward is never used in model mode
    assert [r.tolist() for r in RewardSource(learner_node, "env", "cpu").rewards(chunks)] == [[7.0] * 4] * 2
    remembering = RewardSource(learner_node, "model", "cpu", frame_channels=5)   # env.event_memory's frames
    remembering.refresh(force=True)                          # nets for RGB frames: refused, nothing scored wrongly
    assert remembering.version == 0 and not remembering.ready
    assert any(k.endswith("/weights_unusable") for k in learner_node.counters.snapshot())


def _publish_reward(publisher, version: int, pref_seq: int, frame_channels: int = 3) -> None:
    from reward_service.ensemble import RewardEnsemble
    from reward_service.normalise import RewardNormaliser
    from reward_service.scoring import export_weights
    ensemble = RewardEnsemble("small", {"input_hw": 64, "channels": [4, 4], "hidden": 8, "in_channels": frame_channels},
                              1, seed=version)
    publisher.publish(version, export_weights(ensemble, RewardNormaliser(1), version, pref_seq=pref_seq))


def test_seed_mode_waits_for_a_reward_model_trained_on_k_new_labels(bus):
    """Algorithm 3.1: the aux phase waits until the model *in use* has seen K labels more than at the last
    pass; a restarted learner (reward model already at label 10) does not pass at once."""
    import threading

    from common.transport import WeightsPublisher
    from learner.rewards import RewardSource, SeedGate
    from learner.service import wait_for_rewards

    reward_node, learner_node = bus.node("reward", "r0"), bus.node("learner", "l0")
    publisher = WeightsPublisher(reward_node, "reward")
    _publish_reward(publisher, 1, pref_seq=10)
    source, gate = RewardSource(learner_node, "model", "cpu"), SeedGate(3)
    assert _wait(lambda: source.pref_seq == 10, 20, lambda: (time.sleep(0.2), source.refresh(force=True)))
    done, waited = threading.Event(), []

    def aux_wait():
        waited.append(wait_for_rewards(learner_node, source, "waiting_for_labels",
                                       lambda: gate.passes(source.pref_seq), "test"))
        done.set()

    worker = threading.Thread(target=aux_wait)
    worker.start()
    assert not done.wait(1.5) and learner_node.counters.get("waiting_for_labels") == 1
    _publish_reward(publisher, 2, pref_seq=12)                  # two new labels: not enough
    assert not done.wait(2.0) and source.pref_seq == 12
    _publish_reward(publisher, 3, pref_seq=13)                  # trained on the third: the aux phase may run
    assert done.wait(10) and source.version == 3 and waited[0] > 3.0
    worker.join()
    assert learner_node.counters.get("waiting_for_labels") == 0 and gate.mark == 13


def test_learner_trains_nothing_until_the_first_reward_model(bus):
    """reward=model without reward weights: chunks arrive, no update is made (no zero-reward training);
    stats say it is waiting; the first published reward version starts training, every update scored by it."""
    from common.transport import WeightsPublisher

    run_dir, lc = small_learner_setup(bus)
    lc.reward, lc.batch_chunks, lc.minibatch_chunks, lc.aux_every, lc.aux_epochs = "model", 2, 1, 100, 0
    lc.max_policy_lag = 100
    actor = InProcessActor(bus)
    stats = actor.node.subscribe(actor.node.keys.stats("learner", "learner"), Stats, when_full="drop_oldest")
    learner = bus.spawn("learner", log_name="learner-wait")
    assert _wait(lambda: actor.versions, 90, lambda: actor.follow(force=True)), bus.log("learner-wait")
    for _ in range(6):                                          # three batches' worth of chunks
        actor.send_chunk()
    waiting = []
    assert _wait(lambda: waiting.append(_stats_counter(stats, "waiting_for_reward")) or 1 in waiting, 20,
                 lambda: time.sleep(0.3)), bus.log("learner-wait")
    time.sleep(2.0)
    actor.follow(force=True)
    metrics_file = run_dir / "metrics" / "learner.jsonl"
    assert actor.versions == [0] and not (metrics_file.exists() and metrics_file.read_text()), bus.log("learner-wait")

    publisher = WeightsPublisher(bus.node("reward", "r0"), "reward")
    _publish_reward(publisher, 1, pref_seq=5, frame_channels=bus.cfg.env.obs_channels)   # the env's frames
    assert _wait(lambda: actor.versions[-1] >= 2, 60, actor.send_chunk), bus.log("learner-wait")
    learner.terminate()
    assert learner.wait(timeout=30) == 0, bus.log("learner-wait")
    lines = [json.loads(l) for l in (run_dir / "metrics" / "learner.jsonl").read_text().splitlines()]
    assert lines and all(l["reward_version"] == 1 for l in lines), lines
    assert _stats_counter(stats, "waiting_for_reward") in (0, None)


def test_learner_starts_from_bc_output_and_keeps_it_as_the_prior(bus, tmp_path):
    """BC → RL: with policy.arch=vpt + a .model/.weights pair (what `launch.py bc` writes), learner and actor
    build the policy from the files, version 0 is exactly those weights, and π_prior stays them while π trains."""
    import gymnasium as gym
    import torch

    from common.models.vpt_files import read_weights, save_weights, write_model_file
    run_dir = Path(bus.cfg.run.run_dir)
    pc = bus.cfg.policy
    pc.impala_chans, pc.cnn_outsize, pc.hidsize, pc.n_blocks, pc.heads, pc.memory_len = [4, 8, 8], 32, 32, 1, 2, 8
    torch.manual_seed(5)
    cloned = make_policy(pc, gym.spaces.Discrete(17))
    with torch.no_grad():
        for p in cloned.parameters():
            p.add_(0.01 * torch.randn_like(p))      # not the fresh init: "trained" weights to start from
    write_model_file(tmp_path / "bc.model", cloned.spec())
    save_weights(cloned, tmp_path / "bc.weights")
    pc.arch, pc.model_file, pc.weights_file = "vpt", str(tmp_path / "bc.model"), str(tmp_path / "bc.weights")
    bus.cfg.actor.chunk_len = 8
    lc = bus.cfg.learner
    lc.reward, lc.batch_chunks, lc.minibatch_chunks, lc.lr = "env", 2, 1, 1e-3
    lc.aux_every, lc.aux_epochs, lc.checkpoint_every, lc.max_policy_lag = 1, 1, 1, 100
    actor = InProcessActor(bus)
    learner = bus.spawn("learner", log_name="learner-bc")
    assert _wait(lambda: actor.versions, 90, lambda: actor.follow(force=True)), bus.log("learner-bc")
    expected = read_weights(tmp_path / "bc.weights")
    for name, tensor in actor.policy.state_dict().items():         # version 0 = the BC weights, bit for bit
        assert torch.equal(tensor, expected[name]), name
    assert _wait(lambda: checkpoint.list_checkpoints(run_dir), 120, actor.send_chunk), bus.log("learner-bc")
    learner.terminate()
    assert learner.wait(timeout=30) == 0, bus.log("learner-bc")
    state = checkpoint.load_latest(run_dir)[0]["learner"]
    assert all(torch.equal(state["prior"][k], expected[k]) for k in expected)          # π_prior: the BC policy
    assert any(not torch.equal(state["policy"][k], expected[k]) for k in expected)     # π has moved from it


def test_chunk_order_drops_repeats_and_counts_rewinds():
    from learner.chunk_order import ChunkOrder
    order = ChunkOrder()
    assert [order.check("a.0", i) for i in (0, 1, 1, 3, 0, 1)] == ["next", "next", "repeat", "gap", "rewound", "next"]
    assert order.check("a.1", 5) == "next"                       # streams are independent


def test_learner_checkpoints_by_time_and_rejects_repeated_chunks(bus):
    """A learner killed before its first iteration-count checkpoint lost every env step (issue 15); now it
    also checkpoints by time. A chunk index repeated on a stream is rejected, an older one counted."""
    run_dir, lc = small_learner_setup(bus)
    lc.reward, lc.batch_chunks, lc.minibatch_chunks, lc.aux_every, lc.aux_epochs = "env", 2, 1, 2, 1
    lc.checkpoint_every, lc.checkpoint_every_s, lc.max_policy_lag = 100000, 0.5, 100
    actor = InProcessActor(bus)
    stats = actor.node.subscribe(actor.node.keys.stats("learner", "learner"), Stats, when_full="drop_oldest")
    learner = bus.spawn("learner", log_name="learner-t")
    assert _wait(lambda: actor.versions, 90, lambda: actor.follow(force=True)), bus.log("learner-t")
    chunks, _ = actor.core.collect_chunk()
    for _ in range(2):
        actor.pub.put(chunks[0])                                    # the same chunk twice: the second is rejected
    assert _wait(lambda: checkpoint.list_checkpoints(run_dir), 120, actor.send_chunk), bus.log("learner-t")
    actor.pub.put(chunks[0])                                        # an old index: counted, kept (a restart)
    counters = {}

    def seen() -> bool:
        for _key, msg in stats.drain():
            counters.update(msg.counters)
        return counters.get("chunks_rewound/traj/actor-t", 0) >= 1
    assert _wait(seen, 20, lambda: time.sleep(0.3)), (counters, bus.log("learner-t"))
    assert counters["rejected_cause/traj/chunk_repeat"] == 1 and counters["rejected/traj/actor-t"] == 1
    learner.kill()                                                  # kill -9 long before iteration 100000
    learner.wait(timeout=10)
    state, _ = checkpoint.load_latest(run_dir)
    assert state["learner"]["counters"]["env_steps"] >= 2 * 8
