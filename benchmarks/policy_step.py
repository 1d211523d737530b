"""Benchmark ``policy_step``: per-step inference cost of the VPT policy and what chunking buys.

For the Crafter default size (``make_policy(PolicyConfig(), Discrete(17))``) and the VPT 1x foundation size
(from ``shared/reference/vpt-models/foundation-model-1x.model``, random weights) it measures, with one CPU
thread (as actors run) and batch 1:

* ``ms_per_step``: one T=1 forward (what an actor does every env step);
* ``chunked_ms_per_frame``: one T=chunk_len forward divided by chunk_len (what the learner does);
* ``ratio`` = chunked_ms_per_frame / ms_per_step (< 1: chunked replay is cheaper per frame).

Times are the wall time of the fastest block of calls (the machine is shared; this estimates the cost
without other load); ``cpu_*`` gives the mean CPU time of the single-threaded process beside them.

Prints one JSON line per size; exits 0 whether or not the targets are met (``ms_per_step_target`` is the
Crafter actor budget of 3 ms; the ratio is reported only).

    python benchmarks/policy_step.py [--quick] [--threads N] [--sizes crafter_default,vpt_1x]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.config import PolicyConfig  # noqa: E402
from common.models.factory import make_policy  # noqa: E402
from common.models.vpt import load_vpt  # noqa: E402

CRAFTER_STEP_TARGET_MS = 3.0


def _model_file() -> Path:
    for candidate in (ROOT.parent / "shared" / "reference" / "vpt-models", Path("/work/shared/reference/vpt-models")):
        if (candidate / "foundation-model-1x.model").exists():
            return candidate / "foundation-model-1x.model"
    raise FileNotFoundError("foundation-model-1x.model not found under shared/reference/vpt-models")


def _time(fn, reps: int, blocks: int = 5) -> tuple[float, float]:
    """(best-block wall seconds, mean CPU seconds) per call.

    The machine is shared, so the wall time of the fastest block of calls estimates the cost without
    other load; the mean CPU time of this single-threaded process is reported beside it.
    """
    fn()  # warm-up (mask caches, allocator)
    per_block = max(1, reps // blocks)
    best, cpu0 = float("inf"), time.process_time()
    for _ in range(blocks):
        wall0 = time.perf_counter()
        for _ in range(per_block):
            fn()
        best = min(best, (time.perf_counter() - wall0) / per_block)
    return best, (time.process_time() - cpu0) / (per_block * blocks)


def measure(policy, chunk_len: int, step_reps: int, chunk_reps: int) -> dict:
    h, w, c = policy.img_shape
    frames = torch.randint(0, 256, (1, chunk_len, h, w, c), dtype=torch.uint8)
    first = torch.zeros(1, chunk_len, dtype=torch.bool)
    state = {"s": policy.initial_state(1)}

    def one_step():
        _, state["s"] = policy(frames[:, :1], first[:, :1], state["s"])

    def one_chunk():
        policy(frames, first, policy.initial_state(1))

    with torch.inference_mode():
        for _ in range(5):
            one_step()
        step_s, step_cpu = _time(one_step, step_reps)
        chunk_s, chunk_cpu = _time(one_chunk, chunk_reps, blocks=min(chunk_reps, 3))
    chunk_per_frame = chunk_s / chunk_len
    return {"ms_per_step": round(step_s * 1e3, 3), "chunked_ms_per_frame": round(chunk_per_frame * 1e3, 3),
            "ratio": round(chunk_per_frame / step_s, 3), "chunk_len": chunk_len,
            "cpu_ms_per_step": round(step_cpu * 1e3, 3),
            "cpu_chunked_ms_per_frame": round(chunk_cpu / chunk_len * 1e3, 3)}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="policy_step", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer repetitions and shorter chunks (CI smoke)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (actors use 1)")
    parser.add_argument("--sizes", default="crafter_default,vpt_1x", help="comma list: crafter_default,vpt_1x")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    for size in args.sizes.split(","):
        if size == "crafter_default":
            import gymnasium as gym
            policy = make_policy(PolicyConfig(), gym.spaces.Discrete(17)).eval()
            chunk, step_reps, chunk_reps = (32, 100, 3) if args.quick else (64, 500, 9)
        elif size == "vpt_1x":
            policy = load_vpt(_model_file())
            chunk, step_reps, chunk_reps = (8, 5, 1) if args.quick else (64, 30, 3)
        else:
            parser.error(f"unknown size {size!r}")
        result = measure(policy, chunk, step_reps, chunk_reps)
        line = {"bench": "policy_step", "size": size, **result, "target": None, "threads": args.threads,
                "params": sum(p.numel() for p in policy.parameters()), "quick": args.quick}
        if size == "crafter_default":
            line["ms_per_step_target"] = CRAFTER_STEP_TARGET_MS
            line["step_target_met"] = result["ms_per_step"] <= CRAFTER_STEP_TARGET_MS
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
