"""replay_speed: batched whole-chunk training ÷ per-step replay (the thesis' way), same model and data.

The thesis' learner (before its broken "batch fix") recomputed log-probs by feeding each observation of a
32-step minibatch one at a time, carrying the recurrent state (§3.3.1 "Each observation and action in the
mini-batch must be iterated"). Ours replays whole chunks ``[B,T]`` from their stored start state in one
forward. Both do the same work here: one PPO policy-loss forward + backward + Adam step over every step of
the same chunks with the same policy; after an untimed pass of each on the same shapes, we time both
``--repeats`` times, alternating, and report median time(per-step) / median time(batched).

    python benchmarks/replay_speed.py [--quick]
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
import torch

from common.config import Config
from common.envs import make_env
from common.models.factory import make_policy
from common.models.policy_api import action_logp, cat_states, flatten_state, unflatten_state
from learner import losses

TARGET = 10.0


def make_data(policy, n_chunks: int, T: int, n_actions: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = torch.from_numpy(rng.integers(0, 256, (n_chunks, T, 64, 64, 3), dtype=np.uint8))
    first = torch.from_numpy(rng.random((n_chunks, T)) < 0.02)
    first[:, 0] = True
    actions = torch.from_numpy(rng.integers(0, n_actions, (n_chunks, T)))
    with torch.no_grad():
        state = cat_states([policy.initial_state(1) for _ in range(n_chunks)])
        out, _ = policy(obs, first, state)
        logp_old = action_logp(out.logp, {"action": actions})
    advantage = torch.from_numpy(rng.normal(size=(n_chunks, T)).astype(np.float32))
    return obs, first, actions, logp_old, advantage, state


def detach(state):
    return unflatten_state(state, [None if t is None else t.detach() for t in flatten_state(state)])


def train_batched(policy, data, chunks_per_mb: int) -> float:
    obs, first, actions, logp_old, adv, state = data
    optim = torch.optim.Adam(policy.parameters(), lr=1e-6)
    start = time.perf_counter()
    for i in range(0, obs.shape[0], chunks_per_mb):
        idx = torch.arange(i, min(i + chunks_per_mb, obs.shape[0]))
        state_mb = unflatten_state(state, [None if t is None else t[idx] for t in flatten_state(state)])
        out, _ = policy(obs[idx], first[idx], state_mb)
        loss = losses.clipped_surrogate_loss(action_logp(out.logp, {"action": actions[idx]}), logp_old[idx],
                                             adv[idx], 0.2)
        optim.zero_grad()
        loss.backward()
        optim.step()
    return time.perf_counter() - start


def train_per_step(policy, data, steps_per_mb: int) -> float:
    obs, first, actions, logp_old, adv, _ = data
    optim = torch.optim.Adam(policy.parameters(), lr=1e-6)
    start = time.perf_counter()
    for c in range(obs.shape[0]):
        state = policy.initial_state(1)
        for s in range(0, obs.shape[1], steps_per_mb):
            logps = []
            for t in range(s, min(s + steps_per_mb, obs.shape[1])):
                out, state = policy(obs[c:c + 1, t:t + 1], first[c:c + 1, t:t + 1], state)
                logps.append(action_logp(out.logp, {"action": actions[c:c + 1, t:t + 1]}))
            sl = slice(s, s + len(logps))
            loss = losses.clipped_surrogate_loss(torch.cat(logps, 1), logp_old[c:c + 1, sl], adv[c:c + 1, sl], 0.2)
            optim.zero_grad()
            loss.backward()
            optim.step()
            state = detach(state)
    return time.perf_counter() - start


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="2 chunks × 32 steps instead of 8 × 64")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads for both ways")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each way (the ratio of the medians)")
    args = parser.parse_args(argv)
    for name in ("repeats", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = Config()
    n_chunks, T = (2, 32) if args.quick else (8, 64)
    env = make_env(cfg.env)
    policy = make_policy(cfg.policy, env.action_space)
    env.close()
    data = make_data(policy, n_chunks, T, int(env.action_space.n))
    chunks_per_mb = n_chunks if args.quick else n_chunks // 2

    def run_batched() -> float:
        return train_batched(copy.deepcopy(policy), data, chunks_per_mb=chunks_per_mb)

    def run_per_step() -> float:
        return train_per_step(copy.deepcopy(policy), data, steps_per_mb=32)

    run_batched(), run_per_step()  # warm-up on the very shapes timed (oneDNN, allocator: first-call costs), untimed
    batched, per_step = [], []
    ways = [(batched, run_batched), (per_step, run_per_step)]
    for r in range(args.repeats):  # alternate which goes first, so a change in machine load hits both
        for times, run in (ways if r % 2 == 0 else ways[::-1]):
            times.append(run())
    ratio = float(np.median(per_step) / np.median(batched))
    print(json.dumps({"bench": "replay_speed", "ratio": round(ratio, 2), "target": TARGET, "met": ratio >= TARGET,
                      "repeat_ratios": [round(p / b, 2) for p, b in zip(per_step, batched)],
                      "batched_s": round(float(np.median(batched)), 3), "per_step_s": round(float(np.median(per_step)), 3),
                      "steps": n_chunks * T, "chunks": n_chunks, "chunk_len": T, "chunks_per_minibatch": chunks_per_mb,
                      "policy": cfg.policy.arch, "threads": args.threads, "repeats": args.repeats, "quick": args.quick}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
