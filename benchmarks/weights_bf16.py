"""What sending the policy to actors in bfloat16 (``learner.publish_dtype=bfloat16``) saves and costs.

Saves: the policy blob's bytes, fp32 vs bf16, for the Crafter default policy (any size: half, but for the int
and bool buffers).
Costs: actors act with the bf16-rounded weights, so before any update the learner's ratio π_θ/π_behaviour is no
longer exactly 1. Measured on real Crafter chunks: one actor acts with the rounded policy (as it would after
loading the blob), the learner's fp32 policy replays the same chunks from the states they carry, and the ratio's
deviation from 1 is reported per step (mean, p99, max, share beyond the clip ε) beside the same measurement with
fp32 weights. The policy is first moved away from its initialisation by ``--train-iterations`` PPG iterations on
real chunks (a fresh policy's near-uniform logits would understate the rounding's effect).

Prints one JSON line: ``ratio`` = bf16 blob bytes ÷ fp32 blob bytes (report only).
"""
from __future__ import annotations

import argparse
import copy

import numpy as np
import torch

import _common
from _common import report

from actors.core import RolloutCore
from common.config import Config
from common.envs import make_env
from common.models.factory import make_policy
from common.models.policy_api import action_logp
from learner.ppg import PPGLearner
from learner.replay import Chunk
from learner.service import policy_blob


def to_chunk(msg) -> Chunk:
    return Chunk(actor_id=f"{msg.actor_id}.{msg.env_index}", seq=msg.chunk_index, policy_version=msg.policy_version,
                 obs_thwc=msg.obs_thwc, first_t=msg.first_t.astype(bool),
                 actions={h: msg.actions_ta[:, i].astype(np.int64) for i, h in enumerate(msg.action_heads)},
                 behaviour_logp_t=msg.behaviour_logp_t, next_obs_hwc=msg.next_obs_hwc, next_first=msg.next_first,
                 policy_state=list(msg.state_arrays), env_reward_t=msg.env_reward_t)


def collect(policy, cfg, rounds: int, seed: int) -> list[Chunk]:
    envs = [make_env(cfg.env, seed=seed + i) for i in range(cfg.actor.envs_per_actor)]
    core = RolloutCore(envs, policy, "bench", cfg.actor.chunk_len, cfg.actor.segment_len, 10 ** 9, seed=seed)
    core.record_segments = False
    chunks = []
    for _ in range(rounds):
        chunks += [to_chunk(c) for c in core.collect_chunk()[0]]
    return chunks


def rounded(policy, dtype: str):
    actor = copy.deepcopy(policy)
    if dtype == "bfloat16":
        with torch.no_grad():
            for tensor in actor.state_dict().values():
                if tensor.dtype == torch.float32:
                    tensor.copy_(tensor.to(torch.bfloat16).to(torch.float32))
    return actor.eval()


@torch.no_grad()
def ratio_deviation(learner: PPGLearner, chunks: list[Chunk], clip_eps: float) -> dict:
    batch = learner.prepare(chunks, [c.env_reward_t for c in chunks])
    learner.policy.eval()
    out, _ = learner.policy(batch.tensors["obs"], batch.tensors["first"], batch.states["policy"])
    logp = action_logp(out.logp, batch.group("action"))
    dev = (torch.exp(logp - batch.tensors["behaviour_logp"]) - 1).abs().flatten().numpy()
    return {"mean_abs": float(dev.mean()), "p99_abs": float(np.quantile(dev, 0.99)), "max_abs": float(dev.max()),
            "beyond_clip": float((dev > clip_eps).mean()), "steps": int(dev.size)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer chunks and training iterations")
    parser.add_argument("--train-iterations", type=int, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = Config()
    iterations = args.train_iterations if args.train_iterations is not None else (2 if args.quick else 8)
    rounds = 1 if args.quick else 4
    env = make_env(cfg.env, seed=0)
    torch.manual_seed(0)
    policy = make_policy(cfg.policy, env.action_space)
    learner = PPGLearner(policy, make_policy(cfg.policy, env.action_space), cfg.learner)
    for k in range(iterations):                      # move the policy off its initialisation on real chunks
        chunks = collect(rounded(learner.policy, "float32"), cfg, -(-cfg.learner.batch_chunks //
                                                                    cfg.actor.envs_per_actor), seed=100 + k)
        learner.iteration(chunks[:cfg.learner.batch_chunks], [c.env_reward_t for c in chunks][:cfg.learner.batch_chunks])
    sizes = {d: len(policy_blob(learner.policy, 1, d)) for d in ("float32", "bfloat16")}
    result = {}
    for dtype in ("float32", "bfloat16"):
        learner.critic_carry.reset()
        chunks = collect(rounded(learner.policy, dtype), cfg, rounds, seed=7)
        result[dtype] = ratio_deviation(learner, chunks, cfg.learner.clip_eps)
    details = {"blob_bytes": sizes, "ratio_dev_before_update": result, "train_iterations": iterations,
               "policy": cfg.policy.arch}
    report("weights_bf16", sizes["bfloat16"] / sizes["float32"], None, **details)


if __name__ == "__main__":
    main()
