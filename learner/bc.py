"""``launch.py bc``: behavioural cloning of a VPT-family policy on demonstrations (thesis §3.2, RQ1).

    # OpenAI files + BASALT data (pairs of .mp4 + .jsonl)
    python launch.py bc --model foundation-model-1x.model --weights foundation-model-1x.weights \\
        --data data/MineRLBasaltBuildVillageHouse --out runs/bc-house
    # the Crafter default policy (policy.* settings) on `launch.py record` demonstrations
    python launch.py bc --data demos/trees --out runs/bc-trees --set bc.lr=3e-4

Loss = NLL + λ·KL(π_θ ‖ π_original) on sequences with first flags; defaults are the thesis' table 3.1
(λ 0.5, Adam lr 1e-6, weight decay 0.01, batch 32, grad clip 5, 1 epoch, ReduceLROnPlateau 0.1/50/1e-7 stepped
every 100 batches).

A batch (one optimiser step) is ``bc.batch_size`` lanes × ``bc.seq_len`` frames: each lane plays episodes back
to back and carries its memory from one batch to the next, so the defaults train on 32 × 64 = 2048 frames per
step. They go through the network ``bc.micro_batch`` lanes at a time, gradients summed (the same step as one
pass over the whole batch); by default the micro-batch is the most lanes whose activations fit
``bc.memory_budget_gb`` (0 = min(4 GB, half the memory available)), measured with one probe forward at start.
When even one lane cannot fit, bc stops at start with a message naming the setting to change.

``--set bc.freeze=true`` trains only the π head and the last layer. The episodes are split 80/20 by episode
(``bc.val_fraction``, ``bc.split_seed``); validation NLL is logged before, during and after.

Writes to --out: ``bc.weights`` (VPT format: torch.save(state_dict)), ``bc.safetensors``, ``bc.model``
(describes the policy, so ``load_vpt(bc.model, bc.weights)`` loads it), ``initial.weights`` (the start, when
it was not a file), ``metrics/bc.jsonl``, ``tensorboard/bc/``, ``checkpoint/`` (``--resume`` continues from it),
``split.json`` and the resolved config. Bad demonstration files are reported by name and line and skipped.

``--search N`` runs a random search of N trials instead (``learner/bc_search.py``: learning rate, weight decay,
λ, batch size, frozen layers; each trial at most ``--trial-batches``, scored on the validation split) and writes
``search/results.tsv``, ``search/best.json`` and ``search/best.toml``; ``--resume`` continues it.
"""
from __future__ import annotations

import copy
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from common.config import ConfigError, build_arg_parser, load_config, save_resolved
from common.fsutil import atomic_write

if TYPE_CHECKING:
    from common.data.loader import ReaderSpec


def build_parser():
    parser = build_arg_parser("launch.py bc", __doc__)
    parser.add_argument("--model", help="OpenAI-format .model file (default: the config's policy, e.g. Crafter's)")
    parser.add_argument("--weights", help=".weights / .safetensors to start from; also the KL reference π_original")
    parser.add_argument("--data", help="folder of demonstrations (bc.data)")
    parser.add_argument("--out", help="output folder (default run.run_dir)")
    parser.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint")
    parser.add_argument("--device", default="auto", help="torch device: auto (cuda if available) | cpu | cuda")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--search", type=int, metavar="N", help="random search: N trials (learner/bc_search.py)")
    parser.add_argument("--trial-batches", type=int, default=2000, help="--search: batches per trial (thesis: 2000)")
    parser.add_argument("--search-seed", type=int, default=0, help="--search: seed of the trials' values")
    parser.add_argument("--search-space", default="", help="--search: e.g. 'lr=1e-6:1e-4,batch_size=8|16'")
    return parser


def build_policies(cfg, model: str | None, weights: str | None):
    """(policy to train, frozen reference, whether the start came from a file)."""
    from common.models.vpt import load_state_dict_checked, load_vpt
    from common.models.vpt_files import read_weights
    if model:
        policy = load_vpt(model, weights)
    else:
        from common.envs import make_env
        from common.models.factory import make_policy
        env = make_env(cfg.env)
        action_space = env.action_space
        env.close()
        policy = make_policy(cfg.policy, action_space)
        if weights:
            load_state_dict_checked(policy, read_weights(weights), source=weights)
    from_file = bool(weights or (not model and cfg.policy.weights_file))
    return policy, copy.deepcopy(policy).eval(), from_file


def reader_spec(cfg, policy, episodes) -> "ReaderSpec":
    from common.data.loader import ReaderSpec, detect_format
    fmt = cfg.bc.format if cfg.bc.format != "auto" else detect_format(episodes)
    heads = dict(policy.action_heads)
    want = ("buttons", "camera") if fmt == "basalt" else ("action",)
    if tuple(sorted(heads)) != tuple(sorted(want)):
        raise ConfigError(f"bc: {fmt} demonstrations need a policy with heads {want}, this one has {tuple(heads)}")
    size = cfg.bc.frame_size or int(policy.img_shape[0])
    if size != int(policy.img_shape[0]):
        raise ConfigError(f"bc.frame_size={size} but the policy takes {policy.img_shape[0]}×{policy.img_shape[1]}")
    return ReaderSpec(format=fmt, size=size, n_actions=heads.get("action", 0), skip_null=cfg.bc.skip_null_actions,
                      skip_agent_null=cfg.bc.skip_agent_null, cursor_png=cfg.bc.cursor_png)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(args)
        if args.data:
            cfg.bc.data = args.data
        if not cfg.bc.data:
            raise ConfigError("bc: no demonstrations: give --data DIR (or bc.data)")
        if args.out:
            cfg.run.run_dir = args.out
        if args.search is not None:
            from learner.bc_search import parse_space
            if args.search < 1 or args.trial_batches < 1:
                raise ConfigError(f"--search and --trial-batches must be ≥ 1, got {args.search}, {args.trial_batches}")
            space = parse_space(args.search_space)
    except ConfigError as exc:
        print(f"launch.py bc: {exc}", file=sys.stderr)
        return 2
    import torch
    from common.data.loader import find_episodes, split_episodes
    from common.models.vpt_files import ModelFileError, save_weights, write_model_file
    from learner.bc_train import BCTrainer

    if cfg.bc.threads:
        torch.set_num_threads(cfg.bc.threads)
    out = Path(cfg.run.run_dir)
    try:
        episodes, warnings = find_episodes(cfg.bc.data)
        for w in warnings:
            print(f"bc: {w}", file=sys.stderr)
        if len(episodes) < 1:
            raise ConfigError(f"bc: no .mp4 + .jsonl episodes under {cfg.bc.data}")
        policy, reference, from_file = build_policies(cfg, args.model, args.weights)
        spec = reader_spec(cfg, policy, episodes)
    except (ConfigError, ModelFileError, FileNotFoundError, ValueError) as exc:
        print(f"launch.py bc: {exc}", file=sys.stderr)
        return 2
    train, val = split_episodes(episodes, cfg.bc.val_fraction, cfg.bc.split_seed)
    out.mkdir(parents=True, exist_ok=True)
    save_resolved(cfg, out, "bc")
    atomic_write(out / "split.json", json.dumps({"format": spec.format, "train": [e.episode_id for e in train],
                                                "val": [e.episode_id for e in val]}, indent=1))
    write_model_file(out / "bc.model", policy.spec())
    if not from_file and not args.resume:
        save_weights(policy, out / "initial.weights")
    device = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    if args.search is not None:
        from learner.bc_search import run_search
        try:
            result = run_search(policy, reference, cfg, out, train, val, spec, args.search, args.trial_batches,
                                args.search_seed, space, args.resume, device, not args.no_progress)
        except ConfigError as exc:
            print(f"launch.py bc: {exc}", file=sys.stderr)
            return 2
        print(json.dumps(result))
        return 0
    trainer = BCTrainer(policy, reference, cfg.bc, out, device=device, progress_bar=not args.no_progress)
    try:
        micro = trainer.plan_memory(spec)
    except ConfigError as exc:
        trainer.close()
        print(f"launch.py bc: {exc}", file=sys.stderr)
        return 2
    print(f"bc: batch {cfg.bc.batch_size} lanes × {cfg.bc.seq_len} frames, {micro} lanes per forward/backward "
          f"(~{trainer.activation_bytes_per_lane / 2**30:.2f} GB of activations per lane)", file=sys.stderr)
    if args.resume and trainer.load_checkpoint():
        print(f"bc: resumed from {out / 'checkpoint'} at batch {trainer.progress.batches}", file=sys.stderr)
    print(f"bc: {spec.format} demonstrations, {len(train)} train / {len(val)} validation episodes, "
          f"device {device}", file=sys.stderr)
    try:
        summary = trainer.fit(train, val, spec)
    finally:
        trainer.close()
    policy.cpu()
    save_weights(policy, out / "bc.weights")
    save_weights(policy, out / "bc.safetensors")
    print(json.dumps({"bc": str(out), "format": spec.format, "train_episodes": len(train),
                      "val_episodes": len(val), **summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
