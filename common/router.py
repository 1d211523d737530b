"""``launch.py router``: a Zenoh router in this Python process (no zenohd binary needed)."""
from __future__ import annotations

import sys
import threading
from pathlib import Path

from common.config import build_arg_parser, parse_config
from common.security import client_settings, make_secure_dir
from common.stop_signals import stop_on_signals
from common.transport import open_router


def main(argv: list[str]) -> int:
    parser = build_arg_parser("launch.py router", __doc__)
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable); default tcp/127.0.0.1:7447. "
                             "Use tcp/0.0.0.0:7447 to accept services and labellers from other hosts")
    parser.add_argument("--users-file", default="",
                        help="file of user:password lines; clients must then pass --set transport.user=... "
                             "--set transport.password_file=... (or $HPPG_ZENOH_PASSWORD)")
    parser.add_argument("--secure", metavar="DIR", default="",
                        help="TLS + user/password + per-role ACL (docs/security.md): creates a CA, certificates, "
                             "credentials and zenoh JSON5 configs in DIR (kept if DIR/router.json5 exists)")
    parser.add_argument("--host", action="append", default=[], metavar="NAME",
                        help="--secure: a name or address clients reach this router by (certificate SAN; repeatable)")
    parser.add_argument("--labeller", action="append", default=[], metavar="USER",
                        help="--secure: a labeller account to create (repeatable)")
    parser.add_argument("--mtls", action="store_true", help="--secure: clients need a certificate of the CA too")
    args, cfg = parse_config(parser, argv)
    default_listen = "tls/127.0.0.1:7447" if args.secure else "tcp/127.0.0.1:7447"
    listen = args.listen or cfg.transport.listen or [default_listen]
    if args.secure:
        router_json5 = Path(args.secure) / "router.json5"
        if not router_json5.exists():
            make_secure_dir(args.secure, cfg.run.name, args.host, listen, args.labeller, args.mtls)
            print(f"made a CA, certificates and credentials in {args.secure}", flush=True)
        cfg.transport.zenoh_config = str(router_json5)
        if any(not ep.startswith("tls/") for ep in listen):
            parser.error("--secure listens on tls/ endpoints only")
    stop = threading.Event()
    stop_on_signals(stop, "router")
    session = open_router(cfg.transport, listen, args.users_file)
    print(f"router listening on {', '.join(listen)}", flush=True)
    if args.secure:
        print(f"services connect with --connect {listen[0]} "
              + " ".join(client_settings(args.secure, "<role>")[1::2]), flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
