"""``launch.py router``: a Zenoh router in this Python process (no zenohd binary needed)."""
from __future__ import annotations

import sys
import threading

from common.config import build_arg_parser, parse_config
from common.stop_signals import stop_on_signals
from common.transport import open_router


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py router", __doc__)
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable); default tcp/127.0.0.1:7447. "
                             "Use tcp/0.0.0.0:7447 to accept services and labellers from other hosts")
    parser.add_argument("--users-file", default="",
                        help="file of user:password lines; clients must then pass --set transport.user=... "
                             "--set transport.password=...")
    args, cfg = parse_config(parser, argv)
    listen = args.listen or cfg.transport.listen or ["tcp/127.0.0.1:7447"]
    stop = threading.Event()
    stop_on_signals(stop, "router")
    session = open_router(cfg.transport, listen, args.users_file)
    print(f"router listening on {', '.join(listen)}", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
