"""bc_loader: the fraction of BC training time spent waiting for decoded data (target <= 0.10).

Writes demonstrations in both formats into a temp folder — Crafter-format (64×64, FFV1) and BASALT-format
(640×360 mp4v video + contractor jsonl, decoded, cursor-composited and resized to 128×128) — and trains the
BC loop on them with background decoding workers. Prints one JSON line per format:

    {"bench": "bc_loader", "format": "crafter", "ratio": 0.03, "target": 0.10, "met": true, ...}

``ratio`` = time the training loop was blocked on the loader ÷ training wall time (worker start-up included;
``steady_ratio`` leaves the first batch out). Exits 0 whether or not the target is met.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TARGET = 0.10


def write_crafter(folder: Path, episodes: int, length: int) -> None:
    import crafter
    from common.data.crafter_demos import DiscreteEpisodeWriter
    env = crafter.Env(size=(64, 64), seed=0)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        obs = env.reset()
        writer = DiscreteEpisodeWriter(folder / f"ep{e:03d}")
        for _ in range(length):
            action = int(rng.integers(17))
            writer.add(obs, action)
            obs, _, done, _ = env.step(action)
            if done:
                obs = env.reset()
        writer.close()


def write_basalt(folder: Path, episodes: int, length: int) -> None:
    import cv2
    rng = np.random.default_rng(0)
    keys = [[], ["key.keyboard.w"], ["key.keyboard.w", "key.keyboard.space"], ["key.keyboard.a"]]
    for e in range(episodes):
        name = f"player-{e:012x}-20220101-000000"
        video = cv2.VideoWriter(str(folder / f"{name}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 20, (640, 360))
        base = rng.integers(0, 255, (45, 80, 3), dtype=np.uint8)
        lines = []
        for t in range(length):
            frame = cv2.resize(np.roll(base, t, axis=1), (640, 360), interpolation=cv2.INTER_LINEAR)
            video.write(frame)
            gui = bool(t % 50 > 45)
            lines.append({"mouse": {"x": 320.0, "y": 180.0, "dx": float(rng.integers(-30, 30)),
                                    "dy": float(rng.integers(-5, 5)), "buttons": [0] if t % 7 == 0 else [],
                                    "newButtons": []},
                          "keyboard": {"keys": keys[t % 4], "newKeys": [], "chars": ""},
                          "isGuiOpen": gui, "hotbar": (t // 40) % 9})
        video.release()
        (folder / f"{name}.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))


def run(fmt: str, data: Path, out: Path, batches: int, workers: int, batch_size: int, seq_len: int) -> dict:
    import gymnasium as gym
    import torch
    from common.config import BCConfig, PolicyConfig
    from common.data.loader import ReaderSpec, find_episodes
    from common.models.factory import make_policy
    from learner.bc_train import BCTrainer
    torch.manual_seed(0)
    if fmt == "crafter":
        space, spec = gym.spaces.Discrete(17), ReaderSpec("crafter", 64, 17)
        pcfg = PolicyConfig()                                    # the Crafter default policy
    else:
        space = gym.spaces.Dict({"buttons": gym.spaces.Discrete(8641), "camera": gym.spaces.Discrete(121)})
        spec = ReaderSpec("basalt", 128)
        pcfg = PolicyConfig(img_size=128, hidsize=256, n_blocks=2)   # a small VPT at VPT's input size
    policy, reference = make_policy(pcfg, space), make_policy(pcfg, space)
    cfg = BCConfig(batch_size=batch_size, seq_len=seq_len, lr=1e-4, max_batches=batches, epochs=100,
                   num_workers=workers, worker_kind="process", val_every=0, scheduler=False,
                   checkpoint_every=10**9)
    episodes, _ = find_episodes(data)
    trainer = BCTrainer(policy, reference, cfg, out, progress_bar=False)
    summary = trainer.fit(episodes, [], spec)
    trainer.close()
    steady = (summary["data_wait_s"] - summary["data_first_batch_wait_s"]) / max(
        summary["seconds"] - summary["data_first_batch_wait_s"], 1e-9)
    ratio = summary["data_wait_frac"]
    return {"bench": "bc_loader", "format": fmt, "ratio": round(ratio, 4), "target": TARGET,
            "met": ratio <= TARGET, "steady_ratio": round(steady, 4), "batches": summary["batches"],
            "steps": summary["train_steps"], "seconds": round(summary["seconds"], 2),
            "steps_per_s": round(summary["train_steps"] / summary["seconds"], 1), "workers": workers,
            "batch_size": batch_size, "seq_len": seq_len, "torch_threads": torch.get_num_threads()}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a few batches only (CI)")
    parser.add_argument("--workers", type=int, default=2, help="decoding worker processes")
    parser.add_argument("--formats", default="crafter,basalt")
    args = parser.parse_args(argv)
    batches = 3 if args.quick else 30
    batch_size, seq_len = (2, 16) if args.quick else (8, 32)
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in args.formats.split(","):
            data = Path(tmp) / fmt
            data.mkdir()
            n_eps, length = batch_size * 2, (batches * seq_len) // 2 + seq_len
            (write_crafter if fmt == "crafter" else write_basalt)(data, n_eps, length)
            print(json.dumps(run(fmt, data, Path(tmp) / f"out-{fmt}", batches, args.workers, batch_size, seq_len)),
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
