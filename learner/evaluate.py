"""``launch.py eval``: judge a policy on the env as the thesis and the Crafter paper do.

    python launch.py eval --random --episodes 20                            # the random baseline
    python launch.py eval --run-dir runs/crafter-env --episodes 20           # newest checkpoint there
    python launch.py eval --run-dir runs/x --checkpoint runs/bc/bc.weights   # any agent spec (eval_rollout)

Without ``--config``, a checkpoint is evaluated under the config its learner saved in the run directory
(``config.learner.toml``), so the policy is built exactly as the learner built it; ``--set`` overrides
apply on top (e.g. ``--set env.max_episode_steps=500``). Actions are sampled (stochastic policy), one env, one
step at a time, carrying state.

Writes ``<run_dir>/eval/<name>/`` (``--out`` to choose): ``eval.json`` (per episode its return, length,
achievements, video and — when the run has a reward model — the predicted reward per step beside the true one
and their correlation; totals: mean return, each achievement's success rate, the Crafter score, the pooled
correlation of predicted and true reward for the newest reward version; for MineRL the blocks placed per
episode), ``episode-KKK.webm``, ``reward-KKK.png`` and ``achievements.png``. Prints one summary JSON line.

Episode k starts from seed ``--seed + k``: the same worlds for every policy evaluated. Crafter itself is not
reproducible step for step across processes (its creature balancing picks from sets of objects, which iterate
in memory-address order), so two runs of the same command give the same worlds but not the same episodes; with
few episodes the mean moves accordingly (random actions, 5 episodes: 0.7 to 1.7 here).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from common.config import ConfigError, build_arg_parser, load_config, parse_config
from common.envs import make_env
from learner.eval_report import (episode_entry, newest_reward_scorer, plot_reward, plot_success_rates,
                                 summarise)
from learner.eval_rollout import AgentError, load_agent, rollout
from preference_service.clips import WebmWriter


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py eval", __doc__)
    parser.add_argument("--random", action="store_true", help="uniformly random actions (the baseline)")
    parser.add_argument("--checkpoint", metavar="SPEC",
                        help="agent to evaluate: a run dir, learner .pt, .weights/.safetensors (default: --run-dir)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--out", help="output folder (default <run_dir>/eval/<agent>-<time>)")
    parser.add_argument("--no-video", action="store_true", help="write no episode videos")
    parser.add_argument("--fps", type=float, default=15.0, help="frames per second of the episode videos")
    args, cfg = parse_config(parser, argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    if args.fps <= 0:
        parser.error(f"--fps must be positive, got {args.fps}")
    saved = Path(cfg.run.run_dir) / "config.learner.toml"
    if not args.random and args.config is None and saved.is_file():
        args.config = str(saved)   # the learner's own resolved config, with this command's --set on top
        try:
            cfg = load_config(args)
        except ConfigError as exc:
            parser.error(f"{saved}: {exc}")
    try:
        scorer = newest_reward_scorer(cfg.run.run_dir, cfg)
    except Exception as exc:   # a reward checkpoint of another architecture, or a damaged file
        parser.error(f"{Path(cfg.run.run_dir) / 'reward' / 'checkpoint.pt'}: cannot load the reward model: {exc}")
    # a model of RGB frames (trained without env.event_memory) scores the RGB channels; one that reads the memory
    # needs it from the env
    channels = scorer.ensemble.frame_channels if scorer is not None else 0
    if channels > cfg.env.obs_channels:
        parser.error(f"the reward model reads frames of {channels} channels (env.event_memory's), the env here gives "
                     f"{cfg.env.obs_channels}: set env.event_memory=auto")
    torch.set_num_threads(1)   # one frame at a time, as the actors step: more threads only contend (3x slower here)
    env = make_env(cfg.env, seed=args.seed)
    spec = "random" if args.random else (args.checkpoint or cfg.run.run_dir)
    try:
        agent = load_agent(spec, env, cfg, args.seed)
    except AgentError as exc:
        parser.error(str(exc))
    out = Path(args.out) if args.out else Path(cfg.run.run_dir) / "eval" / f"{agent.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    crafter = cfg.env.spec == "crafter"
    episodes, entries, predicted = [], [], []
    for k in tqdm(range(args.episodes), desc="episodes", leave=False):
        video, writer = None, None
        if not args.no_video:
            video = f"episode-{k:03d}.webm"
            writer = WebmWriter(out / video, args.fps, cfg.env.view_size, cfg.env.view_size)
        ep = rollout(env, agent, args.seed + k, cfg.env.max_episode_steps, on_view=writer.write if writer else None)
        if writer:
            writer.close()
        pred_t = scorer.score_episode(ep.obs_thwc[..., :channels]) if scorer is not None else None
        entry = episode_entry(k, ep, video, pred_t)
        if pred_t is not None:
            predicted.append(pred_t)
            entry["reward_plot"] = f"reward-{k:03d}.png"
            corr = entry["reward_correlation"]
            plot_reward(out / entry["reward_plot"], pred_t, ep.rewards_t,
                        f"episode {k} (seed {ep.seed}), reward v{scorer.version}: correlation "
                        f"{'n/a' if corr is None else f'{corr:+.3f}'}")
        ep.obs_thwc = None   # frames are not needed past scoring; long episodes stay out of memory
        episodes.append(ep)
        entries.append(entry)
    env.close()
    totals = summarise(episodes, entries, crafter, predicted if scorer is not None else None,
                       scorer.version if scorer is not None else None)
    if crafter:
        plot_success_rates(out / "achievements.png", totals["success_rates"], totals["crafter_score"])
    report = {"eval": agent.source, "config": args.config, "env": cfg.env.spec, "out": str(out), **totals,
              "per_episode": entries}
    (out / "eval.json").write_text(json.dumps(report, indent=1))
    line = {k: v for k, v in report.items() if k not in ("per_episode", "success_rates")}
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
