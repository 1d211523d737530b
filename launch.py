#!/usr/bin/env python
"""HPPG — Human-Guided Phasic Policy Gradient over Zenoh. One entry point for every process.

  python launch.py all --run-dir runs/demo --max-env-steps 5000 --labeller synthetic
  python launch.py router --listen tcp/0.0.0.0:7447
  python launch.py learner --connect tcp/HOST:7447
  python launch.py label --connect tcp/HOST:7447            # a labeller's browser client

Run `python launch.py <command> --help` for each command's options.
"""
from __future__ import annotations

import importlib
import os
import sys

# opencv's own warnings (read only at import, so set before any module imports cv2); its FFmpeg wrapper's
# per-clip "VP80 tag is not supported" line bypasses this and is silenced in preference_service/clips.py
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

COMMANDS = {
    "all": ("common.supervisor", "router + actors + learner + reward + preference (+ labeller) on this machine"),
    "router": ("common.router", "a Zenoh router (services elsewhere connect to it with --connect)"),
    "actor": ("actors.service", "a rollout actor: steps envs, publishes trajectory chunks and clips"),
    "learner": ("learner.service", "the PPG learner: trains on chunks, publishes policy weights"),
    "reward": ("reward_service.service", "the reward service: trains the reward ensemble on preferences"),
    "preference": ("preference_service.service", "the preference service: stores clips, serves pairs, stores labels"),
    "label": ("preference_service.label_client", "a labeller: browser client, or --synthetic teacher"),
    "status": ("common.status", "who is on the bus and their counters"),
    "bc": ("learner.bc", "behavioural cloning of a VPT policy on demonstrations"),
    "record": ("actors.record", "record Crafter demonstrations (scripted policy or checkpoint)"),
    "compare": ("preference_service.compare_service", "people (or a simulated teacher) compare checkpoints: win rates, TrueSkill"),
    "eval": ("learner.evaluate", "judge a checkpoint (or --random): returns, achievements, Crafter score, videos, r̂ vs r"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [__doc__.strip(), "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"launch.py: unknown command {command!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[command][0])
    try:
        return int(module.main(rest) or 0)
    except ConnectionError as exc:   # e.g. no router at --connect: the message says where, a traceback adds nothing
        print(f"launch.py {command}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
