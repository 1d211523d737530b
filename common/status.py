"""``launch.py status``: who is on the bus (liveliness) and each node's latest counters."""
from __future__ import annotations

import json
import sys
import time

from common.config import build_arg_parser, parse_config
from common.summary import StatsBoard, format_table_4_1
from common.transport import alive_nodes, describe_runs, open_session
from common.wire import Keys


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py status", __doc__)
    parser.add_argument("--wait", type=float, default=3.0, help="seconds to listen for stats")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    args, cfg = parse_config(parser, argv)
    try:
        session = open_session(cfg.transport)
    except ConnectionError as exc:
        print(f"status: {exc}", file=sys.stderr)
        return 1
    try:
        board = StatsBoard(session, cfg.run.name)
        time.sleep(args.wait)
        nodes = alive_nodes(session, Keys(cfg.run.name))
        summary = board.summary(wall_seconds=0.0)
        board.close()
        others = "" if nodes else describe_runs(session, cfg.run.name)
    finally:
        session.close()
    if args.json:
        print(json.dumps({"alive": nodes, **summary}, indent=2))
        return 0
    where = ", ".join(cfg.transport.connect)
    if not nodes:
        print(f"status: nobody is on run {cfg.run.name!r} at {where} ({others}; pick one with --run-name)",
              file=sys.stderr)
        return 1
    print(f"run {cfg.run.name!r} at {where}; alive:", ", ".join(nodes))
    if board.nodes("preference"):
        print("labels (thesis table 4.1):")
        print("\n".join(format_table_4_1(summary["table_4_1"])))
    for name, counters in summary["nodes"].items():
        shown = ", ".join(f"{k}={v:g}" for k, v in sorted(counters.items()) if not k.startswith("sent/"))
        print(f"  {name}: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
