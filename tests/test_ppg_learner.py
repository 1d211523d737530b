"""The PPG core (learner.ppg) on a real GRU policy and a real tiny pixel env: exact recurrent replay,
disjoint critic, signs, lag filter, and that it learns."""

import numpy as np
import pytest
import torch

from common.config import LearnerConfig
from common.models.policy_api import action_logp, flatten_state
from learner.intake import BatchSelector
from learner.ppg import PPGLearner, RewardNormalizer
from learner.replay import ChunkBatch, minibatch_indices
from tests.ppg_fixtures import GRUPolicy, collect_round, make_streams, small_vpt_policy, train_on_colour_task

# a plain GRU, the real (small) VPT policy, and its feed-forward member (policy.n_blocks=0: no state at all)
POLICIES = {"gru": GRUPolicy, "vpt": small_vpt_policy,
            "feedforward": lambda seed: small_vpt_policy(seed=seed, n_blocks=0)}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_learner(kind="gru", **overrides):
    cfg = LearnerConfig(**{"batch_chunks": 4, "minibatch_chunks": 2, "lr": 3e-3, "critic_lr": 3e-3,
                           "aux_lr": 3e-3, **overrides})
    policy, critic = POLICIES[kind](seed=0), POLICIES[kind](seed=1)
    return PPGLearner(policy, critic, cfg), policy


def trainable(module, prefix):
    return {k: v.detach().clone() for k, v in module.named_parameters() if k.startswith(prefix) and v.requires_grad}


def same(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


def rollout(learner, n_streams=3, rounds=2, length=12, seed=0):
    streams = make_streams(learner.policy, n_streams, seed=seed)
    chunks = []
    for _ in range(rounds):
        chunks += collect_round(streams, length, learner.counters.policy_version)
    return chunks, streams


@pytest.mark.parametrize("kind", POLICIES)
def test_recomputed_logp_equals_behaviour_logp_before_any_update(kind):
    learner, policy = make_learner(kind)
    chunks, _ = rollout(learner, rounds=3)
    assert any(c.first_t[1:].any() for c in chunks), "need episode starts inside chunks"
    if kind == "feedforward":
        assert all(c.policy_state == [] for c in chunks), "a feed-forward policy ships no state"
    else:
        assert any(np.abs(np.concatenate([a.ravel() for a in c.policy_state])).sum() > 0 for c in chunks), \
            "later chunks must start from a non-zero carried state"
    batch = learner.prepare(chunks, [c.env_reward_t for c in chunks])
    with torch.no_grad():
        out, _ = policy(batch.tensors["obs"], batch.tensors["first"], batch.states["policy"])
    logp = action_logp(out.logp, batch.group("action"))
    torch.testing.assert_close(logp, batch.tensors["behaviour_logp"], atol=1e-5, rtol=0)
    metrics = learner.policy_phase(batch)
    assert metrics["ratio_max_abs_dev_first"] < 1e-5


def test_a_stream_cut_into_consecutive_chunks_gets_the_advantages_of_the_uncut_chunk():
    """actor.chunk_len shorter than a batch's span: a stream's consecutive chunks in one batch get the critic
    values and the GAE of one long chunk (the critic's state and the λ-recursion both carried across the cut)."""
    import dataclasses
    # rewards unnormalised: the normaliser's running std would differ over its first few steps, not the GAE
    whole_learner, _ = make_learner("gru", normalize_rewards=False)
    cut_learner, _ = make_learner("gru", normalize_rewards=False)
    long_chunks, _ = rollout(whole_learner, n_streams=2, rounds=1, length=12)
    cut = []
    for c in long_chunks:
        for k, sl in enumerate((slice(0, 6), slice(6, 12))):
            cut.append(dataclasses.replace(
                c, seq=c.seq * 2 + k, obs_thwc=c.obs_thwc[sl], first_t=c.first_t[sl],
                actions={h: a[sl] for h, a in c.actions.items()}, behaviour_logp_t=c.behaviour_logp_t[sl],
                env_reward_t=c.env_reward_t[sl],
                next_obs_hwc=c.obs_thwc[6] if k == 0 else c.next_obs_hwc,
                next_first=bool(c.first_t[6]) if k == 0 else c.next_first))
    assert not any(c.first_t[6] for c in long_chunks), "the cut must fall inside an episode to test the carry"
    whole = whole_learner.prepare(long_chunks, [c.env_reward_t for c in long_chunks])
    parts = cut_learner.prepare(cut[::-1], [c.env_reward_t for c in cut[::-1]])   # arrival order does not matter
    for key in ("value_old", "advantage_raw", "value_target"):
        rejoined = parts.tensors[key].reshape(2, 12)   # prepared in (stream, seq) order: a0 s0, a0 s1, a1 s0, a1 s1
        torch.testing.assert_close(rejoined, whole.tensors[key], atol=1e-5, rtol=0)


@pytest.mark.parametrize("centre", ["proximal", "behaviour"])
def test_lagged_chunks_start_at_ratio_one_only_with_the_proximal_centre(centre):
    """Chunks acted by an older version (actors run a batch ahead): with clip_centre=proximal the ratio
    π/π_old is 1 at the first step whatever the lag, and π_prox/π_behaviour is the importance weight; with the
    thesis' behaviour centre the first ratio is already off 1."""
    learner, _ = make_learner("gru", clip_centre=centre)
    chunks, _ = rollout(learner, rounds=2)
    learner.iteration(chunks, [c.env_reward_t for c in chunks])    # the policy moves on: chunks are now one behind
    batch = learner.prepare(chunks, [c.env_reward_t for c in chunks])
    metrics = learner.policy_phase(batch)
    if centre == "proximal":
        assert metrics["ratio_max_abs_dev_first"] < 1e-5
        assert metrics["behaviour_ratio_max_abs_dev"] > 1e-3
    else:
        assert metrics["ratio_max_abs_dev_first"] > 1e-3 and "behaviour_ratio_max_abs_dev" not in metrics


@pytest.mark.parametrize("publish_dtype", ["float32", "bfloat16"])
def test_proximal_centre_runs_the_policy_only_over_chunks_of_older_versions(publish_dtype):
    """π_old of chunks acted by the weights the policy holds now is their behaviour log-prob (no forward pass);
    chunks of an older version, or acted with bfloat16-rounded weights, get the policy's forward."""
    learner, policy = make_learner("gru", publish_dtype=publish_dtype)
    chunks, _ = rollout(learner, rounds=2)
    batch = learner.prepare(chunks, [c.env_reward_t for c in chunks])
    forwards = []
    hook = policy.register_forward_hook(lambda module, args, out: forwards.append(args[0].shape[0]))
    logp_old, stale = learner._proximal_logp(batch)
    hook.remove()
    with torch.no_grad():
        out, _ = policy(batch.tensors["obs"], batch.tensors["first"], batch.states["policy"])
    torch.testing.assert_close(logp_old, action_logp(out.logp, batch.group("action")), atol=1e-5, rtol=0)
    if publish_dtype == "float32":
        assert len(stale) == 0 and forwards == []
        torch.testing.assert_close(logp_old, batch.tensors["behaviour_logp"], atol=0, rtol=0)
    else:
        assert len(stale) == batch.n_chunks and sum(forwards) == batch.n_chunks
    learner.iteration(chunks, [c.env_reward_t for c in chunks])          # now every chunk is one version behind
    lagged = learner.prepare(chunks, [c.env_reward_t for c in chunks])
    logp_old, stale = learner._proximal_logp(lagged)
    assert len(stale) == lagged.n_chunks
    assert not torch.allclose(logp_old, lagged.tensors["behaviour_logp"], atol=1e-3)


@pytest.mark.parametrize("kind", POLICIES)
def test_batched_replay_equals_step_by_step(kind):
    learner, policy = make_learner(kind)
    chunks, _ = rollout(learner, rounds=2)
    batch = learner.prepare(chunks, [c.env_reward_t for c in chunks])
    obs, first, state = batch.tensors["obs"], batch.tensors["first"], batch.states["policy"]
    with torch.no_grad():
        full, full_state = policy(obs, first, state)
        steps, step_state = [], state
        for t in range(obs.shape[1]):
            out, step_state = policy(obs[:, t:t + 1], first[:, t:t + 1], step_state)
            steps.append(out)
    torch.testing.assert_close(full.logp["action"], torch.cat([s.logp["action"] for s in steps], 1), atol=1e-5, rtol=0)
    torch.testing.assert_close(full.value, torch.cat([s.value for s in steps], 1), atol=1e-5, rtol=0)
    for a, b in zip(flatten_state(full_state), flatten_state(step_state)):
        if a is not None:
            torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


@pytest.mark.parametrize("kind", POLICIES)
def test_critic_state_carried_across_chunks_in_actor_order(kind):
    learner, _ = make_learner(kind)
    chunks, _ = rollout(learner, n_streams=2, rounds=3)
    shuffled = [chunks[i] for i in (5, 0, 3, 1, 4, 2)]          # arrival order must not matter
    batch = learner.prepare(shuffled, [c.env_reward_t for c in shuffled])
    # reference: the critic over each actor's whole stream as one sequence from the zero state
    for actor in ("a0", "a1"):
        own = sorted([c for c in chunks if c.actor_id == actor], key=lambda c: c.seq)
        obs = torch.from_numpy(np.concatenate([c.obs_thwc for c in own]))[None]
        first = torch.from_numpy(np.concatenate([c.first_t for c in own]))[None].clone()
        first[0, 0] = True
        with torch.no_grad():
            out, _ = learner.critic(obs, first, learner.critic.initial_state(1))
        rows = [i for i in range(batch.n_chunks) if i in _rows_of(batch, chunks, actor)]
        got = torch.cat([batch.tensors["value_old"][i] for i in rows])
        torch.testing.assert_close(got, out.value[0], atol=1e-5, rtol=0)


def _rows_of(batch, chunks, actor):
    # prepare sorts chunks by (actor, seq): rows of `actor` are contiguous, in seq order
    order = sorted(range(len(chunks)), key=lambda i: (chunks[i].actor_id, chunks[i].seq))
    return [row for row, i in enumerate(order) if chunks[i].actor_id == actor]


def test_missing_predecessor_restarts_critic_from_zero_with_first_forced():
    learner, _ = make_learner()
    chunks, _ = rollout(learner, n_streams=1, rounds=3)
    batch = learner.prepare([chunks[0], chunks[2]], [c.env_reward_t for c in (chunks[0], chunks[2])])
    assert bool(batch.tensors["critic_first"][1, 0])                   # gap at seq 1: forced start
    assert bool(batch.tensors["critic_first"][0, 0])                   # first chunk ever seen
    assert float(batch.states["critic"][1].abs().sum()) == 0.0
    assert float(batch.states["critic"][0].abs().sum()) == 0.0


@pytest.mark.parametrize("kind", POLICIES)
def test_critic_is_disjoint_and_phases_touch_the_right_parameters(kind):
    learner, policy = make_learner(kind, aux_every=1, aux_epochs=1, kl_prior_coef=0.0)
    with pytest.raises(ValueError):
        PPGLearner(policy, policy, learner.cfg)
    chunks, _ = rollout(learner)
    batch = learner.prepare(chunks, [c.env_reward_t for c in chunks])
    pi_before, aux_v_before = trainable(policy, "pi_head"), trainable(policy, "value_head")
    critic_v_before, critic_pi_before = trainable(learner.critic, "value_head"), trainable(learner.critic, "pi_head")
    learner.policy_phase(batch)
    assert not same(trainable(policy, "pi_head"), pi_before)
    # the policy phase never trains the policy's own value head (it is PPG's auxiliary head) ...
    assert same(trainable(policy, "value_head"), aux_v_before)
    # ... and the critic learns only through its value output
    assert not same(trainable(learner.critic, "value_head"), critic_v_before)
    assert same(trainable(learner.critic, "pi_head"), critic_pi_before)
    assert learner.aux_due()
    metrics = learner.aux_phase()
    assert not same(trainable(policy, "value_head"), aux_v_before)
    assert metrics["aux_kl"] >= 0 and len(learner.buffer) == 0


def test_policy_value_coef_trains_the_policys_value_head_in_the_policy_phase():
    for coef, trained in ((0.0, False), (0.5, True)):
        learner, policy = make_learner("vpt", policy_value_coef=coef)
        chunks, _ = rollout(learner)
        batch = learner.prepare(chunks, [c.env_reward_t for c in chunks])
        before = trainable(policy, "value_head")
        metrics = learner.policy_phase(batch)
        assert (not same(trainable(policy, "value_head"), before)) == trained
        assert ("policy_value_loss" in metrics) == trained


@pytest.mark.parametrize("kind", POLICIES)
def test_kl_to_prior_pulls_policy_back_to_prior(kind):
    # zero advantages and no entropy bonus: only λ·KL(π_prior ‖ π) drives the update, which must shrink it
    learner, policy = make_learner(kind, kl_prior_coef=1.0, kl_prior_decay=1.0, entropy_coef=0.0,
                                   normalize_advantages=False, lr=1e-2)
    with torch.no_grad():
        for name, param in policy.named_parameters():   # move the action head away from the prior
            if name.startswith("pi_head") and name.endswith("weight"):
                param.add_(torch.randn_like(param) * (1.0 + 10 * param.abs().max()))
    chunks, _ = rollout(learner)
    batch = learner.prepare(chunks, [np.zeros_like(c.env_reward_t) for c in chunks])
    batch.tensors["advantage"].zero_()
    kls = [learner.policy_phase(batch)["kl_prior"] for _ in range(8)]
    assert kls[-1] < 0.5 * kls[0], kls


def test_lambda_decays_per_iteration():
    learner, _ = make_learner(kl_prior_coef=0.2, kl_prior_decay=0.5, aux_every=100)
    chunks, _ = rollout(learner, rounds=1)
    learner.iteration(chunks, [c.env_reward_t for c in chunks])
    assert learner.counters.kl_prior_coef == pytest.approx(0.1)
    assert learner.counters.policy_version == 1 and learner.counters.iterations == 1


def test_stale_chunks_are_dropped_counted_and_freshest_trained_first():
    learner, _ = make_learner(max_policy_lag=2)
    selector = BatchSelector(learner.cfg.max_policy_lag)
    chunks, _ = rollout(learner, n_streams=1, rounds=6)
    for c, v in zip(chunks, (2, 3, 3, 4, 5, 5)):
        c.policy_version = v
    batch, rest = selector.select(chunks, 2, version=5)
    assert [(c.policy_version, c.seq) for c in batch] == [(5, 4), (5, 5)]       # freshest, stream order kept
    assert [(c.policy_version, c.seq) for c in rest] == [(4, 3), (3, 1), (3, 2)]
    assert selector.chunks_dropped == 1 and dict(selector.dropped_lag_histogram) == {3: 1}
    assert dict(selector.lag_histogram) == {0: 2}
    batch, rest = selector.select(rest, 4, version=5)                            # not enough: nothing trained
    assert batch is None and len(rest) == 3 and dict(selector.lag_histogram) == {0: 2}
    batch, rest = selector.select(rest, 1, version=5, max_pending=2)             # cap: the oldest is dropped
    assert [c.policy_version for c in batch] == [4] and [c.seq for c in rest] == [1]
    assert selector.chunks_dropped == 2 and dict(selector.lag_histogram) == {0: 2, 1: 1}
    prepared = learner.prepare(batch, [c.env_reward_t for c in batch])
    assert prepared.n_chunks == 1
    restored = BatchSelector(2)
    restored.load_state_dict(selector.state_dict())
    assert restored.state_dict() == selector.state_dict()


def test_chunks_claiming_an_unpublished_version_are_rejected_not_trained_first():
    learner, _ = make_learner(max_policy_lag=2)
    selector = BatchSelector(learner.cfg.max_policy_lag)
    chunks, _ = rollout(learner, n_streams=1, rounds=3)
    for c, v in zip(chunks, (3, 9, 3)):     # the learner is at version 3; version 9 was never published
        c.policy_version = v
    batch, rest = selector.select(chunks, 1, version=3)
    assert [c.policy_version for c in batch + rest] == [3, 3]
    assert selector.chunks_future_rejected == 1 and selector.chunks_dropped == 0
    assert min(selector.lag_histogram) >= 0


def test_value_clip_window_is_centred_on_the_critic_head_output():
    """VPT's critic predicts a normalised value and its normaliser moves with each batch's targets. V_old must
    be taken as the head output it, so before any critic step V − V_old = 0 and clipping changes nothing."""
    learner, _ = make_learner("vpt", critic_lr=0.0, value_epochs=1, minibatch_chunks=6, policy_epochs=1,
                              value_clip_eps=0.01, normalize_rewards=False)
    chunks, _ = rollout(learner, rounds=2)
    rewards = [10.0 + 5.0 * c.env_reward_t for c in chunks]     # targets far from the fresh normaliser's stats
    batch = learner.prepare(chunks, rewards)
    with torch.no_grad():
        out, _ = learner.critic(batch.tensors["obs"], batch.tensors["critic_first"], batch.states["critic"])
    torch.testing.assert_close(batch.tensors["value_old_head"], out.value_normalized, atol=1e-5, rtol=0)
    metrics = learner.policy_phase(batch)                       # critic_lr = 0: the critic stays where it was
    normalizer = learner.critic.value_head.normalizer
    target = normalizer.normalize(batch.tensors["value_target"])
    unclipped = 0.5 * float(((out.value_normalized - target) ** 2).mean())
    assert metrics["value_loss"] == pytest.approx(unclipped, rel=1e-4)


def test_stop_request_interrupts_between_optimiser_steps():
    from learner.ppg import IterationInterrupted
    learner, _ = make_learner()
    chunks, _ = rollout(learner)
    learner.stop_requested = lambda: learner.counters.optimizer_steps >= 1
    with pytest.raises(IterationInterrupted):
        learner.iteration(chunks, [c.env_reward_t for c in chunks])
    assert learner.counters.optimizer_steps == 1 and learner.counters.iterations == 0
    assert learner.counters.policy_version == 0 and learner.counters.env_steps == 0
    # interrupted in the aux phase: the finished policy phase keeps its count and gets a version
    learner.cfg.aux_every = 1
    steps = learner.counters.optimizer_steps
    learner.stop_requested = lambda: learner.counters.iterations == 1 and learner.counters.optimizer_steps > steps + 4
    with pytest.raises(IterationInterrupted):
        learner.iteration(chunks, [c.env_reward_t for c in chunks])
    assert learner.counters.iterations == 1 and learner.counters.policy_version == 1
    assert learner.counters.aux_phases == 0


@pytest.mark.parametrize("fraction, chunks_trained", [(1.0, 6), (0.5, 4), (0.1, 2)])
def test_aux_phase_trains_on_its_fraction_of_the_buffer_in_whole_minibatches(fraction, chunks_trained):
    learner, _ = make_learner(aux_every=1, aux_epochs=1, aux_fraction=fraction)
    chunks, _ = rollout(learner)                               # 6 chunks, minibatches of 2
    learner.policy_phase(learner.prepare(chunks, [c.env_reward_t for c in chunks]))
    sample = learner._aux_sample(learner.buffer.all())
    assert sample.n_chunks == chunks_trained
    obs = learner.buffer.all().tensors["obs"]
    picked = [int(torch.nonzero((obs == o).flatten(1).all(1))[0]) for o in sample.tensors["obs"]]
    assert picked == sorted(set(picked))                       # distinct chunks of B, in B's order
    steps = learner.counters.optimizer_steps
    learner.aux_phase()
    assert learner.counters.optimizer_steps - steps == 2 * chunks_trained // 2   # a policy and a critic step each
    assert len(learner.buffer) == 0


def test_minibatches_are_whole_chunks_covering_the_batch_once():
    parts = minibatch_indices(7, 3, torch.Generator().manual_seed(0))
    assert [len(p) for p in parts] == [3, 3, 1]
    assert sorted(torch.cat(parts).tolist()) == list(range(7))
    batch = ChunkBatch({"first": torch.zeros(7, 5, dtype=torch.bool), "x": torch.arange(35).reshape(7, 5)},
                       {"s": torch.arange(7.0)[:, None]})
    sub = batch.select(parts[0])
    assert sub.tensors["x"].shape == (3, 5) and torch.equal(sub.states["s"][:, 0].long(), parts[0])


def test_reward_normalizer_scales_by_return_std():
    norm = RewardNormalizer(gamma=0.0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        norm("a", rng.normal(0, 10, 64).astype(np.float32), np.zeros(64, bool))
    out = norm("a", np.full(4, 10.0, np.float32), np.zeros(4, bool))
    assert out == pytest.approx(np.ones(4), rel=0.1)   # std of returns ≈ 10 when γ = 0


def test_learns_the_colour_task():
    torch.manual_seed(0)
    learner, policy = make_learner(kl_prior_coef=0.0, batch_chunks=8, minibatch_chunks=4)
    means, _ = train_on_colour_task(learner, make_streams(policy, 4), 30)
    assert np.mean(means[:5]) < 0.35 and np.mean(means[-5:]) > 0.45, means


def test_without_an_aux_phase_no_batch_is_kept_for_one():
    """learner.aux_epochs = 0 (PPO with a disjoint critic): the aux buffer B stays empty, so memory does not grow
    with every iteration."""
    learner, _ = make_learner("gru", aux_epochs=0, aux_every=1)
    for _ in range(3):
        chunks, _ = rollout(learner, rounds=1)
        metrics = learner.iteration(chunks, [c.env_reward_t for c in chunks])
        assert len(learner.buffer) == 0 and "aux_kl" not in metrics
    assert learner.counters.aux_phases == 0 and learner.counters.iterations == 3


def test_a_batch_passed_over_counts_its_env_steps_and_a_version_and_trains_nothing():
    """The reward warm-up's batches: counted towards learner.max_env_steps, a new version of the same weights,
    no policy phase (iterations), nothing kept for the aux phase."""
    learner, policy = make_learner("gru")
    before, critic_before = trainable(policy, ""), trainable(learner.critic, "")
    chunks, _ = rollout(learner, rounds=1)
    assert learner.pass_over(chunks) == 1
    c = learner.counters
    assert c.env_steps == c.env_steps_passed_over == sum(len(ch.first_t) for ch in chunks) > 0
    assert c.policy_version == 1
    assert c.iterations == 0 and c.optimizer_steps == 0 and len(learner.buffer) == 0
    assert same(before, trainable(policy, "")) and same(critic_before, trainable(learner.critic, ""))


@pytest.mark.parametrize("per_minibatch", [False, True])
def test_advantages_are_normalised_over_the_batch_or_each_minibatch(monkeypatch, per_minibatch):
    from learner import losses
    seen = []
    original = losses.clipped_surrogate_loss

    def spy(logp_new, logp_old, advantage, *args):
        seen.append(advantage.detach().clone())
        return original(logp_new, logp_old, advantage, *args)

    monkeypatch.setattr(losses, "clipped_surrogate_loss", spy)
    learner, _ = make_learner(normalize_advantages_per_minibatch=per_minibatch, policy_epochs=1)
    chunks, _ = rollout(learner)
    batch = learner.prepare(chunks, [c.env_reward_t + np.arange(len(c.env_reward_t)) * 0.1 for c in chunks])
    learner.policy_phase(batch)
    assert len(seen) == len(chunks) // 2                     # minibatches of 2 chunks
    means = [float(a.mean()) for a in seen]
    stds = [float(a.std()) for a in seen]
    if per_minibatch:                                        # SB3's scope: every minibatch at mean 0, std 1
        assert means == pytest.approx([0] * len(seen), abs=1e-5) and stds == pytest.approx([1] * len(seen), abs=1e-4)
    else:                                                    # over the batch: the minibatches' own stats differ
        whole = torch.cat(seen)
        assert float(whole.mean()) == pytest.approx(0, abs=1e-5) and float(whole.std()) == pytest.approx(1, abs=1e-3)
        assert max(abs(m) for m in means) > 1e-3


def test_adam_eps_reaches_all_three_optimisers():
    learner, _ = make_learner(adam_eps=1e-5)
    for optim in (learner.policy_optim, learner.aux_optim, learner.critic_optim):
        assert all(group["eps"] == 1e-5 for group in optim.param_groups)


def test_linear_lr_schedule_falls_to_zero_at_max_env_steps_from_the_first_trained_step():
    """learner.lr_schedule=linear: every optimiser's lr is its base × the share of the trained span still ahead —
    1 at the first step trained (after a warm-up's passed-over steps), 0 at learner.max_env_steps; auto (the
    default) is linear with a budget and constant without; linear without max_env_steps fails at start naming the
    setting."""
    from common.config import ConfigError
    learner, _ = make_learner("gru", lr_schedule="linear", max_env_steps=24 * 4 * 4)
    chunks, _ = rollout(learner, n_streams=4, rounds=1, length=24)          # 96 steps a batch
    learner.pass_over(chunks)                                               # a warm-up batch: 96 of 384 passed over
    seen = []
    for _ in range(3):
        metrics = learner.iteration(chunks, [c.env_reward_t for c in chunks])
        seen.append((metrics["lr"], learner.critic_optim.param_groups[0]["lr"], learner.aux_optim.param_groups[0]["lr"]))
    base = (learner.cfg.lr, learner.cfg.critic_lr, learner.cfg.aux_lr)
    for k, lrs in enumerate(seen):                                          # trained span 288: 0, 96, 192 done
        assert lrs == pytest.approx(tuple(b * (1 - k * 96 / 288) for b in base))
    assert learner.lr_factor() == 0.0                                       # 384 of 384: the end
    constant, _ = make_learner("gru", lr_schedule="constant", max_env_steps=384)
    constant.iteration(chunks, [c.env_reward_t for c in chunks])
    assert constant.policy_optim.param_groups[0]["lr"] == constant.cfg.lr and constant.lr_factor() == 1.0
    auto, _ = make_learner("gru", max_env_steps=192)                       # the default: linear with a budget...
    auto.iteration(chunks, [c.env_reward_t for c in chunks])
    assert auto.cfg.lr_schedule == "auto" and auto.lr_factor() == pytest.approx(0.5)
    unbounded, _ = make_learner("gru")                                      # ...constant without one
    unbounded.iteration(chunks, [c.env_reward_t for c in chunks])
    assert unbounded.lr_factor() == 1.0
    with pytest.raises(ConfigError, match="learner.lr_schedule"):
        LearnerConfig(lr_schedule="linear").validate()
    with pytest.raises(ConfigError, match="learner.lr_schedule"):
        LearnerConfig(lr_schedule="cosine", max_env_steps=10).validate()
