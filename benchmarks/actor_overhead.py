"""Actor env steps/s with Zenoh publishing ÷ the same loop without transport (target ≥ 0.85).

The same RolloutCore (Crafter, default small VPT policy, one env, chunks of 64, segments of 25 every 100 steps)
runs in alternating blocks: publishing every chunk (BLOCK) and segment through a router to a draining receiver
process, and not publishing at all. Steps/s of each mode come from the same run, side by side.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import _common
from _common import report

import torch

from actors.core import RolloutCore
from common.config import Config
from common.envs import make_env
from common.models.factory import make_policy
from common.transport import Node, free_port, open_router

HERE = Path(__file__).resolve().parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="shorter blocks")
    args = parser.parse_args()
    chunks_per_block, blocks = (4, 2) if args.quick else (10, 4)
    torch.set_num_threads(1)
    cfg = Config()
    port = free_port()
    cfg.transport.connect = [f"tcp/127.0.0.1:{port}"]
    router = open_router(cfg.transport, cfg.transport.connect)
    sink = subprocess.Popen([sys.executable, str(HERE / "_sink.py"), "zenoh", f"hppg/{cfg.run.name}/**",
                             cfg.transport.connect[0], str(10 ** 9)], stdout=subprocess.PIPE, text=True)
    assert sink.stdout.readline().strip() == "ready"
    env = make_env(cfg.env, seed=0)
    core = RolloutCore([env], make_policy(cfg.policy, env.action_space).eval(), "bench", cfg.actor.chunk_len,
                       cfg.actor.segment_len, cfg.actor.segment_every)
    node = Node(cfg, "actor", "bench", handle_signals=False)
    traj_pub = node.publisher(node.keys.traj("bench"), reliable=True)
    seg_pub = node.publisher(node.keys.segments("bench"), reliable=False)
    time.sleep(0.5)
    core.collect_chunk()  # warm-up
    timing = {True: [0.0, 0], False: [0.0, 0]}
    for block in range(2 * blocks):
        publish = block % 2 == 0
        start, steps0 = time.perf_counter(), core.env_steps
        for _ in range(chunks_per_block):
            chunks, segments = core.collect_chunk()
            if publish:
                for chunk in chunks:
                    traj_pub.put(chunk)
                for segment in segments:
                    seg_pub.put(segment)
        timing[publish][0] += time.perf_counter() - start
        timing[publish][1] += core.env_steps - steps0
    node.close()
    sink.kill()
    sink.wait()
    router.close()
    with_tx = timing[True][1] / timing[True][0]
    without = timing[False][1] / timing[False][0]
    report("actor_overhead", with_tx / without, 0.85, steps_per_s_publishing=round(with_tx, 1),
           steps_per_s_no_transport=round(without, 1), env_steps=core.env_steps)


if __name__ == "__main__":
    main()
