#!/usr/bin/env python
"""reward_scoring: frames/s scored through the reward service's scorer ÷ the bare forward pass (target ≥ 0.8).

"Through the service" is what every consumer does: rebuild a :class:`RewardScorer` from the published weights
blob and call ``score(frames_nhwc uint8)`` — input checks, batching, eval mode, no grad, per-member
normalisation, numpy out.  The bare forward pass is the same ensemble's members called directly on ready-made
uint8 tensors of the same batch size under ``torch.inference_mode()``.  Both run side by side in this process,
alternating, on the same frames; the ratio uses the median of the repeats.

    python benchmarks/reward_scoring.py [--quick] [--arch small|thesis] [--frames N] [--threads T]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from reward_service.ensemble import RewardEnsemble  # noqa: E402
from reward_service.normalise import RewardNormaliser  # noqa: E402
from reward_service.scoring import RewardScorer, export_weights  # noqa: E402

TARGET = 0.8


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="benchmarks/reward_scoring.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer frames and repeats (CI smoke run)")
    parser.add_argument("--arch", default="small", choices=["small", "thesis"], help="reward network")
    parser.add_argument("--frames", type=int, default=0, help="frames per measurement (default 2048; quick 512)")
    parser.add_argument("--size", type=int, default=64, help="frame side (Crafter: 64)")
    parser.add_argument("--members", type=int, default=3, help="ensemble size")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    n_frames = args.frames or (512 if args.quick else 2048)
    repeats = 3 if args.quick else 7
    if args.arch == "thesis":
        n_frames = max(64, n_frames // 8)  # 256×256 input: about 10× the work per frame

    kwargs = {"input_hw": args.size} if args.arch == "small" else {}
    ensemble = RewardEnsemble(args.arch, kwargs, args.members, seed=0)
    normaliser = RewardNormaliser(args.members)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (n_frames, args.size, args.size, 3), dtype=np.uint8)
    normaliser.fit(rng.normal(size=(args.members, 64)))
    scorer = RewardScorer.from_weights(export_weights(ensemble, normaliser, version=1, pref_seq=0))
    bare = scorer.ensemble   # the very same modules, eval mode
    batches_t = [torch.from_numpy(frames[i:i + scorer.batch_size]) for i in range(0, n_frames, scorer.batch_size)]

    def through_service() -> float:
        t0 = time.perf_counter()
        scorer.score(frames)
        return time.perf_counter() - t0

    def bare_forward() -> float:
        t0 = time.perf_counter()
        with torch.inference_mode():
            for batch_t in batches_t:
                for member in bare.members:
                    member(batch_t)
        return time.perf_counter() - t0

    through_service(), bare_forward()  # warm-up (allocator, kernels)
    service_s, bare_s = [], []
    for _ in range(repeats):
        service_s.append(through_service())
        bare_s.append(bare_forward())
    service_fps = n_frames / statistics.median(service_s)
    bare_fps = n_frames / statistics.median(bare_s)
    ratio = service_fps / bare_fps
    print(json.dumps({"bench": "reward_scoring", "ratio": round(ratio, 3), "target": TARGET,
                      "met": ratio >= TARGET, "service_frames_per_s": round(service_fps, 1),
                      "bare_frames_per_s": round(bare_fps, 1), "arch": args.arch, "members": args.members,
                      "frames": n_frames, "frame_size": args.size, "batch": scorer.batch_size,
                      "threads": args.threads, "repeats": repeats, "quick": args.quick}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
