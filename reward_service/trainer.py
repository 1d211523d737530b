"""The pure core of the reward service: continuous Bradley–Terry training of the ensemble (no Zenoh).

The shell feeds preferences in sequence order with :meth:`RewardTrainer.add`; each new preference earns
``steps_per_pref`` training steps, spent by :meth:`train_some`.  Every ``eval_every`` steps the trainer validates
(ensemble accuracy and loss on held-out preferences, agreement with the oracle where true returns exist),
adapts each member's L2 strength, and refits the reward normalisation on recent segments.  :meth:`should_publish`
says when the weights are worth publishing (they beat the published weights, or ``publish_every`` steps passed;
"beat" is judged on the newest held-out pairs, which both models are scored on at each validation — a copy of the
published weights is kept for it — so the judgement is like with like and on the clips the policy makes now, not
on pairs from when the published model went out; "beat" means more of those pairs ordered right, the loss deciding
only between equal accuracies: the learner rescales r̂ to a fixed std, so how confident the returns are is thrown
away and the order is what it uses), and
:meth:`export_weights` stamps a new version.  :meth:`state_dict` / :meth:`load_state_dict` checkpoint everything
needed to resume (ensemble, optimiser, L2 strengths, normaliser, counters, last sequence number).
"""
from __future__ import annotations

import copy
import json
import math

import numpy as np
import torch

from common.config import RewardConfig
from reward_service.augment import shift_segments
from reward_service.bt_loss import bradley_terry_loss, preference_prob
from reward_service.reward_form import PAIRED_FORMS, input_channels, segment_returns, step_rewards
from reward_service.buffer import PairBatch, PreferenceBuffer, PreferenceSample
from reward_service.ensemble import AdaptiveL2, RewardEnsemble
from reward_service.normalise import RewardNormaliser
from reward_service.scoring import RewardScorer, export_weights


def net_kwargs(cfg: RewardConfig, frame_size: int | None = None, frame_channels: int = 3) -> dict:
    """The network kwargs: ``reward.arch_kwargs`` JSON, with the small net's input size defaulting to the env's,
    and its input channels to those of the env's frames in ``reward.form`` where they are more than RGB."""
    kwargs = json.loads(cfg.arch_kwargs) if cfg.arch_kwargs else {}
    if cfg.arch in ("small", "inventory") and frame_size and "input_hw" not in kwargs:
        kwargs["input_hw"] = int(frame_size)
    if frame_channels != 3:
        kwargs.setdefault("in_channels", input_channels(cfg.form, frame_channels))
    return kwargs


class CheckpointMismatch(ValueError):
    """A readable checkpoint of another reward net than the config asks for."""


class RewardTrainer:
    def __init__(self, cfg: RewardConfig, arch_kwargs: dict | None = None, seed: int = 0):
        self.cfg, self.seed = cfg, seed
        self.device = torch.device(cfg.device)
        self.ensemble = RewardEnsemble(cfg.arch, arch_kwargs or {}, cfg.ensemble_size, seed,
                                       cfg.form).to(self.device)
        self.optimizer = torch.optim.Adam(self.ensemble.parameters(), lr=cfg.lr)
        self.l2 = AdaptiveL2(cfg.ensemble_size, cfg.l2_init, cfg.l2_ratio_low, cfg.l2_ratio_high,
                             enabled=cfg.l2_adapt)
        self.buffer = PreferenceBuffer(cfg.buffer_size, cfg.ensemble_size, cfg.val_fraction, seed)
        self.normaliser = RewardNormaliser(cfg.ensemble_size, cfg.norm_target_std)
        self.normaliser_step = -1   # the training step whose weights the normaliser was fit on
        self.rng = np.random.default_rng([seed, 7])
        self.step = 0                 # training steps taken
        self.version = 0              # last exported weights version
        self.last_seq = 0             # highest preference sequence number trained into the buffer
        self.prefs_trained = 0        # preferences added since the start of the run (survives restarts)
        self.budget = 0               # training steps still earned by preferences
        self.pretrained = 0           # 1 once `--pretrain` finished (a restart does not pretrain again)
        self.published: RewardEnsemble | None = None   # a copy of the weights last published: the gate's rival
        self.steps_at_publish = 0
        self.seq_at_publish = 0       # last_seq when the published weights went out
        self.seq_at_step = 0          # last_seq at the newest training step
        self.publish_at_seq = 0       # a model trained since this label came goes out at once, gate or not (0 off)
        self.last_eval: dict = {}

    # ------------------------------------------------------------------ data
    def add(self, sample: PreferenceSample) -> None:
        """Add one preference (in sequence order).  One at or below ``last_seq`` (a replay refilling the buffer
        after a restart) is buffered but neither counts as new nor earns training steps. ValueError for frames
        the nets do not take (another frame size: the buffer's check; other channels, e.g. with and without
        env.event_memory: this one)."""
        channels = self.ensemble.frame_channels
        for frames in (sample.obs_a_thwc, sample.obs_b_thwc):
            if getattr(frames, "ndim", 0) == 4 and frames.shape[-1] != channels:
                raise ValueError(f"preference {sample.seq}: frames of {frames.shape[-1]} channels, the reward nets "
                                 f"take {channels} (env.event_memory must agree across services)")
        self.buffer.add(sample)
        if sample.seq > self.last_seq:
            self.last_seq = sample.seq
            self.prefs_trained += 1
            self.budget += self.cfg.steps_per_pref

    @property
    def ready(self) -> bool:
        return self.buffer.n_train >= max(self.cfg.min_prefs, 1)

    # ------------------------------------------------------------------ training
    def _member_pair_losses(self, batch: PairBatch, training: bool = False, ensemble: RewardEnsemble | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-member returns and Bradley–Terry losses: (R_a [M,B], R_b [M,B], loss [M,B]).  ``training`` adds
        what only a training step has: each clip moved by a random offset (``reward.augment_shift``) and
        λ·Σ_t |r̂_t| over both clips' steps in the loss (``reward.sparsity``); validation and the gate score
        the clips as they are, by the Bradley–Terry loss alone. ``ensemble``: another set of weights (the gate's
        published copy) in place of the trained one."""
        frames = torch.from_numpy(batch.frames_nhwc).to(self.device)
        lengths = np.bincount(batch.segment_index_n, minlength=2 * batch.n_pairs).tolist()   # packed in order
        sparsity = self.cfg.sparsity if training else 0.0
        if training:
            frames = shift_segments(frames, lengths, self.cfg.augment_shift, self.rng)
        mu_b = torch.from_numpy(batch.mu_b).to(self.device)
        ensemble = self.ensemble if ensemble is None else ensemble
        rewards_mn = ensemble.member_rewards(frames, lengths)
        returns = segment_returns(rewards_mn, lengths, ensemble.form)
        ret_a, ret_b = returns[:, 0::2], returns[:, 1::2]
        loss_mb = bradley_terry_loss(ret_a, ret_b, mu_b, self.cfg.random_response, self.cfg.label_smoothing)
        if sparsity > 0.0:   # a Laplace prior on each step's reward: quiet steps pay 0, as the env's reward
            abs_sums = segment_returns(rewards_mn.abs(), lengths, self.ensemble.form)
            loss_mb = loss_mb + sparsity * (abs_sums[:, 0::2] + abs_sums[:, 1::2])
        return ret_a, ret_b, loss_mb

    def train_step(self) -> dict:
        """One Adam step on every member: bootstrap-weighted BT loss + that member's adaptive L2."""
        self.ensemble.train()
        batch = self.buffer.sample_train(self.cfg.batch_size, self.rng)
        counts_mb = torch.from_numpy(batch.counts_mb).to(self.device)
        _, _, loss_mb = self._member_pair_losses(batch, training=True)
        data_loss_m = (counts_mb * loss_mb).sum(1) / counts_mb.sum(1).clamp_min(1.0)
        l2_m = torch.stack([self.l2.strength[m] * self.ensemble.l2_penalty(m) for m in range(len(data_loss_m))])
        total = (data_loss_m + l2_m).sum()
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.ensemble.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        self.step += 1
        return {"step": self.step, "train_loss": float(data_loss_m.detach().mean()), "grad_norm": float(grad_norm)}

    def train_some(self, max_steps: int) -> list[dict]:
        """Spend up to ``max_steps`` of the earned budget; validates every ``eval_every`` steps."""
        logs = []
        while self.budget > 0 and max_steps > 0 and self.ready:
            log = self.train_step()
            self.seq_at_step = self.last_seq
            self.budget -= 1
            max_steps -= 1
            if self.step % self.cfg.eval_every == 0:
                log.update(self.evaluate())
            logs.append(log)
        return logs

    def fit_epochs(self, epochs: int, patience: int = 0, progress=None, should_stop=None) -> list[dict]:
        """Pretraining: ``epochs`` passes over the training split (the thesis: 200 epochs on ~1000 labels).

        Validates after every epoch; with ``patience`` > 0 it stops after that many epochs without a lower
        validation loss and restores the best ensemble (early stopping — the thesis trained blind).
        ``should_stop()`` (e.g. a SIGTERM flag) ends it early, after the current epoch.
        """
        logs: list[dict] = []
        steps_per_epoch = max(1, math.ceil(self.buffer.n_train / self.cfg.batch_size))
        best_loss, best_state, since_best = math.inf, None, 0
        for epoch in range(epochs):
            if should_stop is not None and should_stop():
                break
            for _ in range(steps_per_epoch):
                logs.append(self.train_step())
            logs[-1].update(self.evaluate(), epoch=epoch + 1)
            if progress is not None:
                progress.update(1)
                progress.set_postfix(val_loss=logs[-1].get("val_loss"), val_acc=logs[-1].get("val_acc"))
            val_loss = logs[-1].get("val_loss", math.nan)
            if not math.isfinite(val_loss):
                continue
            if val_loss < best_loss:
                best_loss, since_best = val_loss, 0
                best_state = {k: v.detach().clone() for k, v in self.ensemble.state_dict().items()}
            else:
                since_best += 1
                if patience and since_best >= patience:
                    break
        if best_state is not None and patience:
            self.ensemble.load_state_dict(best_state)
            logs[-1].update(self.evaluate(), restored_best=True)
        return logs

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def _eval_split(self, seqs: list[int], ensemble: RewardEnsemble | None = None) -> dict:
        ensemble = self.ensemble if ensemble is None else ensemble
        ensemble.eval()
        batch = self.buffer.batch(seqs, bootstrap=False)
        ret_a, ret_b, loss_mb = self._member_pair_losses(batch, ensemble=ensemble)
        mu_b = torch.from_numpy(batch.mu_b).to(self.device)
        true_diff_b = torch.from_numpy(batch.true_diff_b).to(self.device)
        p_ens = preference_prob(ret_a, ret_b).mean(0)  # ensemble P(a ≻ b): mean of the members' (eq. 3.10)
        decided = mu_b != 0.5                          # accuracy counts strict preferences only
        correct = ((p_ens > 0.5) == (mu_b > 0.5))[decided]
        known = torch.isfinite(true_diff_b) & (true_diff_b != 0)
        oracle = ((p_ens > 0.5) == (true_diff_b > 0))[known]
        label_oracle = ((mu_b > 0.5) == (true_diff_b > 0))[known & decided]

        def frac(x):
            return float(x.float().mean()) if len(x) else math.nan
        correct_b = torch.where(decided, ((p_ens > 0.5) == (mu_b > 0.5)).float(), torch.nan)
        return {"loss_m": loss_mb.mean(1).cpu().tolist(), "loss_b": loss_mb.mean(0).cpu().tolist(),
                "correct_b": correct_b.cpu().tolist(),
                "acc": frac(correct), "oracle_agreement": frac(oracle),
                "label_oracle_agreement": frac(label_oracle), "n": len(seqs)}

    def evaluate(self) -> dict:
        """Validation metrics; adapts L2 per member and refits the normaliser."""
        cap = self.cfg.eval_max_pairs
        val_seqs = self.buffer.seqs("val")[-cap:]
        train_seqs = self.buffer.seqs("train")
        if len(train_seqs) > cap:
            train_seqs = [train_seqs[i] for i in sorted(self.rng.choice(len(train_seqs), cap, replace=False))]
        out: dict = {"step": self.step}
        if train_seqs:
            tr = self._eval_split(train_seqs)
            out.update(train_eval_loss=float(np.mean(tr["loss_m"])), train_acc=tr["acc"])
        if val_seqs:
            va = self._eval_split(val_seqs)
            out.update(val_loss=float(np.mean(va["loss_m"])), val_acc=va["acc"], val_n=va["n"],
                       oracle_agreement=va["oracle_agreement"], label_oracle_agreement=va["label_oracle_agreement"])
            if train_seqs and len(val_seqs) >= 8:  # too few held-out pairs make the ratio noise
                out["l2"] = [self.l2.update(m, tr["loss_m"][m], va["loss_m"][m]) for m in range(len(va["loss_m"]))]
        gate = self._gate_comparison(val_seqs, va) if val_seqs else None
        if gate is not None:
            (out["gate_loss"], out["gate_published_loss"], out["gate_acc"], out["gate_published_acc"],
             out["gate_n"]) = gate
        self.refit_normaliser()
        self.last_eval = out
        return out

    @torch.no_grad()
    def refit_normaliser(self) -> None:
        segments = self.buffer.recent_segments(self.cfg.norm_segments)
        if not segments:
            return
        if self.ensemble.form == "potential" or self.ensemble.form in PAIRED_FORMS:   # step rewards: whole segments
            lengths = np.array([len(seg) for seg in segments])
            n_kept = max(1, int(np.searchsorted(np.cumsum(lengths), self.cfg.norm_max_frames, side="right")))
            frames, lengths = np.concatenate(segments[:n_kept]), lengths[:n_kept]
            cut_t = np.zeros(len(frames) - 1, bool)
            cut_t[np.cumsum(lengths)[:-1] - 1] = True            # o_{t+1} starts the next segment
            rewards_mt = step_rewards(torch.from_numpy(self.scorer().member_rewards(frames, lengths.tolist())),
                                      torch.from_numpy(cut_t), self.ensemble.form)[:, ~cut_t]
            if rewards_mt.shape[1] >= 2:   # events: the typical step (nothing happens) pays 0
                self.normaliser.fit(rewards_mt.numpy(), "median" if self.ensemble.form in PAIRED_FORMS else "mean")
                self.normaliser_step = self.step
            return
        frames = np.concatenate(segments)
        if len(frames) > self.cfg.norm_max_frames:
            frames = frames[np.sort(self.rng.choice(len(frames), self.cfg.norm_max_frames, replace=False))]
        if len(frames) >= 2:
            self.normaliser.fit(self.scorer().member_rewards(frames))
            self.normaliser_step = self.step

    def refit_normaliser_if_stale(self) -> None:
        """Refit unless the normaliser was fit on the weights held now. Between validations the weights move on,
        and the members' raw rewards spread by a few hundredths, so a normaliser fit on older weights offsets
        every reward by whole stds in whatever scores them: published weights, and a checkpoint's (a resumed
        service, an evaluation, a frozen-model run)."""
        if self.normaliser_step != self.step:
            self.refit_normaliser()

    def checkpoint_state(self) -> dict:
        """:meth:`state_dict` with the normaliser fit on the weights it holds."""
        self.refit_normaliser_if_stale()
        return self.state_dict()

    # ------------------------------------------------------------------ publishing
    def _gate_comparison(self, seqs: list[int], now: dict) -> tuple[float, float, float, float, int] | None:
        """(loss now, the published weights' loss, accuracy now, the published weights' accuracy, n) on the
        validation pairs ``seqs`` (``now``: this model's ``_eval_split`` of them); accuracies over the strict
        preferences (nan if none). None before anything was published."""
        if self.published is None:
            return None
        published = self._eval_split(seqs, self.published)

        def accuracy(correct: list[float]) -> float:
            decided = [c for c in correct if not math.isnan(c)]
            return float(np.mean(decided)) if decided else math.nan
        return (float(np.mean(now["loss_b"])), float(np.mean(published["loss_b"])),
                accuracy(now["correct_b"]), accuracy(published["correct_b"]), len(seqs))

    def _keep_published(self) -> None:
        """Copy the weights going out (the gate's rival until the next version)."""
        if self.published is None:
            self.published = copy.deepcopy(self.ensemble)
        else:
            self.published.load_state_dict(self.ensemble.state_dict())

    MIN_GATE_PAIRS = 8   # fewer held-out pairs judge nothing: the new model goes out

    @classmethod
    def _gate_passed(cls, ev: dict) -> bool:
        """More of the gate's pairs ordered right, or as many at a lower loss (nan accuracies count as equal);
        passed with too few pairs to judge by (a first model scored on one "equal" pair kept out all others)."""
        if ev["gate_n"] < cls.MIN_GATE_PAIRS:
            return True
        acc, published_acc = ev["gate_acc"], ev["gate_published_acc"]
        if not (math.isnan(acc) or math.isnan(published_acc)) and acc != published_acc:
            return acc > published_acc
        return ev["gate_loss"] < ev["gate_published_loss"]

    def should_publish(self) -> bool:
        """Publish when the model beats the published weights on the newest validation pairs (both scored on them
        at each evaluation: :meth:`_gate_passed`), or ``publish_every`` steps passed. With too few held-out pairs
        to judge by (the first model goes out before any pair is held out) the new model goes out at each
        evaluation: otherwise the policy would train on a model of a handful of labels for ``publish_every``
        steps, which on a shared CPU is most of a run."""
        if self.step == 0 or self.step == self.steps_at_publish:
            return False
        if self.seq_at_publish < self.publish_at_seq <= self.seq_at_step:
            return True   # the learner's reward warm-up waits for this label: a noisy gate must not hold it
        ev = self.last_eval
        if ev.get("step") == self.step and "val_loss" in ev and (
                "gate_loss" not in ev or self._gate_passed(ev)):
            return True
        return self.step - self.steps_at_publish >= self.cfg.publish_every or self.version == 0

    def export_weights(self, new_version: bool = True) -> bytes:
        """The weights blob (safetensors with everything needed to rebuild), stamped with a new version unless
        ``new_version`` is False (re-serving the checkpointed version after a restart)."""
        self._keep_published()
        if not new_version:
            return export_weights(self.ensemble, self.normaliser, self.version, self.last_seq,
                                  self.cfg.random_response)
        self.refit_normaliser_if_stale()
        self.version += 1
        self.steps_at_publish, self.seq_at_publish = self.step, self.last_seq
        return export_weights(self.ensemble, self.normaliser, self.version, self.last_seq, self.cfg.random_response)

    def scorer(self) -> RewardScorer:
        """A scorer sharing this trainer's networks (eval mode while it scores; training re-enables train mode)."""
        return RewardScorer(self.ensemble, self.normaliser, self.version, self.last_seq, self.cfg.score_batch,
                            self.device)

    # ------------------------------------------------------------------ checkpoint
    def state_dict(self) -> dict:
        return {"ensemble": self.ensemble.state_dict(), "optimizer": self.optimizer.state_dict(),
                "l2": list(self.l2.strength), "norm": self.normaliser.to_json(),
                "counters": {"step": self.step, "version": self.version, "last_seq": self.last_seq,
                             "prefs_trained": self.prefs_trained, "budget": self.budget,
                             "steps_at_publish": self.steps_at_publish, "pretrained": self.pretrained},
                **self.ensemble.describe()}   # arch, arch_kwargs, ensemble_size, form: the net this checkpoint holds

    def load_state_dict(self, state: dict) -> None:
        form = state.get("form", "frame")   # checkpoints before reward.form held frame-form nets
        if state["arch"] != self.ensemble.arch or json.loads(state["arch_kwargs"]) != self.ensemble.arch_kwargs \
                or form != self.ensemble.form:
            raise CheckpointMismatch(f"checkpoint is for reward net {state['arch']} {state['arch_kwargs']} ({form} "
                                     f"form), config asks for {self.ensemble.arch} {self.ensemble.arch_kwargs} "
                                     f"({self.ensemble.form} form)")
        self.ensemble.load_state_dict(state["ensemble"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.l2.strength = [float(v) for v in state["l2"]]
        self.normaliser = RewardNormaliser.from_json(state["norm"], self.ensemble.n_members)
        self.normaliser_step = int(state["counters"]["step"])
        for key, value in state["counters"].items():
            setattr(self, key, int(value))
        self.published = None   # a restarted service re-serves these weights (export_weights(new_version=False))
        self.seq_at_publish = self.last_seq   # ... which have seen every label it holds: no warm-up publish again
