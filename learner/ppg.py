"""The pure PPG learner core (thesis §3.3, algorithm 3.1, table 3.2): no Zenoh, plain inputs and outputs.

One *iteration* = ``prepare`` a batch of whole chunks (critic values, rewards, GAE) → ``policy_phase``
(E_π epochs of the clipped surrogate + entropy bonus + λ·KL(π_prior ‖ π) on the policy, E_V epochs of the
clipped value loss on the disjoint critic) → every N_π iterations ``aux_phase`` over the buffer B
(L_joint on the policy, value loss on the critic, E_aux epochs) → a new policy version.

Models: ``policy`` is the actor's network; its own value head is PPG's *auxiliary* value head and is
trained only in the aux phase. ``critic`` is a second network of the same family (by default narrower,
``learner.critic_policy``) whose value head is the critic (V_θV); only its value output is used.
``prior`` is a frozen copy of the policy
training started from (BC or foundation weights). See :mod:`learner.replay` for how recurrent states
are replayed.
"""
from __future__ import annotations

import collections
import copy
import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn

from common.models.policy_api import action_logp, cat_states, entropy, state_from_arrays
from learner import losses
from learner.gae import dones_from_first, gae_advantages, successors
from learner.replay import Chunk, ChunkBatch, ReplayBuffer, StateCarry, minibatch_indices

ADAM_BETAS = (0.9, 0.999)  # table 3.2


class RewardNormalizer:
    """Divide rewards by the running std of the discounted return (official PPG's reward normaliser).

    The thesis never normalises rewards (vpt-notes §3.7 bug 5). Returns are tracked per actor stream in
    chunk order and reset at episode starts.
    """

    def __init__(self, gamma: float, eps: float = 1e-8):
        self.gamma, self.eps = gamma, eps
        self.count, self.mean, self.var = 0, 0.0, 1.0
        self._returns: dict[str, float] = {}

    def __call__(self, stream: str, reward_t: np.ndarray, first_t: np.ndarray) -> np.ndarray:
        ret = self._returns.get(stream, 0.0)
        returns_t = np.empty(len(reward_t), np.float64)
        for t, (r, first) in enumerate(zip(reward_t, first_t)):
            ret = (0.0 if first else ret * self.gamma) + float(r)
            returns_t[t] = ret
        self._returns[stream] = ret
        self._update(returns_t)
        return (reward_t / math.sqrt(self.var + self.eps)).astype(np.float32)

    def _update(self, x: np.ndarray) -> None:  # Chan et al. parallel mean/variance
        n, mean, var = len(x), float(x.mean()), float(x.var())
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta ** 2 * self.count * n / total
        self.mean, self.var, self.count = self.mean + delta * n / total, m2 / total, total

    def state_dict(self) -> dict:
        return {"count": self.count, "mean": self.mean, "var": self.var, "returns": dict(self._returns)}

    def load_state_dict(self, state: dict) -> None:
        self.count, self.mean, self.var = int(state["count"]), float(state["mean"]), float(state["var"])
        self._returns = {str(k): float(v) for k, v in state.get("returns", {}).items()}


@dataclass
class Counters:
    policy_version: int = 0     # version of the weights the policy holds now (published after each iteration)
    iterations: int = 0         # policy phases done (= learner_updates)
    aux_phases: int = 0
    optimizer_steps: int = 0
    env_steps: int = 0          # steps trained on (dropped chunks not counted)
    env_steps_passed_over: int = 0   # of env_steps, those of batches passed over (the reward warm-up)
    kl_prior_coef: float = 0.0  # λ now (decays per iteration)


class IterationInterrupted(Exception):
    """Raised between optimiser steps when ``stop_requested()``: weights are consistent (a whole number of
    steps); an interrupted policy phase is not counted, an interrupted aux phase is dropped after a counted
    policy phase (which then gets its version); the shell saves a checkpoint and exits."""


def _trainable(module: nn.Module) -> list[nn.Parameter]:
    return [p for p in module.parameters() if p.requires_grad]


class PPGLearner:
    def __init__(self, policy: nn.Module, critic: nn.Module, cfg, prior: nn.Module | None = None,
                 device: str | torch.device = "cpu", seed: int = 0):
        """``cfg`` is a :class:`common.config.LearnerConfig`; ``prior`` defaults to a frozen copy of ``policy``."""
        if policy is critic:
            raise ValueError("the critic must be a separate model instance (PPG's disjoint value network)")
        self.cfg = cfg
        self.device = torch.device(device)
        self.policy = policy.to(self.device)
        self.critic = critic.to(self.device)
        self.prior = (prior if prior is not None else copy.deepcopy(policy)).to(self.device)
        self.prior.eval()
        for p in self.prior.parameters():
            p.requires_grad_(False)
        self.policy_optim = torch.optim.Adam(_trainable(policy), lr=cfg.lr, betas=ADAM_BETAS, eps=cfg.adam_eps,
                                             weight_decay=cfg.weight_decay)
        self.aux_optim = torch.optim.Adam(_trainable(policy), lr=cfg.aux_lr, betas=ADAM_BETAS, eps=cfg.adam_eps,
                                          weight_decay=cfg.weight_decay)
        self.critic_optim = torch.optim.Adam(_trainable(critic), lr=cfg.critic_lr, betas=ADAM_BETAS, eps=cfg.adam_eps,
                                             weight_decay=cfg.weight_decay)
        self.counters = Counters(kl_prior_coef=cfg.kl_prior_coef)
        self.reward_normalizer = RewardNormalizer(cfg.gamma)
        self.critic_carry, self.prior_carry = StateCarry(), StateCarry()
        self.buffer = ReplayBuffer()
        self.stop_requested: Callable[[], bool] = lambda: False  # checked after every optimiser step
        self.generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def prepare(self, chunks: list[Chunk], rewards_t: list[np.ndarray]) -> ChunkBatch:
        """Stack chunks, compute V_old with the critic, π_prior, (normalised) rewards, GAE.

        ``rewards_t[i]`` is chunk i's reward per step (reward model scores or env reward).
        """
        if not chunks or len(chunks) != len(rewards_t):
            raise ValueError(f"prepare: need one reward array per chunk, got {len(chunks)} chunks / "
                             f"{len(rewards_t)} rewards")
        lengths = {c.length for c in chunks}
        if len(lengths) != 1:
            raise ValueError(f"prepare: chunks of different lengths {sorted(lengths)}")
        # Per-actor order matters for the critic/prior state carry and the reward normaliser.
        order = sorted(range(len(chunks)), key=lambda i: (chunks[i].actor_id, chunks[i].seq))
        chunks = [chunks[i] for i in order]
        rewards_t = [np.asarray(rewards_t[i], np.float32) for i in order]
        if self.cfg.normalize_rewards:
            rewards_t = [self.reward_normalizer(c.actor_id, r, c.first_t) for c, r in zip(chunks, rewards_t)]

        obs = torch.from_numpy(np.stack([c.obs_thwc for c in chunks]))
        first = torch.from_numpy(np.stack([c.first_t for c in chunks]).astype(bool))
        next_obs = torch.from_numpy(np.stack([c.next_obs_hwc for c in chunks]))
        next_first = torch.tensor([bool(c.next_first) for c in chunks])
        tensors = {
            "obs": obs, "first": first,
            "behaviour_logp": torch.from_numpy(np.stack([c.behaviour_logp_t for c in chunks]).astype(np.float32)),
            "reward": torch.from_numpy(np.stack(rewards_t)),
            "policy_version": torch.tensor([c.policy_version for c in chunks]),
        }
        # acted by the weights the policy holds now (decided here, on the rank that prepares, for every rank)
        tensors["acted_by_current"] = (tensors["policy_version"] == self.counters.policy_version) & \
            torch.tensor(self.cfg.publish_dtype == "float32")   # bfloat16: actors acted with rounded weights
        for head in chunks[0].actions:
            tensors[f"action/{head}"] = torch.from_numpy(np.stack([c.actions[head] for c in chunks]).astype(np.int64))
        template = self.policy.initial_state(1)
        policy_state = cat_states([state_from_arrays(template, c.policy_state) for c in chunks])

        critic_state, critic_first, (value_old, value_old_head), value_next = self._carry_forward(
            self.critic, self.critic_carry, chunks, obs, first, next_obs, next_first, want_value=True)
        prior_logp = {}
        if self.counters.kl_prior_coef > 0:   # λ = 0: the prior's forward pass would be wasted
            _, _, prior_logp, _ = self._carry_forward(
                self.prior, self.prior_carry, chunks, obs, first, next_obs, next_first, want_value=False)

        done = dones_from_first(first, next_first)
        # consecutive chunks of one stream in this batch: the λ-recursion runs across their boundary
        successor = successors([c.actor_id for c in chunks], [c.seq for c in chunks])
        advantage, value_target = gae_advantages(tensors["reward"], value_old, value_next, done,
                                                 self.cfg.gamma, self.cfg.gae_lambda, successor)
        # value_old_head: V_old as the critic's head output it (normalised for VPT), the centre of the clip window
        tensors.update(critic_first=critic_first, value_old=value_old, value_old_head=value_old_head,
                       value_target=value_target, advantage_raw=advantage)
        if self.cfg.normalize_advantages and advantage.numel() > 1:
            advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
        tensors["advantage"] = advantage
        for head, lp in prior_logp.items():
            tensors[f"prior_logp/{head}"] = lp
        # per chunk, so data-parallel ranks (which never see the warm-up's passed-over steps) train at rank 0's lr
        tensors["lr_factor"] = torch.full((len(chunks),), self.lr_factor())
        return ChunkBatch({k: v.cpu() for k, v in tensors.items()},
                          {"policy": policy_state, "critic": critic_state})

    def lr_factor(self) -> float:
        """The lrs' multiplier now: 1, or with ``learner.lr_schedule=linear`` (``auto`` with a budget) the share of the
        trained span (from the first step trained, after the reward warm-up, to ``learner.max_env_steps``) still
        ahead."""
        if self.cfg.lr_schedule == "constant" or not self.cfg.max_env_steps:
            return 1.0
        c = self.counters
        span = self.cfg.max_env_steps - c.env_steps_passed_over
        return float(min(1.0, max(0.0, 1.0 - (c.env_steps - c.env_steps_passed_over) / max(1, span))))

    def _set_lrs(self, factor: float) -> None:
        for optim, lr in ((self.policy_optim, self.cfg.lr), (self.critic_optim, self.cfg.critic_lr),
                          (self.aux_optim, self.cfg.aux_lr)):
            for group in optim.param_groups:
                group["lr"] = lr * factor

    def _carry_forward(self, model, carry: StateCarry, chunks, obs, first, next_obs, next_first, want_value):
        """Run ``model`` over each actor's chunks in order, carrying its state (see learner.replay).

        Chunks are processed in rounds (round k = the k-th chunk of every actor in the batch) so each
        forward is batched. Returns (start states [N], first flags used [N,T], (value, head-space value) or
        logp, next value).
        """
        n = len(chunks)
        rank, seen = [], collections.Counter()
        for c in chunks:
            rank.append(seen[c.actor_id])
            seen[c.actor_id] += 1
        start_states = [None] * n
        first_used = first.clone()
        outputs: list = [None] * n
        next_values = torch.zeros(n)
        for k in range(max(rank) + 1):
            idx = [i for i in range(n) if rank[i] == k]
            states = []
            for i in idx:
                state = carry.start_state(chunks[i].actor_id, chunks[i].seq)
                if state is None:  # no predecessor: zero state and force an episode start at t=0
                    state = model.initial_state(1)
                    first_used[i, 0] = True
                states.append(state)
                start_states[i] = state
            state_in = _to_device(cat_states(states), self.device)
            out, state_out = model(obs[idx].to(self.device), first_used[idx].to(self.device), state_in)
            for j, i in enumerate(idx):
                carry.store(chunks[i].actor_id, chunks[i].seq, _index_cpu(state_out, j))
                if want_value:
                    head = out.value if out.value_normalized is None else out.value_normalized
                    outputs[i] = (out.value[j].float().cpu(), head[j].float().cpu())
                else:
                    outputs[i] = {h: lp[j].cpu() for h, lp in out.logp.items()}
            if want_value:
                boot, _ = model(next_obs[idx][:, None].to(self.device), next_first[idx][:, None].to(self.device),
                                state_out)
                next_values[idx] = boot.value[:, 0].float().cpu()
        start = cat_states([_to_device(s, "cpu") for s in start_states])
        if want_value:   # (value, value in the head's own space)
            return start, first_used, tuple(torch.stack(v) for v in zip(*outputs)), next_values
        return start, first_used, {h: torch.stack([o[h] for o in outputs]) for h in outputs[0]}, None

    # ------------------------------------------------------------ phases

    def policy_phase(self, batch: ChunkBatch) -> dict[str, float]:
        """E_π epochs on the policy (eq. 3.4, signs corrected), then E_V epochs on the critic (eq. 3.8).

        With ``learner.clip_centre=proximal`` π_old is the policy as this phase starts (one forward over the
        batch) and each step is weighted by π_old/π_behaviour (losses.clipped_surrogate_loss), so chunks acted
        by an older version start at ratio 1 like on-policy ones."""
        cfg, stats = self.cfg, collections.defaultdict(list)
        self._set_lrs(float(batch.tensors["lr_factor"][0]))   # the aux phase after it trains at this lr too
        proximal = cfg.clip_centre == "proximal"
        if proximal:   # π_old = the policy now, before this phase's first step
            logp_prox, stale = self._proximal_logp(batch)
            if len(stale):
                behaviour_dev = (logp_prox[stale] - batch.tensors["behaviour_logp"][stale]).exp().sub(1).abs().max()
                stats["behaviour_ratio_max_abs_dev"].append(float(behaviour_dev))
        self.policy.train()
        for epoch in range(cfg.policy_epochs):
            for idx in self._minibatches(batch.n_chunks):
                mb = batch.select(idx)
                out = self._forward(self.policy, mb, "policy", mb.tensors["first"])
                logp_new = action_logp(out.logp, self._dev_group(mb, "action"))
                logp_behaviour = mb.tensors["behaviour_logp"].to(self.device)
                logp_old = logp_prox[idx].to(self.device) if proximal else logp_behaviour
                advantage = mb.tensors["advantage_raw" if cfg.normalize_advantages_per_minibatch else "advantage"]
                if cfg.normalize_advantages_per_minibatch and advantage.numel() > 1:   # SB3 PPO's scope
                    advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
                surrogate = losses.clipped_surrogate_loss(logp_new, logp_old, advantage.to(self.device),
                                                          cfg.clip_eps, logp_behaviour if proximal else None)
                ent = entropy(out.logp)
                ent_loss = losses.entropy_bonus_loss(ent, cfg.entropy_coef)
                loss = surrogate + ent_loss
                if cfg.policy_value_coef > 0:   # the policy's own value head on every step too (PPO's shared loss)
                    aux_value, (aux_target,) = _value_space(self.policy, out, mb.tensors["value_target"].to(self.device))
                    value_part = losses.aux_value_loss(aux_value, aux_target)
                    loss = loss + cfg.policy_value_coef * value_part
                    stats["policy_value_loss"].append(float(value_part.detach()))
                prior_logp = self._dev_group(mb, "prior_logp")
                if prior_logp:
                    kl_prior = losses.kl_loss(prior_logp, out.logp, 1.0)
                    loss = loss + self.counters.kl_prior_coef * kl_prior
                    stats["kl_prior"].append(float(kl_prior.detach()))
                grad_norm = self._step(self.policy_optim, self.policy, loss)
                with torch.no_grad():
                    log_ratio = logp_new - logp_old
                    ratio = log_ratio.exp()
                    if epoch == 0 and not stats["ratio_max_abs_dev_first"]:
                        stats["ratio_max_abs_dev_first"].append(float((ratio - 1).abs().max()))
                    stats["policy_loss"].append(float(surrogate.detach()))
                    stats["entropy"].append(float(ent.mean()))
                    stats["approx_kl_old"].append(float(((ratio - 1) - log_ratio).mean()))
                    stats["clip_fraction"].append(float(((ratio - 1).abs() > cfg.clip_eps).float().mean()))
                    stats["policy_grad_norm"].append(grad_norm)
        self.critic.train()
        for model in (self.critic, self.policy):   # value normalisers see each batch's targets once
            _update_value_normalizer(model, batch.tensors["value_target"].to(self.device))
        for _ in range(cfg.value_epochs):
            for idx in self._minibatches(batch.n_chunks):
                mb = batch.select(idx)
                out = self._forward(self.critic, mb, "critic", mb.tensors["critic_first"])
                # eq. 3.6-3.8 in the head's space: V_old as the head output it (before this batch's normaliser
                # update), so the clip window starts centred on V; the target is mapped with the current stats
                value, (target,) = _value_space(self.critic, out, mb.tensors["value_target"].to(self.device))
                value_old = mb.tensors["value_old_head"].to(self.device)
                value_loss = losses.clipped_value_loss(value, value_old, target, cfg.value_clip_eps)
                stats["value_loss"].append(float(value_loss.detach()))
                stats["critic_grad_norm"].append(self._step(self.critic_optim, self.critic, value_loss))
        if cfg.aux_epochs > 0:   # B is only for the aux phase; with none it would grow without bound
            self.buffer.add(batch)
        self.counters.iterations += 1
        self.counters.env_steps += batch.n_steps
        result = {k: float(np.mean(v)) for k, v in stats.items()}
        result.update(kl_prior_coef=self.counters.kl_prior_coef, lr=self.policy_optim.param_groups[0]["lr"],
                      reward_mean=float(batch.tensors["reward"].mean()),
                      advantage_raw_std=float(batch.tensors["advantage_raw"].std()),
                      value_target_mean=float(batch.tensors["value_target"].mean()),
                      explained_variance=_explained_variance(batch.tensors["value_old"], batch.tensors["value_target"]))
        self.counters.kl_prior_coef *= cfg.kl_prior_decay
        return result

    def aux_due(self) -> bool:
        return self.cfg.aux_epochs > 0 and len(self.buffer) > 0 and self.counters.iterations % self.cfg.aux_every == 0

    def aux_phase(self) -> dict[str, float]:
        """Algorithm 3.1 lines 28–32: snapshot π_before_aux on all of B, then E_aux epochs of L_joint
        (eq. 2.3) on the policy and ½·MSE (eq. 2.2) on the critic; B is emptied afterwards. With
        ``learner.aux_fraction`` < 1 both run on that share of B's chunks (``_aux_sample``), which sets the phase's
        price: it costs a policy phase per batch trained on.

        The critic's aux value loss is unclipped: its V_old is from before the policy phases that followed,
        so clipping around it would hold the critic back (official PPG also uses plain MSE here).
        """
        cfg, stats = self.cfg, collections.defaultdict(list)
        data = self._aux_sample(self.buffer.all())
        before = self._snapshot_logp(data)                       # line 28: π_θold(·|s_t) for all s_t in B
        for head, lp in before.items():
            data.tensors[f"before_aux/{head}"] = lp
        self.policy.train()
        self.critic.train()
        for _ in range(cfg.aux_epochs):
            for idx in self._minibatches(data.n_chunks):
                mb = data.select(idx)
                target = mb.tensors["value_target"].to(self.device)
                out = self._forward(self.policy, mb, "policy", mb.tensors["first"])
                aux_value, (aux_target,) = _value_space(self.policy, out, target)
                joint, parts = losses.aux_joint_loss(aux_value, aux_target, self._dev_group(mb, "before_aux"),
                                                     out.logp, cfg.beta_clone)
                stats["aux_joint_loss"].append(float(joint.detach()))
                stats["aux_value_loss"].append(float(parts["aux_value"]))
                stats["aux_kl"].append(float(parts["aux_kl"]))
                stats["aux_grad_norm"].append(self._step(self.aux_optim, self.policy, joint))
                critic_out = self._forward(self.critic, mb, "critic", mb.tensors["critic_first"])
                critic_value, (critic_target,) = _value_space(self.critic, critic_out, target)
                value_loss = losses.clipped_value_loss(critic_value, critic_target, critic_target, 0.0)
                stats["aux_critic_value_loss"].append(float(value_loss.detach()))
                self._step(self.critic_optim, self.critic, value_loss)
        self.buffer.clear()
        self.counters.aux_phases += 1
        return {k: float(np.mean(v)) for k, v in stats.items()}

    def _aux_sample(self, data: ChunkBatch) -> ChunkBatch:
        """``learner.aux_fraction`` of B's chunks, drawn at random in whole minibatches (the shared generator: every
        data-parallel rank draws the same ones); all of B at 1."""
        if self.cfg.aux_fraction >= 1.0:
            return data
        size = self.cfg.minibatch_chunks
        n_keep = min(data.n_chunks, size * max(1, math.ceil(self.cfg.aux_fraction * data.n_chunks / size)))
        return data.select(torch.randperm(data.n_chunks, generator=self.generator)[:n_keep].sort().values)

    def finish_iteration(self) -> int:
        """Close an iteration: the policy now holds a new version; returns it."""
        self.counters.policy_version += 1
        return self.counters.policy_version

    def pass_over(self, chunks: list[Chunk]) -> int:
        """A batch seen and not trained on (the shell's reward warm-up): its env steps count towards the budget,
        the weights are unchanged and go out as a new version; returns it."""
        n_steps = sum(len(c.first_t) for c in chunks)
        self.counters.env_steps += n_steps
        self.counters.env_steps_passed_over += n_steps
        return self.finish_iteration()

    def iteration(self, chunks: list[Chunk], rewards_t: list[np.ndarray],
                  before_aux: Callable[[], None] | None = None) -> dict[str, float]:
        """prepare → policy phase → (``before_aux()``, aux phase if due) → new version.

        The metrics carry each part's wall time (``seconds/prepare``, ``seconds/policy_phase``,
        ``seconds/aux_phase``; the aux phase's excludes ``before_aux``)."""
        t0 = time.perf_counter()
        batch = self.prepare(chunks, rewards_t)
        t1 = time.perf_counter()
        metrics = self.policy_phase(batch)
        t2 = time.perf_counter()
        metrics.update({"seconds/prepare": t1 - t0, "seconds/policy_phase": t2 - t1, "seconds/aux_phase": 0.0})
        if self.aux_due():
            try:
                if before_aux is not None:
                    before_aux()
                t3 = time.perf_counter()
                metrics.update(self.aux_phase())
                metrics["seconds/aux_phase"] = time.perf_counter() - t3
            except IterationInterrupted:
                self.finish_iteration()   # the policy phase completed and is counted: its weights get a version
                raise
        metrics["policy_version"] = self.finish_iteration()
        return metrics

    # ------------------------------------------------------------ helpers

    def _forward(self, model, mb: ChunkBatch, state_name: str, first_bt: torch.Tensor):
        out, _ = model(mb.tensors["obs"].to(self.device), first_bt.to(self.device),
                       _to_device(mb.states[state_name], self.device))
        return out

    def _dev_group(self, mb: ChunkBatch, prefix: str) -> dict[str, torch.Tensor]:
        return {k: v.to(self.device) for k, v in mb.group(prefix).items()}

    def _minibatches(self, n_chunks: int) -> list[torch.Tensor]:
        """The chunk indices this process trains on in each minibatch (all of them; a data-parallel rank's share
        in :class:`learner.data_parallel.DataParallelPPG`)."""
        return minibatch_indices(n_chunks, self.cfg.minibatch_chunks, self.generator)

    def reduce_gradients(self, params: list[nn.Parameter]) -> None:
        """Between backward and the gradient clip: nothing here; data-parallel ranks average gradients."""

    def _step(self, optim: torch.optim.Optimizer, model: nn.Module, loss: torch.Tensor) -> float:
        optim.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for group in optim.param_groups for p in group["params"]]
        self.reduce_gradients(params)
        grad_norm = torch.nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm)
        optim.step()
        self.counters.optimizer_steps += 1
        if self.stop_requested():
            raise IterationInterrupted("stop requested during an iteration")
        return float(grad_norm)

    def _proximal_logp(self, batch: ChunkBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """log π_old(a_t|s_t) [N,T] for the proximal clip centre (the policy as this phase starts), and the rows
        that needed a forward pass. A chunk acted by the version the policy holds now, with the float32 weights
        it holds, already carries that log-prob as its behaviour log-prob (actors on-policy,
        ``actor.chunks_ahead=0``), so only chunks of older versions are run through the policy."""
        logp_old = batch.tensors["behaviour_logp"].clone()
        stale = torch.nonzero(~batch.tensors["acted_by_current"]).flatten()
        if len(stale):
            older = batch.select(stale)
            logp_old[stale] = action_logp(self._snapshot_logp(older), older.group("action"))
        return logp_old, stale

    @torch.no_grad()
    def _snapshot_logp(self, data: ChunkBatch) -> dict[str, torch.Tensor]:
        self.policy.eval()
        parts = []
        for start in range(0, data.n_chunks, self.cfg.minibatch_chunks):
            mb = data.select(torch.arange(start, min(start + self.cfg.minibatch_chunks, data.n_chunks)))
            out = self._forward(self.policy, mb, "policy", mb.tensors["first"])
            parts.append({h: lp.cpu() for h, lp in out.logp.items()})
        return {h: torch.cat([p[h] for p in parts]) for h in parts[0]}

    # ------------------------------------------------------------ persistence

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(), "critic": self.critic.state_dict(), "prior": self.prior.state_dict(),
            "policy_optim": self.policy_optim.state_dict(), "aux_optim": self.aux_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "counters": dict(vars(self.counters)), "reward_normalizer": self.reward_normalizer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.prior.load_state_dict(state["prior"])
        self.policy_optim.load_state_dict(state["policy_optim"])
        self.aux_optim.load_state_dict(state["aux_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        known = {f.name for f in dataclasses.fields(Counters)}   # older checkpoints also held intake counters
        self.counters = Counters(**{k: v for k, v in state["counters"].items() if k in known})
        self.reward_normalizer.load_state_dict(state["reward_normalizer"])
        self.buffer.clear()          # the aux buffer is not checkpointed: the phase restarts after a resume
        self.critic_carry.reset()
        self.prior_carry.reset()


def _to_device(state, device):
    from common.models.policy_api import flatten_state, unflatten_state
    return unflatten_state(state, [None if t is None else t.to(device) for t in flatten_state(state)])


def _index_cpu(state, j: int):
    from common.models.policy_api import flatten_state, unflatten_state
    return unflatten_state(state, [None if t is None else t[j:j + 1].detach().cpu() for t in flatten_state(state)])


def _value_normalizer(model):
    return getattr(getattr(model, "value_head", None), "normalizer", None)


def _update_value_normalizer(model, targets: torch.Tensor) -> None:
    normalizer = _value_normalizer(model)
    if normalizer is not None:
        normalizer.update(targets)


def _value_space(model, out, *denormalized: torch.Tensor):
    """Value losses are taken where the head predicts: VPT's value head outputs a normalised value
    (EWMA-normalised targets, ``ScaledMSEHead``), so predictions, V_old and targets are compared in that
    space; models without a normaliser use the plain value. Returns (prediction, [tensors mapped])."""
    normalizer = _value_normalizer(model)
    if normalizer is None or out.value_normalized is None:
        return out.value.float(), list(denormalized)
    return out.value_normalized.float(), [normalizer.normalize(t).float() for t in denormalized]


def _explained_variance(pred: torch.Tensor, target: torch.Tensor) -> float:
    var = float(target.var())
    return float("nan") if var == 0 else 1.0 - float((target - pred).var()) / var
