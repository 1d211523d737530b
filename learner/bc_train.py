"""Behavioural cloning on sequences: loss = NLL + λ·KL(π_θ ‖ π_original) (thesis §3.2, table 3.1).

Unlike VPT's and the thesis' BC scripts (one step at a time, detached state, the reference evaluated with the
*trained* model's memory), each batch row is a ``seq_len``-step sequence of one lane of episodes with first
flags; gradients flow through the whole sequence; memory is carried (detached) to the lane's next sequence.
The frozen original policy runs over the same frames with its *own* memory, so the KL compares the two
policies on the same history.

Loss per batch = Σ_{b,t valid} [−log π_θ(a_t|o_≤t) + λ·KL(π_θ(·|o_≤t) ‖ π_orig(·|o_≤t))] / #valid, i.e. the
thesis' per-sample loss averaged like its ``/batch_size``. The batch goes through the network ``micro_batch``
lanes at a time with gradients summed (``learner/bc_memory.py``), so the defaults fit in memory.
Adam(lr, weight_decay), grad-norm clip, ReduceLROnPlateau on the mean training loss every ``scheduler_every``
batches; validation NLL on held-out
episodes; resumable checkpoints (policy + optimiser + scheduler + counters + finished episodes).
"""
from __future__ import annotations


import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.config import BCConfig
from common.fsutil import atomic_write
from common.metrics import MetricsLog
from common.data.loader import Batch, EpisodeFiles, ReaderSpec, SequenceLoader, count_lines
from common.models.policy_api import action_logp, cat_states, flatten_state, kl_divergence, unflatten_state

CHECKPOINT_DIR = "checkpoint"


def bc_loss(logp: dict[str, torch.Tensor], ref_logp: dict[str, torch.Tensor], actions: dict[str, torch.Tensor],
            mask_bt: torch.Tensor, kl_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean over valid steps of −log π_θ(a) + λ·KL(π_θ ‖ π_orig); the KL is minimised (gradient through π_θ)."""
    nll_bt = -action_logp(logp, actions)
    kl_bt = kl_divergence(logp, {h: lp.detach() for h, lp in ref_logp.items()})
    m = mask_bt.to(nll_bt.dtype)
    n = m.sum().clamp(min=1.0)
    nll, kl = (nll_bt * m).sum() / n, (kl_bt * m).sum() / n
    loss = nll + kl_weight * kl
    return loss, {"loss": float(loss.detach()), "nll": float(nll.detach()), "kl": float(kl.detach()),
                  "steps": int(m.sum())}


def trainable_parameters(policy: torch.nn.Module, cfg: BCConfig) -> list[torch.nn.Parameter]:
    """All parameters, or with ``freeze`` only those under ``trainable_prefixes`` (π head + last layer)."""
    chosen = []
    for name, p in policy.named_parameters():
        keep = (not cfg.freeze or any(name.startswith(pref) for pref in cfg.trainable_prefixes))
        if name.startswith("value_head."):
            keep = False   # BC has no value target; the value head keeps its weights
        p.requires_grad_(keep and p.requires_grad)
        if keep and p.requires_grad:
            chosen.append(p)
    if not chosen:
        raise ValueError(f"bc.freeze: no parameter name starts with any of {cfg.trainable_prefixes}")
    return chosen


def to_torch(batch: Batch, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    frames = torch.from_numpy(batch.frames_bthwc).to(device, non_blocking=True)
    first = torch.from_numpy(batch.first_bt).to(device)
    mask = torch.from_numpy(batch.mask_bt).to(device)
    actions = {h: torch.from_numpy(a).to(device) for h, a in batch.actions.items()}
    return frames, first, mask, actions


def detach_state(state):
    return unflatten_state(state, [None if t is None else t.detach() for t in flatten_state(state)])


def slice_state(state, lanes: slice):
    """The recurrent state of some lanes (every state leaf is batch-first)."""
    return unflatten_state(state, [None if t is None else t[lanes] for t in flatten_state(state)])


def slice_batch(batch: Batch, lanes: slice) -> Batch:
    return Batch(batch.frames_bthwc[lanes], {h: a[lanes] for h, a in batch.actions.items()}, batch.first_bt[lanes],
                 batch.mask_bt[lanes], batch.finished)


@dataclass
class Progress:
    """Everything besides the weights that a resumed run needs."""
    epoch: int = 0
    batches: int = 0              # optimiser steps so far (all epochs)
    steps: int = 0                # valid training steps so far
    finished: tuple = ()          # episodes fully trained on in the current epoch
    best_val_nll: float = math.inf


class BCTrainer:
    def __init__(self, policy: torch.nn.Module, reference: torch.nn.Module, cfg: BCConfig, out_dir: str | Path,
                 device: str | torch.device = "cpu", progress_bar: bool = True):
        self.cfg, self.out = cfg, Path(out_dir)
        self.device = torch.device(device)
        self.policy = policy.to(self.device).train()
        self.reference = reference.to(self.device).eval()
        for p in self.reference.parameters():
            p.requires_grad_(False)
        self.params = trainable_parameters(self.policy, cfg)
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.optimizer, mode="min", factor=cfg.scheduler_factor, patience=cfg.scheduler_patience,
            min_lr=cfg.scheduler_min_lr)
        self.progress = Progress()
        self.micro_batch = cfg.micro_batch or None    # lanes per forward/backward; plan_memory() picks it
        self.activation_bytes_per_lane = 0
        self.progress_bar = progress_bar
        self.loader_stats: dict = {}
        self.history: list[dict] = []
        self.out.mkdir(parents=True, exist_ok=True)
        self._metrics = MetricsLog(self.out, "bc")

    # ------------------------------------------------------------------ logging
    def log_metrics(self, kind: str, values: dict) -> None:
        row = {"kind": kind, "batch": self.progress.batches, "epoch": self.progress.epoch, "time": time.time(),
               **values}
        self.history.append(row)
        self._metrics.write(self.progress.batches, row, kind=kind)

    def close(self) -> None:
        self._metrics.close()

    # ------------------------------------------------------------------ one batch
    def plan_memory(self, spec: ReaderSpec) -> int:
        """Choose the lanes per forward/backward (learner/bc_memory.py); ConfigError when nothing fits."""
        from learner.bc_memory import activation_bytes_per_lane, fixed_bytes, plan_micro_batch
        per_lane = activation_bytes_per_lane(self.policy, self.cfg.seq_len, (spec.size, spec.size, 3), self.device)
        fixed = fixed_bytes(self.policy, sum(p.numel() for p in self.params))
        self.micro_batch = plan_micro_batch(self.cfg, per_lane, fixed)
        self.activation_bytes_per_lane = per_lane
        return self.micro_batch

    def forward_pair(self, batch: Batch, state, ref_state, backward: bool = False):
        """Policy and frozen reference over the batch, ``micro_batch`` lanes at a time. With ``backward`` each
        micro-batch's loss, weighted by its share of the batch's valid steps, is backpropagated at once (its
        graph freed), so the gradients add up to those of the whole batch's mean loss.
        Returns (metrics of the whole batch, policy state, reference state)."""
        lanes = batch.first_bt.shape[0]
        step = self.micro_batch or lanes
        n_valid = int(batch.mask_bt.sum())
        totals = {"loss": 0.0, "nll": 0.0, "kl": 0.0}
        states, ref_states = [], []
        for start in range(0, lanes, step):
            lane = slice(start, min(start + step, lanes))
            frames, first, mask, actions = to_torch(slice_batch(batch, lane), self.device)
            with torch.set_grad_enabled(backward):
                out, sub_state = self.policy(frames, first, slice_state(state, lane))
            with torch.no_grad():
                ref_out, sub_ref = self.reference(frames, first, slice_state(ref_state, lane))
            loss, m = bc_loss(out.logp, ref_out.logp, actions, mask, self.cfg.kl_weight)
            share = m["steps"] / max(n_valid, 1)
            if backward and m["steps"] > 0:
                (loss * share).backward()
            for key in totals:
                totals[key] += m[key] * share
            states.append(detach_state(sub_state))
            ref_states.append(sub_ref)
        return {**totals, "steps": n_valid}, cat_states(states), cat_states(ref_states)

    def train_step(self, batch: Batch, state, ref_state):
        self.optimizer.zero_grad(set_to_none=True)
        metrics, state, ref_state = self.forward_pair(batch, state, ref_state, backward=True)
        if metrics["steps"] > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.cfg.max_grad_norm)
            self.optimizer.step()
            metrics["grad_norm"] = float(grad_norm)
        return metrics, state, ref_state

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def validate(self, episodes: list[EpisodeFiles], spec: ReaderSpec) -> dict:
        """Mean NLL / KL / loss per valid step over the held-out episodes (first val_max_batches batches)."""
        if not episodes:
            return {}
        cfg = self.cfg
        was_training = self.policy.training
        self.policy.eval()
        lanes = min(cfg.batch_size, len(episodes))
        state, ref_state = self.policy.initial_state(lanes), self.reference.initial_state(lanes)
        totals = dict(nll=0.0, kl=0.0, loss=0.0, steps=0)
        with SequenceLoader(episodes, spec, lanes, cfg.seq_len, num_workers=cfg.num_workers,
                            worker_kind=cfg.worker_kind, prefetch=cfg.prefetch, seed=cfg.split_seed) as loader:
            for i, batch in enumerate(loader):
                if cfg.val_max_batches and i >= cfg.val_max_batches:
                    break
                m, state, ref_state = self.forward_pair(batch, state, ref_state)
                for k in ("nll", "kl", "loss"):
                    totals[k] += m[k] * m["steps"]
                totals["steps"] += m["steps"]
            skipped = loader.stats["episodes_skipped"] + loader.stats["episodes_cut_short"]
        self.policy.train(was_training)
        n = max(totals["steps"], 1)
        return {"nll": totals["nll"] / n, "kl": totals["kl"] / n, "loss": totals["loss"] / n,
                "steps": totals["steps"], "episodes_skipped": skipped}

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self) -> Path:
        """<out>/checkpoint/{policy.safetensors, trainer.pt}, each written with common.fsutil.atomic_write."""
        from safetensors.torch import save
        folder = self.out / CHECKPOINT_DIR
        folder.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().contiguous() for k, v in self.policy.state_dict().items()}
        trainer = {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                   "progress": asdict(self.progress)}
        atomic_write(folder / "policy.safetensors", save(state))
        atomic_write(folder / "trainer.pt", lambda fh: torch.save(trainer, fh))
        return folder

    def load_checkpoint(self) -> bool:
        """Resume from <out>/checkpoint if it is there; returns whether it was."""
        folder = self.out / CHECKPOINT_DIR
        if not (folder / "trainer.pt").is_file():
            return False
        from safetensors.torch import load_file
        self.policy.load_state_dict(load_file(str(folder / "policy.safetensors"), device=str(self.device)))
        saved = torch.load(folder / "trainer.pt", map_location=self.device, weights_only=True)
        self.optimizer.load_state_dict(saved["optimizer"])
        self.scheduler.load_state_dict(saved["scheduler"])
        p = saved["progress"]
        self.progress = Progress(p["epoch"], p["batches"], p["steps"], tuple(p["finished"]), p["best_val_nll"])
        return True

    # ------------------------------------------------------------------ the loop
    def fit(self, train: list[EpisodeFiles], val: list[EpisodeFiles], spec: ReaderSpec) -> dict:
        cfg, prog = self.cfg, self.progress
        if self.micro_batch is None:
            self.plan_memory(spec)
        total_steps = sum(count_lines(j) for ep in train for _, j in ep.recordings)
        per_epoch = max(1, math.ceil(total_steps / (cfg.batch_size * cfg.seq_len)))
        total = per_epoch * cfg.epochs if not cfg.max_batches else min(cfg.max_batches, per_epoch * cfg.epochs)
        if prog.batches == 0:
            self.log_metrics("val", self.validate(val, spec))
        bar = tqdm(total=total, initial=min(prog.batches, total), desc="bc", unit="batch",
                   disable=not self.progress_bar, dynamic_ncols=True)
        window: list[float] = []
        wait_s, t_start = 0.0, time.perf_counter()
        stop = False
        while prog.epoch < cfg.epochs and not stop:
            lanes = cfg.batch_size
            state, ref_state = self.policy.initial_state(lanes), self.reference.initial_state(lanes)
            finished = set(prog.finished)
            loader = SequenceLoader(train, spec, lanes, cfg.seq_len, num_workers=cfg.num_workers,
                                    worker_kind=cfg.worker_kind, prefetch=cfg.prefetch,
                                    seed=cfg.split_seed * 1000 + prog.epoch, exclude=finished)
            with loader:
                for batch in loader:
                    metrics, state, ref_state = self.train_step(batch, state, ref_state)
                    finished.update(batch.finished)
                    if metrics["steps"] == 0:
                        continue
                    prog.batches += 1
                    prog.steps += metrics["steps"]
                    prog.finished = tuple(sorted(finished))
                    window.append(metrics["loss"])
                    bar.update(1)
                    bar.set_postfix(loss=f"{metrics['loss']:.3f}", nll=f"{metrics['nll']:.3f}",
                                    kl=f"{metrics['kl']:.4f}", lr=f"{self.optimizer.param_groups[0]['lr']:.1e}")
                    if cfg.scheduler and prog.batches % cfg.scheduler_every == 0:
                        self.scheduler.step(float(np.mean(window)))
                    if prog.batches % cfg.scheduler_every == 0 or prog.batches == 1:
                        self.log_metrics("train", {**metrics, "mean_loss": float(np.mean(window)),
                                                   "lr": self.optimizer.param_groups[0]["lr"],
                                                   "data_wait_frac": loader.stats["wait_s"] /
                                                   max(time.perf_counter() - t_start, 1e-9)})
                    if prog.batches % cfg.scheduler_every == 0:
                        window = []
                    if cfg.val_every and prog.batches % cfg.val_every == 0:
                        self.log_metrics("val", self.validate(val, spec))
                    if prog.batches % cfg.checkpoint_every == 0:
                        self.save_checkpoint()
                    if cfg.max_batches and prog.batches >= cfg.max_batches:
                        stop = True
                        break
                wait_s += loader.stats["wait_s"]
                self.loader_stats = {k: self.loader_stats.get(k, 0) + v for k, v in loader.stats.items()}
                for message in loader.messages:
                    tqdm.write(f"bc: {message}")
            if not stop:
                prog.epoch += 1
                prog.finished = ()
        bar.close()
        elapsed = time.perf_counter() - t_start
        final_val = self.validate(val, spec)
        self.log_metrics("val", final_val)
        self.save_checkpoint()
        first_val = next((r for r in self.history if r["kind"] == "val" and r.get("steps")), {})
        summary = {"batches": prog.batches, "train_steps": prog.steps, "epochs_done": prog.epoch,
                   "micro_batch": self.micro_batch, "activation_gb_per_lane": self.activation_bytes_per_lane / 2**30,
                   "val_nll_first": first_val.get("nll"), "val_nll_final": final_val.get("nll"),
                   "data_wait_frac": wait_s / max(elapsed, 1e-9), "data_wait_s": wait_s,
                   "data_first_batch_wait_s": self.loader_stats.get("first_batch_wait_s", 0.0), "seconds": elapsed,
                   **{f"train_{k}": v for k, v in self.loader_stats.items() if k.startswith("episodes_")}}
        self.log_metrics("summary", summary)
        return summary
