"""Reward weights as a self-describing blob, and the scorer every consumer (learner, preference service) uses.

The blob is safetensors bytes: tensors ``member<m>.<param>`` plus str -> str metadata that rebuilds the ensemble
with no config — ``arch``, ``arch_kwargs`` (JSON), ``ensemble_size``, ``form``, ``norm`` (JSON normalisation stats),
``version``, ``pref_seq`` (the last preference sequence number the weights have seen), ``random_response``.

``RewardScorer.score_steps(sequences)`` returns the normalised ensemble reward of each step, in the ensemble's
``form`` (metadata ``form``; blobs without it are ``frame``): f(o_t), g(o_t, o_{t+1}) for ``transition``, or
φ(o_{t+1}) − φ(o_t) for ``potential`` (:mod:`reward_service.reward_form`). Scoring is always in eval mode and without gradients (the thesis scored in
train mode, so Dropout and BatchNorm made its rewards random).
"""
from __future__ import annotations

import json

import numpy as np
import torch

from common.weights_blob import WeightsBlobError, pack_state, unpack_state
from common.models.reward_net import build_reward_net
from reward_service.ensemble import RewardEnsemble
from reward_service.normalise import RewardNormaliser
from reward_service.reward_form import FRAME_CHANNELS, PAIRED_FORMS, check_form, net_input, segment_returns, step_rewards

WEIGHTS_FORMAT = "hppg-reward/1"


class RewardWeightsError(WeightsBlobError):
    """A reward weights blob is malformed or does not match the architecture it names."""


def export_weights(ensemble: RewardEnsemble, normaliser: RewardNormaliser, version: int, pref_seq: int,
                   random_response: float = 0.1) -> bytes:
    """Serialise ``ensemble`` + normalisation stats into safetensors bytes (see module docstring)."""
    tensors = {f"member{m}.{name}": t for m, member in enumerate(ensemble.members)
               for name, t in member.state_dict().items()}
    metadata = {"format": WEIGHTS_FORMAT, **ensemble.describe(), "norm": normaliser.to_json(),
                "version": str(int(version)), "pref_seq": str(int(pref_seq)),
                "random_response": repr(float(random_response))}
    return pack_state(tensors, metadata)


class RewardScorer:
    """Normalised ensemble rewards from frames; built from a weights blob alone."""

    def __init__(self, ensemble: RewardEnsemble, normaliser: RewardNormaliser, version: int = 0,
                 pref_seq: int = 0, batch_size: int = 256, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.ensemble = ensemble.to(self.device).eval()
        self.normaliser = normaliser
        self.version, self.pref_seq, self.batch_size = int(version), int(pref_seq), int(batch_size)

    @classmethod
    def from_weights(cls, blob: bytes, batch_size: int = 256, device: str | torch.device = "cpu") -> "RewardScorer":
        try:
            tensors, meta = unpack_state(blob)
        except RewardWeightsError:
            raise
        except WeightsBlobError as exc:
            raise RewardWeightsError(str(exc)) from None
        if meta.get("format") != WEIGHTS_FORMAT:
            raise RewardWeightsError(f"reward weights: format {meta.get('format')!r}, expected {WEIGHTS_FORMAT!r}")
        try:
            n_members = int(meta["ensemble_size"])
            arch_kwargs = json.loads(meta["arch_kwargs"])
            version, pref_seq = int(meta["version"]), int(meta["pref_seq"])
            normaliser = RewardNormaliser.from_json(meta["norm"], n_members)
            form = check_form(meta.get("form", "frame"))
        except (KeyError, ValueError, TypeError) as exc:
            raise RewardWeightsError(f"reward weights: bad metadata: {exc!r}") from None
        if not isinstance(arch_kwargs, dict) or not 1 <= n_members <= 64:
            raise RewardWeightsError(f"reward weights: bad arch_kwargs / ensemble_size {n_members}")
        try:
            _check_sizes(meta["arch"], arch_kwargs, n_members, tensors)
            ensemble = RewardEnsemble(meta["arch"], arch_kwargs, n_members, form=form)
            for m, member in enumerate(ensemble.members):
                prefix = f"member{m}."
                member.load_state_dict({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)},
                                       strict=True)
            if any(not k.startswith(tuple(f"member{m}." for m in range(n_members))) for k in tensors):
                raise RewardWeightsError("reward weights: tensors for members beyond ensemble_size")
        except RewardWeightsError:
            raise
        except Exception as exc:  # bad arch / kwargs, or load_state_dict: shape or name mismatch
            raise RewardWeightsError(f"reward weights do not match arch {meta.get('arch')!r}: {exc}") from None
        if not all(torch.isfinite(t).all() for t in tensors.values() if t.is_floating_point()):
            raise RewardWeightsError("reward weights: non-finite parameters")
        return cls(ensemble, normaliser, version, pref_seq, batch_size, device)

    @property
    def n_members(self) -> int:
        return self.ensemble.n_members

    @torch.inference_mode()
    def member_rewards(self, frames_nhwc: np.ndarray, lengths: list[int] | None = None) -> np.ndarray:
        """Raw per-frame rewards of every member -> float32 [M, N] (what the Bradley–Terry model was fit on);
        ``lengths``: runs of consecutive frames (segments, sequences; None = one run), see ``net_input``."""
        inputs_nhwc = net_input(self.ensemble.rows_read(_check_frames(frames_nhwc)), lengths, self.form)
        out = np.empty((self.n_members, len(inputs_nhwc)), np.float32)
        for start in range(0, len(inputs_nhwc), self.batch_size):
            chunk = torch.from_numpy(inputs_nhwc[start:start + self.batch_size]).to(self.device)
            out[:, start:start + len(chunk)] = self.ensemble.member_outputs(chunk).float().cpu().numpy()
        return out

    @property
    def form(self) -> str:
        return self.ensemble.form

    def member_segment_returns(self, segments: list[np.ndarray]) -> np.ndarray:
        """Raw returns R of every member for each segment -> float64 [M, S] (one batched pass over all frames)."""
        lengths = [len(s) for s in segments]
        rewards_mn = torch.from_numpy(self.member_rewards(np.concatenate(segments), lengths).astype(np.float64))
        return segment_returns(rewards_mn, lengths, self.form).numpy()

    @torch.inference_mode()
    def score_steps(self, sequences: list[tuple[np.ndarray, np.ndarray]],
                    disagreement_coef: float = 0.0) -> list[np.ndarray]:
        """Normalised ensemble reward of each step -> one float32 [T] per sequence (``disagreement_coef``:
        RewardNormaliser.apply's penalty on the members' disagreement).

        Each sequence is (frames o_0 … o_T uint8 [T+1,H,W,3], cut_t bool [T]: o_{t+1} starts a new episode); all
        frames go through the networks in batches together. The frame form scores o_0 … o_{T-1}.
        """
        rewards_mn = torch.from_numpy(self.member_rewards(np.concatenate([frames for frames, _ in sequences]),
                                                          [len(frames) for frames, _ in sequences]))
        out, start = [], 0
        for frames, cut_t in sequences:
            part_mt1 = rewards_mn[:, start:start + len(frames)]
            start += len(frames)
            cut_t = torch.from_numpy(np.asarray(cut_t, bool))
            steps_t = self.normaliser.apply(step_rewards(part_mt1, cut_t, self.form), disagreement_coef)
            if self.form in PAIRED_FORMS:   # no transition across an episode start: the typical step's 0
                steps_t = steps_t.masked_fill(cut_t, 0.0)
            out.append(steps_t.float().numpy())
        return out

    def score_episode(self, obs_thwc: np.ndarray) -> np.ndarray:
        """Normalised reward of each step of one episode's T observations -> [T]; the last step, whose next frame
        is not kept, scores as if nothing changed after it."""
        frames = np.concatenate([obs_thwc, obs_thwc[-1:]])
        return self.score_steps([(frames, np.zeros(len(obs_thwc), bool))])[0]

    @torch.inference_mode()
    def score(self, frames_nhwc: np.ndarray) -> np.ndarray:
        """Normalised ensemble reward per frame -> float32 [N] (eval mode, no grad, batched)."""
        return self.normaliser.apply(torch.from_numpy(self.member_rewards(frames_nhwc))).float().numpy()


def _check_sizes(arch: str, arch_kwargs: dict, n_members: int, tensors: dict[str, torch.Tensor]) -> None:
    """The network ``arch_kwargs`` describe must hold exactly the blob's tensors, checked on the meta device
    (no memory) before anything is allocated: the sender's metadata alone never sizes an allocation."""
    with torch.device("meta"):
        shapes = {k: tuple(v.shape) for k, v in build_reward_net(arch, **arch_kwargs).state_dict().items()}
    for m in range(n_members):
        got = {k[len(f"member{m}."):]: tuple(t.shape) for k, t in tensors.items() if k.startswith(f"member{m}.")}
        if got != shapes:
            raise RewardWeightsError(f"reward weights: member {m}'s tensors do not match arch {arch!r} "
                                     f"{arch_kwargs} ({len(got)} tensors for {len(shapes)} parameters)")


def _check_frames(frames_nhwc) -> np.ndarray:
    if not isinstance(frames_nhwc, np.ndarray) or frames_nhwc.dtype != np.uint8 or frames_nhwc.ndim != 4 \
            or frames_nhwc.shape[-1] not in FRAME_CHANNELS:
        raise ValueError(f"score expects uint8 frames [N,H,W,3 or 5], got {getattr(frames_nhwc, 'dtype', None)} "
                         f"{getattr(frames_nhwc, 'shape', None)}")
    return np.ascontiguousarray(frames_nhwc)
