"""The labeller's local web server (stdlib ``http.server``, threaded): the page in ``web/`` talks to it, it
talks Zenoh to the preference service.

Routes: ``GET /`` (+ ``/app.js``, ``/style.css``) the page; ``POST /api/pair`` leases the next pair, as JSON
(or ``{"status": "none" | "unreachable", "message": ...}``); ``GET /clip/<pair>/<left|right>`` the clip bytes
(always ``video/webm``, with HTTP Range support, which Chromium uses for media); ``POST /api/label``
``{label_id, pair_id, lease_id, choice, time_taken_s}`` → the service's ack. The page makes the label id once
per pair and resends the same id until acked, and this server retries each label over Zenoh too, so nothing
is stored twice.

Only the labeller's own browser may act (docs/security.md): the page's address carries a per-labeller token in
its fragment (``/#token=...``, never sent in a request line), which the page sends as ``X-HPPG-Token`` (clips:
``?token=``); every request must name this server in ``Host`` (no DNS rebinding), a POST must come from this
server's ``Origin``, and a lease is only taken by POST. Every reply carries nosniff, a CSP with
``frame-ancestors 'none'`` and no referrer.
"""
from __future__ import annotations

import json
import logging
import os
import hmac
import re
import secrets
import signal
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from common.stop_signals import StopSignals
from common.transport import Node
from common.wire import LabelSubmit, WireError, encode
from preference_service.label_client import LabelLink, ServiceUnreachable

log = logging.getLogger("hppg.label.web")

WEB_DIR = Path(__file__).with_name("web")
STATIC = {"/": ("index.html", "text/html; charset=utf-8"),
          "/index.html": ("index.html", "text/html; charset=utf-8"),
          "/app.js": ("app.js", "text/javascript; charset=utf-8"),
          "/style.css": ("style.css", "text/css; charset=utf-8")}
MAX_BODY = 64 * 1024
_CLIP_RE = re.compile(r"^/clip/([A-Za-z0-9_.\-]{1,128})/(left|right)$")
_RANGE_RE = re.compile(r"^bytes=(\d*)-(\d*)$")
CLIP_TYPE = "video/webm"   # fixed: a type from the wire (text/html, say) would let a clip run script here
SECURITY_HEADERS = {"X-Content-Type-Options": "nosniff", "X-Frame-Options": "DENY", "Referrer-Policy": "no-referrer",
                    "Content-Security-Policy": "default-src 'self'; media-src 'self'; object-src 'none'; "
                                               "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"}


class LabelApp:
    """State behind the page: the Zenoh link (opened in the background, retried) and the current clips."""

    def __init__(self, cfg, labeller: str, token: str | None = None):
        self.cfg, self.labeller = cfg, labeller
        self.token = token or secrets.token_urlsafe(18)   # in the page's address; required on every API call
        self.endpoints = ", ".join(cfg.transport.connect) or "(no --connect given)"
        self.link: LabelLink | None = None
        self.node: Node | None = None
        self.connect_error = f"connecting to the preference service at {self.endpoints} ..."
        self.stop = threading.Event()
        self._clips: dict[str, tuple[bytes, bytes, str]] = {}
        self._lock = threading.Lock()
        self._problem = ""   # the last problem told on the terminal ("" = none)

    def tell(self, problem: str) -> None:
        """Say a problem on the terminal too (the page is not where everyone looks), once until it changes."""
        with self._lock:
            if problem == self._problem:
                return
            before, self._problem = self._problem, problem
        if problem:
            log.warning("%s", problem)
        elif before:
            log.info("the preference service answers again")

    def connect_forever(self) -> None:
        while not self.stop.is_set() and self.link is None:
            try:
                self.node = Node(self.cfg, "label", self.labeller, handle_signals=False)
                self.link = LabelLink(self.node, self.labeller, self.cfg.label.query_timeout_s)
                log.info("connected to %s", self.endpoints)
            except ConnectionError as exc:
                self.connect_error = f"{exc} (retrying every 2 s)"
                self.tell(self.connect_error)
                self.stop.wait(2.0)

    def close(self) -> None:
        self.stop.set()
        if self.node is not None:
            self.node.close()

    def _unreachable(self, text: str) -> dict:
        return {"status": "unreachable", "message": text, "labeller": self.labeller}

    def api_pair(self) -> dict:
        if self.link is None:
            return self._unreachable(self.connect_error)
        try:
            offer = self.link.next_pair(want_clips=True)
        except ServiceUnreachable as exc:
            problem = f"connected, but {exc}; is the training run (launch.py all / launch.py preference) up?"
            self.tell(problem)
            return self._unreachable(problem)
        self.tell("")
        base = {"labeller": self.labeller, "labelled": offer.labelled, "waiting": offer.waiting,
                "task_text": offer.task_text, "evaluation": offer.evaluation}
        if offer.status != "ok":
            return {**base, "status": "none", "message": offer.message or "no pair is waiting yet"}
        with self._lock:
            self._clips[offer.pair_id] = (offer.left_clip, offer.right_clip, offer.clip_mime)
            while len(self._clips) > 4:
                self._clips.pop(next(iter(self._clips)))
        return {**base, "status": "ok", "pair_id": offer.pair_id, "lease_id": offer.lease_id,
                "lease_expires_s": offer.lease_expires_s, "mime": CLIP_TYPE,
                "left_url": f"/clip/{offer.pair_id}/left?token={self.token}",
                "right_url": f"/clip/{offer.pair_id}/right?token={self.token}"}

    def clip(self, pair_id: str, side: str) -> tuple[bytes, str] | None:
        with self._lock:
            entry = self._clips.get(pair_id)
        if entry is None:
            return None
        return (entry[0] if side == "left" else entry[1]), CLIP_TYPE

    def api_label(self, body: dict) -> tuple[int, dict]:
        try:
            label = LabelSubmit(label_id=str(body["label_id"]), pair_id=str(body["pair_id"]),
                                lease_id=str(body["lease_id"]), choice=str(body["choice"]), labeller=self.labeller,
                                time_taken_s=float(body.get("time_taken_s", 0.0)))
            encode(label)   # validates ids, choice, finite time
        except (KeyError, TypeError, ValueError, WireError) as exc:
            return HTTPStatus.BAD_REQUEST, {"status": "error", "message": f"bad label: {exc}"}
        if self.link is None:
            return HTTPStatus.SERVICE_UNAVAILABLE, self._unreachable(self.connect_error)
        try:
            ack = self.link.submit(label, retry_for_s=20.0)
        except ServiceUnreachable:
            return HTTPStatus.SERVICE_UNAVAILABLE, self._unreachable(
                "the preference service did not acknowledge the label; it will be resent")
        with self._lock:   # the page moves on to the next pair whatever the answer
            self._clips.pop(label.pair_id, None)
        return HTTPStatus.OK, {"status": ack.status, "message": ack.message, "label_id": ack.label_id}


class Handler(BaseHTTPRequestHandler):
    app: LabelApp   # set on the subclass made by make_server
    server_version = "hppg-label/1"

    def log_message(self, fmt, *args):   # quiet: one debug line per request
        log.debug("%s " + fmt, self.address_string(), *args)

    def _send(self, code: int, body: bytes, ctype: str, extra: dict | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for k, v in {**SECURITY_HEADERS, **(extra or {})}.items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, code: int, data: dict) -> None:
        self._send(code, json.dumps(data).encode(), "application/json")

    def _refused(self, post: bool) -> str:
        """Why this request may not act for the labeller ("" when it may)."""
        port = self.server.server_address[1]
        own = {f"{h}:{port}" for h in ("127.0.0.1", "localhost", "[::1]", self.server.server_address[0])}
        host = self.headers.get("Host", "")
        if host not in own:
            return f"Host {host[:80]!r} is not this labelling server"
        origin = self.headers.get("Origin")
        if post and origin is not None and origin != f"http://{host}":
            return f"Origin {origin[:80]!r} is not this labelling page"
        query = dict(p.split("=", 1) for p in self.path.partition("?")[2].split("&") if "=" in p)
        token = self.headers.get("X-HPPG-Token") or query.get("token", "")
        if not hmac.compare_digest(token.encode(), self.app.token.encode()):
            return "missing or wrong token: open the address launch.py label printed"
        return ""

    def do_HEAD(self):
        self.do_GET()

    def do_GET(self):
        path = self.path.split("?", 1)[0]
        refused = self._refused(post=False)
        if path in STATIC and not refused.startswith("Host"):   # the page itself holds nothing; the API does
            name, ctype = STATIC[path]
            self._send(HTTPStatus.OK, (WEB_DIR / name).read_bytes(), ctype)
        elif refused:
            self._json(HTTPStatus.FORBIDDEN, {"status": "error", "message": refused})
        elif path == "/api/pair":
            self._json(HTTPStatus.METHOD_NOT_ALLOWED, {"status": "error", "message": "a lease is taken by POST"})
        elif m := _CLIP_RE.match(path):
            found = self.app.clip(m.group(1), m.group(2))
            if found is None:
                self._json(HTTPStatus.NOT_FOUND, {"status": "error", "message": "no such clip (pair done?)"})
            else:
                self._send_media(*found)
        else:
            self._json(HTTPStatus.NOT_FOUND, {"status": "error", "message": f"no page {path}"})

    def _send_media(self, data: bytes, ctype: str) -> None:
        rng = _RANGE_RE.match(self.headers.get("Range", "").strip())
        if rng is None or not (rng.group(1) or rng.group(2)):
            self._send(HTTPStatus.OK, data, ctype, {"Accept-Ranges": "bytes"})
            return
        size = len(data)
        if rng.group(1):
            start = int(rng.group(1))
            end = min(int(rng.group(2)), size - 1) if rng.group(2) else size - 1
        else:   # suffix range: the last N bytes
            start, end = max(size - int(rng.group(2)), 0), size - 1
        if start >= size or start > end:
            self._send(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE, b"", ctype, {"Content-Range": f"bytes */{size}"})
            return
        self._send(HTTPStatus.PARTIAL_CONTENT, data[start:end + 1], ctype,
                   {"Accept-Ranges": "bytes", "Content-Range": f"bytes {start}-{end}/{size}"})

    def do_POST(self):
        refused = self._refused(post=True)
        if refused:
            self._json(HTTPStatus.FORBIDDEN, {"status": "error", "message": refused})
            return
        if self.path == "/api/pair":
            length = int(self.headers.get("Content-Length") or 0)
            self.rfile.read(min(max(length, 0), MAX_BODY))   # the body says nothing; the connection stays in step
            self._json(HTTPStatus.OK, self.app.api_pair())
            return
        if self.path != "/api/label":
            self._json(HTTPStatus.NOT_FOUND, {"status": "error", "message": f"no endpoint {self.path}"})
            return
        length = int(self.headers.get("Content-Length") or 0)
        if length <= 0 or length > MAX_BODY:
            self._json(HTTPStatus.BAD_REQUEST, {"status": "error", "message": "label body missing or too big"})
            return
        try:
            body = json.loads(self.rfile.read(length))
            if not isinstance(body, dict):
                raise ValueError("expected a JSON object")
        except ValueError as exc:
            self._json(HTTPStatus.BAD_REQUEST, {"status": "error", "message": f"bad JSON: {exc}"})
            return
        code, reply = self.app.api_label(body)
        self._json(code, reply)


def make_server(app: LabelApp, host: str, port: int) -> ThreadingHTTPServer:
    handler = type("BoundHandler", (Handler,), {"app": app})
    server = ThreadingHTTPServer((host, port), handler)
    server.daemon_threads = True
    return server


def serve_labelling_page(cfg, labeller: str) -> int:
    app = LabelApp(cfg, labeller)
    try:
        server = make_server(app, cfg.label.http_host, cfg.label.http_port)
    except OSError as exc:
        print(f"launch.py label: cannot serve on {cfg.label.http_host}:{cfg.label.http_port}: {exc}",
              file=sys.stderr)
        return 1
    host, port = server.server_address[:2]
    connector = threading.Thread(target=app.connect_forever, daemon=True, name="zenoh-connect")
    connector.start()

    def on_signal(count: int, signum: signal.Signals) -> None:   # on the watcher thread, not in the handler
        if count == 1:
            threading.Thread(target=server.shutdown, daemon=True).start()
        else:
            os._exit(128 + signum.value)

    StopSignals(on_signal)
    print(f"labelling page for {labeller}: open http://{host}:{port}/#token={app.token} in your browser "
          f"(preference service via {app.endpoints})", flush=True)
    try:
        server.serve_forever(poll_interval=0.2)
    finally:
        server.server_close()
        app.close()
    return 0

