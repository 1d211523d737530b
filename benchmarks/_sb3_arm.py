"""The stable-baselines3 arm of ``vs_sb3``: PPO on Crafter with the settings a user would pick, then evaluation.

Run by ``benchmarks/vs_sb3.py`` as its own process (so it can be given its own CPU share). Writes
``progress.jsonl`` ({"time", "steps", "return_last100", "length_last100"} after every rollout; the mean training
return and length of the last 100 episodes, once one has ended) and prints one JSON line with the evaluation.
Needs the optional extra: ``pip install -e '.[peers]'``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import _common  # noqa: F401  (makes the repo importable)
from common.config import EnvConfig
from common.envs import make_env

# SB3 PPO as issue 13 gives it: CnnPolicy, 2 envs, n_steps 512, batch 256, 4 epochs, lr 3e-4, ent 0.01
PPO_SETTINGS = dict(n_steps=512, batch_size=256, n_epochs=4, learning_rate=3e-4, ent_coef=0.01)
N_ENVS = 2


def policy_frames_env(seed: int | None = None):
    """Crafter as HPPG's policy sees it: the RGB frame only. ``env.event_memory``'s two channels (on for Crafter by
    default) are the reward net's and the policy drops them, so SB3's CnnPolicy, which reads every channel it is
    given, gets none either: with them it would play with a memory of the episode's inventory changes that HPPG's
    arm has not."""
    return make_env(EnvConfig(spec="crafter", event_memory="off"), seed=seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, required=True, help="env steps to train on")
    parser.add_argument("--episodes", type=int, required=True, help="evaluation episodes")
    parser.add_argument("--eval-seed", type=int, default=12345, help="episode k is played on seed eval-seed + k")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (vs_sb3 gives each arm one core's share)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    import torch
    torch.set_num_threads(args.threads)
    try:
        from stable_baselines3 import PPO
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.env_util import make_vec_env
    except ImportError:
        sys.exit("vs_sb3 needs stable-baselines3: pip install -e '.[peers]'")
    from learner.eval_metrics import crafter_score, success_rates
    from learner.eval_rollout import Agent, rollout

    args.out.mkdir(parents=True, exist_ok=True)
    progress = (args.out / "progress.jsonl").open("w")

    class Progress(BaseCallback):
        def _on_rollout_end(self) -> None:
            point = {"time": time.time(), "steps": int(self.num_timesteps)}
            episodes = list(self.model.ep_info_buffer)   # SB3's Monitor: the last 100 episodes' returns
            if episodes:
                point["return_last100"] = round(sum(e["r"] for e in episodes) / len(episodes), 3)
                point["length_last100"] = round(sum(e["l"] for e in episodes) / len(episodes), 1)
            progress.write(json.dumps(point) + "\n")
            progress.flush()

        def _on_step(self) -> bool:
            return True

    started = time.time()
    progress.write(json.dumps({"time": started, "steps": 0}) + "\n")
    vec = make_vec_env(policy_frames_env, n_envs=N_ENVS, seed=args.seed)
    model = PPO("CnnPolicy", vec, seed=args.seed, verbose=0, **PPO_SETTINGS)
    model.learn(total_timesteps=args.steps, callback=Progress())
    progress.write(json.dumps({"time": time.time(), "steps": int(model.num_timesteps), "done": True}) + "\n")
    progress.close()
    model.save(args.out / "ppo_crafter")

    env = policy_frames_env(seed=args.eval_seed)
    # stochastic actions, like launch.py eval; SB3's CNN policy is memoryless, so reset does nothing
    agent = Agent("sb3", str(args.out / "ppo_crafter.zip"),
                  lambda obs, first: int(model.predict(obs, deterministic=False)[0]), lambda: None)
    episodes = [rollout(env, agent, args.eval_seed + k, 10000) for k in range(args.episodes)]
    rates = success_rates([ep.unlocked for ep in episodes])
    print(json.dumps({"arm": "sb3", "train_seconds": round(time.time() - started, 1),
                      "env_steps": int(model.num_timesteps), "returns": [round(ep.total, 2) for ep in episodes],
                      "lengths": [ep.length for ep in episodes], "success_rates": rates,
                      "crafter_score": round(crafter_score(rates), 4)}), flush=True)

if __name__ == "__main__":
    main()
