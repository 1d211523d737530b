"""Evaluate a policy on the env: mean episode return of a learner checkpoint's policy, or of random actions.

    python launch.py eval --random --episodes 20                            # the random baseline
    python launch.py eval --run-dir runs/crafter-env --episodes 20           # newest checkpoint there

Without ``--config``, a checkpoint is evaluated under the config its learner saved in the run directory
(``config.learner.toml``), so the policy is built exactly as the learner built it; ``--set`` overrides
apply on top (e.g. ``--set env.max_episode_steps=500``). Actions are sampled (stochastic policy), one env, one step at a time, carrying state.
Prints one JSON line.

Episode k starts from seed ``--seed + k``: the same worlds for every policy evaluated. Crafter itself is not
reproducible step for step across processes (its creature balancing picks from sets of objects, which iterate
in memory-address order), so two runs of the same command give the same worlds but not the same episodes; with
few episodes the mean moves accordingly (random actions, 5 episodes: 0.7 to 1.7 here).
"""
from __future__ import annotations

import json
import sys

import numpy as np
import torch
from tqdm import tqdm

from pathlib import Path

from common.config import ConfigError, build_arg_parser, load_config, parse_config
from common.envs import make_env
from common.models.factory import make_policy
from common.models.policy_api import sample_actions
from learner import checkpoint


def run_episodes(env, act, episodes: int, seed: int, max_steps: int) -> list[float]:
    returns = []
    for ep in tqdm(range(episodes), desc="episodes", leave=False):
        obs, _ = env.reset(seed=seed + ep)
        act(None, True)
        total, first = 0.0, True
        for _ in range(max_steps):
            obs, reward, terminated, truncated, _ = env.step(act(obs, first))
            total += float(reward)
            first = False
            if terminated or truncated:
                break
        returns.append(total)
    return returns


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py eval", __doc__)
    parser.add_argument("--random", action="store_true", help="uniformly random actions (the baseline)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=12345)
    args, cfg = parse_config(parser, argv)
    saved = Path(cfg.run.run_dir) / "config.learner.toml"
    if not args.random and args.config is None and saved.is_file():
        args.config = str(saved)   # the learner's own resolved config, with this command's --set on top
        try:
            cfg = load_config(args)
        except ConfigError as exc:
            parser.error(f"{saved}: {exc}")
    env = make_env(cfg.env, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    source = "random"
    if args.random:
        def act(obs, first):
            return None if obs is None else int(rng.integers(env.action_space.n))
    else:
        policy = make_policy(cfg.policy, env.action_space).eval()
        found = checkpoint.load_latest(cfg.run.run_dir)
        if found is None:
            parser.error(f"no learner checkpoint in {checkpoint.checkpoint_dir(cfg.run.run_dir)}")
        state_dict, path = found
        policy.load_state_dict(state_dict["learner"]["policy"])
        source = str(path)
        generator = torch.Generator().manual_seed(args.seed)
        holder = {"state": policy.initial_state(1)}

        @torch.no_grad()
        def act(obs, first):
            if obs is None:
                holder["state"] = policy.initial_state(1)
                return None
            out, holder["state"] = policy(torch.from_numpy(obs)[None, None], torch.tensor([[first]]), holder["state"])
            return int(sample_actions(out.logp, generator)["action"][0, 0])
    returns = run_episodes(env, act, args.episodes, args.seed, cfg.env.max_episode_steps)
    print(json.dumps({"eval": source, "config": args.config, "env": cfg.env.spec, "episodes": len(returns),
                      "mean_return": round(float(np.mean(returns)), 3),
                      "std_return": round(float(np.std(returns)), 3), "returns": [round(r, 2) for r in returns]}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
